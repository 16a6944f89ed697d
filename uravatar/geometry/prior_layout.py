"""The prior's UV layout: the template grid's UVs, stretched so that the face gets more texels.

The template's own UVs are a cylinder (u around the head, v from the crown to the shoulders), in
which the face (brows to chin, jaw to jaw) covers under a tenth of the square: at 128² texels a
face Gaussian sat 3.9 mm from the next, about 3 px of a 240² real frame, and the avatar could
not draw what is finer. Production head layouts give the face most of the map (RGCA's, the
paper's 1024² UV space); here a separable, monotone stretch of u and v does it, so the grid's
rows and columns stay the map's rows and columns (the convolutional decoders see the same
neighbourhoods) and every map size keeps its meaning. Everything that reads or writes a map
in the prior's layout takes its UVs from here: the prior's Gaussian anchors and eye crops, the
T_mean / G_mean / ΔG bakes of 06_uv and s02_uv, the guide mesh, the exported guide mesh, and the
FLARE-style baseline's texture, so both methods have the same texels on the face.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uravatar.io.errors import StageInputError


@dataclass(frozen=True)
class AxisStretch:
    """A monotone map of [0, 1] onto itself whose density is ``gain`` times higher on
    [start, end] than outside it, with raised-cosine ramps of width ``ramp`` at both ends."""

    start: float
    end: float
    gain: float
    ramp: float = 0.05

    def density(self, x: np.ndarray) -> np.ndarray:
        inside = np.clip(np.minimum(x - self.start, self.end - x) / self.ramp + 0.5, 0.0, 1.0)
        return 1.0 + (self.gain - 1.0) * 0.5 * (1.0 - np.cos(np.pi * inside))

    def _table(self) -> tuple[np.ndarray, np.ndarray]:
        grid = np.linspace(0.0, 1.0, 4097)
        density = self.density(grid)
        cumulative = np.concatenate([[0.0], np.cumsum(0.5 * (density[1:] + density[:-1]) * np.diff(grid))])
        return grid, cumulative / cumulative[-1]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        grid, stretched = self._table()
        return np.interp(np.asarray(x, np.float64), grid, stretched)

    def inverse(self, y: np.ndarray) -> np.ndarray:
        grid, stretched = self._table()
        return np.interp(np.asarray(y, np.float64), stretched, grid)


@dataclass(frozen=True)
class PriorLayout:
    """Fields: u: around the head, the front (jaw to jaw, u 0.31-0.69 on the template) 3× as
    dense as the back; v: down the head, the forehead to the chin (v 0.24-0.70) 2.5× as dense as
    the crown and the neck. The face gets 2.5× the texels of the plain grid (3.9 → 2.5 mm apart
    at 128²), the back of the head about a fifth."""

    u: AxisStretch = AxisStretch(0.30, 0.70, 3.0)
    v: AxisStretch = AxisStretch(0.24, 0.70, 2.5)
    name: str = "face-weighted-1"

    def __call__(self, grid_uv: np.ndarray) -> np.ndarray:
        grid_uv = np.asarray(grid_uv, np.float64)
        return np.stack([self.u(grid_uv[..., 0]), self.v(grid_uv[..., 1])], axis=-1)

    def inverse(self, prior_uv: np.ndarray) -> np.ndarray:
        """The template grid UVs of prior-layout UVs (to read a grid-layout texture there)."""
        prior_uv = np.asarray(prior_uv, np.float64)
        return np.stack([self.u.inverse(prior_uv[..., 0]), self.v.inverse(prior_uv[..., 1])], axis=-1)


PRIOR_LAYOUT = PriorLayout()


def prior_uv(template) -> np.ndarray:
    """[V, 2] float64 UVs of every template vertex in the prior's layout: the head's stretched by
    ``PRIOR_LAYOUT``, the eyeballs' (their own sphere UVs) as they are."""
    uv = np.array(template.uv, np.float64)
    n_head = template.num_head_vertices
    uv[:n_head] = PRIOR_LAYOUT(uv[:n_head])
    return uv


GRID_LAYOUT = "template-grid"  # what maps written before the layout was recorded used


def recorded_layout(arrays: dict) -> str:
    """The prior layout a ``delta_g.npz`` was baked in (its ``layout`` entry; ``GRID_LAYOUT`` for
    files written before it was recorded)."""
    return str(arrays["layout"]) if "layout" in arrays else GRID_LAYOUT


def require_prior_layout(arrays: dict, path, stage: str, subject: str, fix: str) -> None:
    """A ``StageInputError`` of ``stage`` (with ``fix``, the rerun) unless the ``delta_g.npz`` read
    from ``path`` was baked in the prior's layout: maps of another layout would put every texel of
    T_mean, G_mean and ΔG on the wrong Gaussian."""
    layout = recorded_layout(arrays)
    if layout != PRIOR_LAYOUT.name:
        problem = f"{path} holds maps in the UV layout {layout!r}; the prior reads {PRIOR_LAYOUT.name!r}"
        raise StageInputError(stage, subject, problem, fix)


__all__ = [
    "AxisStretch",
    "GRID_LAYOUT",
    "PRIOR_LAYOUT",
    "PriorLayout",
    "prior_uv",
    "recorded_layout",
    "require_prior_layout",
]
