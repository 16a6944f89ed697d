"""Intrinsics of the head-pose stage: COLMAP's, the capture's provided ones, or square pixels,
the recorded picture's principal point and the focal length that best explains the static-head frames
(``focal_search``: the profile of the landmark fitting cost over a log grid, refined by golden
section), with its uncertainty interval."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from uravatar.capture.head_pose_inputs import HeadPoseInputs
from uravatar.capture.head_pose_settings import (
    INTRINSICS_COLMAP,
    INTRINSICS_ESTIMATED,
    INTRINSICS_PROVIDED,
    HeadPoseSettings,
)
from uravatar.capture.landmark_pnp import fit_subject_landmarks
from uravatar.capture.pose_geometry import intrinsics_matrix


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
    """The focal length (square pixels, the principal point at the recorded picture's centre,
    ``HeadPoseInputs.estimated_K``) that best explains the
    static-head frames: for each candidate the subject landmarks and poses are fitted
    (`fit_subject_landmarks`), and the candidate with the least fitting cost (reprojection
    plus template prior, a profile of the MAP objective) wins; a log grid over
    `focal_range`, then golden-section refinement inside the best grid interval."""
    long_side = inputs.long_side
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
            K = inputs.estimated_K(float(np.exp(log_focal)))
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
        inputs.estimated_K(float(np.exp(best_x))),
        np.zeros(5),
        INTRINSICS_ESTIMATED,
        search,
    )


def focal_interval(
    search: list[tuple[float, float]], long_side: float, tolerance: float = 0.02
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
