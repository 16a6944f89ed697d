"""Stage 03_head_pose: head → camera rigid transforms and intrinsics for every ingested frame.

The tracking front end of the phone pipeline (URAvatar, Sec. 3.3: a phone scan is tracked with
a generic head before the avatar is fitted to it; docs/phone_stages.md, 03_head_pose):

1. Intrinsics (`choose_intrinsics`): COLMAP's shared refined camera (02_colmap/cameras.json)
   when present; else the capture's `provided_intrinsics` (an importer read a calibration);
   else square pixels, the principal point at the image centre and the focal length that
   best explains the static-head frames (`focal_search`: the profile of the landmark fitting
   cost of step 3 over a log grid of 0.5–1.6 × the long image side, refined by golden
   section; a phone's main camera lies near 0.8–1.2 ×).
2. PnP (`solve_frame_pnp`): per frame, `cv2.solvePnPRansac` of the 2D landmarks against 3D
   landmarks, sampling only points expressions barely move, then `cv2.solvePnPRefineLM` on
   every point consistent with that pose (landmark reprojection refinement).
3. Subject landmarks (`fit_subject_landmarks`): the template is the average head, not the
   subject. The neutral orbit sees the still head from many sides, so the subject's own 3D
   landmarks (and iris centres) are triangulated from the static-head frames, regularised
   toward the template (a MAP estimate with the template as prior). With COLMAP the cameras
   are COLMAP's (metric, head frame); without, PnP and triangulation alternate, each result
   re-aligned to the template by a similarity (the template fixes the head frame and the
   scale, which a single moving camera cannot observe). Every frame is then solved against
   the subject's landmarks.
4. Temporal smoothing (`smooth_poses`): per segment, outliers (far from the interpolation of
   their neighbours) are dropped, then adaptive local-quadratic smoothing with the
   intersection-of-confidence-intervals rule (`ici_smooth`), rotations in the tangent space of
   SO(3) at each frame, each pose weighted by its PnP covariance. Frames without a pose are
   interpolated from their neighbours (`interpolate_poses`).
5. COLMAP fusion (`fuse_colmap`): in the static-head segments the head is the world, so a
   registered frame's COLMAP camera is its head → camera; elsewhere PnP stands.
   `pose_consistency` reports PnP (against the template, and against the subject landmarks)
   versus COLMAP on the frames both cover.
6. The world pose of every camera (`world_cameras`, for the neck in uravatar.capture.gaze):
   COLMAP's camera where registered; in static-head frames the head pose itself; elsewhere
   the rotation from the nearest posed frame found by aligning the room behind the person
   (`align_rotation`, `BackgroundSettings`), with the camera centre held there; where that
   fails the camera is held at the nearest posed frame (the shoulders fixed relative to the
   camera since then). A capture with neither a static head nor COLMAP takes the head's pose
   in its first tracked frame as the rest pose.

Conventions: head frame of the template (metres, y up, z out of the face, x to the subject's
left); x_cam = R x_head + t (OpenCV camera: x right, y down, z forward).
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from uravatar.capture import landmark_layouts as layouts
from uravatar.capture import segments as seg
from uravatar.capture.capture_mode import MODE_FILE, MODE_HANDHELD, MODE_STILL_CAMERA
from uravatar.capture.ingest_frames import FRAMES_CSV, read_ingested_frames
from uravatar.io.arrays import load_npz
from uravatar.io.errors import StageInputError
from uravatar.io.images import read_png

if TYPE_CHECKING:  # gaze builds on this module; only its result type is named here
    from uravatar.capture.gaze import GazeAndNeck
    from uravatar.geometry.head_template import HeadTemplate

STAGE = "head_pose"
SOURCE_COLMAP = "colmap"
SOURCE_PNP = "pnp"
SOURCE_INTERPOLATED = "interpolated"
SOURCES = (SOURCE_COLMAP, SOURCE_PNP, SOURCE_INTERPOLATED)
WORLD_COLMAP = "colmap"
WORLD_STATIC_HEAD = "static_head"
WORLD_BACKGROUND = "background"
WORLD_HELD = "held"
WORLD_FIXED = "fixed_camera"
INTRINSICS_COLMAP = "colmap"
INTRINSICS_PROVIDED = "provided"
INTRINSICS_ESTIMATED = "estimated"
FRAME_NAME = "{k:05d}.png"
SKIN = np.arange(layouts.IBUG_POINTS)
IRISES = np.array([layouts.LEFT_IRIS, layouts.RIGHT_IRIS])


@dataclass(frozen=True)
class HeadPoseSettings:
    """Tunables of the head-pose stage.

    Fields:
        min_confidence: 0.1; a landmark counts as observed above this confidence (as in
            01_landmarks).
        iris_min_confidence: 0.3 for the iris centres (an occluded iris is a guess).
        min_points: 8 observed skin landmarks for a frame's PnP (6 is the minimum of the
            solvers; a couple more keeps RANSAC meaningful).
        exclude_jaw_contour: False; drop the jaw contour (iBUG 0–16) from PnP. Detectors put
            those points on the silhouette, not on fixed skin; enable for detector landmarks
            whose contour slides. The synthetic world's contour is fixed skin.
        stable_landmarks: the points expressions barely move, which RANSAC samples from:
            the jaw contour above the mouth (0–3, 13–16), the nose (27–35) and the eye corners
            (36, 39, 42, 45). An open jaw moves a third of the 68 points coherently, enough
            to win a RANSAC vote over all of them.
        detector_ransac_threshold: 0.04 of the short side for detector landmarks (MediaPipe on
            a real face): the average template's proportions differ from a real face's by a
            few percent of the face, more than 0.02 allows (measured on the real selfie).
        ransac_threshold: 0.02 of the image's short side as the RANSAC inlier threshold
            (detector noise scales with resolution; 3.6 px at 180 px).
        ransac_iterations: 300; ransac_confidence: 0.999.
        min_inlier_fraction: 0.5; fewer inliers than this fraction of the observed points
            rejects the frame's PnP (then it is interpolated).
        focal_range: (0.5, 1.6) × the long image side, the focal search interval when no
            calibration exists; focal_steps: 12 log-spaced candidates, then
            focal_refinements: 8 golden-section steps around the best.
        focal_frames: 24 frames (evenly spread static-head frames) score each candidate.
        shape_iterations: 3 alternations of PnP and triangulation without COLMAP cameras.
        shape_prior_m: 0.006; σ of the template prior in the landmark triangulation (the
            synthetic identities and real adults differ from the mean by a few millimetres).
        landmark_sigma_px: 1.0 at 180 px short side; assumed σ of detector landmarks, scaled
            with the image (weighs observations against the prior).
        min_shape_frames: 6 static-head frames with PnP are needed to fit subject landmarks;
            fewer keeps the template.
        huber_px: 2.0 at 180 px; robust loss scale of triangulation residuals.
        smoothing: True; robust adaptive temporal smoothing of the poses (`smooth_poses`).
        bandwidths: (0, 0.5, 1, 2, 4) frame spacings (the median time between selected
            frames) tried by the ICI rule; ici_gamma: 2.0, the width of its intervals;
            smoothing_degree: 2, local quadratic fits (an orbit accelerates; local-linear
            fits would flatten its turns).
        outlier_rotation_deg: 6.0 and outlier_translation: 0.04 of the head size; a pose
            further than this (or than half the motion between its neighbours) from the
            interpolation of its neighbours is an outlier.
        static_segment_pattern: "neutral"; segments whose name matches (case-insensitive)
            hold a still head (the neutral orbit; Goliath's NeutralScan). A capture without
            segments counts as one static-head orbit.
        detector_landmarks: False; True for a face detector's landmarks (set by
            for_landmark_source): their eye corners bracket the iris at rest.
        gaze_segment_pattern: "gaze"; static-head segments whose name also matches have the
            eyes moving (Goliath's NeutralScanGaze): their iris centres are not triangulated
            (the eyeball fit assumes the eyes look straight ahead, uravatar.capture.gaze).
    """

    min_confidence: float = 0.1
    iris_min_confidence: float = 0.3
    min_points: int = 8
    exclude_jaw_contour: bool = False
    stable_landmarks: tuple[int, ...] = (
        0,
        1,
        2,
        3,
        13,
        14,
        15,
        16,
        27,
        28,
        29,
        30,
        31,
        32,
        33,
        34,
        35,
        36,
        39,
        42,
        45,
    )
    ransac_threshold: float = 0.02
    detector_ransac_threshold: float = 0.04
    ransac_iterations: int = 300
    ransac_confidence: float = 0.999
    min_inlier_fraction: float = 0.5
    focal_range: tuple[float, float] = (0.5, 1.6)
    focal_steps: int = 12
    focal_refinements: int = 8
    focal_frames: int = 24
    shape_iterations: int = 3
    shape_prior_m: float = 0.006
    landmark_sigma_px: float = 1.0
    min_shape_frames: int = 6
    huber_px: float = 2.0
    smoothing: bool = True
    bandwidths: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 4.0)
    ici_gamma: float = 2.0
    smoothing_degree: int = 2
    outlier_rotation_deg: float = 6.0
    outlier_translation: float = 0.04
    static_segment_pattern: str = "neutral"
    gaze_segment_pattern: str = "gaze"
    detector_landmarks: bool = False

    def for_landmark_source(self, source: str) -> "HeadPoseSettings":
        """The settings for landmarks from `source` (01_landmarks' `source`): detector landmarks
        put the jaw contour on the silhouette, where it slides, and fit the template less
        tightly, so PnP drops the contour and widens its inlier threshold."""
        if source != "mediapipe":
            return self
        return replace(
            self,
            exclude_jaw_contour=True,
            ransac_threshold=self.detector_ransac_threshold,
            detector_landmarks=True,
        )


@dataclass(frozen=True)
class BackgroundSettings:
    """Camera rotations of frames COLMAP did not register, from the room (the static scene).

    Each such frame is aligned to the nearest frame with a world pose (a COLMAP camera, or a
    static-head frame whose head pose is its world pose) by direct photometric alignment of
    the background (outside the dilated person masks) under a rotation-only warp
    x' = K R K⁻¹ x (Gauss–Newton, coarse to fine, Huber weights on intensity residuals). The
    camera centre is held at the reference frame's: the translation of a hand-held phone
    between the two (centimetres) against a room metres away biases the rotation by about
    translation / depth (≈ 1.5° for 6 cm at 2.2 m). Frames that fail to align keep the
    reference's world pose (the shoulders fixed relative to the camera since then).

    Fields:
        enabled: True.
        mask_dilation: 0.03 of the short side; the person mask grows by this so the moving
            silhouette and its blur stay out.
        levels: 3 pyramid levels; iterations: 20 Gauss–Newton steps per level.
        blur_px: 0.8, Gaussian pre-blur σ (pixels at full resolution).
        min_gradient: 0.01 (intensity per pixel, 0..1 images); only textured pixels enter.
        huber: 0.04 intensity; robust scale of the photometric residual.
        min_pixels: 150 background pixels (per 180 × 320 frame, scaled by area) must overlap.
        max_rms: 0.08; a larger final photometric RMS rejects the alignment.
        max_rotation_deg: 30.0; a larger rotation from the reference rejects it.
    """

    enabled: bool = True
    mask_dilation: float = 0.03
    levels: int = 3
    iterations: int = 20
    blur_px: float = 0.8
    min_gradient: float = 0.01
    huber: float = 0.04
    min_pixels: int = 150
    max_rms: float = 0.08
    max_rotation_deg: float = 30.0


# ----------------------------------------------------------------------------- inputs


@dataclass
class HeadPoseInputs:
    """What 03_head_pose reads.

    Fields:
        points [K, 70, 2] float64 pixels, confidence [K, 70], valid [K] (01_landmarks).
        width, height: frame size; timestamps [K] seconds; segment [K] names ("" if none).
        static [K] bool: the head is still (a static-head segment).
        provided_intrinsics: capture.json's dict or None.
        colmap: {k: {"K", "dist", "R", "t"}} of registered frames (empty without 02_colmap).
        frames_dir, masks_dir: 00_ingest/frames and 01_landmarks/masks (for the background).
        capture_mode: 02_colmap's capture_mode.json mode ("" without it; uravatar.capture.
            capture_mode): ``still_camera`` keeps one fixed camera as the world.
        rigid [K] bool or None: frames whose face is neutral, so the head is one rigid shape
            (subject landmarks and the focal search use them); None: the static frames.
    """

    points: np.ndarray
    confidence: np.ndarray
    valid: np.ndarray
    width: int
    height: int
    timestamps: np.ndarray
    segment: np.ndarray
    static: np.ndarray
    provided_intrinsics: dict | None = None
    colmap: dict[int, dict] = field(default_factory=dict)
    frames_dir: Path | None = None
    masks_dir: Path | None = None
    capture_mode: str = ""
    rigid: np.ndarray | None = None

    @property
    def count(self) -> int:
        return int(self.points.shape[0])

    @property
    def labelled(self) -> bool:
        return any(str(s) for s in self.segment)

    @property
    def rigid_frames(self) -> np.ndarray:
        return self.static if self.rigid is None else self.rigid


def _fail(subject: str, problem: str, fix: str) -> StageInputError:
    return StageInputError(STAGE, subject, problem, fix)


def _rerun(subject: str, stage: str) -> str:
    return f"rerun the {stage} stage (delete results/subjects/{subject}/{stage})"


def read_colmap_cameras(path: Path, count: int, subject: str) -> dict[int, dict]:
    """02_colmap/cameras.json → {output k: {"K" [3,3], "dist" [n], "R" [3,3], "t" [3]}}."""
    try:
        record = json.loads(Path(path).read_text())
        cams = {}
        for frame in record["frames"]:
            k = int(frame["output"])
            R = np.asarray(frame["R"], float).reshape(3, 3)
            if not 0 <= k < count or not np.allclose(R @ R.T, np.eye(3), atol=1e-4):
                raise ValueError(f"frame {k}: index outside 0..{count - 1} or R not a rotation")
            cams[k] = {
                "K": np.asarray(frame["K"], float).reshape(3, 3),
                "dist": np.asarray(frame.get("dist") or [], float).reshape(-1),
                "R": R,
                "t": np.asarray(frame["t"], float).reshape(3),
            }
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise _fail(
            subject, f"cannot read COLMAP cameras {path} ({exc})", _rerun(subject, "02_colmap")
        ) from exc
    return cams


def static_flags(segment: np.ndarray, pattern: str) -> np.ndarray:
    """[K] bool: frames of a segment whose name matches `pattern`; all frames when no frame
    has a segment (the capture is taken as one neutral orbit)."""
    names = np.asarray(segment, dtype=str)
    if not any(names):
        return np.ones(len(names), bool)
    regex = re.compile(pattern, re.IGNORECASE)
    return np.array([bool(regex.search(n)) for n in names])


def read_inputs(
    ingest_dir: Path, landmarks_dir: Path, colmap_dir: Path | None, subject: str, settings: HeadPoseSettings
) -> HeadPoseInputs:
    """Loads and checks the 00_ingest, 01_landmarks and (optional) 02_colmap folders."""
    ingest_dir, landmarks_dir = Path(ingest_dir), Path(landmarks_dir)
    lm_path = landmarks_dir / "landmarks.npz"
    if not lm_path.is_file():
        raise _fail(subject, f"{lm_path} does not exist", _rerun(subject, "01_landmarks"))
    arrays = load_npz(lm_path)
    points = np.asarray(arrays["points"], np.float64)
    count = points.shape[0]
    confidence = np.asarray(arrays.get("confidence", np.ones(points.shape[:2])), np.float64)
    valid = np.asarray(arrays.get("valid", np.ones(count, bool)), bool)
    if (
        points.ndim != 3
        or points.shape[1:] != (layouts.URAVATAR_POINTS, 2)
        or confidence.shape != points.shape[:2]
        or valid.shape != (count,)
    ):
        raise _fail(
            subject,
            f"{lm_path} holds points {points.shape}, confidence {confidence.shape}, valid {valid.shape}; expected [K, 70, 2], [K, 70], [K]",
            _rerun(subject, "01_landmarks"),
        )

    capture_path = ingest_dir / "capture.json"
    if not capture_path.is_file():
        raise _fail(subject, f"{capture_path} does not exist", _rerun(subject, "00_ingest"))
    try:
        capture = json.loads(capture_path.read_text())
        width, height = int(capture["width"]), int(capture["height"])
    except (ValueError, KeyError, TypeError) as exc:
        raise _fail(
            subject,
            f"{capture_path} is unreadable or lacks width/height ({exc})",
            _rerun(subject, "00_ingest"),
        ) from exc

    timestamps = np.arange(count, dtype=float)
    segment = np.array([""] * count, dtype=object)
    ingested = read_ingested_frames(ingest_dir, subject, STAGE)
    if ingested is not None:
        if ingested.count != count:
            raise _fail(
                subject,
                f"{ingest_dir / FRAMES_CSV} selects {ingested.count} frames but {lm_path} has {count}",
                "rerun 01_landmarks on the current 00_ingest",
            )
        timestamps = ingested.times_or_indices()
        segment = ingested.segment
    else:
        for seg in capture.get("segments") or []:
            if seg.get("start") is not None:
                segment[int(seg["start"]) : int(seg["end"]) + 1] = str(seg["name"])

    colmap = {}
    if colmap_dir is not None:
        cam_path = Path(colmap_dir) / "cameras.json"
        if not cam_path.is_file():
            raise _fail(
                subject,
                f"{cam_path} does not exist",
                _rerun(subject, "02_colmap") + ", or run without --colmap",
            )
        colmap = read_colmap_cameras(cam_path, count, subject)
    capture_mode = ""
    if colmap_dir is not None and (Path(colmap_dir) / MODE_FILE).is_file():
        try:
            capture_mode = str(json.loads((Path(colmap_dir) / MODE_FILE).read_text())["mode"])
        except (ValueError, KeyError, TypeError) as exc:
            raise _fail(
                subject, f"{Path(colmap_dir) / MODE_FILE} is unreadable ({exc})", _rerun(subject, "02_colmap")
            ) from exc
    static = static_flags(segment, settings.static_segment_pattern)
    if capture_mode in (MODE_STILL_CAMERA, MODE_HANDHELD) and not any(segment):
        static = np.zeros(count, bool)  # the head moves in front of the camera: never the world
    masks_dir = landmarks_dir / "masks"
    return HeadPoseInputs(
        points=points,
        confidence=confidence,
        valid=valid,
        width=width,
        height=height,
        timestamps=timestamps,
        segment=segment.astype(str),
        static=static,
        provided_intrinsics=capture.get("provided_intrinsics"),
        colmap=colmap,
        frames_dir=ingest_dir / "frames",
        masks_dir=masks_dir if masks_dir.is_dir() else None,
        capture_mode=capture_mode,
    )


def require_enough_frames(inputs: HeadPoseInputs, min_frames: int, subject: str) -> None:
    """StageInputError unless at least `min_frames` frames have valid landmarks."""
    valid = int(inputs.valid.sum())
    if valid < min_frames:
        raise _fail(
            subject,
            f"only {valid} of {inputs.count} frames have valid landmarks; head tracking needs at least {min_frames}",
            "capture again with the face in view, or lower ingest.min_frames in the config",
        )


# ----------------------------------------------------------------------------- small math


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle in degrees of Ra^T Rb ([..., 3, 3] each)."""
    rel = np.swapaxes(Ra, -1, -2) @ Rb
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def project(points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels [N, 2] of points [N, 3] under x_cam = R x + t."""
    cam = points @ R.T + t
    uv = cam @ K.T
    return uv[:, :2] / uv[:, 2:3]


def invert(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of x' = R x + t ([..., 3, 3], [..., 3])."""
    Rt = np.swapaxes(R, -1, -2)
    return Rt, -np.einsum("...ij,...j->...i", Rt, t)


def similarity(
    source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None
) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama: s, R, t minimising Σ w ‖s R source + t − target‖² ([N, 3] each)."""
    w = np.ones(len(source)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    mu_s, mu_t = w @ source, w @ target
    a, b = source - mu_s, target - mu_t
    cov = (b * w[:, None]).T @ a
    U, S, Vt = np.linalg.svd(cov)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    var = float(w @ (a * a).sum(1))
    s = float(np.trace(np.diag(S) @ D) / max(var, 1e-12))
    return s, R, mu_t - s * R @ mu_s


def undistort(points: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Pixels [..., 2] without lens distortion (OpenCV coefficient order), same K."""
    if dist is None or not np.any(dist):
        return points
    flat = points.reshape(-1, 1, 2).astype(np.float64)
    finite = np.isfinite(flat).all(axis=2)[:, 0]
    out = flat.copy()
    out[finite] = cv2.undistortPoints(flat[finite], K, dist, P=K)
    return out.reshape(points.shape)


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def centred_intrinsics(focal: float, width: int, height: int) -> np.ndarray:
    """Square pixels, principal point at the image centre (OpenCV pixel centres)."""
    return intrinsics_matrix(focal, focal, (width - 1) / 2.0, (height - 1) / 2.0)


# ----------------------------------------------------------------------------- PnP


@dataclass
class FramePose:
    """One frame's PnP: R [3, 3], t [3] head → camera, ok, inliers [L] bool over the model's
    points, rms_px over the inliers, and the pose's standard deviations (radians, metres)."""

    R: np.ndarray
    t: np.ndarray
    ok: bool
    inliers: np.ndarray
    rms_px: float
    sigma_rot: float = float("inf")
    sigma_trans: float = float("inf")


def _scale_px(settings_px: float, width: int, height: int) -> float:
    """A pixel tolerance given at 180 px short side, at this frame size."""
    return settings_px * min(width, height) / 180.0


def pnp_landmark_ids(settings: HeadPoseSettings) -> np.ndarray:
    """The skin landmarks PnP uses (uravatar-70 indices)."""
    ids = SKIN
    if settings.exclude_jaw_contour:
        ids = np.array([i for i in ids if i not in layouts.JAW])
    return ids


def solve_frame_pnp(
    points: np.ndarray,
    observed: np.ndarray,
    model: np.ndarray,
    K: np.ndarray,
    threshold_px: float,
    settings: HeadPoseSettings,
    stable: np.ndarray | None = None,
) -> FramePose:
    """PnP of one frame: cv2.solvePnPRansac (SQPnP minimal sets) on the observed `stable`
    points (those expressions do not move; all points when too few are observed), then
    cv2.solvePnPRefineLM on every point within `threshold_px` of that pose, twice.

    points [L, 2] pixels (undistorted), observed [L] bool, model [L, 3] head-frame points, K,
    stable [L] bool (default all).
    """
    fail = FramePose(np.eye(3), np.zeros(3), False, np.zeros(len(points), bool), float("nan"))
    idx = np.flatnonzero(observed & np.isfinite(points).all(1))
    if len(idx) < settings.min_points:
        return fail
    obj = np.ascontiguousarray(model[idx], np.float64)
    img = np.ascontiguousarray(points[idx], np.float64)
    core = np.ones(len(idx), bool) if stable is None else np.asarray(stable, bool)[idx]
    if core.sum() < settings.min_points:
        core[:] = True
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        obj[core],
        img[core],
        K,
        None,
        iterationsCount=settings.ransac_iterations,
        reprojectionError=threshold_px,
        confidence=settings.ransac_confidence,
        flags=cv2.SOLVEPNP_SQPNP,
    )
    if not ok or inl is None or len(inl) < max(6, settings.min_inlier_fraction * core.sum()):
        return fail
    core_ids = np.flatnonzero(core)[inl.ravel()]
    rvec, tvec = cv2.solvePnPRefineLM(obj[core_ids], img[core_ids], K, None, rvec, tvec)
    inliers = np.zeros(len(idx), bool)
    for _ in range(3):
        R = cv2.Rodrigues(rvec)[0]
        err = np.linalg.norm(project(obj, R, tvec.ravel(), K) - img, axis=1)
        new = err < threshold_px
        if new.sum() < 6 or np.array_equal(new, inliers):
            break
        inliers = new
        rvec, tvec = cv2.solvePnPRefineLM(obj[inliers], img[inliers], K, None, rvec, tvec)
    R, t = cv2.Rodrigues(rvec)[0], tvec.ravel()
    err = np.linalg.norm(project(obj, R, t, K) - img, axis=1)
    if t[2] <= 0 or inliers.sum() < max(6, settings.min_inlier_fraction * len(idx)):
        return fail
    full = np.zeros(len(points), bool)
    full[idx[inliers]] = True
    rms = float(np.sqrt(np.mean(err[inliers] ** 2)))
    sigma_rot, sigma_trans = _pose_spread(obj[inliers], rvec, tvec, K, rms)
    return FramePose(R, t, True, full, rms, sigma_rot, sigma_trans)


def _pose_spread(
    obj: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, K: np.ndarray, rms_px: float
) -> tuple[float, float]:
    """Standard deviations (radians, metres; per component, averaged over axes) of a PnP pose
    from the Gauss–Newton covariance σ² (JᵀJ)⁻¹, σ² the per-axis residual variance."""
    _, jac = cv2.projectPoints(obj, rvec, tvec, K, None)
    J = jac[:, :6]
    dof = max(J.shape[0] - 6, 1)
    var = (rms_px**2) * obj.shape[0] / dof / 2.0  # per image axis
    try:
        cov = var * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return float("inf"), float("inf")
    return float(np.sqrt(np.trace(cov[:3, :3]) / 3.0)), float(np.sqrt(np.trace(cov[3:, 3:]) / 3.0))


def observed_mask(inputs: HeadPoseInputs, settings: HeadPoseSettings) -> np.ndarray:
    """[K, 70] bool: landmark observed (confident, finite) in a valid frame."""
    obs = (inputs.confidence > settings.min_confidence) & np.isfinite(inputs.points).all(2)
    return obs & inputs.valid[:, None]


def solve_all(
    points: np.ndarray,
    observed: np.ndarray,
    model: np.ndarray,
    K: np.ndarray,
    ids: np.ndarray,
    threshold_px: float,
    settings: HeadPoseSettings,
    frames: Sequence[int] | None = None,
) -> list[FramePose | None]:
    """PnP of `frames` (default all) with the landmarks `ids` of `model` [70, 3]."""
    frames = range(len(points)) if frames is None else frames
    stable = np.isin(ids, settings.stable_landmarks)
    out: list[FramePose | None] = [None] * len(points)
    for k in frames:
        out[k] = solve_frame_pnp(
            points[k, ids], observed[k, ids], model[ids], K, threshold_px, settings, stable
        )
    return out


# ----------------------------------------------------------------------------- subject landmarks


def triangulate_landmarks(
    points: np.ndarray,
    observed: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    prior: np.ndarray,
    prior_sigma_m: float,
    sigma_px: float,
    huber_px: float,
    iterations: int = 12,
) -> tuple[np.ndarray, np.ndarray]:
    """MAP 3D landmarks from posed views: Σ_f ρ(‖π_f(X) − u_f‖) / σ_px² + ‖X − prior‖² / σ_prior².

    points [F, L, 2], observed [F, L], R [F, 3, 3], t [F, 3] world → camera, K [3, 3], prior
    [L, 3]. Gauss–Newton with Huber weights, all landmarks at once. Returns X [L, 3] and the
    number of inlying views per landmark [L].
    """
    X = prior.astype(np.float64).copy()
    fx, fy = K[0, 0], K[1, 1]
    obs = observed & np.isfinite(points).all(2)
    u = np.where(obs[..., None], points, 0.0)
    w_prior = 1.0 / prior_sigma_m**2
    for _ in range(iterations):
        cam = np.einsum("fij,lj->fli", R, X) + t[:, None, :]  # [F, L, 3]
        z = np.maximum(cam[..., 2], 1e-6)
        proj = np.stack([fx * cam[..., 0] / z + K[0, 2], fy * cam[..., 1] / z + K[1, 2]], -1)
        r = proj - u  # [F, L, 2]
        norm = np.linalg.norm(r, axis=-1)
        w = np.where(norm <= huber_px, 1.0, huber_px / np.maximum(norm, 1e-12)) * obs / sigma_px**2
        # d proj / d cam, then chain with R
        J_cam = np.zeros((*cam.shape[:2], 2, 3))
        J_cam[..., 0, 0] = fx / z
        J_cam[..., 0, 2] = -fx * cam[..., 0] / z**2
        J_cam[..., 1, 1] = fy / z
        J_cam[..., 1, 2] = -fy * cam[..., 1] / z**2
        J = np.einsum("flab,fbc->flac", J_cam, R)  # [F, L, 2, 3]
        H = np.einsum("fl,flai,flaj->lij", w, J, J) + w_prior * np.eye(3)
        g = np.einsum("fl,flai,fla->li", w, J, r) + w_prior * (X - prior)
        step = np.linalg.solve(H, g[..., None])[..., 0]
        X = X - step
        if np.abs(step).max() < 1e-7:
            break
    cam = np.einsum("fij,lj->fli", R, X) + t[:, None, :]
    proj = cam[..., :2] / np.maximum(cam[..., 2:3], 1e-6) * np.array([fx, fy]) + K[:2, 2]
    inlying = (np.linalg.norm(proj - u, axis=-1) <= 2.0 * huber_px) & obs
    return X, inlying.sum(0)


@dataclass
class SubjectLandmarks:
    """The subject's 3D landmarks [70, 3] in the head frame (skin points, then the iris
    centres), where they came from ("template", "colmap" or "pnp"), the static frames used,
    the similarity scale that aligned them (1 with COLMAP) and the final fitting cost per
    observation (`_map_cost`; inf when not fitted by alternation)."""

    landmarks: np.ndarray
    source: str
    frames: int
    scale: float = 1.0
    cost: float = float("inf")


def fit_subject_landmarks(
    inputs: HeadPoseInputs,
    template_landmarks: np.ndarray,
    K: np.ndarray,
    settings: HeadPoseSettings,
    points: np.ndarray | None = None,
) -> SubjectLandmarks:
    """Subject landmarks from the static-head frames (module docstring, step 3).

    With COLMAP cameras for at least `min_shape_frames` static frames: one triangulation in
    COLMAP's metric head frame. Otherwise PnP and triangulation alternate
    (`shape_iterations`), the result similarity-aligned to the template each time.
    """
    points = inputs.points if points is None else points
    observed = observed_mask(inputs, settings)
    moving_eyes = (
        np.array([bool(re.search(settings.gaze_segment_pattern, n, re.IGNORECASE)) for n in inputs.segment])
        if settings.gaze_segment_pattern
        else np.zeros(inputs.count, bool)
    )
    observed[np.ix_(moving_eyes, IRISES)] = False
    observed[:, IRISES] &= inputs.confidence[:, IRISES] > settings.iris_min_confidence
    if settings.exclude_jaw_contour:
        # A detector's jaw contour is the silhouette, a different skin line in every view: not
        # one 3D point to triangulate (on the real selfie it pulled the jaw 30 mm off).
        observed[:, list(layouts.JAW)] = False
    static = np.flatnonzero(inputs.rigid_frames & inputs.valid)
    sigma = _scale_px(settings.landmark_sigma_px, inputs.width, inputs.height)
    huber = _scale_px(settings.huber_px, inputs.width, inputs.height)
    threshold = settings.ransac_threshold * min(inputs.width, inputs.height)
    registered = [k for k in static if k in inputs.colmap]
    if len(registered) >= settings.min_shape_frames:
        R = np.stack([inputs.colmap[k]["R"] for k in registered])
        t = np.stack([inputs.colmap[k]["t"] for k in registered])
        X, _ = triangulate_landmarks(
            points[registered],
            observed[registered],
            R,
            t,
            K,
            template_landmarks,
            settings.shape_prior_m,
            sigma,
            huber,
        )
        return SubjectLandmarks(X, SOURCE_COLMAP, len(registered))
    if len(static) < settings.min_shape_frames:
        return SubjectLandmarks(template_landmarks.copy(), "template", 0)
    ids = pnp_landmark_ids(settings)
    X = template_landmarks.copy()
    scale, used, cost = 1.0, 0, float("inf")
    for _ in range(settings.shape_iterations):
        poses = solve_all(points, observed, X, K, ids, threshold, settings, frames=static)
        good = [k for k in static if poses[k] is not None and poses[k].ok]
        if len(good) < settings.min_shape_frames:
            break
        used = len(good)
        R = np.stack([poses[k].R for k in good])
        t = np.stack([poses[k].t for k in good])
        inl = np.stack([poses[k].inliers for k in good])
        obs = observed[good].copy()
        obs[:, ids] &= inl  # inliers run over `ids`; RANSAC outliers (expression, mislocated points) leave
        new, _ = triangulate_landmarks(
            points[good], obs, R, t, K, template_landmarks, settings.shape_prior_m, sigma, huber
        )
        cost = _map_cost(
            points[good], obs, R, t, K, new, template_landmarks, settings.shape_prior_m, sigma, huber
        )
        # The template fixes the head frame and scale (gauge of monocular reconstruction).
        s, Rs, ts = similarity(new[SKIN], template_landmarks[SKIN])
        X = new @ Rs.T * s + ts
        scale *= s
    return SubjectLandmarks(X, SOURCE_PNP if used else "template", used, scale, cost)


def _map_cost(
    points: np.ndarray,
    observed: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    X: np.ndarray,
    prior: np.ndarray,
    prior_sigma_m: float,
    sigma_px: float,
    huber_px: float,
) -> float:
    """The objective `triangulate_landmarks` minimises (robust reprojection cost in units of
    σ_px² plus the template prior), per observation."""
    cam = np.einsum("fij,lj->fli", R, X) + t[:, None, :]
    proj = cam[..., :2] / np.maximum(cam[..., 2:3], 1e-6) * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    r = np.linalg.norm(np.where(observed[..., None], proj - np.nan_to_num(points), 0.0), axis=-1)
    huber = np.where(r <= huber_px, r**2, 2 * huber_px * r - huber_px**2)
    data = float(np.sum(huber * observed)) / sigma_px**2
    return (data + float(np.sum((X - prior) ** 2)) / prior_sigma_m**2) / max(int(observed.sum()), 1)


# ----------------------------------------------------------------------------- intrinsics


@dataclass
class Intrinsics:
    """K [3, 3] shared by the frames, dist (OpenCV order) and the source (INTRINSICS_*), with
    the focal-search curve when estimated."""

    K: np.ndarray
    dist: np.ndarray
    source: str
    search: list[tuple[float, float]] = field(default_factory=list)


def focal_search(
    inputs: HeadPoseInputs, template_landmarks: np.ndarray, settings: HeadPoseSettings
) -> Intrinsics:
    """The focal length (square pixels, centred principal point) that best explains the
    static-head frames: for each candidate the subject landmarks and poses are fitted
    (`fit_subject_landmarks`), and the candidate with the least fitting cost (reprojection
    plus template prior, a profile of the MAP objective) wins; a log grid over
    `focal_range`, then golden-section refinement inside the best grid interval."""
    long_side = max(inputs.width, inputs.height)
    pool = np.flatnonzero(inputs.rigid_frames & inputs.valid)
    if len(pool) < settings.min_shape_frames:
        pool = np.flatnonzero(inputs.valid)
    frames = pool[
        np.unique(np.linspace(0, len(pool) - 1, min(settings.focal_frames, len(pool))).round().astype(int))
    ]
    sub = HeadPoseInputs(
        points=inputs.points[frames],
        confidence=inputs.confidence[frames],
        valid=inputs.valid[frames],
        width=inputs.width,
        height=inputs.height,
        timestamps=inputs.timestamps[frames],
        segment=inputs.segment[frames],
        static=np.ones(len(frames), bool),
    )
    cache: dict[float, float] = {}

    def score(log_focal: float) -> float:
        if log_focal not in cache:
            K = centred_intrinsics(float(np.exp(log_focal)), inputs.width, inputs.height)
            cache[log_focal] = fit_subject_landmarks(sub, template_landmarks, K, settings).cost
        return cache[log_focal]

    lo, hi = np.log(long_side * np.array(settings.focal_range))
    grid = np.linspace(lo, hi, settings.focal_steps)
    scores = np.array([score(x) for x in grid])
    best = int(np.argmin(scores))
    a, b = grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)]
    golden = (np.sqrt(5.0) - 1.0) / 2.0
    c, d = b - golden * (b - a), a + golden * (b - a)
    for _ in range(settings.focal_refinements):
        if score(c) < score(d):
            b, d = d, c
            c = b - golden * (b - a)
        else:
            a, c = c, d
            d = a + golden * (b - a)
    best_x = min(cache, key=cache.get)
    search = sorted((float(np.exp(x)), float(v)) for x, v in cache.items())
    return Intrinsics(
        centred_intrinsics(float(np.exp(best_x)), inputs.width, inputs.height),
        np.zeros(5),
        INTRINSICS_ESTIMATED,
        search,
    )


