"""Shadowed diffuse transfer: SH shading that knows which directions the surface cannot see.

Unshadowed, a point's shading under radiance SH L is ``shading_basis(n) @ L`` (Ramamoorthi &
Hanrahan 2001). Eye sockets, the sides of the nose, the ears and the neck under the chin see
only part of the sky, so that model over-predicts their light and the albedo comes out dark
there, by an amount that depends on the environment. Precomputed radiance transfer (Sloan et al.
2002, "shadowed diffuse transfer") fixes this within the same 9 (or 25) unknowns:

    S(x) = (1/π) ∫ V(x, ω) max(0, n·ω) L(ω) dω = t(x) @ L,
    t(x) = shading_basis(n) − (1/π) Σ_j (1 − V_j(x)) max(0, n·ω_j) Y(ω_j) Δω

the exact unshadowed term minus the occluded part, summed over Fibonacci directions ω_j with
visibility V_j from one orthographic shadow map of the mesh per direction (3×3 percentage-
closer filtering, slope-scaled bias). Computed per vertex, interpolated to pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from uravatar.appearance.illumination import shading_basis
from uravatar.geometry.rasterizer import rasterize_orthographic
from uravatar.render.lighting import fibonacci_sphere
from uravatar.render.sh import sh_basis


@dataclass(frozen=True)
class TransferSettings:
    """Fields:
    directions: Fibonacci directions the visibility is sampled in; default 128 (order-2
        lighting varies over ~60°; 128 directions are ~18° apart).
    map_size: texels per side of each direction's shadow map; default 128 (4 mm texels
        over a head and shoulders).
    bias_texels: depth bias in texels, scaled by the surface's slope toward the direction;
        default 1.5 (the 3×3 filter reaches one texel, plus rounding).
    normal_offset_texels: query points move this many texels along their normal; default 1.
    """

    directions: int = 128
    map_size: int = 128
    bias_texels: float = 1.5
    normal_offset_texels: float = 1.0


def _frame_looking_along(direction: np.ndarray) -> np.ndarray:
    """Rotation [3, 3] whose rows are the x, y, z axes of a view looking along ``direction``."""
    z = direction / np.linalg.norm(direction)
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def vertex_visibility(
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray,
    directions: np.ndarray,
    settings: TransferSettings | None = None,
) -> np.ndarray:
    """[V, D] float in [0, 1]: how much of each vertex is lit from each direction (toward the
    light), from orthographic shadow maps of the mesh itself.

    Args:
        vertices: [V, 3]; faces: [F, 3]; normals: [V, 3] unit vertex normals.
        directions: [D, 3] unit directions toward the light.
        settings: ``TransferSettings``.
    """
    st = settings or TransferSettings()
    v = np.asarray(vertices, np.float64)
    centre = 0.5 * (v.min(0) + v.max(0))
    radius = float(np.linalg.norm(v - centre, axis=1).max()) * 1.02
    size = st.map_size
    ppu = (size - 1) / (2.0 * radius)
    texel = 1.0 / ppu
    faces_t = torch.as_tensor(np.asarray(faces, np.int64))
    query = v + st.normal_offset_texels * texel * np.asarray(normals, np.float64)
    out = np.zeros((v.shape[0], len(directions)))
    for j, d in enumerate(np.asarray(directions, np.float64)):
        rot = _frame_looking_along(-d)  # looking from the light toward the head
        view = (v - centre) @ rot.T
        with torch.no_grad():
            depth = rasterize_orthographic(torch.as_tensor(view), faces_t, size, size, ppu).depth.numpy()
        q = (query - centre) @ rot.T
        cu = np.rint(q[:, 0] * ppu + (size - 1) / 2.0).astype(np.int64)
        cv = np.rint(q[:, 1] * ppu + (size - 1) / 2.0).astype(np.int64)
        cos = np.clip(np.asarray(normals) @ d, 0.2, 1.0)
        bias = st.bias_texels * texel * np.sqrt(1.0 - cos**2) / cos
        lit = np.zeros(v.shape[0])
        for dv in (-1, 0, 1):
            for du in (-1, 0, 1):
                u_ = np.clip(cu + du, 0, size - 1)
                v_ = np.clip(cv + dv, 0, size - 1)
                lit += q[:, 2] <= depth[v_, u_] + bias
        out[:, j] = lit / 9.0
    return out


def occlusion_transfer(
    normals: np.ndarray, visibility: np.ndarray, directions: np.ndarray, degree: int
) -> np.ndarray:
    """[V, C] the occluded part (1/π) Σ_j (1 − V_j) max(0, n·ω_j) Y(ω_j) Δω of the transfer."""
    dirs = np.asarray(directions, np.float64)
    solid_angle = 4.0 * np.pi / len(dirs)
    cosines = np.clip(np.asarray(normals, np.float64) @ dirs.T, 0.0, None)  # [V, D]
    blocked = (1.0 - visibility) * cosines * (solid_angle / np.pi)
    return blocked @ sh_basis(dirs, degree)


def shadowed_transfer(
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray,
    degree: int,
    settings: TransferSettings | None = None,
) -> np.ndarray:
    """[V, C] per-vertex occlusion transfer of a mesh (subtract from ``shading_basis(n)``; see the
    module docstring). Zero for a convex surface."""
    st = settings or TransferSettings()
    directions = fibonacci_sphere(st.directions)
    vis = vertex_visibility(vertices, faces, normals, directions, st)
    return occlusion_transfer(normals, vis, directions, degree)


def shaded_basis(normals: np.ndarray, occlusion: np.ndarray | None, degree: int) -> np.ndarray:
    """[..., C] shading design rows: ``shading_basis(n)`` minus an interpolated occlusion
    transfer [..., C] (None: unshadowed)."""
    basis = shading_basis(normals, degree)
    return basis if occlusion is None else basis - occlusion
