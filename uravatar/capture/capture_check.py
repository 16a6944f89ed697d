"""Can this capture make an avatar? Cheap checks of a plain video or stills folder, and the
face-centred crop every later stage works on.

Used by 00_ingest (a capture that cannot work fails there, in seconds, before any long stage)
and by ``uravatar check VIDEO|FOLDER`` (the same checks, printed, plus the capture mode).

Checks (:class:`CheckSettings`), each with what to reshoot when it fails:

- duration and frame rate of the clip;
- a face (MediaPipe Face Mesh) on enough of the selected frames;
- the face's size in pixels (the median face-box height): landmarks, masks and textures need
  pixels;
- sharpness of the face: the no-reference blur metric of Crété-Roffet et al. ("The blur effect:
  perception and estimation with a new no-reference perceptual blur metric", SPIE 2007) on the
  face box resized to a fixed height; 0 is sharp, 1 is flat. It compares the image's
  neighbouring-pixel variations with those left after a strong blur of its own, so it needs no
  reference and does not depend on the face's contrast;
- exposure: the share of face pixels clipped at black or white, and the face's brightness;
- orientation: the face detector scores the face highest with the picture as recorded, not
  turned by a quarter or a half turn (a clip whose rotation flag was lost shows the face on
  its side or upside down, and Face Mesh then fits an upright mesh to it without complaint);
- one person: a second face, about as large as the subject's, on more than a few frames (two
  people in view would give the trackers two identities to follow).

The crop (:func:`plan_crop`): one square around the union of the face boxes over the clip,
grown by ``margin`` face sizes on each side (hair, chin, neck), kept inside the frame, then
resampled (area filter) to the preset's pixel budget when larger. Every stage after ingest then
sees the face at the working resolution the preset is sized for, whatever the phone recorded: a
1280x720 clip with a small face and a 512x512 close-up cost the same downstream.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from uravatar.capture.face_detection import FaceMeshResult
from uravatar.capture.face_measures import face_box, face_quality
from uravatar.capture.pose_geometry import cropped_pixel


@dataclass(frozen=True)
class CheckSettings:
    """Thresholds of the capture checks.

    Fields:
        min_duration_s: 3 s: shorter clips hold too few distinct frames of the face.
        min_fps: 10 frames/s (when the container says).
        min_face_fraction: 0.6 of the selected frames must show a face.
        min_face_px: 96 px median face-box height (the brows to the chin): smaller faces give
            MediaPipe too few pixels for stable landmarks and the texture too few texels.
        max_blur: 0.7 on the blur metric (0 sharp, 1 flat), set on the real portrait
            (../shared/data/real/portrait.jpg, the validation image: 0.56 sharp, 0.66 under a
            Gaussian blur of σ 1 px at 128 px face height, 0.78 at σ 2 px); the clips (tested,
            not tuned on) measure 0.40-0.55 as recorded and 0.72-0.81 blurred by σ 4 px at
            their 220-275 px faces.
        max_clipped: 0.25 of face pixels at 0-4 or 251-255 in any channel.
        min_face_grey: 40 of 255, the median over frames of the face box's median sRGB grey
            level. Phones expose a face to about mid-grey (the real clips measure 80-135);
            below 40 its texture sits in the lowest sixth of the 8-bit range, where
            compression and sensor noise dominate the landmarks and the albedo.
        second_face_ratio: 0.5. A second face counts when its face box is at least this
            fraction of the subject's (the largest face's) height, so a passer-by far behind
            does not.
        max_second_face_fraction: 0.2 of the selected frames may show a second face.
        orientation_frames: 8 selected frames, spread over the clip, scored at each quarter turn.
        orientation_margin: 0.05. The picture counts as turned when another quarter turn's
            median face score beats the recorded orientation's by this much. Upright, the real
            clips score 0.90-0.95 and their best other turn 0.73-0.89 (two_faces: 0.89).
        blur_height: 128 px, the face-box height the blur metric works at.
    """

    min_duration_s: float = 3.0
    min_fps: float = 10.0
    min_face_fraction: float = 0.6
    min_face_px: float = 96.0
    max_blur: float = 0.7
    max_clipped: float = 0.25
    min_face_grey: float = 40.0
    second_face_ratio: float = 0.5
    max_second_face_fraction: float = 0.2
    orientation_frames: int = 8
    orientation_margin: float = 0.05
    blur_height: int = 128


@dataclass(frozen=True)
class CropSettings:
    """The face-centred working crop.

    Fields:
        margin: 0.6 face sizes added on each side of the union of face boxes (a face box spans
            brows to chin; the hair above and the neck below need about that much).
        working_pixels: 57600 (the tiny preset's 180x320 phone frames): the crop is resampled to
            at most this many pixels. The rule passes phone_width x phone_height of the preset.
    """

    margin: float = 0.6
    working_pixels: int = 57600


@dataclass
class Check:
    name: str
    value: float | None
    threshold: float
    passed: bool
    message: str
    fix: str = ""


@dataclass
class CropPlan:
    """Source box [x0, y0, x1, y1) in pixels and the output size; scale = output / source."""

    box: tuple[int, int, int, int]
    width: int
    height: int
    scale: float

    def record(self) -> dict:
        return asdict(self)


@dataclass
class Assessment:
    checks: list[Check]
    boxes: np.ndarray  # [K, 4] face boxes of the selected frames (NaN where none)
    crop: CropPlan | None = None
    extra: dict = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    def failures(self) -> list[Check]:
        return [c for c in self.checks if not c.passed]

    def record(self) -> dict:
        return {
            "passed": self.passed,
            "checks": [asdict(c) for c in self.checks],
            "crop": self.crop.record() if self.crop else None,
            **self.extra,
        }


def _clip_checks(duration_s: float | None, fps: float | None, settings: CheckSettings) -> list[Check]:
    """The clip's duration and frame rate, where the source knows them."""
    checks: list[Check] = []
    if duration_s is not None:
        checks.append(
            Check(
                "duration_s",
                duration_s,
                settings.min_duration_s,
                duration_s >= settings.min_duration_s,
                f"the clip lasts {duration_s:.1f} s (at least {settings.min_duration_s:.0f} s)",
                "record at least 5 seconds: the head turning slowly left and right, then talking",
            )
        )
    if fps:
        checks.append(
            Check(
                "fps",
                fps,
                settings.min_fps,
                fps >= settings.min_fps,
                f"{fps:.1f} frames/s (at least {settings.min_fps:.0f})",
                "record video at 24 frames/s or more",
            )
        )
    return checks


def _second_face_check(second_faces: np.ndarray, settings: CheckSettings) -> Check:
    """More than a few frames with a second face about as large as the subject's."""
    shown = second_faces >= settings.second_face_ratio
    fraction = float(shown.mean()) if shown.size else 0.0
    return Check(
        "second_face",
        fraction,
        settings.max_second_face_fraction,
        fraction <= settings.max_second_face_fraction,
        f"a second face at least {100 * settings.second_face_ratio:.0f}% of the subject's size is in view on {int(shown.sum())} of {shown.size} selected frames (at most {100 * settings.max_second_face_fraction:.0f}%)",
        "film the subject alone: nobody else in the frame, and no photo or screen showing a face",
    )


def upright_turn(assessment: Assessment) -> int:
    """The clockwise quarter turn the ``upright`` check found the face upright at (0 when the
    picture is upright or the check did not run)."""
    return int(assessment.extra.get("upright_turn_deg", 0))


def found_turn(scores: dict[int, float], settings: CheckSettings) -> int:
    """The quarter turn (clockwise degrees) whose median face score beats the recorded
    orientation's by ``orientation_margin``; 0 when none does."""
    best = max(scores, key=lambda turn: scores[turn])
    return best if best != 0 and scores[best] - scores[0] >= settings.orientation_margin else 0


def orientation_check(scores: dict[int, float], frames: int, settings: CheckSettings) -> Check:
    """The picture is upright: no other quarter turn's median face score (``scores``, clockwise
    degrees → score) beats the recorded orientation's by ``orientation_margin``."""
    best = max(scores, key=lambda turn: scores[turn])
    turned = found_turn(scores, settings) != 0
    message = (
        f"the face is upright only with the picture turned {best}° clockwise (face score {scores[best]:.2f} against {scores[0]:.2f} as recorded, median of {frames} frames)"
        if turned
        else f"the face is upright as recorded (face score {scores[0]:.2f}; best other quarter turn {max(v for t, v in scores.items() if t):.2f}, median of {frames} frames)"
    )
    return Check(
        "upright",
        scores[best] - scores[0],
        settings.orientation_margin,
        not turned,
        message,
        f"the frames are stored turned (their orientation flag is missing or wrong): re-export them turned {best}° clockwise (00_ingest turns a video by itself)",
    )


def _face_quality_checks(
    images: list[np.ndarray], boxes: np.ndarray, found: np.ndarray, settings: CheckSettings
) -> list[Check]:
    """Sharpness, clipping and brightness of the face box, medians over the frames with a face."""
    checks: list[Check] = []
    quality = np.array(
        [face_quality(images[k], boxes[k], settings.blur_height) for k in np.flatnonzero(found)]
    )
    blur, clipped, level = (float(v) for v in np.median(quality, axis=0))
    checks.append(
        Check(
            "blur",
            blur,
            settings.max_blur,
            blur <= settings.max_blur,
            f"the face's blur metric is {blur:.2f} (median; 0 sharp, 1 flat; at most {settings.max_blur})",
            "hold the phone steady, focus on the face (tap it), and film in more light",
        )
    )
    checks.append(
        Check(
            "clipped",
            clipped,
            settings.max_clipped,
            clipped <= settings.max_clipped,
            f"{100 * clipped:.0f}% of the face's pixels are clipped to black or white (median; at most {100 * settings.max_clipped:.0f}%)",
            "film in even light, out of direct sun, with the exposure locked on the face",
        )
    )
    checks.append(
        Check(
            "face_grey",
            level,
            settings.min_face_grey,
            level >= settings.min_face_grey,
            f"the face's median grey level is {level:.0f} of 255 (median over frames; at least {settings.min_face_grey:.0f})",
            "film in more light: face a window or a lamp, and let the phone expose for the face",
        )
    )
    return checks


def assess(
    images: list[np.ndarray],
    results: list[FaceMeshResult | None],
    duration_s: float | None,
    fps: float | None,
    settings: CheckSettings = CheckSettings(),
    second_faces: np.ndarray | None = None,
    orientation: dict[int, float] | None = None,
) -> Assessment:
    """The checks of the module docstring on the selected frames (sRGB uint8) and their
    Face Mesh results; ``second_faces`` [K]: each frame's second face as a fraction of the
    subject's height (``subject_and_second_face``), None when not searched; ``orientation``:
    clockwise quarter turn → median face score (``median_orientation_scores``), None when not
    measured."""
    checks = _clip_checks(duration_s, fps, settings)
    boxes = np.stack([face_box(r) for r in results]) if results else np.zeros((0, 4))
    found = np.isfinite(boxes).all(1)
    fraction = float(found.mean()) if len(found) else 0.0
    checks.append(
        Check(
            "face_fraction",
            fraction,
            settings.min_face_fraction,
            fraction >= settings.min_face_fraction,
            f"a face was found on {found.sum()} of {len(found)} selected frames ({100 * fraction:.0f}%, at least {100 * settings.min_face_fraction:.0f}%)",
            "keep one face in the frame, unobstructed, for the whole clip",
        )
    )
    if found.any():
        heights = boxes[found, 3] - boxes[found, 1]
        size = float(np.median(heights))
        checks.append(
            Check(
                "face_px",
                size,
                settings.min_face_px,
                size >= settings.min_face_px,
                f"the face is {size:.0f} px from brows to chin (median; at least {settings.min_face_px:.0f})",
                "hold the phone closer: the face should fill a third of the frame's height or more",
            )
        )
        checks.extend(_face_quality_checks(images, boxes, found, settings))
    if second_faces is not None:
        checks.append(_second_face_check(np.asarray(second_faces, np.float64), settings))
    extra = {}
    if images and orientation is not None:
        checks.append(orientation_check(orientation, min(len(images), settings.orientation_frames), settings))
        extra["orientation_scores"] = {str(turn): score for turn, score in orientation.items()}
        extra["upright_turn_deg"] = found_turn(orientation, settings)
    return Assessment(checks, boxes, extra=extra)


def plan_crop(
    boxes: np.ndarray, width: int, height: int, settings: CropSettings = CropSettings()
) -> CropPlan:
    """The working crop of the module docstring (the whole frame without any face box)."""
    found = np.isfinite(boxes).all(1)
    if not found.any():
        side_w, side_h, x0, y0 = width, height, 0, 0
    else:
        lo = np.percentile(boxes[found, :2], 2, axis=0)
        hi = np.percentile(boxes[found, 2:], 98, axis=0)
        face = float(np.median(boxes[found, 3] - boxes[found, 1]))
        grow = settings.margin * face
        side = int(math.ceil(max(hi[0] - lo[0], hi[1] - lo[1]) + 2 * grow))
        side_w, side_h = min(side, width), min(side, height)
        cx, cy = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])
        x0 = int(round(min(max(cx - side_w / 2, 0), width - side_w)))
        y0 = int(round(min(max(cy - side_h / 2, 0), height - side_h)))
    scale = min(1.0, math.sqrt(settings.working_pixels / float(side_w * side_h)))
    out_w, out_h = max(8, int(round(side_w * scale))), max(8, int(round(side_h * scale)))
    return CropPlan((x0, y0, x0 + side_w, y0 + side_h), out_w, out_h, out_w / side_w)