def focal_interval(
    search: list[tuple[float, float]], long_side: int, tolerance: float = 0.02
) -> list[float] | None:
    """The focal lengths (over the long side) whose fitting cost lies within ``tolerance`` of the
    best: the estimate's uncertainty (a clip that turns little constrains the focal length
    little, and the interval says so). None when the focal length was not estimated."""
    if not search:
        return None
    focals = np.array([f for f, _ in search])
    costs = np.array([c for _, c in search])
    near = focals[costs <= costs.min() * (1.0 + tolerance)]
    return [float(near.min() / long_side), float(near.max() / long_side)]


def choose_intrinsics(
    inputs: HeadPoseInputs, template_landmarks: np.ndarray, settings: HeadPoseSettings
) -> Intrinsics:
    """COLMAP's camera (per-element median over registered frames), else provided_intrinsics,
    else `focal_search`."""
    if inputs.colmap:
        Ks = np.stack([c["K"] for c in inputs.colmap.values()])
        n = max(len(c["dist"]) for c in inputs.colmap.values())
        dists = (
            np.stack([np.pad(c["dist"], (0, n - len(c["dist"]))) for c in inputs.colmap.values()])
            if n
            else np.zeros((1, 0))
        )
        return Intrinsics(np.median(Ks, axis=0), np.median(dists, axis=0), INTRINSICS_COLMAP)
    p = inputs.provided_intrinsics
    if p and all(key in p for key in ("fx", "fy", "cx", "cy")) and p.get("plausible", True):
        sx = inputs.width / float(p.get("width", inputs.width))
        sy = inputs.height / float(p.get("height", inputs.height))
        K = intrinsics_matrix(
            p["fx"] * sx, p["fy"] * sy, (p["cx"] + 0.5) * sx - 0.5, (p["cy"] + 0.5) * sy - 0.5
        )
        return Intrinsics(K, np.asarray(p.get("dist") or [], float), INTRINSICS_PROVIDED)
    return focal_search(inputs, template_landmarks, settings)


