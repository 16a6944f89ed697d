"""Temporal smoothing of per-frame head poses: outliers dropped, adaptive local-quadratic
smoothing with the intersection-of-confidence-intervals rule in the tangent space of SO(3),
interpolation of frames without a pose; ``PoseTrack`` holds the result."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from uravatar.capture.head_pose_settings import HeadPoseSettings
from uravatar.capture.pose_geometry import rotation_angle_deg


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


def _flag_outliers(
    R: np.ndarray,
    t: np.ndarray,
    times: np.ndarray,
    frames: np.ndarray,
    rot_limit: float,
    trans_limit: float,
    outlier: np.ndarray,
) -> None:
    """Sets ``outlier`` of the poses of ``frames`` far from the interpolation of both their
    neighbours; the tolerance grows with how far the neighbours are apart, so a fast orbit does
    not flag its own frames."""
    for prev, k, nxt in zip(frames[:-2], frames[1:-1], frames[2:]):
        pred_R = Slerp(times[[prev, nxt]], Rotation.from_matrix(R[[prev, nxt]]))(times[k]).as_matrix()
        lam = (times[k] - times[prev]) / (times[nxt] - times[prev])
        pred_t = (1 - lam) * t[prev] + lam * t[nxt]
        rot_tol = max(rot_limit, 0.5 * float(rotation_angle_deg(R[prev], R[nxt])))
        trans_tol = max(trans_limit, 0.5 * float(np.linalg.norm(t[nxt] - t[prev])))
        if rotation_angle_deg(pred_R, R[k]) > rot_tol or np.linalg.norm(pred_t - t[k]) > trans_tol:
            outlier[k] = True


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
        _flag_outliers(R, t, times, frames, rot_limit, trans_limit, outlier)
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
