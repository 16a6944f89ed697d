"""Multi-view landmark triangulation and robust similarity alignment (stage 02_colmap).

The 02_colmap stage puts the COLMAP model, which has an arbitrary frame and scale, into the
metric head frame of the neutral orbit: the uravatar-70 landmarks of the neutral-segment
frames are triangulated from the registered cameras (the head is still there, so every view
sees the same 3D points), and a similarity maps them onto the template's landmarks.

Pieces, each a small pure function on float64 arrays:

- :func:`triangulate_dlt`: the weighted linear (DLT) triangulation of one point from N views
  (Hartley & Zisserman, "Multiple View Geometry", 2nd ed., Sec. 12.2, with each view's two
  rows scaled by its confidence).
- :func:`triangulate_robust`: RANSAC over view pairs (Fischler & Bolles 1981), then the
  weighted DLT on the inliers, iterated while the inlier set grows.
- :func:`umeyama`: the least-squares similarity between two point sets (Umeyama, "Least-
  squares estimation of transformation parameters between two point patterns", TPAMI 1991,
  Eqs. (34)-(42)), with per-point weights.
- :func:`robust_similarity`: :func:`umeyama` iteratively reweighted (Huber weights on a robust
  residual scale) and trimmed, since the template is the average head and not the subject,
  so some landmarks (jaw, nose tip) disagree by more than the others.

Conventions: a camera is world→camera ``x_cam = R x + t``; projection matrices act on
homogeneous world points and map to *normalised* image coordinates (``K`` removed,
distortion undone), so thresholds are given in normalised units (pixels / focal length).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Relative size of the smallest singular value gap below which a DLT system is degenerate.
_DLT_RANK_EPS = 1e-12


# ----------------------------------------------------------------------------- cameras


def projection_matrices(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """[N, 3, 4] matrices ``[R | t]`` of N world→camera poses (R [N, 3, 3], t [N, 3]);
    they map homogeneous world points to normalised image coordinates."""
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64)
    return np.concatenate([R, t[..., None]], axis=-1)


def project(P: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points X [..., 3] through P [N, 3, 4]: (x [N, ..., 2], depth [N, ...])."""
    P = np.asarray(P, np.float64)
    X = np.asarray(X, np.float64)
    Xh = np.concatenate([X, np.ones(X.shape[:-1] + (1,))], axis=-1)
    cam = np.einsum("nij,...j->n...i", P, Xh)
    depth = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = cam[..., :2] / depth[..., None]
    return x, depth


def reprojection_errors(P: np.ndarray, X: np.ndarray, x: np.ndarray) -> np.ndarray:
    """[N] distances between the projections of one point X [3] through P [N, 3, 4] and its
    observations x [N, 2] (normalised units); infinite for views where X is behind the camera."""
    proj, depth = project(P, X)
    err = np.linalg.norm(proj - np.asarray(x, np.float64), axis=-1)
    return np.where(depth > 0, err, np.inf)


# ----------------------------------------------------------------------------- triangulation


