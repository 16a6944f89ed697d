"""The pipeline's own tracking of a held-out relighting capture: the full-pipeline protocol of
docs/evaluate.md.

A held-out capture is calibrated and multi-view (calibration.json: each camera's world → camera
transform and intrinsics), the kind of capture the studio corpus is, so it is tracked as studio
s01_track tracks one, with nothing of the ground truth: the landmarks and masks the capture
provides (the synthetic world's perturbed copies, as its phone scans carry) or else 01_landmarks'
MediaPipe landmarks and person masks on every image; head poses triangulated from the calibrated
views (``uravatar.studio.head_pose``); then the mesh tracker with the views of one time sharing
one expression code (``uravatar.studio.tracking``). Evaluation then drives the avatar (ΔG, neck,
gaze) and places the baseline's mesh from what was tracked here, as a pipeline would, where the
oracle rows take them from the ground-truth meshes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from uravatar.capture.face_detection import face_mesh_detector, person_segmenter
from uravatar.capture.landmarks import LandmarkSettings, mediapipe_frame
from uravatar.evaluation.heldout import Rigid
from uravatar.geometry.camera import PinholeCamera
from uravatar.geometry.head_template import HeadTemplate
from uravatar.headmodel import topology as tpl
from uravatar.io.arrays import load_npz
from uravatar.io.color import linear_to_srgb_uint8
from uravatar.io.errors import StageInputError
from uravatar.io.images import read_exr
from uravatar.studio.capture import StudioBundle
from uravatar.studio.head_pose import StudioPoseSettings, estimate_studio_poses
from uravatar.studio.tracking import fold_views, studio_track_settings
from uravatar.tracking.fitting import track_mesh
from uravatar.tracking.report import tracking_report
from uravatar.tracking.settings import MeshTrackSettings

IMAGE_PATTERN = "images/cam{camera}/{frame:06d}.exr"


def heldout_tracker_settings(landmark_source: str, iterations_scale: float = 1.0) -> MeshTrackSettings:
    """Provided landmarks: studio s01_track's settings (the points are consistent across views).
    MediaPipe's: 04_mesh_track's settings for detector landmarks (a one-sided contour, the
    expression prior), with the calibrated poses fixed and no temporal terms (held-out times are
    independent expressions), because MediaPipe's jaw outline slides with the view and the
    studio settings, which trust it, fold the face (measured: 21 mm rms from the tracked scan's
    neutral on a neutral held-out frame, against 8 mm with these). `iterations_scale` scales
    every stage's steps, as mesh_track.iterations_scale does 04_mesh_track's."""
    if landmark_source == "provided":
        return studio_track_settings(iterations_scale)
    return replace(
        MeshTrackSettings().for_landmark_source("mediapipe").with_iterations_scale(iterations_scale),
        lr_pose=0.0,
        w_code_temporal=0.0,
        w_pose_temporal=0.0,
    )


@dataclass(frozen=True)
class HeldoutTrackingSettings:
    """Fields: landmarks (01_landmarks' detector settings, for captures without provided
    landmarks); pose (studio s01_track's triangulation settings); iterations_scale (of the
    tracker's steps). The tracker's settings follow the landmarks' source
    (``heldout_tracker_settings``)."""

    landmarks: LandmarkSettings = field(default_factory=LandmarkSettings)
    pose: StudioPoseSettings = field(default_factory=StudioPoseSettings)
    iterations_scale: float = 1.0


@dataclass
class TrackedHeldout:
    """One held-out capture as the pipeline tracked it, per time (``frames`` [T], the capture's
    frame ids): head → world R [T, 3, 3], t [T, 3]; vertices [T, V, 3] in the head frame; neutral
    [V, 3] the tracked identity (no expression); gaze [T, 2, 3] head-frame unit directions and
    gaze_valid [T, 2]; figures: detections, triangulation residual, the tracker's own figures."""

    frames: np.ndarray
    head_R: np.ndarray
    head_t: np.ndarray
    vertices: np.ndarray
    neutral: np.ndarray
    gaze: np.ndarray
    gaze_valid: np.ndarray
    figures: dict

    def index(self, frame: int) -> int:
        return int(np.flatnonzero(self.frames == int(frame))[0])


@dataclass
class PlacedState:
    """A held-out time placed in the avatar's body frame from the tracking: the head-frame mesh
    [V, 3] and the tracked identity [V, 3] (ΔG is their difference), the mesh in the body frame
    [V, 3] (the baseline renders it), the neck [3] (axis-angle about the template's pivot), the
    gaze [2, 3], and the body → camera camera that puts the avatar's pivot-rotated head where the
    tracker put the head (the rotation's translation residual folded into the camera)."""

    vertices_head: np.ndarray
    neutral_head: np.ndarray
    vertices_body: np.ndarray
    neck: np.ndarray
    gaze: np.ndarray
    camera: PinholeCamera


def _capture_error(stage: str, subject: str, problem: str) -> StageInputError:
    return StageInputError(stage, subject, problem, "regenerate the synthetic subject")


def read_heldout_views(capture_dir: Path, subject: str, stage: str) -> tuple[dict, np.ndarray, np.ndarray]:
    """(calibration.json, the frame ids [T], linear images [T, V, H, W, 3]) of a held-out capture;
    every camera must have every frame."""
    capture_dir = Path(capture_dir)
    try:
        calibration = json.loads((capture_dir / "calibration.json").read_text())
        cameras = calibration["cameras"]
        ids = [str(c["id"]) for c in cameras]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise _capture_error(
            stage, subject, f"{capture_dir / 'calibration.json'} is unreadable ({exc})"
        ) from exc
    first = capture_dir / "images" / f"cam{ids[0]}"
    frames = np.array(sorted(int(p.stem) for p in first.glob("*.exr")), np.int64)
    if not len(frames):
        raise _capture_error(stage, subject, f"{first} holds no image")
    images = []
    for f in frames:
        row = []
        for camera in ids:
            path = capture_dir / IMAGE_PATTERN.format(camera=camera, frame=int(f))
            try:
                row.append(read_exr(path)[..., :3].astype(np.float32))
            except Exception as exc:  # noqa: BLE001 - any reader error: the capture is incomplete
                raise _capture_error(stage, subject, f"held-out image {path} is unreadable ({exc})") from exc
        images.append(np.stack(row))
    return calibration, frames, np.stack(images)


def detect_views(images: np.ndarray, settings: LandmarkSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """01_landmarks' detectors on every image [T, V, H, W, 3] (linear): uravatar-70 points
    [T, V, 70, 2], confidence [T, V, 70] (0 where no usable face was found) and person masks
    [T, V, H, W] bool."""
    T, V, H, W = images.shape[:4]
    points = np.zeros((T, V, 70, 2), np.float32)
    confidence = np.zeros((T, V, 70), np.float32)
    masks = np.zeros((T, V, H, W), bool)
    detector, segmenter = face_mesh_detector(settings.detection), person_segmenter(settings.detection)
    for f in range(T):
        for v in range(V):
            rgb = linear_to_srgb_uint8(np.clip(images[f, v], 0.0, 1.0))
            found = mediapipe_frame(detector.detect(rgb), W, H, settings)
            if found.valid:
                points[f, v], confidence[f, v] = np.nan_to_num(found.points), found.confidence
            masks[f, v] = segmenter.mask(rgb) > 0
    return points, confidence, masks


def provided_views(
    capture_dir: Path, shape: tuple[int, int, int, int], subject: str, stage: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The capture's own landmarks [T, V, 70, 2], confidence [T, V, 70] and masks [T, V, H, W]
    bool where capture.json says it provides them (None otherwise)."""
    capture_dir = Path(capture_dir)
    try:
        meta = json.loads((capture_dir / "capture.json").read_text())
    except (OSError, ValueError):
        return None
    if not (meta.get("landmarks", {}).get("provided") and meta.get("masks", {}).get("provided")):
        return None
    T, V, H, W = shape
    try:
        landmarks = load_npz(capture_dir / meta["landmarks"]["file"])
        points = np.asarray(landmarks["points"], np.float32)
        confidence = np.asarray(landmarks["confidence"], np.float32)
        masks = np.asarray(load_npz(capture_dir / meta["masks"]["file"])["masks"]) > 127
    except (OSError, ValueError, KeyError) as exc:
        raise _capture_error(
            stage, subject, f"{capture_dir}'s provided landmarks or masks are unreadable ({exc})"
        ) from exc
    if points.shape != (T, V, 70, 2) or confidence.shape != (T, V, 70) or masks.shape != (T, V, H, W):
        raise _capture_error(
            stage,
            subject,
            f"{capture_dir}'s provided landmarks {points.shape} / masks {masks.shape} do not match its "
            f"{T} frames × {V} views of {W}×{H}",
        )
    return points, confidence, masks


def track_heldout(
    capture_dir: Path,
    template: HeadTemplate,
    subject: str,
    stage: str,
    settings: HeldoutTrackingSettings = HeldoutTrackingSettings(),
) -> TrackedHeldout:
    """Tracks one held-out capture with the pipeline's code (see the module docstring). A time
    the triangulation cannot pose is an error: the protocol then has nothing to drive."""
    calibration, frames, images = read_heldout_views(capture_dir, subject, stage)
    cameras = calibration["cameras"]
    T, V, H, W = images.shape[:4]
    provided = provided_views(capture_dir, (T, V, H, W), subject, stage)
    source = "provided" if provided is not None else "mediapipe"
    points, confidence, masks = provided if provided is not None else detect_views(images, settings.landmarks)
    bundle = StudioBundle(
        root=Path(capture_dir),
        camera_ids=[str(c["id"]) for c in cameras],
        R=np.array([c["R"] for c in cameras], np.float64).reshape(V, 3, 3),
        t=np.array([c["t"] for c in cameras], np.float64).reshape(V, 3),
        K=np.array([c["K"] for c in cameras], np.float64).reshape(V, 3, 3),
        width=W,
        height=H,
        frames=T,
        exposure=float(calibration.get("exposure", 1.0)),
        lights=None,  # the studio's light rig: a held-out capture is lit by its environment
        points=points,
        confidence=confidence,
        present=np.ones((T, V), bool),
    )
    poses = estimate_studio_poses(bundle, template, settings.pose)
    if not poses.valid.all():
        missing = [int(frames[k]) for k in np.flatnonzero(~poses.valid)]
        raise StageInputError(
            stage,
            subject,
            f"the pipeline's landmarks could not pose held-out frames {missing} of {Path(capture_dir).name} "
            f"(faces found on {int((confidence.max(-1) > 0).sum())} of {T * V} images)",
            "check the held-out capture's framing and exposure, or regenerate the synthetic subject",
        )
    inputs, folded = fold_views(bundle, poses, np.arange(T), images, masks)
    result = track_mesh(inputs, template, heldout_tracker_settings(source, settings.iterations_scale))
    report = tracking_report(result, template, inputs)
    first_view = [folded.observation(k, 0) for k in range(T)]
    figures = {
        "landmark_source": source,
        "images": int(T * V),
        "faces_found": int((confidence.max(-1) > 0).sum()),
        "triangulation_rms_mm_median": float(np.nanmedian(poses.rms_m) * 1000),
        "gaze_valid_fraction": float(poses.gaze_valid.mean()),
        "landmark_reprojection_px_median": report["landmark_reprojection_px"]["median"],
        "silhouette_iou_median": report["silhouette_iou"]["median"],
    }
    return TrackedHeldout(
        frames=frames,
        head_R=poses.R,
        head_t=poses.t,
        vertices=result.vertices[first_view].astype(np.float64),
        neutral=result.neutral.astype(np.float64),
        gaze=poses.gaze,
        gaze_valid=poses.gaze_valid,
        figures=figures,
    )


def place_state(
    track: TrackedHeldout, frame: int, world_to_body: Rigid, camera: PinholeCamera, default_gaze: np.ndarray
) -> PlacedState:
    """The tracked state of held-out ``frame`` in the body frame, seen by ``camera`` (body →
    camera). The tracked head → body transform x ↦ N x + T is the avatar's neck rotation N about
    the pivot p (x ↦ N (x − p) + p) followed by the translation d = T − (p − N p), which moves
    into the camera: t' = t + R_c d."""
    k = track.index(frame)
    head_to_body = world_to_body.compose(Rigid(track.head_R[k], track.head_t[k]))
    pivot = np.asarray(tpl.NECK_PIVOT, np.float64)
    N = head_to_body.R
    d = head_to_body.t - (pivot - N @ pivot)
    R_c, t_c = camera.R.numpy().astype(np.float64), camera.t.numpy().astype(np.float64).reshape(3)
    placed = PinholeCamera(
        K=camera.K.to(torch.float64),
        R=torch.as_tensor(R_c),
        t=torch.as_tensor(t_c + R_c @ d),
        width=camera.width,
        height=camera.height,
    )
    gaze = np.where(track.gaze_valid[k][:, None], track.gaze[k], np.asarray(default_gaze, np.float64))
    return PlacedState(
        vertices_head=track.vertices[k],
        neutral_head=track.neutral,
        vertices_body=head_to_body.apply(track.vertices[k]),
        neck=Rotation.from_matrix(N).as_rotvec(),
        gaze=gaze,
        camera=placed,
    )


__all__ = [
    "HeldoutTrackingSettings",
    "PlacedState",
    "TrackedHeldout",
    "detect_views",
    "place_state",
    "read_heldout_views",
    "track_heldout",
]
