"""2D face landmark layouts and the conversions into ours, `uravatar-70`.

`uravatar-70` (`uravatar/headmodel/topology.py`, LANDMARK_ANCHORS): the 68 points of the iBUG-300W
layout in its order (17 jaw, 10 brows, 9 nose, 12 eyes, 20 mouth; points are numbered from the
subject's right, i.e. image left in a non-mirrored frontal view), then the subject's LEFT iris
centre (index 68, +x in the head frame, image right) and the subject's RIGHT iris centre
(index 69, image left).

MediaPipe Face Mesh (mediapipe 0.10.14, `refine_landmarks=True`) returns 478 points: 468 mesh
points and two iris groups of 5 (centre first). Its indices are anatomical as seen in the image:
33 is the outer corner of the eye on the image left (the subject's right), 263 the one on the
image right; 468 is the centre of the iris on the image left (the subject's RIGHT iris), 473 the
one on the image right (the subject's LEFT iris). Checked on the real portrait and the real selfie
video in tests/test_landmarks.py. (A horizontally mirrored selfie swaps what "left" means; no
image-based detector can tell, so frames must not be mirrored.)

The MediaPipe → iBUG-68 correspondences follow the table of Peizhi Yan's
"Mediapipe_2_Dlib_Landmarks" (github.com/PeizhiYan/Mediapipe_2_Dlib_Landmarks, 2024), where a
few iBUG points sit between two mesh vertices and take their mean.
"""

from __future__ import annotations

import numpy as np

from uravatar.headmodel import topology as tpl

URAVATAR_70 = "uravatar-70"
MEDIAPIPE_478 = "mediapipe-478"
IBUG_68 = "ibug-68"
UNKNOWN_LAYOUT_PREFIX = "goliath-unknown"

MEDIAPIPE_POINTS = 478
MEDIAPIPE_MESH_POINTS = 468
IBUG_POINTS = 68
URAVATAR_POINTS = tpl.NUM_LANDMARKS  # 70
MEDIAPIPE_RIGHT_IRIS = 468  # subject's right, image left
MEDIAPIPE_LEFT_IRIS = 473  # subject's left, image right

# Index groups of uravatar-70 (iBUG-68 order, then irises).
JAW = tuple(range(0, 17))
RIGHT_BROW = tuple(range(17, 22))
LEFT_BROW = tuple(range(22, 27))
NOSE_BRIDGE = tuple(range(27, 31))
NOSE_LOWER = tuple(range(31, 36))
RIGHT_EYE = tuple(range(36, 42))
LEFT_EYE = tuple(range(42, 48))
MOUTH_OUTER = tuple(range(48, 60))
MOUTH_INNER = tuple(range(60, 68))
NOSE_TIP = 30
CHIN = 8
LEFT_IRIS = 68
RIGHT_IRIS = 69
SKIN = tuple(range(IBUG_POINTS))

# For each uravatar-70 point, the MediaPipe indices whose mean it is.
MEDIAPIPE_TO_URAVATAR70: tuple[tuple[int, ...], ...] = (
    # jaw, subject's right ear → chin → subject's left ear
    (127,),
    (234,),
    (93,),
    (132, 58),
    (58, 172),
    (136,),
    (150,),
    (176,),
    (152,),
    (400,),
    (379,),
    (365,),
    (397, 288),
    (361,),
    (323,),
    (454,),
    (356,),
    # right brow (outer → inner), left brow (inner → outer)
    (70,),
    (63,),
    (105,),
    (66,),
    (107,),
    (336,),
    (296,),
    (334,),
    (293,),
    (300,),
    # nose bridge (top → tip), nostril base (subject's right → left)
    (168, 6),
    (197, 195),
    (5,),
    (4,),
    (75,),
    (97,),
    (2,),
    (326,),
    (305,),
    # right eye: outer corner, upper lid ×2, inner corner, lower lid ×2
    (33,),
    (160,),
    (158,),
    (133,),
    (153,),
    (144,),
    # left eye: inner corner, upper lid ×2, outer corner, lower lid ×2
    (362,),
    (385,),
    (387,),
    (263,),
    (373,),
    (380,),
    # outer lip: right corner, upper lip → left corner, lower lip back
    (61,),
    (39,),
    (37,),
    (0,),
    (267,),
    (269,),
    (291,),
    (321,),
    (314,),
    (17,),
    (84,),
    (91,),
    # inner lip: right corner, upper → left corner, lower back
    (78,),
    (82,),
    (13,),
    (312,),
    (308,),
    (317,),
    (14,),
    (87,),
    # iris centres: subject's left, then subject's right
    (MEDIAPIPE_LEFT_IRIS,),
    (MEDIAPIPE_RIGHT_IRIS,),
)
assert len(MEDIAPIPE_TO_URAVATAR70) == URAVATAR_POINTS