# ----------------------------------------------------------------------------- smoothing


def noise_sigma(
    times: np.ndarray, values: np.ndarray, valid: np.ndarray, scale: np.ndarray | None = None
) -> np.ndarray:
    """Robust per-component noise σ [D] of a time series values [N, D] (in units of the
    per-sample `scale` [N] when given): the MAD of each valid sample's deviation from the
    interpolation of its neighbours (variance (1 + λ² + (1−λ)²) σ² for white noise)."""
    idx = np.flatnonzero(valid)
    if len(idx) < 3:
        return np.full(values.shape[1], np.inf)
    s = np.ones(len(values)) if scale is None else np.asarray(scale, float)
    a, b, c = idx[:-2], idx[1:-1], idx[2:]
    lam = (times[b] - times[a]) / np.maximum(times[c] - times[a], 1e-12)
    d = values[b] - ((1 - lam)[:, None] * values[a] + lam[:, None] * values[c])
    spread = np.sqrt(s[b] ** 2 + ((1 - lam) * s[a]) ** 2 + (lam * s[c]) ** 2)
    d = d / spread[:, None]
    mad = np.median(np.abs(d - np.median(d, axis=0)), axis=0)
    return np.maximum(1.4826 * mad, 1e-12)


def ici_estimate(
    times: np.ndarray,
    values: np.ndarray,
    have: np.ndarray,
    at: float,
    own: int | None,
    bandwidths: Sequence[float],
    gamma: float,
    scale: np.ndarray,
    sigma: np.ndarray,
    spacing: float,
    degree: int = 1,
) -> tuple[np.ndarray, float]:
    """One sample of `ici_smooth`: the estimate at time `at` [D] and its bandwidth (NaN when
    none is supported). have: indices of usable samples; own: the sample at `at` (or None);
    degree: of the local polynomial (lowered where too few samples support it)."""
    dim = values.shape[1]
    lower, upper = np.full(dim, -np.inf), np.full(dim, np.inf)
    out, chosen = np.full(dim, np.nan), float("nan")
    for h in bandwidths:
        if h <= 0:
            if own is None:
                continue
            est, std = values[own], sigma * scale[own]
        else:
            dt = times[have] - at
            near = np.abs(dt) <= 3.0 * h * spacing
            if near.sum() < 2:
                continue
            w = np.exp(-0.5 * (dt[near] / (h * spacing)) ** 2) / scale[have[near]] ** 2
            x = dt[near] / spacing
            deg = min(degree, len(np.unique(np.round(x, 6))) - 1)
            if deg >= 1:
                A = np.stack([x**p for p in range(deg + 1)], 1)
                lin = np.linalg.solve((A * w[:, None]).T @ A + 1e-12 * np.eye(deg + 1), (A * w[:, None]).T)[0]
            else:
                lin = w / w.sum()
            est, std = lin @ values[have[near]], sigma * np.sqrt(np.sum((lin * scale[have[near]]) ** 2))
        lo, hi = np.maximum(lower, est - gamma * std), np.minimum(upper, est + gamma * std)
        if np.any(lo > hi) and np.isfinite(chosen):
            break
        lower, upper = lo, hi
        out, chosen = est, float(h)
    return out, chosen


