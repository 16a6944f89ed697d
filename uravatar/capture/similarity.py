"""Similarity transforms between point sets (``uravatar.capture.triangulation``'s companion):
Umeyama's closed form and a robust, iteratively reweighted fit of a scaled rotation and translation."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Similarity:
    """``y = scale · R x + t`` (R [3, 3] a rotation, t [3])."""

    scale: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, X: np.ndarray) -> np.ndarray:
        """Map points X [..., 3]."""
        return self.scale * np.asarray(X, np.float64) @ self.R.T + self.t

    def inverse(self) -> "Similarity":
        Rinv = self.R.T
        return Similarity(1.0 / self.scale, Rinv, -(Rinv @ self.t) / self.scale)

    def transform_camera(self, R_cam: np.ndarray, t_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A world→camera pose (``x_cam = R_cam x + t_cam``) in the source frame → the same
        camera in the target frame, with camera coordinates scaled by ``scale`` (so a metric
        target gives metric camera coordinates): R' = R_cam Rᵀ, t' = scale · t_cam − R' t."""
        R_new = np.asarray(R_cam, np.float64) @ self.R.T
        t_new = self.scale * np.asarray(t_cam, np.float64) - R_new @ self.t
        return R_new, t_new


def umeyama(
    src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None, with_scale: bool = True
) -> Similarity:
    """The similarity minimising Σ w_i ‖dst_i − (s R src_i + t)‖² (Umeyama 1991, Eqs. 34-42,
    with weights): weighted centroids, weighted cross-covariance Σ = UDVᵀ, R = U S Vᵀ with
    S = diag(1, 1, det(U)det(V)) (a proper rotation, never a mirror), s = tr(DS) / σ²_src.

    Args:
        src, dst: [n, 3] corresponding points (n >= 3, not collinear).
        weights: [n] non-negative weights (default: equal).
        with_scale: False fixes s = 1 (a rigid transform).
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    a, b = src - mu_s, dst - mu_d
    sigma = (b * w[:, None]).T @ a
    U, D, Vt = np.linalg.svd(sigma)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_s = float(w @ (a**2).sum(axis=1))
    scale = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    t = mu_d - scale * R @ mu_s
    return Similarity(scale, R, t)


@dataclass(frozen=True)
class SimilaritySettings:
    """Tunables of :func:`robust_similarity`.

    Fields:
        iterations: 20 reweighting rounds at most (it converges in a handful).
        huber_k: 1.5: residuals beyond huber_k · σ get Huber weight huber_k·σ / r, with σ the
            residuals' robust scale (1.4826 · median); the template's mismatch with the
            subject is smooth over most landmarks, so only a few are down-weighted.
        trim_k: 3.0: residuals beyond trim_k · σ get weight 0 (outliers: a landmark the
            triangulation got wrong).
        min_points: 6 points with weight > 0 at least; fewer and the fit is refused.
        tolerance: 1e-9 change in the weighted cost at which iteration stops.
        min_sigma: 1e-4 (0.1 mm for metric targets): floor of the robust scale, so exact or
            nearly exact correspondences are not trimmed for residuals at rounding level.
    """

    iterations: int = 20
    huber_k: float = 1.5
    trim_k: float = 3.0
    min_points: int = 6
    tolerance: float = 1e-9
    min_sigma: float = 1e-4


@dataclass
class SimilarityFit:
    """A robust similarity fit: the transform, per-point residuals [n] (target units),
    final weights [n] (0 = trimmed), and the rms residual of the kept points."""

    transform: Similarity
    residuals: np.ndarray
    weights: np.ndarray
    rms: float

    @property
    def kept(self) -> np.ndarray:
        return self.weights > 0


_MAD_TO_SIGMA = 1.4826  # σ of a Gaussian from its median absolute deviation


def robust_similarity(
    src: np.ndarray,
    dst: np.ndarray,
    prior_weights: np.ndarray | None = None,
    settings: SimilaritySettings = SimilaritySettings(),
) -> SimilarityFit:
    """Iteratively reweighted and trimmed Umeyama (see :class:`SimilaritySettings`).

    Args:
        src, dst: [n, 3] corresponding points; rows with a NaN are ignored.
        prior_weights: [n] weights multiplied into the robust ones (e.g. triangulation quality).

    Raises:
        ValueError: fewer than ``min_points`` usable or kept points.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    prior = np.ones(len(src)) if prior_weights is None else np.asarray(prior_weights, np.float64)
    usable = np.isfinite(src).all(axis=1) & np.isfinite(dst).all(axis=1) & (prior > 0)
    if usable.sum() < settings.min_points:
        raise ValueError(
            f"only {int(usable.sum())} usable point pairs; at least {settings.min_points} are needed"
        )
    a, b, p = src[usable], dst[usable], prior[usable]
    w = np.ones(len(a))
    transform = umeyama(a, b, p)
    previous = np.inf
    for _ in range(settings.iterations):
        r = np.linalg.norm(transform.apply(a) - b, axis=1)
        sigma = max(_MAD_TO_SIGMA * float(np.median(r)), settings.min_sigma)
        w = np.where(
            r <= settings.huber_k * sigma, 1.0, settings.huber_k * sigma / np.maximum(r, np.finfo(float).tiny)
        )
        w[r > settings.trim_k * sigma] = 0.0
        kept = w > 0
        if kept.sum() < settings.min_points:
            raise ValueError(
                f"only {int(kept.sum())} points survive trimming; at least {settings.min_points} are needed"
            )
        cost = float(np.sum(w * p * r**2))
        transform = umeyama(a[kept], b[kept], (w * p)[kept])
        if abs(previous - cost) <= settings.tolerance * max(cost, 1.0):
            break
        previous = cost
    r = np.linalg.norm(transform.apply(a) - b, axis=1)
    residuals = np.full(len(src), np.nan)
    residuals[usable] = r
    weights = np.zeros(len(src))
    weights[usable] = w
    return SimilarityFit(transform, residuals, weights, float(np.sqrt(np.mean(r[w > 0] ** 2))))
