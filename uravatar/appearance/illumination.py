"""Low-order SH illumination for inverse rendering: shading basis, a non-negative fit, rotation.

Conventions are those of ``uravatar.render.sh`` / ``uravatar.render.lighting``: real orthonormal
SH of the incident *radiance* L(ω), flat index l·l + l + m, directions toward the light. A
Lambertian point of albedo ρ and normal n reflects ρ · S(n) with the *shading*

    S(n) = E(n) / π = Σ_lm (Â_l / π) L_lm Y_lm(n)            (Ramamoorthi & Hanrahan 2001)

so ``shading_basis(n) @ L`` is S, and albedo and shading multiply to radiance. Odd bands above 1
have Â_l = 0: irradiance does not see them, so fits keep only the bands that shade.

"Non-negative illumination" is imposed as membership of the SH cone: L is the projection of a
non-negative radiance, L = Σ_j w_j Y(ω_j) with w ≥ 0 on a dense set of directions ω_j. (The SH
truncation of a real, non-negative environment is itself often negative near a strong light's
horizon, so a pointwise L(ω) ≥ 0 constraint would exclude the truth; the cone does not.) All
numpy float64; these are small dense problems.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import nnls

from uravatar.render.lighting import fibonacci_sphere
from uravatar.render.sh import lambert_zonal, sh_band_of_index, sh_basis, sh_count

_AXES = np.eye(3)


def shading_zonal(degree: int) -> np.ndarray:
    """[(degree+1)²] per-coefficient Â_l / π: radiance SH → shading SH (zero for odd l > 1)."""
    return lambert_zonal(degree, per_coefficient=True).numpy() / np.pi


def shading_basis(normals: np.ndarray, degree: int) -> np.ndarray:
    """Shading design matrix: S(n) = ``shading_basis(n, d) @ L`` for radiance SH L [(d+1)², 3].

    Args:
        normals: [..., 3] unit normals.
        degree: SH degree (2 or more for faces; bands with Â_l = 0 give zero columns).

    Returns:
        [..., (degree+1)²] float64.
    """
    return sh_basis(np.asarray(normals, dtype=np.float64), degree) * shading_zonal(degree)


def shading_from_sh(sh: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """[..., 3] shading S = E/π of radiance SH ``sh [C, 3]`` at unit ``normals [..., 3]``."""
    degree = int(np.sqrt(sh.shape[0])) - 1
    return shading_basis(normals, degree) @ sh


def shading_bands(degree: int) -> np.ndarray:
    """[(degree+1)²] bool: coefficients that irradiance depends on (Â_l ≠ 0)."""
    return np.abs(shading_zonal(degree)) > 0


def cone_basis(degree: int, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Directions [count, 3] (Fibonacci sphere) and their SH rows [count, (degree+1)²] that span
    the non-negative-radiance cone: L = rows.T @ w, w ≥ 0."""
    directions = fibonacci_sphere(count)
    return directions, sh_basis(directions, degree)