def triangulate_dlt(P: np.ndarray, x: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Weighted linear triangulation of one point (H&Z Sec. 12.2).

    Args:
        P: [N, 3, 4] projection matrices (N >= 2), to normalised coordinates.
        x: [N, 2] observations (normalised coordinates).
        weights: [N] per-view weights (confidence); each view's two equations are scaled by it.

    Returns:
        X [3]; NaN when the system is degenerate (the point at infinity, rank < 3).
    """
    P = np.asarray(P, np.float64)
    x = np.asarray(x, np.float64)
    w = np.ones(len(P)) if weights is None else np.asarray(weights, np.float64)
    rows = np.concatenate([x[:, :1] * P[:, 2] - P[:, 0], x[:, 1:2] * P[:, 2] - P[:, 1]], axis=0)
    rows *= np.concatenate([w, w])[:, None]
    _, s, vt = np.linalg.svd(rows)
    Xh = vt[-1]
    if abs(Xh[3]) <= _DLT_RANK_EPS * max(np.abs(Xh[:3]).max(), 1.0) or (
        len(s) >= 3 and s[2] <= _DLT_RANK_EPS * s[0]
    ):
        return np.full(3, np.nan)
    return Xh[:3] / Xh[3]


def triangulation_angle(centres: np.ndarray, X: np.ndarray) -> float:
    """Largest angle (degrees) at X [3] between the rays to the camera centres [N, 3]."""
    rays = np.asarray(centres, np.float64) - np.asarray(X, np.float64)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    cosines = np.clip(rays @ rays.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(cosines.min())))


@dataclass(frozen=True)
class TriangulationSettings:
    """Tunables of robust landmark triangulation.

    Fields:
        max_error: 0.02 normalised units (≈ 5 px at f = 266 px, the tiny preset's focal
            length): a view is an inlier when the point reprojects this close. Landmark
            detectors are off by a few pixels; more is a mislabelled or occluded point.
        min_views: 3 inlier views at least; two views cannot reject an outlier.
        min_angle_deg: 5°: the inlier rays must span at least this angle, or depth is
            unconstrained.
        min_confidence: 0.1: observations at or below this confidence are ignored (the
            landmarks stage's threshold for an observed point).
        ransac_pairs: 200 view pairs tried at most (all pairs when there are fewer).
        seed: 0, the RANSAC sampler's seed (results are reproducible).
        refine_iterations: 3 rounds of DLT-on-inliers → re-score.
    """

    max_error: float = 0.02
    min_views: int = 3
    min_angle_deg: float = 5.0
    min_confidence: float = 0.1
    ransac_pairs: int = 200
    seed: int = 0
    refine_iterations: int = 3


@dataclass
class TriangulatedPoint:
    """One triangulated point: X [3] (NaN if it failed), inliers [N] bool, rms reprojection
    error of the inliers (normalised units), triangulation angle (degrees)."""

    X: np.ndarray
    inliers: np.ndarray
    rms: float
    angle_deg: float

    @property
    def ok(self) -> bool:
        return bool(np.isfinite(self.X).all())


def _failed(n: int) -> TriangulatedPoint:
    return TriangulatedPoint(np.full(3, np.nan), np.zeros(n, bool), float("nan"), 0.0)


def triangulate_robust(
    P: np.ndarray,
    x: np.ndarray,
    confidence: np.ndarray,
    settings: TriangulationSettings = TriangulationSettings(),
) -> TriangulatedPoint:
    """One point from N views, robust to outlying observations.

    RANSAC (Fischler & Bolles 1981) over view pairs: each pair's DLT point is scored by the
    number of views reprojecting within ``max_error`` (ties: lower summed error); the best
    inlier set is then re-triangulated with the confidence-weighted DLT of all its views and
    re-scored, ``refine_iterations`` times.

    Args:
        P: [N, 3, 4] projection matrices to normalised coordinates.
        x: [N, 2] observations in normalised coordinates (NaN = not observed).
        confidence: [N] observation confidence in [0, 1].

    Returns:
        A :class:`TriangulatedPoint`; ``X`` is NaN when fewer than ``min_views`` views agree or
        their rays span less than ``min_angle_deg``.
    """
    P = np.asarray(P, np.float64)
    x = np.asarray(x, np.float64)
    conf = np.asarray(confidence, np.float64)
    n = len(P)
    usable = np.isfinite(x).all(axis=1) & (conf > settings.min_confidence)
    ids = np.flatnonzero(usable)
    if len(ids) < max(settings.min_views, 2):
        return _failed(n)
    pairs = np.array([(a, b) for i, a in enumerate(ids) for b in ids[i + 1 :]])
    if len(pairs) > settings.ransac_pairs:
        rng = np.random.default_rng(settings.seed)
        pairs = pairs[rng.choice(len(pairs), settings.ransac_pairs, replace=False)]

    best_count, best_cost, best_inliers = 0, np.inf, None
    for a, b in pairs:
        X = triangulate_dlt(P[[a, b]], x[[a, b]])
        if not np.isfinite(X).all():
            continue
        err = reprojection_errors(P[ids], X, x[ids])
        inl = err < settings.max_error
        count, cost = int(inl.sum()), float(np.minimum(err, settings.max_error).sum())
        if count > best_count or (count == best_count and cost < best_cost):
            best_count, best_cost, best_inliers = count, cost, inl
    if best_inliers is None or best_count < settings.min_views:
        return _failed(n)

    inliers = ids[best_inliers]
    X = np.full(3, np.nan)
    for _ in range(max(settings.refine_iterations, 1)):
        X = triangulate_dlt(P[inliers], x[inliers], conf[inliers])
        if not np.isfinite(X).all():
            return _failed(n)
        err = reprojection_errors(P[ids], X, x[ids])
        new = ids[err < settings.max_error]
        if len(new) < settings.min_views:
            return _failed(n)
        if np.array_equal(new, inliers):
            break
        inliers = new
    mask = np.zeros(n, bool)
    mask[inliers] = True
    centres = -np.einsum("nji,nj->ni", P[inliers, :, :3], P[inliers, :, 3])
    angle = triangulation_angle(centres, X)
    err = reprojection_errors(P[inliers], X, x[inliers])
    result = TriangulatedPoint(X, mask, float(np.sqrt(np.mean(err**2))), angle)
    if angle < settings.min_angle_deg:
        return TriangulatedPoint(np.full(3, np.nan), mask, result.rms, angle)
    return result


def triangulate_landmarks(
    R: np.ndarray,
    t: np.ndarray,
    points: np.ndarray,
    confidence: np.ndarray,
    settings: TriangulationSettings = TriangulationSettings(),
) -> list[TriangulatedPoint]:
    """Every landmark of N views of a still head.

    Args:
        R, t: [N, 3, 3], [N, 3] world→camera poses of the views.
        points: [N, L, 2] landmarks in normalised image coordinates (NaN = missing).
        confidence: [N, L] their confidence (0 = not observed).

    Returns:
        L :class:`TriangulatedPoint` (see :func:`triangulate_robust`).
    """
    P = projection_matrices(R, t)
    points = np.asarray(points, np.float64)
    confidence = np.asarray(confidence, np.float64)
    return [triangulate_robust(P, points[:, j], confidence[:, j], settings) for j in range(points.shape[1])]


# ----------------------------------------------------------------------------- similarity


# ----------------------------------------------------------------------------- rotations


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle (degrees) of Ra Rbᵀ for [..., 3, 3] rotation stacks."""
    rel = np.einsum("...ij,...kj->...ik", np.asarray(Ra, np.float64), np.asarray(Rb, np.float64))
    cos = np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def camera_centres(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """[N, 3] centres −Rᵀt of world→camera poses R [N, 3, 3], t [N, 3]."""
    return -np.einsum("nji,nj->ni", np.asarray(R, np.float64), np.asarray(t, np.float64))
