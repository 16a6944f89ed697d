"""02_colmap's library entry: from the ingested frames and their landmarks to cameras in the
metric head frame, or to the reason the capture's cameras come from elsewhere.

``reconstruct`` runs what the package's modules do in order (masks, structure from motion,
the landmark bundle adjustment, the alignment to the template) and decides, from what COLMAP
registered and the baseline of its cameras, whether the model is the capture's cameras
(``CaptureMode`` orbit) or not (handheld, still). A labelled orbit without a baseline is an
error; an unlabelled clip without one falls back to the face's poses (03_head_pose).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from uravatar.capture import capture_mode as cm
from uravatar.capture import triangulation as tri
from uravatar.capture.colmap_sfm.alignment import (
    Alignment,
    AlignmentSettings,
    LandmarkBundleReport,
    align_to_template,
    head_frame_cameras,
    landmark_bundle_adjustment,
)
from uravatar.capture.colmap_sfm.face_check import face_rotation_disagreement_deg
from uravatar.capture.colmap_sfm.inputs import SKIN_LANDMARKS, LandmarkInputs
from uravatar.capture.colmap_sfm.masks import write_colmap_masks
from uravatar.capture.colmap_sfm.model import registered_frames, shared_camera
from uravatar.capture.colmap_sfm.reconstruction import SfmResult, run_sfm
from uravatar.capture.colmap_sfm.report import enough_registered, require_registration, sfm_report
from uravatar.capture.colmap_sfm.settings import MASK_NONE, STAGE, FrameSet, SfmSettings
from uravatar.geometry.head_template import HeadTemplate
from uravatar.io.errors import StageInputError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SfmInputs:
    """What ``reconstruct`` reads: the subject, its 00_ingest frames folder and FrameSet,
    01_landmarks' inputs, the neutral frames' indices, whether the clip labels an orbit, the
    neutral segments' names, the COLMAP mask mode, the ingest's provided intrinsics (or None),
    the head template and the settings."""

    subject: str
    frames_dir: Path
    frames: FrameSet
    landmarks: LandmarkInputs
    neutral: np.ndarray
    labelled: bool
    neutral_segments: tuple[str, ...]
    mask_mode: str
    intrinsics: dict | None
    template: HeadTemplate
    settings: SfmSettings
    alignment: AlignmentSettings


@dataclass
class SfmOutcome:
    """The capture mode after COLMAP, the report, and, when the model is the capture's cameras
    (``has_cameras``), the reconstruction, its shared camera, the alignment to the head frame, the
    head-frame cameras of the registered frames, the SfM run's figures and the landmark bundle
    adjustment's."""

    mode: cm.CaptureMode
    report: dict
    result: SfmResult
    reconstruction: pycolmap.Reconstruction | None = None
    camera: pycolmap.Camera | None = None
    alignment: Alignment | None = None
    cameras: list[dict] | None = None
    landmark_bundle: LandmarkBundleReport | None = None

    @property
    def has_cameras(self) -> bool:
        return self.cameras is not None


def _landmark_bundle(inputs: SfmInputs, rec: pycolmap.Reconstruction, threads: int) -> LandmarkBundleReport:
    lm = inputs.landmarks
    bundle = landmark_bundle_adjustment(
        rec, inputs.frames, inputs.neutral, lm.points, lm.confidence, lm.valid, inputs.settings, threads
    )
    log.info(
        "landmark bundle adjustment: %d tracks, %d observations, focal %.1f -> %.1f px",
        bundle.tracks,
        bundle.observations,
        bundle.focal_before,
        bundle.focal_after,
    )
    return bundle


def _handheld(
    inputs: SfmInputs, mode: cm.CaptureMode, why: str, result: SfmResult, registered: list
) -> SfmOutcome:
    """The outcome of an unlabelled clip whose COLMAP model cannot place the head: handheld,
    with the head's poses from the face and the camera's rotation from the room."""
    log.info("%s: %s; taken as handheld", inputs.subject, why)
    handheld = cm.CaptureMode(
        cm.MODE_HANDHELD,
        f"{mode.reason}, but {why}: the head's poses come from the face and the camera's rotation from the room",
        mode.motion,
        settings=mode.settings,
    )
    report = sfm_report(result, registered, inputs.frames, inputs.neutral) | {"colmap_run": True}
    return SfmOutcome(handheld, report, result)


def _aligned(inputs: SfmInputs, camera: pycolmap.Camera, registered: list) -> Alignment:
    lm, template = inputs.landmarks, inputs.template
    return align_to_template(
        inputs.subject,
        camera,
        registered,
        inputs.neutral,
        lm.points,
        lm.confidence,
        lm.valid,
        template.landmarks[:SKIN_LANDMARKS],
        template.size,
        inputs.alignment,
    )


