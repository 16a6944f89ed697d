"""Z-buffer triangle rasterizer in pure torch.

The rasterizer works in two passes:

1. Visibility (no autograd). Triangles are culled (behind the near plane,
   zero screen area, outside the image, optionally back-facing), each remaining
   triangle's pixel bounding box is expanded into candidate (triangle, pixel)
   pairs in memory-bounded chunks, 2D edge functions decide coverage at pixel
   centres and a scatter-based z-buffer keeps the nearest triangle per pixel
   (ties go to the smallest triangle id, so results are deterministic).
2. Attributes (autograd). For every covered pixel the barycentrics and depth of
   the winning triangle are recomputed from the vertex positions, so gradients
   flow to ``xy`` and ``z`` (and through the camera to world-space vertices).

Conventions: pixel centres sit at integer coordinates (pixel row ``i``, column
``j`` is sampled at ``u = j, v = i``), ``u`` points right and ``v`` down.

Triangles are not clipped: in the perspective case a triangle with any vertex at
``z <= near`` is dropped entirely, not partially drawn.

Winding: with ``cull_backfaces`` a triangle is kept when it is front-facing,
i.e. its vertices appear counter-clockwise in the image as a viewer sees it
(equivalently, its right-hand-rule normal ``(v1 - v0) x (v2 - v0)`` points
towards the camera). In pixel coordinates (v down) this is a *negative* signed
area ``(u1 - u0)(v2 - v0) - (v1 - v0)(u2 - u0) < 0``.

Why this is long: the two passes are one algorithm (cull and box, split into memory-bounded
bands, cover, z-merge, recompute with autograd) over private work-item types, with the three
public entries (screen, perspective, orthographic) and the interpolation every caller uses.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from uravatar.geometry.camera import PinholeCamera

DEFAULT_NEAR = 1e-4
DEFAULT_MAX_PAIRS_PER_CHUNK = 2**22
_TRIANGLE_CORNERS = 3


@dataclass(frozen=True)
class RasterSettings:
    """Options for the rasterizer.

    Fields:
        cull_backfaces: drop triangles that are not front-facing (see module docstring).
        max_pairs_per_chunk: upper bound on candidate (triangle, pixel) pairs
            evaluated at once; bounds peak memory (roughly 200 bytes per pair in
            float32, so the default peaks near 0.8 GB). A bounding-box row wider
            than this is still evaluated in one piece.
    """

    cull_backfaces: bool = False
    max_pairs_per_chunk: int = DEFAULT_MAX_PAIRS_PER_CHUNK


@dataclass
class Fragments:
    """Per-pixel rasterization result.

    Fields:
        triangle_id: ``[H, W]`` int64 index of the visible face, -1 where no triangle covers the pixel.
        barycentrics: ``[H, W, 3]`` perspective-correct barycentrics of the visible face's
            vertices (screen-linear for orthographic); 0 on background. Differentiable
            with respect to vertex positions.
        depth: ``[H, W]`` camera-space z of the visible surface (orthographic: the supplied
            z interpolated linearly); +inf on background. Differentiable.
    """

    triangle_id: Tensor
    barycentrics: Tensor
    depth: Tensor

    @property
    def mask(self) -> Tensor:
        """``[H, W]`` bool, True where a triangle covers the pixel."""
        return self.triangle_id >= 0


# ---------------------------------------------------------------------------
# Shared per-pair math (used by both passes so they agree exactly)
# ---------------------------------------------------------------------------


def _cross2(ax: Tensor, ay: Tensor, bx: Tensor, by: Tensor) -> Tensor:
    return ax * by - ay * bx


def _signed_area2(tri_xy: Tensor) -> Tensor:
    """Twice the signed screen area of triangles ``[N, 3, 2]`` -> ``[N]``."""
    d1 = tri_xy[:, 1] - tri_xy[:, 0]
    d2 = tri_xy[:, 2] - tri_xy[:, 0]
    return _cross2(d1[:, 0], d1[:, 1], d2[:, 0], d2[:, 1])


def _screen_barycentrics(x: Tensor, y: Tensor, area2: Tensor, qx: Tensor, qy: Tensor) -> Tensor:
    """Screen-space barycentrics ``[N, 3]`` of points ``(qx, qy) [N]`` in triangles with corners ``x, y [N, 3]``.

    Each weight is the edge function of the opposite edge built from the
    differences ``p - q``: an edge shared by two triangles then yields exactly
    negated values in both, which keeps coverage watertight, and the differences
    stay small near the pixel, which keeps float32 accurate.
    """
    dx = x - qx.unsqueeze(1)
    dy = y - qy.unsqueeze(1)
    dx0, dx1, dx2 = dx.unbind(1)
    dy0, dy1, dy2 = dy.unbind(1)
    edges = torch.stack(
        [_cross2(dx1, dy1, dx2, dy2), _cross2(dx2, dy2, dx0, dy0), _cross2(dx0, dy0, dx1, dy1)], dim=1
    )
    return edges / area2.unsqueeze(1)


def _correct_barycentrics(
    screen_bary: Tensor, tri_z: Tensor, perspective_correct: bool
) -> tuple[Tensor, Tensor]:
    """Turn screen barycentrics ``[N, 3]`` into (barycentrics ``[N, 3]``, depth ``[N]``)."""
    if not perspective_correct:
        return screen_bary, (screen_bary * tri_z).sum(dim=1)
    weights = screen_bary / tri_z
    inv_depth = weights.sum(dim=1)
    return weights / inv_depth.unsqueeze(1), 1.0 / inv_depth


# ---------------------------------------------------------------------------
# Pass 1: visibility
# ---------------------------------------------------------------------------


# Column layout of _TriangleBoxes.geometry: one gather per pair fetches everything.
_COL_X = slice(0, 3)
_COL_Y = slice(3, 6)
_COL_Z = slice(6, 9)
_COL_AREA = 9


@dataclass(frozen=True)
class _TriangleBoxes:
    """Surviving triangles with their clamped integer pixel bounding boxes.

    Fields:
        face_id: ``[T]`` int64 index into the input faces.
        geometry: ``[T, 10]`` corner u (cols 0-2), corner v (3-5), corner z (6-8),
            twice the signed screen area (9).
        col0, col1, row0, row1: ``[T]`` int64 inclusive pixel ranges.
    """

    face_id: Tensor
    geometry: Tensor
    col0: Tensor
    col1: Tensor
    row0: Tensor
    row1: Tensor


@dataclass(frozen=True)
class _WorkItems:
    """Row bands of triangle bounding boxes, each evaluated as one block of pairs.

    Fields:
        table: ``[M, 4]`` int64 columns: index into ``_TriangleBoxes``, first row,
            first column, band width in pixels.
        count: ``[M]`` number of pixels in the band.
    """

    table: Tensor
    count: Tensor


def _cull_and_box(
    xy: Tensor,
    z: Tensor,
    faces: Tensor,
    height: int,
    width: int,
    perspective_correct: bool,
    near: float,
    cull_backfaces: bool,
) -> _TriangleBoxes:
    """Drop unusable triangles and box the rest (pixel centres at integer coordinates)."""
    tri_xy = xy[faces]
    tri_z = z[faces]
    area2 = _signed_area2(tri_xy)
    keep = torch.isfinite(tri_xy).all(dim=(1, 2)) & torch.isfinite(tri_z).all(dim=1)
    keep &= area2 != 0
    if perspective_correct:
        keep &= (tri_z > near).all(dim=1)
    if cull_backfaces:
        keep &= area2 < 0

    lo = tri_xy.amin(dim=1).ceil()
    hi = tri_xy.amax(dim=1).floor()
    limit = torch.tensor([width - 1, height - 1], dtype=xy.dtype, device=xy.device)
    keep &= (lo <= hi).all(dim=1) & (hi >= 0).all(dim=1) & (lo <= limit).all(dim=1)

    idx = keep.nonzero().squeeze(1)
    # Clamp in floating point before casting so huge coordinates cannot overflow int64.
    lo = torch.maximum(lo[idx], torch.zeros_like(limit)).long()
    hi = torch.minimum(hi[idx], limit).long()
    geometry = torch.cat([tri_xy[idx, :, 0], tri_xy[idx, :, 1], tri_z[idx], area2[idx].unsqueeze(1)], dim=1)
    return _TriangleBoxes(
        face_id=idx, geometry=geometry, col0=lo[:, 0], col1=hi[:, 0], row0=lo[:, 1], row1=hi[:, 1]
    )


def _exclusive_cumsum(x: Tensor) -> Tensor:
    return torch.cumsum(x, dim=0) - x


def _split_into_bands(boxes: _TriangleBoxes, max_pairs: int) -> _WorkItems:
    """Split bounding boxes into row bands of at most ``max_pairs`` pixels (at least one row)."""
    box_w = boxes.col1 - boxes.col0 + 1
    box_h = boxes.row1 - boxes.row0 + 1
    rows_per_band = torch.clamp(max_pairs // box_w, min=1)
    bands = (box_h + rows_per_band - 1) // rows_per_band
    tri = torch.repeat_interleave(torch.arange(len(bands), device=bands.device), bands)
    band_index = torch.arange(len(tri), device=tri.device) - _exclusive_cumsum(bands)[tri]
    row0 = boxes.row0[tri] + band_index * rows_per_band[tri]
    band_h = torch.minimum(rows_per_band[tri], boxes.row1[tri] + 1 - row0)
    band_w = box_w[tri]
    table = torch.stack([tri, row0, boxes.col0[tri], band_w], dim=1)
    return _WorkItems(table=table, count=band_w * band_h)


def _chunk_bounds(counts: Tensor, max_pairs: int) -> list[tuple[int, int]]:
    """Greedy consecutive item ranges whose pair totals stay within ``max_pairs``."""
    inclusive = torch.cumsum(counts, dim=0).cpu()
    bounds: list[tuple[int, int]] = []
    start, total = 0, len(inclusive)
    while start < total:
        base = int(inclusive[start - 1]) if start > 0 else 0
        end = int(torch.searchsorted(inclusive, base + max_pairs, right=True))
        end = max(end, start + 1)
        bounds.append((start, end))
        start = end
    return bounds


def _chunk_fragments(
    boxes: _TriangleBoxes,
    items: _WorkItems,
    start: int,
    end: int,
    width: int,
    perspective_correct: bool,
) -> tuple[Tensor, Tensor, Tensor]:
    """Covered pairs of items ``[start, end)`` as (pixel index ``[P]``, depth ``[P]``, face id ``[P]``)."""
    counts = items.count[start:end]
    local_item = torch.repeat_interleave(torch.arange(end - start, device=counts.device), counts)
    # index_select: noticeably faster than advanced indexing for these large gathers on CPU.
    first_pair = _exclusive_cumsum(counts).index_select(0, local_item)
    offset = torch.arange(len(local_item), device=counts.device) - first_pair
    tri, row0, col0, band_w = items.table[start:end].index_select(0, local_item).unbind(1)
    row_in_band = offset // band_w
    row = row0 + row_in_band
    col = col0 + offset - row_in_band * band_w

    geometry = boxes.geometry.index_select(0, tri)
    dtype = geometry.dtype
    screen_bary = _screen_barycentrics(
        geometry[:, _COL_X], geometry[:, _COL_Y], geometry[:, _COL_AREA], col.to(dtype), row.to(dtype)
    )
    inside = (screen_bary >= 0).all(dim=1).nonzero().squeeze(1)
    _, depth = _correct_barycentrics(
        screen_bary.index_select(0, inside), geometry[:, _COL_Z].index_select(0, inside), perspective_correct
    )
    pixel = (row * width + col).index_select(0, inside)
    return pixel, depth, boxes.face_id.index_select(0, tri.index_select(0, inside))


def _merge_zbuffer(
    best_depth: Tensor,
    best_id: Tensor,
    pix: Tensor,
    depth: Tensor,
    face_id: Tensor,
    sentinel: int,
) -> tuple[Tensor, Tensor]:
    """Fold pairs into the running z-buffer: nearest depth wins, then smallest face id."""
    new_depth = best_depth.scatter_reduce(0, pix, depth, reduce="amin", include_self=True)
    at_min = depth == new_depth[pix]
    # The previous winner keeps its claim only if nothing in this chunk was strictly nearer.
    candidates = torch.where(best_depth == new_depth, best_id, torch.full_like(best_id, sentinel))
    new_id = candidates.scatter_reduce(0, pix[at_min], face_id[at_min], reduce="amin", include_self=True)
    return new_depth, new_id


def _visible_faces(
    xy: Tensor,
    z: Tensor,
    faces: Tensor,
    height: int,
    width: int,
    perspective_correct: bool,
    near: float,
    settings: RasterSettings,
) -> Tensor:
    """Visible face id per pixel, flattened ``[H * W]`` int64 (-1 for background)."""
    num_pixels = height * width
    sentinel = faces.shape[0]
    best_depth = torch.full((num_pixels,), float("inf"), dtype=xy.dtype, device=xy.device)
    best_id = torch.full((num_pixels,), sentinel, dtype=torch.long, device=xy.device)
    boxes = _cull_and_box(xy, z, faces, height, width, perspective_correct, near, settings.cull_backfaces)
    if boxes.face_id.numel() > 0:
        items = _split_into_bands(boxes, settings.max_pairs_per_chunk)
        for start, end in _chunk_bounds(items.count, settings.max_pairs_per_chunk):
            pix, depth, face_id = _chunk_fragments(boxes, items, start, end, width, perspective_correct)
            best_depth, best_id = _merge_zbuffer(best_depth, best_id, pix, depth, face_id, sentinel)
    return torch.where(best_id == sentinel, torch.full_like(best_id, -1), best_id)


# ---------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------


def _validate(xy: Tensor, z: Tensor, faces: Tensor, height: int, width: int) -> None:
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"xy must be [V, 2], got {tuple(xy.shape)}")
    if z.shape != xy.shape[:1]:
        raise ValueError(f"z must be [V] matching xy, got {tuple(z.shape)}")
    if faces.ndim != 2 or faces.shape[1] != _TRIANGLE_CORNERS:
        raise ValueError(f"faces must be [F, 3], got {tuple(faces.shape)}")
    if faces.dtype.is_floating_point:
        raise TypeError("faces must be an integer tensor")
    if height <= 0 or width <= 0:
        raise ValueError(f"image size must be positive, got {height}x{width}")


def rasterize_screen(
    xy: Tensor,
    z: Tensor,
    faces: Tensor,
    height: int,
    width: int,
    *,
    perspective_correct: bool = True,
    near: float = DEFAULT_NEAR,
    settings: RasterSettings | None = None,
) -> Fragments:
    """Rasterize screen-space triangles with a z-buffer.

    Args:
        xy: ``[V, 2]`` pixel coordinates (u right, v down; pixel centres at integers).
        z: ``[V]`` camera depth (perspective) or any depth (orthographic).
        faces: ``[F, 3]`` vertex indices.
        height, width: image size.
        perspective_correct: True for a pinhole projection (barycentrics corrected with
            ``1/z``, triangles with a vertex at ``z <= near`` dropped); False for an
            orthographic projection (barycentrics linear in screen space, no near test).
        near: near-plane depth for the perspective case.
        settings: culling and memory options.

    Returns:
        :class:`Fragments` of size ``[height, width]``, on the device and dtype of ``xy``.
    """
    settings = settings or RasterSettings()
    _validate(xy, z, faces, height, width)
    faces = faces.to(device=xy.device, dtype=torch.long)
    z = z.to(xy.dtype)
    with torch.no_grad():
        visible = _visible_faces(
            xy.detach(), z.detach(), faces, height, width, perspective_correct, near, settings
        )

    covered = (visible >= 0).nonzero().squeeze(1)
    face_id = visible[covered]
    corners = faces[face_id]
    tri_xy = xy[corners]
    screen_bary = _screen_barycentrics(
        tri_xy[..., 0],
        tri_xy[..., 1],
        _signed_area2(tri_xy),
        (covered % width).to(xy.dtype),
        (covered // width).to(xy.dtype),
    )
    bary, depth = _correct_barycentrics(screen_bary, z[corners], perspective_correct)

    num_pixels = height * width
    bary_full = xy.new_zeros((num_pixels, _TRIANGLE_CORNERS)).index_put((covered,), bary)
    depth_full = xy.new_full((num_pixels,), float("inf")).index_put((covered,), depth)
    return Fragments(
        triangle_id=visible.reshape(height, width),
        barycentrics=bary_full.reshape(height, width, _TRIANGLE_CORNERS),
        depth=depth_full.reshape(height, width),
    )


def rasterize(
    vertices: Tensor,
    faces: Tensor,
    camera: PinholeCamera,
    settings: RasterSettings | None = None,
    *,
    near: float = DEFAULT_NEAR,
) -> Fragments:
    """Rasterize a world-space mesh ``vertices [V, 3]``, ``faces [F, 3]`` seen by ``camera``.

    The camera is cast to the vertices' dtype and device. Returns
    ``[camera.height, camera.width]`` fragments with perspective-correct barycentrics.
    """
    camera = camera.to(dtype=vertices.dtype, device=vertices.device)
    points_cam = camera.world_to_camera(vertices)
    z = points_cam[:, 2]
    # Vertices at or behind the near plane only belong to dropped triangles; a safe
    # divisor keeps their (unused) projections finite so backward never sees 0/0.
    safe_z = torch.where(z > near, z, torch.ones_like(z))
    uv, _ = camera.camera_to_pixels(torch.cat([points_cam[:, :2], safe_z.unsqueeze(1)], dim=1))
    return rasterize_screen(
        uv,
        z,
        faces,
        camera.height,
        camera.width,
        perspective_correct=True,
        near=near,
        settings=settings,
    )


def rasterize_orthographic(
    vertices_view: Tensor,
    faces: Tensor,
    height: int,
    width: int,
    pixels_per_unit: float,
    settings: RasterSettings | None = None,
) -> Fragments:
    """Orthographic rasterization (e.g. shadow maps of distant lights).

    ``vertices_view [V, 3]`` are in a view frame (x right, y down, z forward = depth);
    pixel ``u = x * ppu + (W - 1) / 2``, ``v = y * ppu + (H - 1) / 2``. Barycentrics are
    linear in screen space and depth is z interpolated linearly; no near plane applies.
    """
    centre = vertices_view.new_tensor([(width - 1) / 2.0, (height - 1) / 2.0])
    uv = vertices_view[:, :2] * pixels_per_unit + centre
    return rasterize_screen(
        uv,
        vertices_view[:, 2],
        faces,
        height,
        width,
        perspective_correct=False,
        settings=settings,
    )


def interpolate(attributes: Tensor, faces: Tensor, fragments: Fragments) -> Tensor:
    """Interpolate per-vertex ``attributes [V, C]`` at every pixel -> ``[H, W, C]``.

    Differentiable with respect to ``attributes`` and, through
    ``fragments.barycentrics``, vertex positions; 0 on background.
    """
    if attributes.ndim != 2:
        raise ValueError(f"attributes must be [V, C], got {tuple(attributes.shape)}")
    height, width = fragments.triangle_id.shape
    flat_id = fragments.triangle_id.reshape(-1)
    covered = (flat_id >= 0).nonzero().squeeze(1)
    corners = faces.to(device=attributes.device, dtype=torch.long)[flat_id[covered]]
    bary = fragments.barycentrics.reshape(-1, _TRIANGLE_CORNERS)[covered]
    dtype = torch.result_type(attributes, bary)
    values = torch.einsum("pk,pkc->pc", bary.to(dtype), attributes[corners].to(dtype))
    out = attributes.new_zeros((height * width, attributes.shape[1]), dtype=dtype)
    return out.index_put((covered,), values).reshape(height, width, attributes.shape[1])
