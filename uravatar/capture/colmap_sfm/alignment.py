"""Aligning the COLMAP model to the metric head template: triangulated neutral landmarks, landmark bundle adjustment, the similarity, head-frame cameras."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import pycolmap

from uravatar.capture import similarity as sim
from uravatar.capture import triangulation as tri
from uravatar.capture.colmap_sfm.model import (
    RegisteredFrame,
    normalised_points,
    opencv_intrinsics,
    registered_frames,
    shared_camera,
)
from uravatar.capture.colmap_sfm.reconstruction import bundle_options, filter_points, global_bundle
from uravatar.capture.colmap_sfm.settings import (
    CAPTURE_FIX,
    COLMAP_PIXEL_OFFSET,
    STAGE,
    FrameSet,
    SfmSettings,
)
from uravatar.io.errors import StageInputError


@dataclass(frozen=True)
class AlignmentSettings:
    """Tunables of the head-frame alignment.

    Fields:
        triangulation: robust triangulation settings; ``max_error`` there is replaced by
            ``max_error_px`` / focal length.
        similarity: robust similarity settings.
        max_error_px: 4 px: a landmark view reprojecting further is an outlier.
        min_views: 3 registered neutral frames with landmarks at least.
        min_landmarks: 20 of the 68 skin landmarks must triangulate.
        max_rms: 0.06 of the template's size: a larger rms residual means the landmarks do not
            form a head (a failed reconstruction), not a subject unlike the template (whose
            face differs from the average by far less).
        max_face_rotation_deg: 10 degrees: an unlabelled clip whose faces' own poses (template
            PnP) turn further than this (median) from COLMAP's head-frame cameras has a head
            that moved in the room, and is taken as handheld (``face_check``; synthetic orbits
            3.5 degrees).
    """

    triangulation: tri.TriangulationSettings = field(default_factory=tri.TriangulationSettings)
    similarity: sim.SimilaritySettings = field(default_factory=sim.SimilaritySettings)
    max_error_px: float = 4.0
    min_views: int = 3
    min_landmarks: int = 20
    max_rms: float = 0.06
    max_face_rotation_deg: float = 10.0


@dataclass
class Alignment:
    """The similarity head ← COLMAP and how it was found.

    Fields:
        transform: x_head = scale · R x_colmap + t.
        landmarks_colmap: [L, 3] triangulated landmarks (COLMAP frame; NaN where it failed).
        triangulated: [L] bool.
        views: number of registered neutral frames used.
        residuals: [L] per-landmark residual after the fit (metres; NaN where not used).
        weights: [L] final robust weights (0 = trimmed or not triangulated).
        rms, median: residual of the kept landmarks (metres).
        reprojection_rms_px: rms reprojection error of the triangulated landmarks.
    """

    transform: sim.Similarity
    landmarks_colmap: np.ndarray
    triangulated: np.ndarray
    views: int
    residuals: np.ndarray
    weights: np.ndarray
    rms: float
    median: float
    reprojection_rms_px: float

    def record(self) -> dict:
        """alignment.json content."""
        kept = self.weights > 0
        return {
            "convention": "x_head = scale * R @ x_colmap + t (metres, head frame of the neutral orbit)",
            "scale": self.transform.scale,
            "R": self.transform.R,
            "t": self.transform.t,
            "residual_rms_m": self.rms,
            "residual_median_m": self.median,
            "landmarks_triangulated": int(self.triangulated.sum()),
            "landmarks_used": int(kept.sum()),
            "views": self.views,
            "landmark_reprojection_rms_px": self.reprojection_rms_px,
            "landmark_residuals_m": [None if not np.isfinite(r) else float(r) for r in self.residuals],
            "landmark_weights": self.weights,
            "landmarks_colmap": [None if not np.isfinite(p).all() else p for p in self.landmarks_colmap],
        }


def _alignment_error(subject: str, problem: str) -> StageInputError:
    return StageInputError(
        STAGE, subject, problem, "the head must be fully in view during the neutral orbit; " + CAPTURE_FIX
    )


def triangulate_neutral_landmarks(
    camera: pycolmap.Camera,
    registered: Sequence[RegisteredFrame],
    neutral: np.ndarray,
    points: np.ndarray,
    confidence: np.ndarray,
    valid: np.ndarray,
    ids: Sequence[int],
    max_error_px: float,
    settings: tri.TriangulationSettings = tri.TriangulationSettings(),
) -> tuple[np.ndarray, list[tri.TriangulatedPoint]]:
    """Robust triangulation (:func:`uravatar.capture.triangulation.triangulate_robust`) of
    landmarks ``ids`` from the registered neutral frames with landmarks.

    Args:
        camera: the shared camera (undistorts the landmarks).
        points, confidence, valid: 01_landmarks arrays ([K, 70, 2] OpenCV pixels, [K, 70], [K]).
        max_error_px: inlier threshold in pixels (replaces ``settings.max_error``).

    Returns:
        ks [V] the output indices of the views used, and one result per landmark id (its
        ``inliers`` index into ks).
    """
    views = [f for f in registered if neutral[f.k] and valid[f.k]]
    ks = np.array([f.k for f in views], dtype=int)
    if len(views) < 2:
        return ks, [
            tri.TriangulatedPoint(np.full(3, np.nan), np.zeros(len(views), bool), float("nan"), 0.0)
            for _ in ids
        ]
    ids = list(ids)
    x = normalised_points(camera, points[ks][:, ids])
    focal = float(camera.mean_focal_length())
    tri_settings = tri.TriangulationSettings(**{**asdict(settings), "max_error": max_error_px / focal})
    R = np.stack([f.R for f in views])
    t = np.stack([f.t for f in views])
    return ks, tri.triangulate_landmarks(R, t, x, confidence[ks][:, ids], tri_settings)


@dataclass
class LandmarkBundleReport:
    """What :func:`landmark_bundle_adjustment` did: landmark tracks and observations added,
    the focal length before and after (px), and the mean SIFT reprojection error after."""

    tracks: int
    observations: int
    focal_before: float
    focal_after: float
    reprojection_error_px: float


def landmark_bundle_adjustment(
    reconstruction: pycolmap.Reconstruction,
    frames: FrameSet,
    neutral: np.ndarray,
    points: np.ndarray,
    confidence: np.ndarray,
    valid: np.ndarray,
    settings: SfmSettings,
    threads: int = 1,
) -> LandmarkBundleReport:
    """Bundle adjustment with the neutral orbit's landmarks as extra tracks, in place.

    In the neutral orbit the head is as still as the room, so each landmark in
    ``settings.landmark_ids`` that triangulates consistently is one more 3D point whose track
    spans the orbit. On a copy of the model the landmark tracks are added (their inlier views
    only) and poses, intrinsics and all points are adjusted ``landmark_rounds`` times (Cauchy
    loss); the poses and intrinsics found are copied back and the model's own SIFT points
    re-adjusted to them (poses and intrinsics fixed) and filtered. The model written keeps
    only COLMAP's SIFT points and observations.
    """
    camera = shared_camera(reconstruction)
    focal_before = float(camera.mean_focal_length())
    registered = registered_frames(reconstruction, frames)
    ks, results = triangulate_neutral_landmarks(
        camera,
        registered,
        neutral,
        points,
        confidence,
        valid,
        settings.landmark_ids,
        settings.landmark_max_error_px,
    )
    work = pycolmap.Reconstruction(reconstruction)
    image_ids = {work.image(i).name: i for i in work.reg_image_ids()}
    tracks = observations = 0
    for j, result in zip(settings.landmark_ids, results):
        if not result.ok:
            continue
        track = pycolmap.Track()
        for v in np.flatnonzero(result.inliers):
            image = work.image(image_ids[frames.names[ks[v]]])
            image.points2D.append(
                pycolmap.Point2D(np.asarray(points[ks[v], j], np.float64) + COLMAP_PIXEL_OFFSET)
            )
            track.add_element(image.image_id, image.num_points2D() - 1)
        work.add_point3D(result.X, track)
        tracks += 1
        observations += int(result.inliers.sum())
    if tracks:
        for _ in range(settings.landmark_rounds):
            global_bundle(work, bundle_options(settings, threads))
        for image_id in reconstruction.reg_image_ids():
            reconstruction.image(image_id).frame.rig_from_world = work.image(image_id).frame.rig_from_world
        for camera_id in reconstruction.cameras:
            reconstruction.cameras[camera_id].params = work.cameras[camera_id].params
        global_bundle(
            reconstruction, bundle_options(settings, threads, intrinsics=False, poses=False), fix_gauge=False
        )
        filter_points(reconstruction, settings)
    return LandmarkBundleReport(
        tracks,
        observations,
        focal_before,
        float(shared_camera(reconstruction).mean_focal_length()),
        float(reconstruction.compute_mean_reprojection_error()),
    )


def align_to_template(
    subject: str,
    camera: pycolmap.Camera,
    registered: Sequence[RegisteredFrame],
    neutral: np.ndarray,
    points: np.ndarray,
    confidence: np.ndarray,
    valid: np.ndarray,
    template_landmarks: np.ndarray,
    template_size: float,
    settings: AlignmentSettings = AlignmentSettings(),
) -> Alignment:
    """Triangulate the neutral frames' landmarks and fit head ← COLMAP.

    Args:
        camera: the shared COLMAP camera (undistorts the landmarks).
        registered: registered frames (COLMAP frame).
        neutral: [K] bool, frames of the still head.
        points, confidence, valid: 01_landmarks arrays ([K, 70, 2] OpenCV pixels, [K, 70], [K]).
        template_landmarks: [L, 3] the template's landmarks to align to (the 68 skin ones);
            the first L landmarks of ``points`` correspond.
        template_size: the template's head size (metres), the unit of ``max_rms``.

    Raises:
        StageInputError when too few views or landmarks are usable or the fit is poor.
    """
    count = len(template_landmarks)
    ks, results = triangulate_neutral_landmarks(
        camera,
        registered,
        neutral,
        points,
        confidence,
        valid,
        range(count),
        settings.max_error_px,
        settings.triangulation,
    )
    if len(ks) < settings.min_views:
        raise _alignment_error(
            subject,
            f"only {len(ks)} registered neutral frames have landmarks; at least {settings.min_views} are needed to triangulate them",
        )
    focal = float(camera.mean_focal_length())
    ok = np.array([r.ok for r in results])
    X = np.stack([r.X for r in results])
    if ok.sum() < settings.min_landmarks:
        raise _alignment_error(
            subject,
            f"only {int(ok.sum())} of {count} landmarks triangulate consistently from {len(ks)} registered neutral frames; at least {settings.min_landmarks} are needed",
        )
    rms_px = float(np.sqrt(np.nanmean([r.rms**2 for r in results if r.ok]))) * focal
    try:
        fit = sim.robust_similarity(X, template_landmarks, np.where(ok, 1.0, 0.0), settings.similarity)
    except ValueError as exc:
        raise _alignment_error(
            subject, f"no similarity maps the triangulated landmarks onto the template ({exc})"
        ) from exc
    kept = fit.weights > 0
    median = float(np.median(fit.residuals[kept]))
    if fit.rms > settings.max_rms * template_size:
        raise _alignment_error(
            subject,
            f"the triangulated landmarks do not fit the template head (rms {fit.rms * 1000:.1f} mm, more than {settings.max_rms * template_size * 1000:.1f} mm)",
        )
    return Alignment(fit.transform, X, ok, len(ks), fit.residuals, fit.weights, fit.rms, median, rms_px)


def head_frame_cameras(
    alignment: Alignment, camera: pycolmap.Camera, registered: Sequence[RegisteredFrame], frames: FrameSet
) -> list[dict]:
    """cameras.json ``frames``: every registered frame world→camera in the metric head frame."""
    K, dist = opencv_intrinsics(camera)
    out = []
    for f in registered:
        R, t = alignment.transform.transform_camera(f.R, f.t)
        out.append(
            {
                "output": f.k,
                "name": frames.names[f.k],
                "segment": frames.segments[f.k],
                "K": K,
                "dist": dist,
                "R": R,
                "t": t,
                "width": frames.width,
                "height": frames.height,
            }
        )
    return out
