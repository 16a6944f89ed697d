"""Segments of a clip that carries no labels, found from its landmarks (a real selfie video).

A labelled capture (the synthetic world, Goliath) names its neutral orbit and its expression
span. A plain video does not, yet 03_head_pose needs frames where the head is rigid (a neutral
face: the subject's landmarks are triangulated and the focal length searched there), and the
neck and gaze must be measured on every frame rather than assumed.

- Expression (:func:`expression_scores`): each frame's landmarks are solved by PnP against the
  template on the points expressions barely move; the residual of the points expressions do
  move (brows, eyes, mouth), in units of the frame's inter-ocular distance, is the frame's
  expression score. The template is not the subject, so every frame carries a common offset;
  the clip's own quantiles, not an absolute threshold, decide (:func:`label_segments`).
- Head motion: the angular speed of the PnP head rotation; frames turning faster than
  ``moving_deg_per_s`` are head-moving.

Labels: ``neutral`` (score at most the ``neutral_quantile`` of the clip, head still),
``expression`` (the rest, head still), ``moving`` (head turning). 03_head_pose writes them to
poses.npz (``segment``) and its report.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uravatar.capture import landmark_layouts as layouts

NEUTRAL, EXPRESSION, MOVING = "neutral", "expression", "moving"
# The points expressions move: brows, eyes, mouth (uravatar-70 / iBUG order).
EXPRESSIVE = np.array(
    layouts.RIGHT_BROW
    + layouts.LEFT_BROW
    + layouts.RIGHT_EYE
    + layouts.LEFT_EYE
    + layouts.MOUTH_OUTER
    + layouts.MOUTH_INNER
)
EYE_CORNERS = (36, 45)


@dataclass(frozen=True)
class SegmentSettings:
    """Tunables of unlabelled segmentation.

    Fields:
        neutral_quantile: 0.4: the 40 % least expressive frames are the neutral ones (a talking
            head is mostly near neutral; the rigid-shape fit needs a dozen frames or more).
        min_neutral: 8 frames at least, taken by score when the quantile gives fewer.
        moving_deg_per_s: 60 deg/s of head rotation makes a frame head-moving (a deliberate head
            turn; talking nods stay under it).
    """

    neutral_quantile: float = 0.4
    min_neutral: int = 8
    moving_deg_per_s: float = 60.0


def expression_scores(points: np.ndarray, projected: np.ndarray, have: np.ndarray) -> np.ndarray:
    """[K] RMS residual of the expressive points (observed ``points`` [K, 70, 2] against the
    template's under each frame's PnP, ``projected`` [K, 70, 2]) over the inter-ocular distance;
    NaN where ``have`` is False."""
    scores = np.full(len(points), np.nan)
    for k in np.flatnonzero(have):
        iod = float(np.linalg.norm(points[k, EYE_CORNERS[0]] - points[k, EYE_CORNERS[1]]))
        residual = np.linalg.norm(points[k, EXPRESSIVE] - projected[k, EXPRESSIVE], axis=1)
        if iod > 0 and np.isfinite(residual).any():
            scores[k] = float(np.sqrt(np.nanmean(residual**2))) / iod
    return scores


def angular_speed_deg(R: np.ndarray, times: np.ndarray, have: np.ndarray) -> np.ndarray:
    """[K] head rotation speed (deg/s) from each frame to its nearest measured neighbours."""
    speed = np.full(len(R), np.nan)
    idx = np.flatnonzero(have)
    for i, k in enumerate(idx):
        rates = []
        for j in (idx[i - 1] if i > 0 else None, idx[i + 1] if i + 1 < len(idx) else None):
            if j is None or times[j] == times[k]:
                continue
            cos = np.clip((np.trace(R[k].T @ R[j]) - 1.0) / 2.0, -1.0, 1.0)
            rates.append(np.degrees(np.arccos(cos)) / abs(times[j] - times[k]))
        if rates:
            speed[k] = float(np.mean(rates))
    return speed


def label_segments(
    scores: np.ndarray, speed: np.ndarray, settings: SegmentSettings = SegmentSettings()
) -> np.ndarray:
    """[K] labels (NEUTRAL / EXPRESSION / MOVING; "" where unmeasured)."""
    labels = np.full(len(scores), "", dtype=object)
    moving = np.isfinite(speed) & (speed > settings.moving_deg_per_s)
    still = np.isfinite(scores) & ~moving
    labels[moving] = MOVING
    if still.any():
        threshold = float(np.quantile(scores[still], settings.neutral_quantile))
        order = np.flatnonzero(still)[np.argsort(scores[still])]
        neutral = still & (scores <= threshold)
        if neutral.sum() < settings.min_neutral:
            neutral[order[: settings.min_neutral]] = True
        labels[still] = EXPRESSION
        labels[neutral] = NEUTRAL
    return labels.astype(str)


__all__ = [
    "NEUTRAL",
    "EXPRESSION",
    "MOVING",
    "SegmentSettings",
    "expression_scores",
    "angular_speed_deg",
    "label_segments",
]
