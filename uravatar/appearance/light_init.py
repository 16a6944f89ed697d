"""Initial environment lights from the SH illumination estimate (URAvatar Sec. 3.3.1).

The light fit optimises the intensities of N = 512 distant point lights "uniformly distributed
on the sphere" (Fibonacci directions here), starting from the albedo stage's illumination
estimate (the paper takes it from its relighting network). The low-order SH only fixes bands
0–2 of the light, so the intensities are the non-negative, least-norm lights whose SH matches it:

    min_I  ||W (Yᵀ I_c − L_c)||² + λ Σ_(i,j) (I_ci − I_cj)² + μ ||I_c||²   s.t.  I ≥ 0   (per channel)

with Y [N, C] the SH of the directions, W the shading weights Â_l/π (bands are matched as the
images saw them; bands irradiance cannot see get no weight), and (i, j) neighbouring
directions. Solved with ``scipy.optimize.nnls`` on the augmented system. Many light sets share
these few SH coefficients; the smoothness picks a smooth one (the way a band-limited estimate
should be read) whose channels overlap, so the lights are not split into single-colour
patches; the ridge keeps the problem strictly convex.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import nnls

from uravatar.appearance.illumination import shading_zonal
from uravatar.io.color import linear_to_srgb_uint8
from uravatar.io.images import contact_sheet
from uravatar.render.latlong import latlong_directions, sample_latlong
from uravatar.render.lighting import (
    DistantLights,
    fibonacci_sphere,
    lights_to_envmap,
    project_envmap_to_sh,
    project_lights_to_sh,
)
from uravatar.render.sh import sh_band_of_index, sh_basis

WEIGHTINGS = ("shading", "radiance")


@dataclass(frozen=True)
class LightInitSettings:
    """Fields:
    count: number of distant lights; default 512 (the paper's N).
    smoothness: λ relative to the mean squared column norm of the weighted SH system;
        default 0.05.
    neighbours: nearest directions each light is tied to by the smoothness; default 6.
    ridge: μ, relative like λ; default 1e-4.
    weighting: ``shading`` (match SH weighted by Â_l/π, as images constrain them) or
        ``radiance`` (unit weights on bands 0–2).
    preview_height: rows of the lat-long preview (width twice); default 64.
    """

    count: int = 512
    smoothness: float = 0.05
    neighbours: int = 6
    ridge: float = 1e-4
    weighting: str = "shading"
    preview_height: int = 64

    def __post_init__(self) -> None:
        if self.weighting not in WEIGHTINGS:
            raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {self.weighting!r}")


def sh_to_lights(sh: np.ndarray, settings: LightInitSettings | None = None) -> DistantLights:
    """N non-negative distant lights whose SH matches ``sh [C, 3]`` (radiance SH, head frame).

    Returns:
        ``DistantLights`` (float64): Fibonacci directions [N, 3], intensities [N, 3].
    """
    st = settings or LightInitSettings()
    sh = np.asarray(sh, np.float64)
    degree = int(np.sqrt(sh.shape[0])) - 1
    directions = fibonacci_sphere(st.count)
    rows = sh_basis(directions, degree)  # [N, C]
    if st.weighting == "shading":
        w = shading_zonal(degree)
    else:
        w = (sh_band_of_index(degree) <= 2).astype(np.float64)
    keep = np.abs(w) > 0
    design = rows[:, keep].T * w[keep, None]  # [C', N]
    scale = float(np.mean(np.sum(design**2, axis=0)))
    edges = sphere_neighbour_edges(directions, st.neighbours)
    difference = np.zeros((len(edges), st.count))
    difference[np.arange(len(edges)), edges[:, 0]] = 1.0
    difference[np.arange(len(edges)), edges[:, 1]] = -1.0
    system = np.vstack(
        [design, np.sqrt(st.smoothness * scale) * difference, np.sqrt(st.ridge * scale) * np.eye(st.count)]
    )
    intensities = np.zeros((st.count, 3))
    for c in range(3):
        target = np.concatenate([w[keep] * sh[keep, c], np.zeros(len(edges) + st.count)])
        intensities[:, c], _ = nnls(system, target, maxiter=50 * st.count)
    return DistantLights(torch.from_numpy(directions), torch.from_numpy(intensities))


def sphere_neighbour_edges(directions: np.ndarray, neighbours: int) -> np.ndarray:
    """[E, 2] unique undirected edges joining every direction [N, 3] to its nearest ones."""
    dots = directions @ directions.T
    np.fill_diagonal(dots, -np.inf)
    nearest = np.argsort(-dots, axis=1, kind="stable")[:, :neighbours]
    edges = np.stack([np.repeat(np.arange(len(directions)), neighbours), nearest.ravel()], axis=1)
    return np.unique(np.sort(edges, axis=1), axis=0)


def lights_sh(lights: DistantLights, degree: int = 2) -> np.ndarray:
    """[(degree+1)², 3] float64 SH of distant lights (Dirac deltas)."""
    return project_lights_to_sh(lights.to(dtype=torch.float64), degree).numpy()


def lights_latlong(lights: DistantLights, height: int = 64) -> np.ndarray:
    """[H, 2H, 3] float32 lat-long radiance preview of the lights (``lights_to_envmap``)."""
    return lights_to_envmap(lights, height, 2 * height).astype(np.float32)


def rotate_envmap(env: np.ndarray, rotation: np.ndarray, height: int | None = None) -> np.ndarray:
    """Lat-long map seen in a rotated frame: out(ω) = env(Rᵀ ω), e.g. R = world → head.

    Args:
        env: [H, 2H, 3] lat-long radiance in the source frame.
        rotation: [3, 3] source → target rotation.
        height: output rows (default the input's).
    """
    h = env.shape[0] if height is None else height
    dirs = latlong_directions(h, 2 * h)
    return sample_latlong(np.asarray(env, np.float64), dirs @ np.asarray(rotation, np.float64)).astype(
        np.float32
    )


def _tonemap(env: np.ndarray) -> np.ndarray:
    """Exposure to a mean of 0.18, then sRGB uint8."""
    lum = float(np.mean(env @ np.array([0.2126, 0.7152, 0.0722])))
    return linear_to_srgb_uint8(env * (0.18 / max(lum, 1e-12)))


def sh_latlong(sh: np.ndarray, height: int) -> np.ndarray:
    """[H, 2H, 3] radiance of SH lighting ``sh [C, 3]`` on a lat-long grid."""
    degree = int(np.sqrt(sh.shape[0])) - 1
    return (sh_basis(latlong_directions(height, 2 * height), degree) @ sh).astype(np.float32)


def comparison_image(
    init_env: np.ndarray,
    reference_env: np.ndarray | None = None,
    labels: tuple[str, str] = ("light init", "ground truth"),
    scale: int = 3,
) -> np.ndarray:
    """uint8 sheet: the initial lights' lat-long map and its SH (bands 0–2), beside a reference
    (e.g. the ground-truth environment rotated into the head frame) and its SH; every tile exposed
    to a mean of 0.18 and enlarged ``scale`` times (nearest)."""
    height = init_env.shape[0]
    maps = [init_env]
    names = [labels[0]]
    maps.append(
        np.clip(sh_latlong(project_envmap_to_sh(np.asarray(init_env, np.float64), 2), height), 0.0, None)
    )
    names.append(f"{labels[0]}, SH 0-2")
    if reference_env is not None:
        ref = np.asarray(reference_env, np.float32)
        maps.append(rotate_envmap(ref, np.eye(3), height) if ref.shape[0] != height else ref)
        names.append(labels[1])
        maps.append(
            np.clip(sh_latlong(project_envmap_to_sh(np.asarray(ref, np.float64), 2), height), 0.0, None)
        )
        names.append(f"{labels[1]}, SH 0-2")
    tiles = [np.repeat(np.repeat(_tonemap(m), scale, axis=0), scale, axis=1) for m in maps]
    return contact_sheet(tiles, columns=2, labels=names)
