"""Brute-force ray-casting rasterizer, an independent reference for :mod:`rasterizer`.

Instead of screen-space edge functions, every pixel casts a ray from the camera
centre through its pixel centre and intersects it with *every* triangle in world
space (Möller–Trumbore). Barycentrics of the hit point are perspective-correct by
construction and depth is the hit's camera z. It is slow (``O(pixels x faces)``)
and meant for tests and benchmarks only.

Unlike the fast path, triangles crossing the near plane are not dropped: their
part in front of the camera is hit normally.
"""

from __future__ import annotations

import torch
from torch import Tensor

from uravatar.geometry.camera import PinholeCamera
from uravatar.geometry.rasterizer import DEFAULT_NEAR, Fragments

DEFAULT_CHUNK_PIXELS = 64
# |det| below this fraction of |ray| * |normal| means the ray grazes the triangle's plane.
_PARALLEL_REL_EPS = 1e-12
_NO_HIT_ID = -1


def _pixel_grid(row0: int, row1: int, width: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """Pixel centres ``[(row1 - row0) * width, 2]`` as (u, v), row-major."""
    rows = torch.arange(row0, row1, dtype=dtype, device=device)
    cols = torch.arange(width, dtype=dtype, device=device)
    v, u = torch.meshgrid(rows, cols, indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1)], dim=1)


def _nearest_hit(t: Tensor, hit: Tensor) -> tuple[Tensor, Tensor]:
    """Per ray: smallest ``t [P, F]`` among hits, ties to the smallest face id -> (id ``[P]``, t ``[P]``)."""
    t = torch.where(hit, t, torch.full_like(t, float("inf")))
    # argmin-style reductions return the first minimal index, i.e. the smallest face id on ties.
    t_min, best = t.min(dim=1)
    return torch.where(torch.isinf(t_min), torch.full_like(best, _NO_HIT_ID), best), t_min


def _gather_hits(best: Tensor, u: Tensor, v: Tensor, t_min: Tensor) -> tuple[Tensor, Tensor]:
    """Barycentrics ``[P, 3]`` and depth ``[P]`` of the chosen hits (0 / inf for misses)."""
    index = best.clamp(min=0).unsqueeze(1)
    bu = u.gather(1, index).squeeze(1)
    bv = v.gather(1, index).squeeze(1)
    bary = torch.stack([1.0 - bu - bv, bu, bv], dim=1)
    missed = best < 0
    bary = torch.where(missed.unsqueeze(1), torch.zeros_like(bary), bary)
    depth = torch.where(missed, torch.full_like(t_min, float("inf")), t_min)
    return bary, depth