def ici_smooth(
    times: np.ndarray,
    values: np.ndarray,
    valid: np.ndarray,
    bandwidths: Sequence[float],
    gamma: float,
    scale: np.ndarray | None = None,
    sigma: np.ndarray | None = None,
    degree: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """Adaptive local-linear smoothing with the intersection-of-confidence-intervals rule
    (Goldenshluger & Nemirovski, "On spatially adaptive estimation of nonparametric
    regression", 1997; Katkovnik, "A new method for varying adaptive bandwidth selection",
    1999): per sample, Gaussian-kernel estimates of growing bandwidth are computed with their
    standard deviations; the largest bandwidth whose interval [ŷ_h ± γ σ_h] still intersects
    those of all smaller ones is kept. Steady stretches are averaged widely, fast motion keeps
    short windows.

    times [N], values [N, D], valid [N], bandwidths ascending in median sample spacings (0 =
    the sample itself), gamma (≈ 2), scale [N] relative noise of each sample (weights 1/scale²;
    default 1), sigma [D] noise at scale 1 (estimated by `noise_sigma` if None). Every sample
    gets an estimate (unobserved ones from their neighbours). Returns [N, D] and the chosen
    bandwidth [N] (NaN where no sample supports any bandwidth).
    """
    values = np.asarray(values, float)
    n, dim = values.shape
    rel = np.ones(n) if scale is None else np.asarray(scale, float)
    sigma = noise_sigma(times, values, valid, rel) if sigma is None else np.asarray(sigma, float)
    spacing = float(np.median(np.diff(times))) if n > 1 else 1.0
    usable = valid & np.isfinite(values).all(1) & np.isfinite(rel)
    have = np.flatnonzero(usable)
    out = np.full((n, dim), np.nan)
    chosen = np.full(n, np.nan)
    for k in range(n):
        out[k], chosen[k] = ici_estimate(
            times,
            values,
            have,
            times[k],
            k if usable[k] else None,
            bandwidths,
            gamma,
            rel,
            sigma,
            spacing,
            degree,
        )
    return out, chosen


def smooth_poses(
    R: np.ndarray,
    t: np.ndarray,
    have: np.ndarray,
    times: np.ndarray,
    groups: np.ndarray,
    head_size: float,
    settings: HeadPoseSettings,
    sigma_rot: np.ndarray | None = None,
    sigma_trans: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust temporal smoothing of head poses within each group (segment).

    R [K, 3, 3], t [K, 3], have [K] (pose present), times [K], groups [K] labels, and each
    pose's noise (sigma_rot [K] radians, sigma_trans [K] metres, from PnP; estimated from the
    series when None). First, outliers: poses further than `outlier_rotation_deg` /
    `outlier_translation` (or half the motion between the neighbours, if more) from the
    interpolation of their two neighbours (slerp; the first and last frame of a group are not
    judged). Then the adaptive ICI
    smoothing (`ici_smooth`) of the rotation vectors in the chart at the group's middle
    rotation and of the translations; a fast orbit keeps short windows, a steady head wide
    ones. Returns smoothed R, t and the outlier flags [K] (outliers are removed, left to
    interpolation).
    """
    R_out, t_out = R.copy(), t.copy()
    outlier = np.zeros(len(R), bool)
    if not settings.smoothing:
        return R_out, t_out, outlier
    rot_limit, trans_limit = settings.outlier_rotation_deg, settings.outlier_translation * head_size
    spacing = np.median(np.diff(times)) if len(times) > 1 else 1.0
    for g in np.unique(groups):
        frames = np.flatnonzero((groups == g) & have)
        # outliers: far from the interpolation of both neighbours (tolerance grows with how far
        # the neighbours are apart, so a fast orbit does not flag its own frames)
        for prev, k, nxt in zip(frames[:-2], frames[1:-1], frames[2:]):
            pred_R = Slerp(times[[prev, nxt]], Rotation.from_matrix(R[[prev, nxt]]))(times[k]).as_matrix()
            lam = (times[k] - times[prev]) / (times[nxt] - times[prev])
            pred_t = (1 - lam) * t[prev] + lam * t[nxt]
            rot_tol = max(rot_limit, 0.5 * float(rotation_angle_deg(R[prev], R[nxt])))
            trans_tol = max(trans_limit, 0.5 * float(np.linalg.norm(t[nxt] - t[prev])))
            if rotation_angle_deg(pred_R, R[k]) > rot_tol or np.linalg.norm(pred_t - t[k]) > trans_tol:
                outlier[k] = True
        keep = frames[~outlier[frames]]
        if len(keep) < 3:
            continue
        sr = np.ones(len(keep)) if sigma_rot is None else sigma_rot[keep]
        st = np.ones(len(keep)) if sigma_trans is None else sigma_trans[keep]
        sub_t = times[keep]
        everyone = np.arange(len(keep))
        unit = np.ones(3)
        noise_r = unit if sigma_rot is not None else None
        noise_t = unit if sigma_trans is not None else noise_sigma(sub_t, t[keep], np.ones(len(keep), bool))
        for i, k in enumerate(keep):
            # rotations in the tangent space at this frame's own rotation
            tangent = Rotation.from_matrix(np.swapaxes(R[k], 0, 1) @ R[keep]).as_rotvec()
            nr = noise_r if noise_r is not None else noise_sigma(sub_t, tangent, np.ones(len(keep), bool))
            vec, _ = ici_estimate(
                sub_t,
                tangent,
                everyone,
                times[k],
                i,
                settings.bandwidths,
                settings.ici_gamma,
                sr,
                nr,
                spacing,
                settings.smoothing_degree,
            )
            R_out[k] = R[k] @ Rotation.from_rotvec(vec).as_matrix()
            t_out[k], _ = ici_estimate(
                sub_t,
                t[keep],
                everyone,
                times[k],
                i,
                settings.bandwidths,
                settings.ici_gamma,
                st,
                noise_t,
                spacing,
                settings.smoothing_degree,
            )
    return R_out, t_out, outlier


def interpolate_poses(
    R: np.ndarray, t: np.ndarray, have: np.ndarray, times: np.ndarray, span: int = 2
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fills frames without a pose from the posed frames around them: a cubic through up to
    `span` posed frames on each side (rotations in the tangent space at the nearest one;
    slerp / linear with one each side), the nearest pose held beyond the ends. A sparse orbit
    turns too fast between samples for slerp. Returns R, t and `between` [K] (True where a
    missing frame lies between two posed frames)."""
    R, t = R.copy(), t.copy()
    known = np.flatnonzero(have)
    between = np.zeros(len(R), bool)
    if len(known) == 0:
        return R, t, between
    for k in np.flatnonzero(~have):
        before, after = known[times[known] < times[k]][-span:], known[times[known] > times[k]][:span]
        if len(before) == 0 or len(after) == 0:
            nearest = known[np.argmin(np.abs(times[known] - times[k]))]
            R[k], t[k] = R[nearest], t[nearest]
            continue
        nb = np.concatenate([before, after])
        anchor = nb[np.argmin(np.abs(times[nb] - times[k]))]
        x = times[nb] - times[k]
        tangent = Rotation.from_matrix(np.swapaxes(R[anchor], 0, 1) @ R[nb]).as_rotvec()
        degree = len(nb) - 1
        vec = np.array([np.polyval(np.polyfit(x, tangent[:, d], degree), 0.0) for d in range(3)])
        R[k] = R[anchor] @ Rotation.from_rotvec(vec).as_matrix()
        t[k] = [np.polyval(np.polyfit(x, t[nb, d], degree), 0.0) for d in range(3)]
        between[k] = True
    return R, t, between


# ----------------------------------------------------------------------------- fusion


@dataclass
class PoseTrack:
    """Head → camera for every frame: R [K, 3, 3], t [K, 3], source [K] (SOURCES), valid [K]
    (a measured or interpolated pose), rms_px [K] landmark reprojection error (NaN where not
    measured), inliers [K] landmark inlier counts, and raw_R / raw_t: each frame's own PnP
    before smoothing and fusion (the smoothed pose where PnP failed)."""

    R: np.ndarray
    t: np.ndarray
    source: np.ndarray
    valid: np.ndarray
    rms_px: np.ndarray
    inliers: np.ndarray
    raw_R: np.ndarray
    raw_t: np.ndarray


def pnp_track(
    inputs: HeadPoseInputs,
    model: np.ndarray,
    K: np.ndarray,
    head_size: float,
    settings: HeadPoseSettings,
    points: np.ndarray | None = None,
) -> tuple[PoseTrack, np.ndarray]:
    """PnP of every valid frame against `model` [70, 3], smoothed per segment; frames without
    a pose interpolated. Returns the track and the raw (unsmoothed) PnP success [K]."""
    points = inputs.points if points is None else points
    observed = observed_mask(inputs, settings)
    ids = pnp_landmark_ids(settings)
    threshold = settings.ransac_threshold * min(inputs.width, inputs.height)
    poses = solve_all(
        points, observed, model, K, ids, threshold, settings, frames=np.flatnonzero(inputs.valid)
    )
    have = np.array([p is not None and p.ok for p in poses])
    R = np.stack([p.R if p is not None else np.eye(3) for p in poses])
    t = np.stack([p.t if p is not None else np.zeros(3) for p in poses])
    rms = np.array([p.rms_px if p is not None and p.ok else np.nan for p in poses])
    inl = np.array([int(p.inliers.sum()) if p is not None and p.ok else 0 for p in poses])
    sigma_rot = np.array([p.sigma_rot if p is not None and p.ok else np.inf for p in poses])
    sigma_trans = np.array([p.sigma_trans if p is not None and p.ok else np.inf for p in poses])
    raw_R, raw_t = R.copy(), t.copy()
    R, t, outlier = smooth_poses(
        R, t, have, inputs.timestamps, inputs.segment, head_size, settings, sigma_rot, sigma_trans
    )
    measured = have & ~outlier
    R, t, between = interpolate_poses(R, t, measured, inputs.timestamps)
    source = np.where(measured, SOURCE_PNP, SOURCE_INTERPOLATED).astype(object)
    valid = measured | between
    raw_R[~have], raw_t[~have] = R[~have], t[~have]
    return PoseTrack(R, t, source, valid, rms, inl, raw_R, raw_t), have


def fuse_colmap(track: PoseTrack, inputs: HeadPoseInputs) -> PoseTrack:
    """Registered static-head frames take COLMAP's camera as their head → camera (the head is
    the world there); other frames keep PnP (module docstring, step 5)."""
    R, t, source, valid = track.R.copy(), track.t.copy(), track.source.copy(), track.valid.copy()
    for k, cam in inputs.colmap.items():
        if inputs.static[k]:
            R[k], t[k], source[k], valid[k] = cam["R"], cam["t"], SOURCE_COLMAP, True
    return PoseTrack(R, t, source, valid, track.rms_px, track.inliers, track.raw_R, track.raw_t)


def pose_consistency(track: PoseTrack, have: np.ndarray, inputs: HeadPoseInputs) -> dict:
    """PnP vs COLMAP on static-head frames both cover: median / max rotation difference (deg)
    and median / max translation difference (m)."""
    frames = [k for k in inputs.colmap if inputs.static[k] and have[k]]
    if not frames:
        return {
            "frames": 0,
            "rotation_median_deg": None,
            "rotation_max_deg": None,
            "translation_median_m": None,
            "translation_max_m": None,
        }
    rot = rotation_angle_deg(track.R[frames], np.stack([inputs.colmap[k]["R"] for k in frames]))
    trans = np.linalg.norm(track.t[frames] - np.stack([inputs.colmap[k]["t"] for k in frames]), axis=1)
    return {
        "frames": len(frames),
        "rotation_median_deg": float(np.median(rot)),
        "rotation_max_deg": float(np.max(rot)),
        "translation_median_m": float(np.median(trans)),
        "translation_max_m": float(np.max(trans)),
    }


# ----------------------------------------------------------------------------- camera world poses


def _background_mask(
    masks_dir: Path | None, k: int, width: int, height: int, settings: BackgroundSettings
) -> np.ndarray:
    """bool [H, W], True where the room may be seen (outside the dilated person mask)."""
    path = None if masks_dir is None else masks_dir / FRAME_NAME.format(k=k)
    if path is None or not path.is_file():
        return np.ones((height, width), bool)
    person = read_png(path)
    person = person[..., 0] if person.ndim == 3 else person
    radius = max(1, int(round(settings.mask_dilation * min(width, height))))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return cv2.dilate((person > 127).astype(np.uint8), kernel) == 0


def _grey(path: Path) -> np.ndarray:
    rgb = read_png(path)
    grey = cv2.cvtColor(rgb[..., :3], cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
    return grey.astype(np.float32) / 255.0


def scaled_intrinsics(K: np.ndarray, factor: float) -> np.ndarray:
    """K of the image resized by `factor` (pixel edges scale: c' = (c + ½) f − ½)."""
    Ks = K.astype(np.float64).copy()
    Ks[0, 0] *= factor
    Ks[1, 1] *= factor
    Ks[0, 1] *= factor
    Ks[:2, 2] = (K[:2, 2] + 0.5) * factor - 0.5
    return Ks


@dataclass
class _Pyramid:
    images: list[np.ndarray]
    masks: list[np.ndarray]


def _pyramid(image: np.ndarray, mask: np.ndarray, settings: BackgroundSettings) -> _Pyramid:
    images = [cv2.GaussianBlur(image, (0, 0), settings.blur_px)]
    masks = [mask]
    for _ in range(settings.levels - 1):
        images.append(cv2.pyrDown(images[-1]))
        h, w = images[-1].shape
        # a coarse pixel is background only if its whole footprint is
        masks.append(cv2.resize(masks[-1].astype(np.uint8), (w, h), interpolation=cv2.INTER_AREA) >= 1)
    return _Pyramid(images, masks)


def align_rotation(
    reference: _Pyramid, target: _Pyramid, K: np.ndarray, R0: np.ndarray, settings: BackgroundSettings
) -> tuple[np.ndarray, int, float]:
    """Rotation R (reference camera → target camera, x_t ~ K R K⁻¹ x_r) aligning the target's
    background to the reference's, from the initial R0. Returns R, the overlapping pixel count
    and the photometric RMS at the finest level."""
    R = R0.copy()
    count, rms = 0, float("inf")
    for level in reversed(range(settings.levels)):
        Ks = scaled_intrinsics(K, 0.5**level)
        I0, I1 = reference.images[level], target.images[level]
        gx = cv2.Sobel(I1, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        gy = cv2.Sobel(I1, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        g0 = (
            np.hypot(cv2.Sobel(I0, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(I0, cv2.CV_32F, 0, 1, ksize=3)) / 8.0
        )
        ys, xs = np.nonzero(reference.masks[level] & (g0 > settings.min_gradient))
        if len(xs) < 10:
            continue
        rays = np.stack([xs, ys, np.ones(len(xs))], 1) @ np.linalg.inv(Ks).T
        i0 = I0[ys, xs]
        h, w = I1.shape
        for _ in range(settings.iterations):
            X = rays @ R.T
            z = X[:, 2]
            u = Ks[0, 0] * X[:, 0] / z + Ks[0, 2]
            v = Ks[1, 1] * X[:, 1] / z + Ks[1, 2]
            inside = (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
            ok = inside.copy()
            ok[inside] = target.masks[level][np.round(v[inside]).astype(int), np.round(u[inside]).astype(int)]
            if ok.sum() < 10:
                break
            mx, my = u[ok].astype(np.float32)[:, None], v[ok].astype(np.float32)[:, None]
            r = cv2.remap(I1, mx, my, cv2.INTER_LINEAR).ravel() - i0[ok]
            ex = cv2.remap(gx, mx, my, cv2.INTER_LINEAR).ravel()
            ey = cv2.remap(gy, mx, my, cv2.INTER_LINEAR).ravel()
            Xo, zo = X[ok], z[ok]
            # d(intensity)/d(camera point), then a left perturbation R ← exp([δ]×) R moves
            # X by δ × X, so d r / d δ = X × (d intensity / d X).
            dI = np.stack(
                [
                    ex * Ks[0, 0] / zo,
                    ey * Ks[1, 1] / zo,
                    -(ex * Ks[0, 0] * Xo[:, 0] + ey * Ks[1, 1] * Xo[:, 1]) / zo**2,
                ],
                1,
            )
            J = np.cross(Xo, dI)
            wts = np.where(np.abs(r) <= settings.huber, 1.0, settings.huber / np.maximum(np.abs(r), 1e-12))
            H = (J * wts[:, None]).T @ J + 1e-9 * np.eye(3)
            step = -np.linalg.solve(H, (J * wts[:, None]).T @ r)
            R = Rotation.from_rotvec(step).as_matrix() @ R
            count, rms = int(ok.sum()), float(np.sqrt(np.mean(r**2)))
            if np.linalg.norm(step) < 1e-6:
                break
    return R, count, rms


def world_cameras(
    inputs: HeadPoseInputs, track: PoseTrack, K: np.ndarray, settings: BackgroundSettings
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World → camera of every frame (module docstring, step 6), in the head frame of the
    static segment. Returns R [K, 3, 3], t [K, 3] and the source [K] (WORLD_*)."""
    count = inputs.count
    if inputs.capture_mode == MODE_STILL_CAMERA and not inputs.static.any():
        return (*fixed_world(track), np.full(count, WORLD_FIXED, dtype=object))
    world: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    source = np.full(count, WORLD_HELD, dtype=object)
    for k in range(count):
        if k in inputs.colmap:
            world[k] = (inputs.colmap[k]["R"], inputs.colmap[k]["t"])
            source[k] = WORLD_COLMAP
        elif inputs.static[k] and track.source[k] == SOURCE_PNP:
            world[k] = (track.R[k], track.t[k])
            source[k] = WORLD_STATIC_HEAD
    R = np.tile(np.eye(3), (count, 1, 1))
    t = np.zeros((count, 3))
    for k, (Rk, tk) in world.items():
        R[k], t[k] = Rk, tk
    if not world and track.valid.any():
        # No static head and no COLMAP: the head's pose in the first tracked frame is the rest
        # pose (the world), and the neck is measured from there.
        first = (
            int(np.flatnonzero(track.source == SOURCE_PNP)[0])
            if (track.source == SOURCE_PNP).any()
            else int(np.flatnonzero(track.valid)[0])
        )
        world[first] = (track.R[first], track.t[first])
        source[first] = WORLD_STATIC_HEAD
        R[first], t[first] = world[first]
    posed = np.array(sorted(world), int)
    if len(posed) == 0:
        return R, t, source
    usable = settings.enabled and inputs.frames_dir is not None and inputs.frames_dir.is_dir()
    pyramids: dict[int, _Pyramid] = {}

    def pyramid(k: int) -> _Pyramid:
        if k not in pyramids:
            image = _grey(inputs.frames_dir / FRAME_NAME.format(k=k))
            pyramids[k] = _pyramid(
                image, _background_mask(inputs.masks_dir, k, inputs.width, inputs.height, settings), settings
            )
        return pyramids[k]

    area = inputs.width * inputs.height / (180.0 * 320.0)
    relative: dict[int, np.ndarray] = {}  # solved frame -> rotation from its reference
    unposed = [k for k in range(count) if k not in world]
    refs = {
        k: int(posed[np.argmin(np.abs(inputs.timestamps[posed] - inputs.timestamps[k]))]) for k in unposed
    }
    # nearest to their reference first, so each starts from an already solved neighbour
    for k in sorted(unposed, key=lambda j: abs(inputs.timestamps[j] - inputs.timestamps[refs[j]])):
        ref = refs[k]
        Rw, tw = world[ref]
        centre = invert(Rw, tw)[1]
        located = None
        if usable:
            solved = [j for j in relative if refs[j] == ref]
            init = (
                relative[min(solved, key=lambda j: abs(inputs.timestamps[j] - inputs.timestamps[k]))]
                if solved
                else np.eye(3)
            )
            Rrel, pixels, rms = align_rotation(pyramid(ref), pyramid(k), K, init, settings)
            if (
                pixels >= settings.min_pixels * area
                and rms <= settings.max_rms
                and rotation_angle_deg(Rrel, np.eye(3)) <= settings.max_rotation_deg
            ):
                located = Rrel
        if located is not None:
            relative[k] = located
            R[k] = located @ Rw
            source[k] = WORLD_BACKGROUND
        else:
            R[k] = Rw
            source[k] = WORLD_HELD
        t[k] = -R[k] @ centre  # camera centre held at the reference's
    return R, t, source


def fixed_world(track: PoseTrack) -> tuple[np.ndarray, np.ndarray]:
    """World → camera of a still camera: the same for every frame, the head's rest pose (the
    chordal mean of the measured head rotations, projected onto SO(3), and the median
    translation), so the neck is the head's rotation away from where it mostly faces."""
    use = (
        track.valid & (track.source != SOURCE_INTERPOLATED)
        if (track.source != SOURCE_INTERPOLATED).any()
        else track.valid
    )
    U, _, Vt = np.linalg.svd(track.R[use].mean(0))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    t = np.median(track.t[use], axis=0)
    count = len(track.R)
    return np.tile(R, (count, 1, 1)), np.tile(t, (count, 1))


def find_segments(
    inputs: HeadPoseInputs,
    template_landmarks: np.ndarray,
    settings: HeadPoseSettings,
    segment_settings: seg.SegmentSettings = seg.SegmentSettings(),
) -> np.ndarray:
    """Labels of an unlabelled clip (uravatar.capture.segments): PnP against the template at a
    provisional focal length of the long side (the scores barely depend on it)."""
    K = centred_intrinsics(float(max(inputs.width, inputs.height)), inputs.width, inputs.height)
    track, have = pnp_track(inputs, template_landmarks, K, 0.2, settings)
    projected = np.stack(
        [project(template_landmarks, track.raw_R[k], track.raw_t[k], K) for k in range(inputs.count)]
    )
    scores = seg.expression_scores(inputs.points, projected, have)
    speed = seg.angular_speed_deg(track.raw_R, inputs.timestamps, have)
    return seg.label_segments(scores, speed, segment_settings)


# ----------------------------------------------------------------------------- the whole stage


@dataclass
class TrackedHead:
    """Everything `track_head` found.

    Fields:
        intrinsics: the shared camera; points [K, 70, 2]: landmarks without lens distortion.
        template_track, template_have: PnP against the template (independent of COLMAP).
        subject: the subject landmarks; track, have: PnP against them, fused with COLMAP.
        world_R [K, 3, 3], world_t [K, 3], world_source [K]: world → camera (static head frame).
        consistency: {"template_pnp_vs_colmap", "subject_pnp_vs_colmap"}.
    """

    intrinsics: Intrinsics
    points: np.ndarray
    template_track: PoseTrack
    template_have: np.ndarray
    subject: SubjectLandmarks
    track: PoseTrack
    have: np.ndarray
    world_R: np.ndarray
    world_t: np.ndarray
    world_source: np.ndarray
    consistency: dict
    found_segments: np.ndarray | None = None


def track_head(
    inputs: HeadPoseInputs,
    template: "HeadTemplate",
    settings: HeadPoseSettings,
    background: BackgroundSettings,
) -> TrackedHead:
    """Steps 1–6 of the module docstring on one subject's inputs (an unlabelled clip first gets
    its segments from the data, `find_segments`)."""
    found = None
    if not inputs.labelled:
        found = find_segments(inputs, template.landmarks, settings)
        inputs = replace(inputs, rigid=(found == seg.NEUTRAL) | ((found == "") & inputs.static))
    intrinsics = choose_intrinsics(inputs, template.landmarks, settings)
    K = intrinsics.K
    points = undistort(inputs.points, K, intrinsics.dist)
    template_track, template_have = pnp_track(inputs, template.landmarks, K, template.size, settings, points)
    subject = fit_subject_landmarks(inputs, template.landmarks, K, settings, points)
    track, have = pnp_track(inputs, subject.landmarks, K, template.size, settings, points)
    consistency = {
        "template_pnp_vs_colmap": pose_consistency(template_track, template_have, inputs),
        "subject_pnp_vs_colmap": pose_consistency(track, have, inputs),
    }
    fused = fuse_colmap(track, inputs)
    world_R, world_t, world_source = world_cameras(inputs, fused, K, background)
    return TrackedHead(
        intrinsics,
        points,
        template_track,
        template_have,
        subject,
        fused,
        have,
        world_R,
        world_t,
        world_source,
        consistency,
        found,
    )


def pose_arrays(tracked: TrackedHead, measured: "GazeAndNeck") -> dict[str, np.ndarray]:
    """poses.npz content (docs/phone_stages.md, 03_head_pose), plus diagnostics: dist [5+],
    rms_px [K], world_R / world_t / world_source [K] (camera in the static head frame),
    gaze_valid [K, 2], eye_centres [2, 3], subject_landmarks [70, 3]."""
    count = len(tracked.track.R)
    return {
        "head_R": tracked.track.R.astype(np.float64),
        "head_t": tracked.track.t.astype(np.float64),
        "K": np.tile(tracked.intrinsics.K, (count, 1, 1)),
        "dist": np.asarray(tracked.intrinsics.dist, np.float64),
        "source": tracked.track.source.astype(str),
        "valid": tracked.track.valid.astype(bool),
        "rms_px": tracked.track.rms_px,
        "neck": measured.neck,
        "gaze": measured.gaze,
        "gaze_valid": measured.gaze_valid,
        "eye_centres": measured.eye_centres,
        "subject_landmarks": tracked.subject.landmarks,
        "world_R": tracked.world_R,
        "world_t": tracked.world_t,
        "world_source": tracked.world_source.astype(str),
        "segment": (
            tracked.found_segments if tracked.found_segments is not None else np.array([""] * count)
        ).astype(str),
    }


def _counts(values: np.ndarray) -> dict[str, int]:
    names, counts = np.unique(np.asarray(values, str), return_counts=True)
    return {str(n): int(c) for n, c in zip(names, counts)}


def stage_report(
    inputs: HeadPoseInputs, tracked: TrackedHead, measured: "GazeAndNeck", template: "HeadTemplate"
) -> dict:
    """report.json content: frames and pose sources, intrinsics, reprojection, PnP vs COLMAP
    consistency, subject landmarks, world cameras, eyeballs, neck and gaze ranges.

    Consistency is given twice: `template_pnp_vs_colmap` (PnP against the average head, fully
    independent of COLMAP) and `subject_pnp_vs_colmap` (against the subject landmarks, which
    COLMAP's cameras helped triangulate), each the smoothed PnP track on the static-head
    frames COLMAP registered."""
    from uravatar.capture.gaze import gaze_convergence, head_yaw_pitch_roll

    track = tracked.track
    rms = track.rms_px[np.isfinite(track.rms_px)]
    head = np.degrees(head_yaw_pitch_roll(track.R[track.valid])) if track.valid.any() else np.zeros((0, 3))
    subject_shift = np.linalg.norm(tracked.subject.landmarks - template.landmarks, axis=1)
    neck_deg = np.degrees(np.linalg.norm(measured.neck, axis=1))
    return {
        "frames": {
            "count": inputs.count,
            "valid": int(track.valid.sum()),
            "landmarks_valid": int(inputs.valid.sum()),
            "static_head": int(inputs.static.sum()),
            "colmap_registered": len(inputs.colmap),
            "colmap_static_head": int(sum(inputs.static[k] for k in inputs.colmap)),
            "pnp_solved": int(tracked.have.sum()),
            "sources": _counts(track.source),
            "segments": _counts(inputs.segment),
        },
        "intrinsics": {
            "source": tracked.intrinsics.source,
            "K": tracked.intrinsics.K.tolist(),
            "dist": np.asarray(tracked.intrinsics.dist).tolist(),
            "focal_over_long_side": float(tracked.intrinsics.K[0, 0] / max(inputs.width, inputs.height)),
            "provided": inputs.provided_intrinsics,
            "focal_search": tracked.intrinsics.search,
            "focal_interval_over_long_side": focal_interval(
                tracked.intrinsics.search, max(inputs.width, inputs.height)
            ),
        },
        "reprojection": {
            "median_rms_px": float(np.median(rms)) if len(rms) else None,
            "template_median_rms_px": float(np.nanmedian(tracked.template_track.rms_px))
            if np.isfinite(tracked.template_track.rms_px).any()
            else None,
            "median_inliers": float(np.median(track.inliers[tracked.have])) if tracked.have.any() else None,
        },
        "consistency": tracked.consistency,
        "subject_landmarks": {
            "source": tracked.subject.source,
            "frames": tracked.subject.frames,
            "scale_to_template": tracked.subject.scale,
            "median_offset_from_template_m": float(np.median(subject_shift)),
            "max_offset_from_template_m": float(np.max(subject_shift)),
        },
        "world_cameras": _counts(tracked.world_source),
        "eyeballs": {
            "centres": measured.eye_centres.tolist(),
            "fitted": measured.eye_fitted.tolist(),
            "shift_from_template_m": np.linalg.norm(
                measured.eye_centres - template.eye_centres, axis=1
            ).tolist(),
            "radius_m": float(template.eye_radius),
        },
        "neck": {
            "max_deg": float(neck_deg.max()) if len(neck_deg) else 0.0,
            "median_moving_deg": float(np.median(neck_deg[~inputs.static]))
            if (~inputs.static).any()
            else 0.0,
            "measured_frames": int((~inputs.static).sum()),
        },
        "gaze": {
            "valid_left": int(measured.gaze_valid[:, 0].sum()),
            "valid_right": int(measured.gaze_valid[:, 1].sum()),
            "convergence": gaze_convergence(
                measured.gaze,
                track.raw_R,
                track.raw_t,
                measured.eye_centres,
                measured.gaze_valid & track.valid[:, None],
            ),
        },
        "capture_mode": inputs.capture_mode or None,
        "found_segments": _counts(tracked.found_segments) if tracked.found_segments is not None else None,
        "head_vs_camera_deg": {
            "yaw_median": float(np.median(head[:, 0])) if len(head) else None,
            "pitch_median": float(np.median(head[:, 1])) if len(head) else None,
            "roll_median": float(np.median(head[:, 2])) if len(head) else None,
            "yaw_range": [float(head[:, 0].min()), float(head[:, 0].max())] if len(head) else None,
        },
    }


@dataclass(frozen=True)
class PlausibilityThresholds:
    """Ground-truth-free checks of 03_head_pose's output; crossing one is a warning in the
    report, the log and the manifest (the mesh tracker's gates decide whether the chain stops).

    Fields:
        min_vergence_deg: -4 degrees, median signed vergence of a plain clip: eyes fixing a
            point converge (positive), and cannot diverge by more than a few degrees (the
            divergent fusional amplitude of human eyes is about 2 degrees at distance; the
            rest is measurement noise). Below it the eyeball model or the head pose is off.
        max_gaze_to_camera_deg: 30 degrees, median angle between gaze and the ray to the
            camera: a selfie looks at the screen, a few degrees from the lens.
        max_median_rms_px: 0.03 of the short side: the landmarks' PnP reprojection.
    """

    min_vergence_deg: float = -4.0
    max_gaze_to_camera_deg: float = 30.0
    max_median_rms_px: float = 0.03


def plausibility_warnings(
    report: dict,
    width: int,
    height: int,
    labelled: bool,
    thresholds: PlausibilityThresholds = PlausibilityThresholds(),
) -> list[str]:
    """The thresholds the report's figures cross, each with its likely cause. The gaze checks
    apply to plain clips (a selfie looks near the lens); a labelled capture's gaze segment
    looks around on purpose."""
    out = []
    conv = report["gaze"]["convergence"]
    if (
        not labelled
        and conv["vergence_deg_median"] is not None
        and conv["vergence_deg_median"] < thresholds.min_vergence_deg
    ):
        out.append(
            f"the eyes diverge by {-conv['vergence_deg_median']:.1f} degrees (median signed vergence; at least {thresholds.min_vergence_deg:.0f}): the eyeball centres or the head pose are off (glasses that hide the irises, a poor subject-landmark fit)"
        )
    if (
        not labelled
        and conv["to_camera_deg_median"] is not None
        and conv["to_camera_deg_median"] > thresholds.max_gaze_to_camera_deg
    ):
        out.append(
            f"gaze is {conv['to_camera_deg_median']:.0f} degrees from the lens (median; at most {thresholds.max_gaze_to_camera_deg:.0f}): either the subject looked away or the eyeball model is off"
        )
    rms = report["reprojection"]["median_rms_px"]
    if rms is not None and rms > thresholds.max_median_rms_px * min(width, height):
        out.append(
            f"landmark PnP reprojection {rms:.1f} px median (at most {thresholds.max_median_rms_px * min(width, height):.1f}): the template does not explain the landmarks (a wrong focal length, or the landmarks are poor)"
        )
    return out


def plot_poses(
    path: Path, inputs: HeadPoseInputs, tracked: TrackedHead, measured: "GazeAndNeck", subject: str
) -> None:
    """poses.png: head yaw/pitch/roll relative to a frontal camera, the neck's yaw/pitch/roll
    and both eyes' gaze yaw/pitch, over output frames, static-head frames shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from uravatar.capture.gaze import gaze_yaw_pitch, head_yaw_pitch_roll, yaw_pitch_roll

    k = np.arange(inputs.count)
    head = np.degrees(head_yaw_pitch_roll(tracked.track.R))
    neck = np.degrees(yaw_pitch_roll(Rotation.from_rotvec(measured.neck).as_matrix()))
    gaze = np.degrees(gaze_yaw_pitch(measured.gaze))
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    series = [
        ("head vs camera (deg)", [(head[:, i], n) for i, n in enumerate(("yaw", "pitch", "roll"))]),
        ("neck (deg)", [(neck[:, i], n) for i, n in enumerate(("yaw", "pitch", "roll"))]),
        (
            "gaze (deg)",
            [
                (gaze[:, 0, 0], "left yaw"),
                (gaze[:, 0, 1], "left pitch"),
                (gaze[:, 1, 0], "right yaw"),
                (gaze[:, 1, 1], "right pitch"),
            ],
        ),
    ]
    for ax, (title, lines) in zip(axes, series):
        for values, name in lines:
            ax.plot(k, values, label=name, lw=1.2)
        for j in np.flatnonzero(inputs.static):
            ax.axvspan(j - 0.5, j + 0.5, color="0.92", lw=0)
        ax.set_ylabel(title)
        ax.legend(loc="upper right", fontsize=7, ncol=4)
        ax.grid(alpha=0.3)
    colmap = [j for j in k if tracked.track.source[j] == SOURCE_COLMAP]
    axes[0].plot(colmap, head[colmap, 0], "k.", ms=3, label="colmap")
    axes[-1].set_xlabel("output frame (grey: static head)")
    fig.suptitle(f"{subject}: head pose, neck and gaze")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
