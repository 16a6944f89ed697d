"""Real spherical harmonics (SH) up to degree 8, differentiable in torch.

Convention (one place for the whole project)
--------------------------------------------
* Orthonormal real SH: ∫_{S²} Y_i Y_j dω = δ_ij.
* Ordering: flat index ``l*l + l + m`` with m = −l..l, so degree ``d`` has ``(d+1)²`` coefficients.
* The Condon–Shortley phase (−1)^m **is included**, the convention of Sloan's "Stupid Spherical
  Harmonics (SH) Tricks" (2008) and of the 3D Gaussian Splatting code, whose degree ≤ 3
  coefficients are therefore directly interchangeable with ours:
  Y_00 = 1/(2√π), Y_1,−1 = −√(3/4π)·y, Y_1,0 = √(3/4π)·z, Y_1,1 = −√(3/4π)·x.
  In terms of SciPy's complex ``sph_harm_y`` (which carries the phase):
  Y_l,m = √2·Re Y_l^m for m > 0, √2·Im Y_l^|m| for m < 0, Y_l^0 for m = 0.
* The polar axis is the **z component of the argument** (θ from +z, φ = atan2(y, x)), as in those
  references. The project's world is y-up (``uravatar.render.latlong``), but projection and
  evaluation use the same basis, so the choice of polar axis never shows in shaded results; it only
  matters when exchanging coefficients with other code, which uses this same Cartesian form.

The basis is evaluated in Cartesian form (polynomials in x, y, z; no trigonometry), via the
associated Legendre recurrence with the normalisation folded into precomputed coefficients, so it
is stable in float32 and float64, smooth at the poles, and twice differentiable with autograd.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch

MAX_SH_DEGREE = 8
_FOUR_PI = 4.0 * math.pi


def sh_count(degree: int) -> int:
    """Number of coefficients of all bands 0..degree: (degree+1)²."""
    _check_degree(degree)
    return (degree + 1) ** 2


def sh_degree_of(num_coefficients: int) -> int:
    """The degree d of (d+1)² coefficients; ValueError if the count is not a square."""
    degree = math.isqrt(num_coefficients) - 1
    if (degree + 1) ** 2 != num_coefficients:
        raise ValueError(f"{num_coefficients} is not a square number of SH coefficients")
    return degree


def sh_index(l: int, m: int) -> int:  # noqa: E741 - l is the standard name of the SH band
    """Flat index of coefficient (l, m): l*l + l + m."""
    if not -l <= m <= l:
        raise ValueError(f"SH order m={m} outside −l..l for band l={l}")
    return l * l + l + m


def sh_band_of_index(degree: int) -> np.ndarray:
    """[(degree+1)²] int: the band l of every flat coefficient index."""
    _check_degree(degree)
    return np.repeat(np.arange(degree + 1), 2 * np.arange(degree + 1) + 1)


def _check_degree(degree: int) -> None:
    if not isinstance(degree, (int, np.integer)) or not 0 <= degree <= MAX_SH_DEGREE:
        raise ValueError(f"SH degree must be an int in 0..{MAX_SH_DEGREE}, got {degree!r}")


def _normalisation(l: int, m: int) -> float:  # noqa: E741
    """K_lm = √((2l+1)/(4π) · (l−m)!/(l+m)!), m ≥ 0, from exact integer factorials."""
    return math.sqrt((2 * l + 1) / _FOUR_PI * math.factorial(l - m) / math.factorial(l + m))


@lru_cache(maxsize=None)
def recurrence_coefficients(degree: int) -> dict[tuple[int, int], tuple[float, float]]:
    """Coefficients of the *normalised* associated Legendre recurrence.

    With P̄_l^m(z) = K_lm · P_l^m(z) / sin^m θ (a polynomial in z; CS phase included):
      P̄_m^m       = K_mm · (−1)^m (2m−1)!!                    → key (m, m): (value, 0)
      P̄_l^m       = a_lm · z · P̄_{l−1}^m − b_lm · P̄_{l−2}^m    → key (l, m): (a_lm, b_lm)
    where a_lm = (2l−1)/(l−m) · K_lm/K_{l−1,m}, b_lm = (l+m−1)/(l−m) · K_lm/K_{l−2,m}
    (b = 0 for l = m+1). Folding K in keeps every intermediate O(1), so float32 is accurate.
    """
    coefficients: dict[tuple[int, int], tuple[float, float]] = {}
    for m in range(degree + 1):
        double_factorial = math.prod(range(2 * m - 1, 0, -2))  # (2m−1)!!, 1 for m = 0
        coefficients[(m, m)] = ((-1) ** m * double_factorial * _normalisation(m, m), 0.0)
        for l in range(m + 1, degree + 1):  # noqa: E741
            a = (2 * l - 1) / (l - m) * _normalisation(l, m) / _normalisation(l - 1, m)
            b = (l + m - 1) / (l - m) * _normalisation(l, m) / _normalisation(l - 2, m) if l >= m + 2 else 0.0
            coefficients[(l, m)] = (a, b)
    return coefficients


def sh_basis(directions: torch.Tensor | np.ndarray, degree: int) -> torch.Tensor | np.ndarray:
    """Real orthonormal SH basis (module-docstring convention) at unit directions.

    Args:
        directions: [..., 3] unit vectors (x, y, z); not renormalised, so gradients are those of
            the polynomial basis. A numpy array in gives a numpy array out (computed in float64
            if the input is float64).
        degree: highest band, 0..8.

    Returns:
        [..., (degree+1)²] basis values, flat index l*l + l + m.
    """
    _check_degree(degree)
    if isinstance(directions, np.ndarray):
        if not np.issubdtype(directions.dtype, np.floating):
            directions = directions.astype(np.float64)
        return sh_basis(torch.from_numpy(np.ascontiguousarray(directions)), degree).numpy()
    if directions.shape[-1] != 3:
        raise ValueError(f"directions must have shape [..., 3], got {tuple(directions.shape)}")
    x, y, z = directions.unbind(-1)
    coefficients = recurrence_coefficients(degree)
    columns: list[torch.Tensor | None] = [None] * sh_count(degree)
    # (x + iy)^m = sin^m θ (cos mφ + i sin mφ), built by complex multiplication to stay polynomial.
    cos_m, sin_m = torch.ones_like(x), torch.zeros_like(x)
    for m in range(degree + 1):
        if m > 0:
            cos_m, sin_m = x * cos_m - y * sin_m, x * sin_m + y * cos_m
        legendre_prev = torch.full_like(z, coefficients[(m, m)][0])
        legendre_prev2 = torch.zeros_like(z)
        for l in range(m, degree + 1):  # noqa: E741
            if l > m:
                a, b = coefficients[(l, m)]
                legendre_prev, legendre_prev2 = a * z * legendre_prev - b * legendre_prev2, legendre_prev
            if m == 0:
                columns[sh_index(l, 0)] = legendre_prev
            else:
                columns[sh_index(l, m)] = math.sqrt(2.0) * legendre_prev * cos_m
                columns[sh_index(l, -m)] = math.sqrt(2.0) * legendre_prev * sin_m
    return torch.stack(columns, dim=-1)  # type: ignore[arg-type]


def lambert_zonal(
    degree: int, *, per_coefficient: bool = False, dtype: torch.dtype = torch.float64
) -> torch.Tensor:
    """Clamped-cosine convolution coefficients Â_l (Ramamoorthi & Hanrahan 2001, Eq. 8–9).

    Irradiance at normal n from radiance with SH coefficients L_lm is
    E(n) = ∫ L(ω) max(0, n·ω) dω = Σ_lm Â_l L_lm Y_lm(n) (Funk–Hecke), and the SH coefficients of
    ω ↦ max(0, n·ω) itself are Â_l Y_lm(n). Â_0 = π, Â_1 = 2π/3, Â_l = 0 for odd l > 1, and for
    even l: Â_l = 2π (−1)^{l/2−1} / ((l+2)(l−1)) · l! / (2^l ((l/2)!)²)
    (so Â_2 = π/4, Â_4 = −π/24, Â_6 = π/64, Â_8 = −π/128).

    Returns:
        [degree+1] per band, or [(degree+1)²] repeated per coefficient if ``per_coefficient``.
    """
    _check_degree(degree)
    values = []
    for l in range(degree + 1):  # noqa: E741
        if l == 0:
            values.append(math.pi)
        elif l == 1:
            values.append(2.0 * math.pi / 3.0)
        elif l % 2:
            values.append(0.0)
        else:
            half = l // 2
            values.append(
                2.0
                * math.pi
                * (-1) ** (half - 1)
                / ((l + 2) * (l - 1))
                * math.factorial(l)
                / (2**l * math.factorial(half) ** 2)
            )
    per_band = torch.tensor(values, dtype=dtype)
    if per_coefficient:
        return per_band[torch.from_numpy(sh_band_of_index(degree))]
    return per_band
