"""Which kind of capture a phone clip is, found from its frames before any structure from motion.

Real scans come in three kinds (docs/phone_stages.md, "Capture modes"):

- ``orbit``: the phone orbits a still head (URAvatar's protocol). The room behind the person
  moves in the image and the cameras have a real baseline: COLMAP's cameras are the head's
  poses.
- ``still_camera``: a phone held still in front of a turning, talking head (most selfie
  videos). The room does not move; a structure-from-motion model of such a clip has no
  baseline (every camera centre in one cluster), so COLMAP is not run at all and the head's
  poses come from the face (landmark PnP, refined by the mesh tracker) under one fixed camera.
- ``handheld``: the room moves, but COLMAP's cameras carry no baseline worth the name against
  the distance to the face (a hand-held selfie that wobbles): the face gives the head poses,
  the room's rotation gives the camera's (03_head_pose, background alignment).

Cues (:func:`measure_capture_motion`), each cheap (a few seconds on a 60-frame clip):

1. Room stillness: textured patches at corners of the room (outside the dilated person masks
   of both frames) in frames ``pair_gap`` apart, compared with the same pixels of the other
   frame by normalized cross-correlation. Under a still camera the room stays where it was
   (every patch matches itself: the real wood-wall clip); under a moving one almost none does
   (the synthetic orbit). This needs no tracking to succeed, so large orbit steps cannot
   fool it; it is informative only where the room has texture (a plain wall gives none).
2. Torso stability: the person mask below the face (shoulders, chest), per frame, against the
   per-pixel median of all frames (IoU). A turning head on a still body in front of a still
   camera keeps it (IoU ≈ 0.9+); an orbit sweeps the body's silhouette across the frame.
3. Head motion in the landmarks (reported, not decided on): the range of the nose-between-the-
   jaw-ends yaw cue and of the face centre's image position.

The baseline test after COLMAP (:func:`baseline_ratio`) is the spread of the registered camera
centres (RMS distance from their mean) over their median distance to the head.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

MODE_ORBIT = "orbit"
MODE_STILL_CAMERA = "still_camera"
MODE_HANDHELD = "handheld"
MODES = (MODE_ORBIT, MODE_STILL_CAMERA, MODE_HANDHELD)
MODE_FILE = "capture_mode.json"


@dataclass(frozen=True)
class CaptureModeSettings:
    """Tunables of capture-mode detection.

    Fields:
        pair_gap: 6 output frames between the two frames of a room-stillness pair (a tenth of
            a 60-frame selection: an orbit turns by several degrees over it).
        max_corners: 200 corners per pair; corner_quality: 0.02 (OpenCV's qualityLevel).
        patch: 0.015 of the diagonal, the half-side of a room patch (5 px at 256²).
        min_patch_contrast: 6 grey levels (std of the patch): below it a "corner" is
            compression noise on a plain wall, which matches nothing, moving or not.
        still_ncc: 0.8: a patch whose normalized cross-correlation with the same pixels of the
            other frame exceeds this has not moved.
        background_margin: 0.03 of the diagonal: the person masks of both frames are dilated by
            this much before corners are taken (hair and shoulders move with the person, and
            the mask's edge is not exact).
        min_patches: 10 textured patches for a pair to count.
        min_informative_fraction: 0.4 of the pairs must count for the room to decide.
        still_fraction: 0.7: a room whose patches stay in place this often (median over pairs)
            is a still camera (the real wood-wall clip: 1.0); moving_fraction: 0.3: under this
            the camera moves (the synthetic orbit: 0.0-0.07); between the two the room does not
            decide.
        torso_still_iou: 0.85: a body silhouette this stable against its median, with an
            undecided room, is taken as a still camera.
        min_torso_fraction: 0.02 of the image: a smaller torso region says nothing.
        min_baseline_ratio: 0.1: camera centres spread less than a tenth of their distance to
            the head (a 5 cm wobble at 50 cm) carry no baseline; an orbit of ±65° has ~0.7.
    """

    pair_gap: int = 6
    max_corners: int = 200
    corner_quality: float = 0.02
    patch: float = 0.015
    min_patch_contrast: float = 6.0
    still_ncc: float = 0.8
    background_margin: float = 0.03
    min_patches: int = 10
    min_informative_fraction: float = 0.4
    still_fraction: float = 0.7
    moving_fraction: float = 0.3
    torso_still_iou: float = 0.85
    min_torso_fraction: float = 0.02
    min_baseline_ratio: float = 0.1


@dataclass
class CaptureMotion:
    """What the cues measured.

    Fields:
        room_still_fraction: median over informative pairs of the fraction of textured room
            patches found at the same pixels (None when the room is uninformative);
            room_pairs / informative_pairs: pairs tried / counted; room_patches_median:
            textured patches per counted pair.
        torso_iou_median: median IoU of the per-frame torso mask with the clip's median torso
            (None when no torso is visible).
        face_centre_range: range (5th-95th percentile) of the face centre's image position,
            a fraction of the diagonal; yaw_cue_range: range of the landmark yaw cue.
    """

    room_still_fraction: float | None
    room_pairs: int
    informative_pairs: int
    room_patches_median: float
    torso_iou_median: float | None
    face_centre_range: float
    yaw_cue_range: float


@dataclass
class CaptureMode:
    """The decision, its evidence and the reason in words."""

    mode: str
    reason: str
    motion: CaptureMotion
    baseline_ratio: float | None = None
    settings: CaptureModeSettings = field(default_factory=CaptureModeSettings)

    def record(self) -> dict:
        return {
            "mode": self.mode,
            "reason": self.reason,
            "baseline_ratio": self.baseline_ratio,
            "motion": asdict(self.motion),
            "settings": asdict(self.settings),
        }


def _person(mask: np.ndarray) -> np.ndarray:
    return np.asarray(mask) >= 128


def _grey(rgb: np.ndarray) -> np.ndarray:
    image = np.asarray(rgb)
    if image.dtype != np.uint8:
        image = np.clip(image * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum() + 1e-6))


def room_stillness(
    greys: list[np.ndarray], masks: list[np.ndarray], settings: CaptureModeSettings
) -> list[tuple[int, float | None]]:
    """Per pair (k, k + pair_gap): how many textured room patches were tested and the fraction
    that match themselves at the same pixel (NCC above ``still_ncc``); None under min_patches."""
    height, width = greys[0].shape
    diag = float(np.hypot(width, height))
    radius = max(1, int(round(settings.background_margin * diag)))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    half = max(3, int(round(settings.patch * diag)))
    gap = max(1, min(settings.pair_gap, len(greys) - 1))
    out: list[tuple[int, float | None]] = []
    for a in range(0, len(greys) - gap, max(1, gap // 2)):
        b = a + gap
        person = (_person(masks[a]) | _person(masks[b])).astype(np.uint8)
        room = (cv2.dilate(person, kernel) == 0).astype(np.uint8)
        room[:half], room[-half:], room[:, :half], room[:, -half:] = 0, 0, 0, 0
        corners = cv2.goodFeaturesToTrack(
            greys[a], settings.max_corners, settings.corner_quality, 2 * half, mask=room * 255
        )
        scores = []
        for x, y in corners[:, 0].astype(int) if corners is not None else np.zeros((0, 2), int):
            pa = greys[a][y - half : y + half + 1, x - half : x + half + 1].astype(np.float64)
            if pa.std() < settings.min_patch_contrast:
                continue  # compression noise on a plain wall, not texture
            scores.append(
                _ncc(pa, greys[b][y - half : y + half + 1, x - half : x + half + 1].astype(np.float64))
            )
        scores = np.array(scores)
        out.append(
            (
                len(scores),
                float(np.mean(scores > settings.still_ncc)) if len(scores) >= settings.min_patches else None,
            )
        )
    return out


def torso_ious(
    masks: list[np.ndarray], points: np.ndarray, valid: np.ndarray, settings: CaptureModeSettings
) -> np.ndarray:
    """IoU of each frame's torso (person mask below the lowest landmark of the median face)
    with the per-pixel median torso; empty when the torso region is too small."""
    height, width = np.asarray(masks[0]).shape[:2]
    if not valid.any():
        return np.zeros(0)
    chin = float(np.nanmedian(np.nanmax(points[valid, :, 1], axis=1)))
    face_height = float(
        np.nanmedian(np.nanmax(points[valid, :, 1], axis=1) - np.nanmin(points[valid, :, 1], axis=1))
    )
    top = int(min(height, max(0, round(chin + 0.25 * face_height))))
    torsos = np.stack([_person(m)[top:] for m in masks])
    if torsos.size == 0 or torsos.mean() < settings.min_torso_fraction * height / max(height - top, 1):
        return np.zeros(0)
    median = np.median(torsos, axis=0) >= 0.5
    inter = (torsos & median).reshape(len(torsos), -1).sum(1)
    union = (torsos | median).reshape(len(torsos), -1).sum(1)
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


def landmark_motion(points: np.ndarray, valid: np.ndarray, width: int, height: int) -> tuple[float, float]:
    """Range of the face centre (fraction of the diagonal) and of the yaw cue over valid frames."""
    from uravatar.capture.landmarks import yaw_proxy

    if not valid.any():
        return 0.0, 0.0
    centres = np.nanmean(points[valid, :68], axis=1)
    centre_range = float(
        np.linalg.norm(np.nanpercentile(centres, 95, axis=0) - np.nanpercentile(centres, 5, axis=0))
        / np.hypot(width, height)
    )
    yaw = np.array([yaw_proxy(p) for p in points[valid]])
    return centre_range, float(np.nanpercentile(yaw, 95) - np.nanpercentile(yaw, 5))


def measure_capture_motion(
    images: list[np.ndarray],
    masks: list[np.ndarray],
    points: np.ndarray,
    valid: np.ndarray,
    settings: CaptureModeSettings = CaptureModeSettings(),
) -> CaptureMotion:
    """The three cues of the module docstring on the ingested frames (RGB, any dtype), their
    01_landmarks person masks (uint8, 255 = person) and landmarks [K, 70, 2]."""
    greys = [_grey(image) for image in images]
    height, width = greys[0].shape
    pairs = room_stillness(greys, masks, settings)
    counted = [f for _, f in pairs if f is not None]
    informative = len(counted) >= max(1, settings.min_informative_fraction * len(pairs))
    patches = [n for n, f in pairs if f is not None]
    ious = torso_ious(masks, points, valid, settings)
    centre_range, yaw_range = landmark_motion(points, valid, width, height)
    return CaptureMotion(
        room_still_fraction=float(np.median(counted)) if informative else None,
        room_pairs=len(pairs),
        informative_pairs=len(counted),
        room_patches_median=float(np.median(patches)) if patches else 0.0,
        torso_iou_median=float(np.median(ious)) if len(ious) else None,
        face_centre_range=centre_range,
        yaw_cue_range=yaw_range,
    )


def classify(
    motion: CaptureMotion, labelled_orbit: bool, settings: CaptureModeSettings = CaptureModeSettings()
) -> CaptureMode:
    """still_camera, or a moving camera (``orbit`` until COLMAP's baseline says otherwise,
    :func:`after_colmap`). ``labelled_orbit``: the capture names a still-head orbit segment
    (the synthetic world, Goliath's NeutralScan), which decides where the pixels cannot."""
    s = settings
    room = f"{motion.informative_pairs} of {motion.room_pairs} frame pairs {s.pair_gap} apart with {s.min_patches}+ textured room patches"
    if motion.room_still_fraction is not None and motion.room_still_fraction >= s.still_fraction:
        return CaptureMode(
            MODE_STILL_CAMERA,
            f"the room behind the person is still: {100 * motion.room_still_fraction:.0f}% of its textured patches stay at the same pixels ({room}; at least {100 * s.still_fraction:.0f}% for a still camera)",
            motion,
            settings=s,
        )
    if motion.room_still_fraction is not None and motion.room_still_fraction <= s.moving_fraction:
        return CaptureMode(
            MODE_ORBIT,
            f"the room behind the person moves: only {100 * motion.room_still_fraction:.0f}% of its textured patches stay at the same pixels ({room})",
            motion,
            settings=s,
        )
    undecided = (
        "the room does not decide"
        if motion.room_still_fraction is not None
        else "the room has too little texture to tell"
    )
    undecided += f" ({room})"
    if labelled_orbit:
        return CaptureMode(
            MODE_ORBIT,
            f"{undecided}; the capture labels a still-head orbit, for COLMAP's baseline to confirm",
            motion,
            settings=s,
        )
    if motion.torso_iou_median is not None and motion.torso_iou_median >= s.torso_still_iou:
        return CaptureMode(
            MODE_STILL_CAMERA,
            f"{undecided}, and the body below the face stays put (median silhouette IoU {motion.torso_iou_median:.2f} against its median; at least {s.torso_still_iou} for a still camera)",
            motion,
            settings=s,
        )
    torso = (
        "no body in view below the face"
        if motion.torso_iou_median is None
        else f"the body's silhouette changes (IoU {motion.torso_iou_median:.2f})"
    )
    return CaptureMode(
        MODE_STILL_CAMERA,
        f"{undecided} and {torso}, so the camera's motion cannot be measured and structure from motion could only reconstruct the moving head: taken as a still camera with the head's poses from the face (shoot in front of a textured background for a measured decision)",
        motion,
        settings=s,
    )


def baseline_ratio(centres: np.ndarray, head_centre: np.ndarray) -> float:
    """RMS distance of camera centres [N, 3] from their mean over their median distance to
    ``head_centre`` [3] (the template origin in the head frame)."""
    centres = np.asarray(centres, np.float64)
    spread = float(np.sqrt(np.mean(np.sum((centres - centres.mean(0)) ** 2, axis=1))))
    distance = float(np.median(np.linalg.norm(centres - np.asarray(head_centre), axis=1)))
    return spread / max(distance, 1e-9)


def after_colmap(mode: CaptureMode, ratio: float) -> CaptureMode:
    """``orbit`` when COLMAP's cameras have a baseline, else ``handheld``."""
    s = mode.settings
    if ratio >= s.min_baseline_ratio:
        return CaptureMode(
            MODE_ORBIT,
            f"{mode.reason}; COLMAP's cameras have a baseline ({ratio:.2f} of their distance to the head, at least {s.min_baseline_ratio})",
            mode.motion,
            ratio,
            s,
        )
    return CaptureMode(
        MODE_HANDHELD,
        f"{mode.reason}, but COLMAP's camera centres spread only {ratio:.3f} of their distance to the head (under {s.min_baseline_ratio}): no baseline, so the head poses come from the face and the camera's rotation from the room",
        mode.motion,
        ratio,
        s,
    )


def mode_figure(path, mode: CaptureMode, names: list[str]) -> None:
    """preview.png of a capture without COLMAP cameras: the mode, its reason and the cues
    against their thresholds."""
    import textwrap

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m, s = mode.motion, mode.settings
    fig, axes = plt.subplots(1, 2, figsize=(9, 4), gridspec_kw={"width_ratios": [1, 1.3]})
    cues = [
        ("room still\nfraction", m.room_still_fraction, s.still_fraction),
        ("torso IoU", m.torso_iou_median, s.torso_still_iou),
        ("baseline\nratio", mode.baseline_ratio, s.min_baseline_ratio),
    ]
    for i, (name, value, threshold) in enumerate(cues):
        if value is None:
            axes[0].text(i, 0.05, "n/a", ha="center")
        else:
            axes[0].bar(i, value, color="tab:blue")
        axes[0].plot([i - 0.4, i + 0.4], [threshold, threshold], "r-")
    axes[0].set_xticks(range(len(cues)), [c[0] for c in cues])
    axes[0].set_ylim(0, 1.05)
    axes[0].set_title("cues (red: threshold)")
    axes[1].axis("off")
    axes[1].text(
        0,
        1,
        f"mode: {mode.mode}\n\n" + "\n".join(textwrap.wrap(mode.reason, 60)) + f"\n\n{len(names)} frames",
        va="top",
        fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


__all__ = [
    "MODE_ORBIT",
    "MODE_STILL_CAMERA",
    "MODE_HANDHELD",
    "MODES",
    "MODE_FILE",
    "CaptureModeSettings",
    "CaptureMotion",
    "CaptureMode",
    "measure_capture_motion",
    "classify",
    "baseline_ratio",
    "after_colmap",
    "room_stillness",
    "torso_ious",
]