def _still_head_cameras(
    inputs: SfmInputs,
    mode: cm.CaptureMode,
    result: SfmResult,
    registered: list,
    camera: pycolmap.Camera,
) -> tuple[Alignment, list[dict], float] | SfmOutcome:
    """COLMAP's cameras in the head frame, the alignment and the faces' disagreement with them
    (``face_check``), or, for an unlabelled clip whose head did not hold still in the room, the
    handheld outcome."""
    try:
        alignment = _aligned(inputs, camera, registered)
    except StageInputError as error:
        if inputs.labelled:
            raise
        # COLMAP followed the camera through the room, but the face does not hold still in that
        # room (a hand-held selfie of a person who moves): its landmarks cannot be triangulated
        # as one rigid head, and the face's own poses are the head's.
        why = f"the face's landmarks are not one still head in COLMAP's model ({error.problem})"
        return _handheld(inputs, mode, why, result, registered)
    cameras = head_frame_cameras(alignment, camera, registered, inputs.frames)
    lm = inputs.landmarks
    face_rotation, compared = face_rotation_disagreement_deg(
        cameras, lm.points, lm.confidence, lm.valid, inputs.template.landmarks
    )
    log.info("faces against COLMAP's cameras: %.1f degrees (median of %d frames)", face_rotation, compared)
    limit = inputs.alignment.max_face_rotation_deg
    if not inputs.labelled and face_rotation > limit:
        why = (
            f"the faces' own poses (template PnP on {compared} frames) turn {face_rotation:.1f} degrees "
            f"(median) from COLMAP's cameras, at most {limit:g}: the head moved in the room"
        )
        return _handheld(inputs, mode, why, result, registered)
    return alignment, cameras, face_rotation


def reconstruct(inputs: SfmInputs, mode: cm.CaptureMode, work: Path, threads: int) -> SfmOutcome:
    """Structure from motion in ``work`` (a scratch folder) for a capture whose mode before
    COLMAP is ``mode`` (not a still camera). Raises StageInputError where a labelled orbit
    registers too few neutral frames or has no baseline."""
    frames, settings, lm = inputs.frames, inputs.settings, inputs.landmarks
    mask_dir = None
    if inputs.mask_mode != MASK_NONE:
        mask_dir = work / "masks"
        write_colmap_masks(
            mask_dir, frames, lm.masks, inputs.mask_mode, settings.mask_margin, inputs.neutral_segments
        )
    result = run_sfm(inputs.frames_dir, frames, mask_dir, work, settings, threads, inputs.intrinsics)
    registered = registered_frames(result.reconstruction, frames)
    if not inputs.labelled and not enough_registered(registered, inputs.neutral, settings):
        # An unlabelled clip whose moving camera COLMAP cannot follow (a hand-held selfie, a
        # blurred room): the face still gives the head's poses.
        return _handheld(
            inputs,
            mode,
            f"structure from motion registered only {len(registered)} of {len(frames.names)} frames",
            result,
            registered,
        )
    require_registration(inputs.subject, registered, inputs.neutral, settings)
    rec = result.reconstruction
    landmark_bundle = None
    if settings.landmark_bundle:
        landmark_bundle = _landmark_bundle(inputs, rec, threads)
        registered = registered_frames(rec, frames)
    camera = shared_camera(rec)
    template = inputs.template
    placed = _still_head_cameras(inputs, mode, result, registered, camera)
    if isinstance(placed, SfmOutcome):
        return placed
    alignment, cameras, face_rotation = placed
    centres = tri.camera_centres(np.array([c["R"] for c in cameras]), np.array([c["t"] for c in cameras]))
    mode = cm.after_colmap(mode, cm.baseline_ratio(centres, np.zeros(3)))
    report = sfm_report(result, registered, frames, inputs.neutral)
    report.update(colmap_run=True, capture_mode=mode.record())
    if mode.mode != cm.MODE_ORBIT:
        if inputs.labelled:
            raise StageInputError(
                STAGE,
                inputs.subject,
                mode.reason,
                "capture the labelled orbit again, moving the phone around the still head by at least ±30 degrees",
            )
        return SfmOutcome(mode, report, result)
    report.update(
        mask_mode=inputs.mask_mode,
        landmark_bundle=landmark_bundle,
        alignment_residual_rms_m=alignment.rms,
        alignment_residual_median_m=alignment.median,
        alignment_residual_rms_head_size=alignment.rms / template.size,
        alignment_scale=alignment.transform.scale,
        landmarks_triangulated=int(alignment.triangulated.sum()),
        face_rotation_disagreement_deg=face_rotation,
        template_size_m=template.size,
    )
    return SfmOutcome(mode, report, result, rec, camera, alignment, cameras, landmark_bundle)


__all__ = ["SfmInputs", "SfmOutcome", "reconstruct"]