def fit_sh_cone(
    normal_matrix: np.ndarray,
    rhs: np.ndarray,
    cone_rows: np.ndarray,
    ridge: float,
    prior: np.ndarray | None = None,
    prior_weight: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Minimise cᵀ A c − 2 bᵀ c + τ ||c − c₀||² + μ ||w||² over c = Pᵀ w, w ≥ 0 (one channel).

    A least-squares shading fit reduces to its normal equations (A, b); the cone keeps the
    illumination physically non-negative, the prior τ ties it to a shared estimate, and the small
    ridge μ on the cone weights makes the solution unique (it prefers spread-out light).

    Args:
        normal_matrix: [C, C] A (symmetric positive semi-definite).
        rhs: [C] b.
        cone_rows: [D, C] P, the SH of the cone directions (``cone_basis``).
        ridge: μ relative to the mean diagonal of Pᵀ (A + τ I) P (dimensionless).
        prior: [C] c₀, or None.
        prior_weight: τ in the units of A.

    Returns:
        (c [C], w [D]).
    """
    count = normal_matrix.shape[0]
    matrix = normal_matrix + prior_weight * np.eye(count)
    vector = rhs + (prior_weight * prior if prior is not None else 0.0)
    # Square root of the quadratic: ||Lᵀc − L⁻¹b||² = cᵀMc − 2bᵀc + const with M = L Lᵀ.
    jitter = 1e-12 * max(float(np.trace(matrix)) / count, 1e-30)
    chol = np.linalg.cholesky(matrix + jitter * np.eye(count))
    design = chol.T @ cone_rows.T  # [C, D]
    target = np.linalg.solve(chol, vector)
    scale = float(np.mean(np.sum(design**2, axis=0)))
    mu = np.sqrt(max(ridge * scale, 1e-30))
    augmented = np.vstack([design, mu * np.eye(cone_rows.shape[0])])
    weights, _ = nnls(
        augmented, np.concatenate([target, np.zeros(cone_rows.shape[0])]), maxiter=50 * cone_rows.shape[0]
    )
    return cone_rows.T @ weights, weights


def rotate_sh(sh: np.ndarray, rotation: np.ndarray, samples: int = 256) -> np.ndarray:
    """SH of the rotated lighting L'(ω) = L(Rᵀ ω): ``sh [C, K]`` seen in a frame where directions
    are ``R @ ω`` (e.g. R = world → head rotation turns world-frame SH into head-frame SH).

    Exact (bands are closed under rotation): least squares on ``samples`` Fibonacci directions.
    """
    degree = int(np.sqrt(sh.shape[0])) - 1
    directions = fibonacci_sphere(samples)
    rotated = sh_basis(directions @ np.asarray(rotation, dtype=np.float64), degree)  # Y(Rᵀ ω)
    values = rotated @ sh
    solution, *_ = np.linalg.lstsq(sh_basis(directions, degree), values, rcond=None)
    return solution


def truncate_sh(sh: np.ndarray, degree: int) -> np.ndarray:
    """Bands 0..degree of ``sh [C, K]`` (zero-padded when ``sh`` has fewer)."""
    out = np.zeros((sh_count(degree), sh.shape[1]), dtype=np.float64)
    n = min(sh.shape[0], out.shape[0])
    out[:n] = sh[:n]
    return out


def dominant_direction(
    sh: np.ndarray, channel_weights: np.ndarray = np.array([0.2126, 0.7152, 0.0722])
) -> np.ndarray:
    """[3] unit direction of the lighting's linear (band-1) part, luminance-weighted.

    Band 1 of any lighting is g · ω for a vector g; g points to where the light comes from on
    average (Sloan 2008, "dominant direction from linear SH"). Convention-free: g_i is the band-1
    basis at the unit axis e_i dotted with the band-1 coefficients.
    """
    if sh.shape[0] < 4:
        raise ValueError("dominant_direction needs SH of degree 1 or more")
    lum = np.asarray(sh, dtype=np.float64) @ channel_weights
    g = sh_basis(_AXES, 1)[:, 1:4] @ lum[1:4]
    return g / max(float(np.linalg.norm(g)), 1e-30)


def sh_correlation(a: np.ndarray, b: np.ndarray, degree: int = 2, skip_dc: bool = False) -> float:
    """Pearson correlation of the flattened bands 0..degree (or 1..degree) of two SH [C, 3]."""
    bands = sh_band_of_index(degree)
    keep = bands >= (1 if skip_dc else 0)
    x = truncate_sh(np.asarray(a, np.float64), degree)[keep].ravel()
    y = truncate_sh(np.asarray(b, np.float64), degree)[keep].ravel()
    return float(np.corrcoef(x, y)[0, 1])


def angle_degrees(a: np.ndarray, b: np.ndarray) -> float:
    """Angle in degrees between two 3-vectors."""
    cos = float(np.dot(a, b) / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-30))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