# iBUG-68 carries no iris: its points get the eye ring's centre at this confidence factor
# (0: "not observed", so no fit trusts it; the position is kept only for drawing).
IBUG_IRIS_CONFIDENCE_FACTOR = 0.0


def _gather_mean(points: np.ndarray, groups: tuple[tuple[int, ...], ...]) -> np.ndarray:
    """[..., N, D] → [..., len(groups), D], each output the mean of its group's points."""
    width = max(len(g) for g in groups)
    # pad every group to the same width by repeating its first index; weights undo the padding
    index = np.array([g + (g[0],) * (width - len(g)) for g in groups])
    weight = np.array([[1.0 / len(g)] * len(g) + [0.0] * (width - len(g)) for g in groups])
    gathered = points[..., index, :]  # [..., G, width, D]
    return np.einsum("...gwd,gw->...gd", gathered, weight)


def mediapipe_to_uravatar70(points: np.ndarray) -> np.ndarray:
    """MediaPipe Face Mesh points [..., 478, D] → uravatar-70 [..., 70, D] (same dtype)."""
    points = np.asarray(points)
    if points.shape[-2] != MEDIAPIPE_POINTS:
        raise ValueError(f"expected {MEDIAPIPE_POINTS} MediaPipe points, got shape {points.shape}")
    return _gather_mean(points, MEDIAPIPE_TO_URAVATAR70).astype(points.dtype, copy=False)


def mediapipe_confidence_to_uravatar70(confidence: np.ndarray) -> np.ndarray:
    """Per-point confidence [..., 478] → [..., 70]: the lowest of each group (a mean of two
    points is only as good as the worse one)."""
    confidence = np.asarray(confidence)
    return np.stack([confidence[..., list(g)].min(axis=-1) for g in MEDIAPIPE_TO_URAVATAR70], axis=-1)


def ibug68_to_uravatar70(points: np.ndarray, confidence: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """iBUG-68 points [..., 68, 2] and confidence [..., 68] → uravatar-70.

    The iris centres are taken as the centres of the eye rings, with confidence scaled by
    IBUG_IRIS_CONFIDENCE_FACTOR (0 by default: an eye ring does not show where the eye looks).
    """
    points = np.asarray(points)
    confidence = np.asarray(confidence)
    if points.shape[-2] != IBUG_POINTS:
        raise ValueError(f"expected {IBUG_POINTS} iBUG points, got shape {points.shape}")
    irises = np.stack(
        [points[..., list(LEFT_EYE), :].mean(-2), points[..., list(RIGHT_EYE), :].mean(-2)], axis=-2
    )
    iris_conf = IBUG_IRIS_CONFIDENCE_FACTOR * np.stack(
        [confidence[..., list(LEFT_EYE)].min(-1), confidence[..., list(RIGHT_EYE)].min(-1)], axis=-1
    )
    return (
        np.concatenate([points, irises.astype(points.dtype)], axis=-2),
        np.concatenate([confidence, iris_conf.astype(confidence.dtype)], axis=-1),
    )


def layout_for_count(count: int) -> str | None:
    """The layout a bare point count implies (478, 68, 70), or None."""
    return {MEDIAPIPE_POINTS: MEDIAPIPE_478, IBUG_POINTS: IBUG_68, URAVATAR_POINTS: URAVATAR_70}.get(
        int(count)
    )


def is_convertible(layout: str) -> bool:
    return layout in (URAVATAR_70, MEDIAPIPE_478, IBUG_68)


def to_uravatar70(points: np.ndarray, confidence: np.ndarray, layout: str) -> tuple[np.ndarray, np.ndarray]:
    """Points [..., L, 2] and confidence [..., L] in `layout` → uravatar-70 ([..., 70, 2], [..., 70]).

    uravatar-70 passes through unchanged (same arrays, bit for bit); unknown layouts raise
    ValueError.
    """
    points = np.asarray(points)
    confidence = np.asarray(confidence)
    if points.shape[:-1] != confidence.shape:
        raise ValueError(f"points {points.shape} and confidence {confidence.shape} do not match")
    if layout == URAVATAR_70:
        if points.shape[-2] != URAVATAR_POINTS:
            raise ValueError(f"layout {URAVATAR_70} needs {URAVATAR_POINTS} points, got {points.shape[-2]}")
        return points, confidence
    if layout == MEDIAPIPE_478:
        return mediapipe_to_uravatar70(points), mediapipe_confidence_to_uravatar70(confidence)
    if layout == IBUG_68:
        return ibug68_to_uravatar70(points, confidence)
    raise ValueError(f"no conversion from landmark layout {layout!r} to {URAVATAR_70}")