def _triangle_terms(
    origin: Tensor, p0: Tensor, e1: Tensor, e2: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Ray-independent Möller–Trumbore terms for rays sharing ``origin [3]``.

    The per-ray cross products of the textbook algorithm are rewritten as scalar
    triple products (``a . (d x b) = d . (b x a)``), so every ray-dependent term is
    a dot product of the ray direction with a per-triangle vector.

    Returns:
        ``(det_vec, u_vec, v_vec)`` each ``[3, F]`` whose products with a direction give
        det, u * det and v * det; ``t_num [F]`` (= t * det); ``normal_norm [F]`` (``|e2 x e1|``).
    """
    s = origin - p0
    q = torch.linalg.cross(s, e1)
    det_vec = torch.linalg.cross(e2, e1)
    u_vec = torch.linalg.cross(e2, s)
    t_num = (e2 * q).sum(dim=1)
    return det_vec.T.contiguous(), u_vec.T.contiguous(), q.T.contiguous(), t_num, det_vec.norm(dim=1)


def _cast_chunk(
    directions: Tensor,
    det_vec: Tensor,
    u_vec: Tensor,
    v_vec: Tensor,
    t_num: Tensor,
    normal_norm: Tensor,
    near: float,
) -> tuple[Tensor, Tensor, Tensor]:
    """Intersect rays ``directions [P, 3]`` with all ``F`` triangles -> (barycentrics ``[P, 3]``, depth ``[P]``, id ``[P]``).

    Ray directions have camera z = 1, so the ray parameter ``t`` is the camera depth.
    """
    det = directions @ det_vec
    scale = directions.norm(dim=1, keepdim=True) * normal_norm
    valid = det.abs() > _PARALLEL_REL_EPS * scale
    inv_det = torch.where(valid, det, torch.ones_like(det)).reciprocal_()
    u = (directions @ u_vec).mul_(inv_det)
    v = (directions @ v_vec).mul_(inv_det)
    t = inv_det.mul_(t_num)
    hit = valid & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > near)
    best, t_min = _nearest_hit(t, hit)
    bary, depth = _gather_hits(best, u, v, t_min)
    return bary, depth, best


def rasterize_bruteforce(
    vertices: Tensor,
    faces: Tensor,
    camera: PinholeCamera,
    chunk_pixels: int = DEFAULT_CHUNK_PIXELS,
    *,
    near: float = DEFAULT_NEAR,
    row_range: tuple[int, int] | None = None,
) -> Fragments:
    """Ray-cast ``vertices [V, 3]`` (world), ``faces [F, 3]`` through every pixel centre of ``camera``.

    Args:
        chunk_pixels: rays intersected with all faces at once (memory ~ chunk_pixels x F).
        near: hits with camera depth ``<= near`` are ignored.
        row_range: optional ``(row0, row1)`` to render only rows ``row0 <= i < row1``
            (the result then has ``row1 - row0`` rows); used to time a slice.

    Returns:
        :class:`Fragments` (no autograd), same conventions as the fast rasterizer.
    """
    with torch.no_grad():
        camera = camera.to(dtype=vertices.dtype, device=vertices.device)
        row0, row1 = row_range if row_range is not None else (0, camera.height)
        corners = vertices[faces.to(device=vertices.device, dtype=torch.long)]
        p0 = corners[:, 0]
        e1 = corners[:, 1] - p0
        e2 = corners[:, 2] - p0
        terms = _triangle_terms(camera.center, p0, e1, e2)
        pixels = _pixel_grid(row0, row1, camera.width, vertices.dtype, vertices.device)

        ids, barys, depths = [], [], []
        for start in range(0, pixels.shape[0], chunk_pixels):
            # World-space rays: R^T maps camera directions to world, preserving camera z = 1.
            directions = camera.pixel_rays(pixels[start : start + chunk_pixels]) @ camera.R
            bary, depth, best = _cast_chunk(directions, *terms, near)
            ids.append(best)
            barys.append(bary)
            depths.append(depth)

        shape = (row1 - row0, camera.width)
        return Fragments(
            triangle_id=torch.cat(ids).reshape(shape),
            barycentrics=torch.cat(barys).reshape(shape + (3,)),
            depth=torch.cat(depths).reshape(shape),
        )


def rasterize_orthographic_bruteforce(
    vertices_view: Tensor,
    faces: Tensor,
    height: int,
    width: int,
    pixels_per_unit: float,
    chunk_pixels: int = DEFAULT_CHUNK_PIXELS,
) -> Fragments:
    """Orthographic reference: parallel rays along +z through every pixel centre.

    Rays start on the plane z = 0 of the view frame and extend both ways
    (no near plane), matching :func:`rasterizer.rasterize_orthographic`; each
    pair is intersected with the textbook Möller–Trumbore cross products.
    """
    with torch.no_grad():
        dtype, device = vertices_view.dtype, vertices_view.device
        corners = vertices_view[faces.to(device=device, dtype=torch.long)]
        p0 = corners[:, 0]
        e1 = corners[:, 1] - p0
        e2 = corners[:, 2] - p0
        direction = torch.tensor([0.0, 0.0, 1.0], dtype=dtype, device=device)
        pixels = _pixel_grid(0, height, width, dtype, device)
        centre = torch.tensor([(width - 1) / 2.0, (height - 1) / 2.0], dtype=dtype, device=device)

        h = torch.linalg.cross(direction.expand_as(e2), e2)  # [F, 3]
        det = (e1 * h).sum(dim=1)  # [F]
        valid_1d = det.abs() > _PARALLEL_REL_EPS * e2.norm(dim=1) * e1.norm(dim=1)
        safe_det = torch.where(valid_1d, det, torch.ones_like(det))
        valid = valid_1d.unsqueeze(0)

        ids, barys, depths = [], [], []
        for start in range(0, pixels.shape[0], chunk_pixels):
            xy = (pixels[start : start + chunk_pixels] - centre) / pixels_per_unit
            origins = torch.cat([xy, torch.zeros_like(xy[:, :1])], dim=1)  # [P, 3]
            s = origins.unsqueeze(1) - p0.unsqueeze(0)  # [P, F, 3]
            u = (s * h).sum(dim=2) / safe_det
            q = torch.linalg.cross(s, e1.unsqueeze(0).expand_as(s), dim=2)
            v = (q * direction).sum(dim=2) / safe_det
            # Origins lie on z = 0 and the direction is +z, so the ray parameter is the depth
            # (possibly negative: orthographic depth is unconstrained).
            t = (q * e2.unsqueeze(0)).sum(dim=2) / safe_det
            hit = valid & (u >= 0) & (v >= 0) & (u + v <= 1)
            best, t_min = _nearest_hit(t, hit)
            bary, depth = _gather_hits(best, u, v, t_min)
            ids.append(best)
            barys.append(bary)
            depths.append(depth)

        return Fragments(
            triangle_id=torch.cat(ids).reshape(height, width),
            barycentrics=torch.cat(barys).reshape(height, width, 3),
            depth=torch.cat(depths).reshape(height, width),
        )