def apply_crop(image: np.ndarray, plan: CropPlan) -> np.ndarray:
    """The crop of an [H, W, C] image (uint8 or float), resampled with an area filter."""
    x0, y0, x1, y1 = plan.box
    patch = np.ascontiguousarray(image[y0:y1, x0:x1])
    if (plan.width, plan.height) == (patch.shape[1], patch.shape[0]):
        return patch
    return cv2.resize(patch, (plan.width, plan.height), interpolation=cv2.INTER_AREA)


def crop_intrinsics(intrinsics: dict, plan: CropPlan, width: int, height: int) -> dict:
    """provided_intrinsics (fx, fy, cx, cy at its own width x height, else the frames'
    ``width`` x ``height``) of the cropped, resampled frames."""
    sx = width / float(intrinsics.get("width") or width)
    sy = height / float(intrinsics.get("height") or height)
    x0, y0 = plan.box[:2]
    out = dict(intrinsics)
    out["fx"], out["fy"] = (
        float(intrinsics["fx"]) * sx * plan.scale,
        float(intrinsics["fy"]) * sy * plan.scale,
    )
    out["cx"] = cropped_pixel((float(intrinsics["cx"]) + 0.5) * sx - 0.5, x0, plan.scale)
    out["cy"] = cropped_pixel((float(intrinsics["cy"]) + 0.5) * sy - 0.5, y0, plan.scale)
    out["width"], out["height"] = plan.width, plan.height
    return out


__all__ = [
    "CheckSettings",
    "CropSettings",
    "Check",
    "CropPlan",
    "Assessment",
    "assess",
    "plan_crop",
    "apply_crop",
    "crop_intrinsics",
]
