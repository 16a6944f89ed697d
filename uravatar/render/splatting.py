"""Differentiable Gaussian splatting rasterizer (pure torch, CPU and CUDA) with an optional gsplat backend.

Image formation is that of 3D Gaussian Splatting (3DGS: Kerbl et al. 2023):
Gaussians are EWA-projected (Zwicker et al. 2001; see
:mod:`uravatar.render.gaussians`), sorted by camera depth and alpha-composited
front to back at every pixel centre::

    alpha_i = min(alpha_max, o_i * exp(power_i)),  power_i = -1/2 d^T Sigma'^-1 d
    C = sum_i f_i alpha_i T_i + T_final * background,  T_i = prod_{j<i} (1 - alpha_j)

with 3DGS's rules: a (Gaussian, pixel) pair contributes only if the pixel
centre lies in the Gaussian's 3-sigma square (:func:`gaussians.pixel_box`),
``power <= 0`` and ``alpha >= alpha_min``; a pixel stops before the first
Gaussian whose inclusion would bring its transmittance below
``transmittance_min``. Unlike 3DGS, whose footprint test is per 16x16 tile,
the square is tested per pixel, so the image does not depend on the tile size.

Torch path (autograd provides the backward pass, except for one linear
sparse gather-scatter, :class:`_BlendPairs`, whose transpose is written out):

1. Project all Gaussians, cull invalid ones (behind the near plane, off
   screen, too transparent to ever reach ``alpha_min``) and sort the rest by
   depth once.
2. Bin by image row instead of by tile: each Gaussian is split into the rows
   of its square (vectorised ``repeat_interleave``), and on each row the pixels
   where ``alpha >= alpha_min`` form one interval, solved in closed form from
   the conic. Pairs below the threshold are therefore never generated (bar a
   few rounding-slack pixels, zeroed by the per-pair test), and there is no
   per-tile padding: every generated pair is a real candidate.
3. The depth-sorted Gaussians are processed front to back in slabs of about
   ``slab_pairs_per_pixel * H * W`` (at most ``max_pairs_per_chunk``)
   candidate pairs. Before a slab is expanded its row intervals are trimmed to
   pixels that have not stopped yet, so Gaussians hidden behind an opaque
   front cost almost nothing; this also bounds memory.
4. A slab's pairs are stably sorted by pixel (16-bit radix keys for images up
   to 65536 pixels), which groups each pixel's pairs in depth order.
   Compositing is a segmented scan: ``log T`` is the cumulative sum of
   ``log(1 - alpha)`` restarted at each pixel (in float64, as the running sum
   spans all pixels), the stop rule is a threshold on it, and ``log T`` of
   every pixel is carried to the next slab. Weighted features are accumulated
   with a sparse CSR product (no ``[pairs, C]`` copies in the forward pass).

Pixel centres follow :class:`~uravatar.geometry.camera.PinholeCamera`: pixel
(row i, col j) is sampled at ``(u, v) = (j, i)``.

Why this is long: the torch path is one algorithm, the numbered steps above, whose private
types (screen, rows, extents, per-pixel state) pass between its steps and whose one
hand-written backward sits beside the forward it transposes; the gsplat backend must match it
constant for constant. Split across modules, the derivation above would no longer sit next to
the code it explains (the design's CPU rasterizer is ours to own, not a library's).
"""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from uravatar.geometry.camera import PinholeCamera
from uravatar.render.gaussians import covariance_3d, pixel_box, project_gaussians

DEFAULT_MAX_PAIRS_PER_CHUNK = 2**22
BACKENDS = ("auto", "torch", "gsplat")

# The log-transmittance running sum is accumulated over all pairs of a slab;
# float32 would lose ~1e-7 * |sum| of absolute precision per pixel.
_SCAN_DTYPE = torch.float64
# Row intervals are solved in float64 whatever the render dtype: the conic
# determinant ac - b^2 cancels badly in float32 for elongated footprints.
_INTERVAL_DTYPE = torch.float64
# Pair-level index arrays (pixels, rows, pair offsets) are int32: half the memory
# traffic of int64 for the integer bookkeeping, ample for any image.
_INDEX_DTYPE = torch.int32
# Conservative slack (in units of dtype eps times the coordinate magnitude)
# when turning the closed-form alpha >= alpha_min interval of a row into pixel
# indices; pixels admitted by the slack are re-tested per pair.
_INTERVAL_SLACK_EPS = 64.0
# Largest image whose pixel ids fit a 16-bit sort key (ids are shifted by
# -2**15 into int16's range). Radix sort cost grows with the key width, so
# such images sort about twice as fast as with int32 keys.
_INT16_KEY_PIXELS = 2**16
_INT16_KEY_OFFSET = 2**15
# Channels appended to the features for compositing: camera depth and one (alpha).
_EXTRA_CHANNELS = 2


@dataclass(frozen=True)
class SplatSettings:
    """Tunables of :func:`splat`.

    Fields:
        near: 0.01. Gaussians with camera-space z below this are culled (3DGS uses 0.2,
            gsplat 0.01; heads are seen from ~0.5 m, so 1 cm only removes Gaussians at or
            behind the camera, where the EWA linearisation is meaningless).
        eps2d: 0.3. Low-pass dilation added to the diagonal of the 2D covariance, in pixels^2
            (3DGS), so every Gaussian covers at least about one pixel.
        fov_clamp: 1.3. Ray slopes x/z, y/z are clamped to ``fov_clamp * tan(fov/2)`` before
            forming the projection Jacobian (3DGS), bounding footprints of off-screen Gaussians.
        alpha_min: 1/255. Pairs with smaller alpha are skipped (3DGS): they cannot change an
            8-bit image and skipping them bounds each footprint.
        alpha_max: 0.99. Upper clamp on alpha (3DGS) so transmittance never hits exactly zero
            and gradients keep flowing to Gaussians behind.
        transmittance_min: 1e-4. A pixel stops before the first Gaussian that would bring its
            transmittance below this (3DGS's early termination).
        tile_size: 16. Tile size handed to the gsplat backend (the value its kernels are tested
            with). The torch path bins by exact per-row pixel spans instead of tiles, so neither
            its output nor its speed depends on this.
        max_pairs_per_chunk: 2**22. Upper bound on the candidate (Gaussian, pixel) pairs
            expanded at once in the torch path, bounding transient memory (roughly 100 bytes per
            pair, so ~0.4 GB); a single Gaussian needing more is still done in one piece. Tensors
            kept for autograd grow with the total number of pairs rendered.
        slab_pairs_per_pixel: 6.0. Depth-slab size of the torch path in candidate pairs per image
            pixel (capped by max_pairs_per_chunk). Pixels that stopped in a slab are skipped in all
            later ones, so smaller slabs waste fewer pairs behind opaque surfaces, while each slab
            costs some whole-image bookkeeping; 4-8 was fastest on the benchmark head scenes.
        backend: "auto". "torch" (always the pure-torch path), "gsplat" (require gsplat on
            CUDA) or "auto" (gsplat when the inputs are on CUDA, ``import gsplat`` works, the
            compositing constants equal gsplat's built-in ones, and a guarded probe render
            succeeds; else torch).
    """

    near: float = 0.01
    eps2d: float = 0.3
    fov_clamp: float = 1.3
    alpha_min: float = 1.0 / 255.0
    alpha_max: float = 0.99
    transmittance_min: float = 1e-4
    tile_size: int = 16
    max_pairs_per_chunk: int = DEFAULT_MAX_PAIRS_PER_CHUNK
    slab_pairs_per_pixel: float = 6.0
    backend: str = "auto"

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"SplatSettings.backend must be one of {BACKENDS}, got {self.backend!r}")
        if not 0.0 < self.alpha_min <= self.alpha_max < 1.0:
            raise ValueError("SplatSettings needs 0 < alpha_min <= alpha_max < 1")
        if self.tile_size < 1 or self.max_pairs_per_chunk < 1 or self.slab_pairs_per_pixel <= 0:
            raise ValueError(
                "SplatSettings.tile_size, max_pairs_per_chunk and slab_pairs_per_pixel must be positive"
            )


@dataclass
class SplatOutput:
    """Rendered images for a batch of ``B`` cameras of equal size ``H x W``.

    Fields:
        features: ``[B, H, W, C]`` composited features plus ``(1 - alpha) * background``.
        alpha: ``[B, H, W]`` accumulated opacity, ``1 - T_final``.
        depth: ``[B, H, W]`` camera z composited like a feature, ``sum_i alpha_i T_i z_i``,
            without background and NOT normalised by ``alpha`` (divide by ``alpha`` for the
            expected depth of the covered part; gsplat's "D" mode).
    """

    features: Tensor
    alpha: Tensor
    depth: Tensor


@dataclass
class _Screen:
    """Differentiable screen-space quantities of the depth-sorted candidates.

    Fields:
        mu: ``[M, 2]`` projected means.
        conic: ``[M, 3]`` inverse 2D covariances ``(a, b, c)``.
        opacity: ``[M]`` opacities.
        extended: ``[M, C + 2]`` features, camera depth and a column of ones (alpha).
        box: ``[M, 4]`` int64 pixel ranges of the 3-sigma squares (:func:`gaussians.pixel_box`).
        columns: ``(mu_u, mu_v, a, b, c, log opacity)``, each ``[M]`` contiguous: gathering
            1D columns per row is much cheaper in backward (1D ``index_add``) than gathering
            rows of ``mu`` / ``conic``.
        pixel_u: ``[H * W]`` column coordinate ``u`` of every pixel centre.
    """

    mu: Tensor
    conic: Tensor
    opacity: Tensor
    extended: Tensor
    box: Tensor
    columns: tuple[Tensor, ...]
    pixel_u: Tensor


@dataclass
class _Rows:
    """Candidate pixel intervals, one per (Gaussian, image row), all ``[R]`` int32.

    Rows are Gaussian-major (front to back) and, per Gaussian, top to bottom, so
    pairs expanded from them come out in depth order for every pixel.

    Fields:
        gaussian: index into the depth-sorted candidates.
        v: image row.
        u_start: first candidate column.
        u_end: last candidate column (``u_end < u_start``: empty).
    """

    gaussian: Tensor
    v: Tensor
    u_start: Tensor
    u_end: Tensor


@dataclass
class _PixelState:
    """Per-pixel compositing state carried from slab to slab, front to back.

    Fields:
        image: ``[H * W, C + 2]`` accumulated ``sum alpha T (features, depth, 1)`` (autograd).
        log_t: ``[H * W]`` float64 log-transmittance after the included Gaussians, ``-inf``
            once the pixel has stopped (autograd).
    """

    image: Tensor
    log_t: Tensor


# ---------------------------------------------------------------------------
# Compositing primitives (pure functions, tested against loops)
# ---------------------------------------------------------------------------


def _keep_at_least(x: Tensor, bound: float, fill: float) -> Tensor:
    """``x`` where ``x >= bound`` (compared in ``x``'s dtype), else ``fill``; differentiable where kept.

    Implemented with ``F.threshold`` (keeps ``x > t``) at the float just below
    ``bound``: one fused elementwise op, several times cheaper on CPU than a
    comparison plus ``torch.where`` or a multiplication by a boolean mask.
    """
    return torch.nn.functional.threshold(x, _float_below(bound, x.dtype), fill)


@functools.lru_cache(maxsize=64)
def _float_below(bound: float, dtype: torch.dtype) -> float:
    """The largest ``dtype`` value below ``bound`` rounded to ``dtype``, so ``x > it`` iff ``x >= bound``."""
    return float(torch.nextafter(torch.tensor(bound, dtype=dtype), torch.tensor(-math.inf, dtype=dtype)))


def pair_alpha(exponent: Tensor, settings: SplatSettings) -> Tensor:
    """``alpha [P] = min(alpha_max, exp(exponent))`` with ``exponent = log(o) + power``, zero below ``alpha_min``.

    A pair with ``alpha < alpha_min`` is skipped by 3DGS, which leaves
    transmittance unchanged, i.e. is exactly ``alpha = 0``. 3DGS also skips
    ``power > 0``; the torch path evaluates ``-power`` as a sum of squares
    (see :func:`_render_slab`), so that case cannot occur there.
    """
    alpha = torch.exp(exponent).clamp_max(settings.alpha_max)
    return _keep_at_least(alpha, settings.alpha_min, 0.0)


def composite_weights(
    alpha: Tensor,
    pixel: Tensor,
    pixel_crow: Tensor,
    transmittance_min: float,
    log_t_before: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Blending weights ``alpha_k T_k`` for pairs grouped by pixel in depth order.

    Args:
        alpha: ``[P]`` per-pair alpha (0 for skipped pairs).
        pixel: ``[P]`` pixel index of each pair, non-decreasing (a pixel's pairs
            contiguous, front to back).
        pixel_crow: ``[num_pixels + 1]`` offsets of each pixel's pairs (CSR row pointers:
            ``pixel_crow[p]`` pairs belong to pixels before ``p``).
        transmittance_min: 3DGS stop rule: a pair is dropped (weight 0), with all
            later pairs of its pixel, once ``T_k (1 - alpha_k) < transmittance_min``.
        log_t_before: ``[num_pixels]`` float64 log-transmittance left by earlier
            (nearer) pairs, ``-inf`` for pixels that already stopped; None for all zero.

    Returns:
        ``(weight [P], log_t_after [num_pixels] float64)``; ``log_t_after`` is ``-inf``
        for pixels that have stopped. ``T_k`` is the exclusive product of ``1 - alpha``
        over the pixel's earlier pairs, computed as a segmented cumulative sum of
        ``log(1 - alpha)``: float64, because the running sum spans all pixels and
        float32 would lose its precision.
    """
    threshold = math.log(transmittance_min)
    log_keep = torch.log(1.0 - alpha)  # alpha <= alpha_max < 1, so 1 - alpha is exact enough
    # Running sum over all pairs with a leading zero: scan[pixel_crow[p]] is the sum just before
    # pixel p's first pair and scan[pixel_crow[p + 1]] the sum at its last pair.
    scan = torch.cat([log_keep.new_zeros(1), log_keep]).to(_SCAN_DTYPE).cumsum(0)
    previous = torch.zeros_like(scan[: len(pixel_crow) - 1]) if log_t_before is None else log_t_before
    # Subtracting the running sum before the segment restarts the scan per pixel.
    base = previous - scan.index_select(0, pixel_crow[:-1])
    # The stop rule as a threshold on log T after each pair: -inf (weight 0) once below it.
    log_t_incl = _keep_at_least(scan[1:] + base.index_select(0, pixel), threshold, -math.inf)
    weight = alpha * torch.exp(log_t_incl.to(alpha.dtype) - log_keep)
    # Same expression as log_t_incl at a pixel's last pair, so the two agree on stopping;
    # included pairs are a prefix, so a pixel stopped iff its last pair fell below the threshold.
    return weight, _keep_at_least(scan.index_select(0, pixel_crow[1:]) + base, threshold, -math.inf)


class _BlendPairs(torch.autograd.Function):
    """``image [num_pixels, K] = A @ values`` with the sparse ``A[pixel_k, source_k] = weight_k``.

    The weighted gather-scatter of features is linear in both ``weight`` and
    ``values``; as sparse CSR products it avoids materialising ``[P, K]``
    per-pair feature copies in the forward pass. torch's own autograd for sparse
    products is orders of magnitude slower, so this (linear, transposed) backward
    is spelled out in torch ops: ``d values = A^T grad`` (a CSR product with the
    pairs in source-major order) and ``d weight_k = grad[pixel_k] . values[source_k]``.
    Checked by ``gradcheck`` in the tests. First-order gradients only.
    """

    @staticmethod
    def forward(  # noqa: PLR0913 - the sparsity structure in both orders
        ctx: torch.autograd.function.FunctionCtx,
        weight: Tensor,
        values: Tensor,
        pixel: Tensor,
        pixel_crow: Tensor,
        source: Tensor,
        source_crow: Tensor,
        pixel_by_source: Tensor,
        perm: Tensor,
    ) -> Tensor:
        num_pixels, num_sources = len(pixel_crow) - 1, len(source_crow) - 1
        ctx.save_for_backward(weight, values, pixel, source, source_crow, pixel_by_source, perm)
        ctx.num_pixels = num_pixels
        return _csr_matmul(pixel_crow, source, weight, (num_pixels, num_sources), values)

    @staticmethod
    def backward(ctx: torch.autograd.function.FunctionCtx, grad: Tensor) -> tuple[Tensor | None, ...]:
        weight, values, pixel, source, source_crow, pixel_by_source, perm = ctx.saved_tensors
        grad = grad.contiguous()
        grad_weight = grad_values = None
        if ctx.needs_input_grad[0]:
            # Row-wise dot products as a batched [1, K] x [K, 1] product: faster on CPU than mul + sum.
            per_pair_grad = grad.index_select(0, pixel).unsqueeze(1)
            per_pair_values = values.index_select(0, source).unsqueeze(2)
            grad_weight = torch.bmm(per_pair_grad, per_pair_values).view(-1)
        if ctx.needs_input_grad[1]:
            # Pair k of the pixel-major order is pair perm[k] of the source-major order.
            weight_by_source = torch.empty_like(weight).index_copy_(0, perm, weight)
            grad_values = _csr_matmul(
                source_crow, pixel_by_source, weight_by_source, (len(source_crow) - 1, ctx.num_pixels), grad
            )
        return grad_weight, grad_values, None, None, None, None, None, None


def _csr_matmul(crow: Tensor, col: Tensor, values: Tensor, size: tuple[int, int], dense: Tensor) -> Tensor:
    """``CSR(crow, col, values) @ dense`` for ``dense [size[1], K]`` -> ``[size[0], K]``."""
    with warnings.catch_warnings():
        # torch flags sparse CSR as beta; the product used here is stable on CPU (MKL) and CUDA (cuSPARSE).
        warnings.simplefilter("ignore", UserWarning)
        matrix = torch.sparse_csr_tensor(crow, col, values, size=size)
        return matrix @ dense


# ---------------------------------------------------------------------------
# Binning
# ---------------------------------------------------------------------------


def _depth_sorted_candidates(valid: Tensor, depths: Tensor, opacities: Tensor, alpha_min: float) -> Tensor:
    """``[M]`` int64 indices of Gaussians that can contribute, sorted front to back (ties by index).

    A Gaussian with ``opacity < alpha_min`` can never reach ``alpha_min`` and is dropped.
    """
    can_pass = valid & (opacities.detach() >= alpha_min)
    idx = torch.nonzero(can_pass).squeeze(-1)
    order = torch.sort(depths.detach()[idx], stable=True).indices
    return idx[order]


def _alpha_level(opacity: Tensor, alpha_min: float) -> Tensor:
    """``L = 2 log(o / alpha_min)`` (float64): pixels with ``alpha >= alpha_min`` satisfy ``d^T conic d <= L``."""
    return 2.0 * torch.log(opacity.to(_INTERVAL_DTYPE) / alpha_min)


@dataclass
class _Extents:
    """Per-candidate (``[M]``, float64 unless noted) terms of the ``alpha >= alpha_min`` ellipse, for row binning.

    Fields:
        v_lo, v_hi: ``[M]`` int64 first and last image row of the ellipse within the 3-sigma square.
        terms: ``(mu_v, mu_u, slope = b/a, a L, ac - b^2, 1/a, slack, box u_min, box u_max)``.
        estimated_pairs: ``[M]`` ellipse area capped by its box rows x columns (slab sizing only).
    """

    v_lo: Tensor
    v_hi: Tensor
    terms: tuple[Tensor, ...]
    estimated_pairs: Tensor


@torch.no_grad()
def _ellipse_extents(screen: _Screen, height: int, alpha_min: float) -> _Extents:
    """Row ranges and row-interval terms of all candidates (see :func:`_candidate_rows`).

    The pixels where ``o exp(power) >= alpha_min`` fill the ellipse
    ``d^T conic d <= L`` with ``L = 2 log(o / alpha_min)``; its rows span
    ``|dy| <= sqrt(L a / (ac - b^2))``, intersected with the 3-sigma square.
    Computed in float64 whatever the render dtype: ``ac - b^2`` cancels badly
    in float32 for elongated footprints.
    """
    eps = torch.finfo(screen.mu.dtype).eps
    box = screen.box
    mu = screen.mu.detach().to(_INTERVAL_DTYPE)
    a, b, c = screen.conic.detach().to(_INTERVAL_DTYPE).unbind(-1)
    det = a * c - b * b
    level = _alpha_level(screen.opacity.detach(), alpha_min)
    half_v = torch.sqrt(level * a / det)
    half_u = torch.sqrt(level * c / det)
    slack_v = _INTERVAL_SLACK_EPS * eps * (mu[:, 1].abs() + half_v + 1.0)
    v_lo = torch.maximum(torch.ceil(mu[:, 1] - half_v - slack_v).clamp(-1, height).long(), box[:, 2])
    v_hi = torch.minimum(torch.floor(mu[:, 1] + half_v + slack_v).clamp(-1, height).long(), box[:, 3])
    slope = b / a
    # |centre| + half over all rows is at most |mu_u| + |b/a| half_v + half_u (the ellipse's
    # horizontal half extent), which bounds the rounding of the interval ends.
    slack_u = _INTERVAL_SLACK_EPS * eps * (mu[:, 0].abs() + slope.abs() * half_v + half_u + 1.0)
    terms = (
        mu[:, 1],
        mu[:, 0],
        slope,
        a * level,
        det,
        1.0 / a,
        slack_u,
        box[:, 0].to(_INTERVAL_DTYPE),
        box[:, 1].to(_INTERVAL_DTYPE),
    )
    box_cells = (v_hi - v_lo + 1).clamp_min(0) * (box[:, 1] - box[:, 0] + 1)
    estimated = torch.minimum(math.pi * level / torch.sqrt(det), box_cells.to(_INTERVAL_DTYPE))
    return _Extents(v_lo, v_hi, tuple(t.contiguous() for t in terms), estimated)


def _slabs(estimated: Tensor, max_pairs: int) -> list[tuple[int, int]]:
    """Cut the depth-sorted candidates into ranges ``(g_lo, g_hi)`` of about ``max_pairs`` estimated pairs.

    A range always holds at least one Gaussian, so one with a huge footprint is never split.
    """
    if len(estimated) == 0:
        return []
    pairs_before = torch.cumsum(estimated, 0) - estimated
    slab_of = torch.div(pairs_before, max_pairs, rounding_mode="floor")
    _, sizes = torch.unique_consecutive(slab_of, return_counts=True)
    bounds = [0, *torch.cumsum(sizes, 0).tolist()]
    return list(zip(bounds[:-1], bounds[1:]))


@torch.no_grad()
def _candidate_rows(ext: _Extents, g_lo: int, g_hi: int, width: int) -> _Rows:
    """Image rows of candidates ``[g_lo, g_hi)`` with their ``alpha >= alpha_min`` intervals.

    On row ``v`` the ellipse ``d^T conic d <= L`` is the interval of ``dx``
    solving ``a dx^2 + 2 b dy dx + c dy^2 <= L`` (discriminant
    ``a L - dy^2 (ac - b^2)``), intersected with the 3-sigma square
    (:func:`gaussians.pixel_box`). Ends get a small rounding slack; the
    per-pair test removes any extra pixel. Done per slab so that the row
    arrays stay cache-sized.
    """
    v_lo, v_hi = ext.v_lo[g_lo:g_hi], ext.v_hi[g_lo:g_hi]
    device = v_lo.device
    n_rows = (v_hi - v_lo + 1).clamp_min(0)
    row_g = torch.repeat_interleave(torch.arange(g_hi - g_lo, device=device), n_rows)
    first_row = torch.cumsum(n_rows, 0) - n_rows
    v0 = (v_lo - first_row).to(_INTERVAL_DTYPE).index_select(0, row_g)
    mu_v, mu_u, slope, a_level, det, inv_a, slack, box_u0, box_u1 = (
        t[g_lo:g_hi].index_select(0, row_g) for t in ext.terms
    )
    v = v0 + torch.arange(len(row_g), device=device, dtype=_INTERVAL_DTYPE)
    dy = v - mu_v
    disc = torch.addcmul(a_level, dy, dy * det, value=-1.0)
    # Rows the ellipse misses get half = -1, i.e. an empty interval.
    half = torch.where(disc >= 0, torch.sqrt(disc.clamp_min(0.0)) * inv_a + slack, -1.0)
    centre = torch.addcmul(mu_u, slope, dy, value=-1.0)
    u_start = torch.maximum(torch.ceil(centre - half), box_u0).clamp_max(width)
    u_end = torch.minimum(torch.floor(centre + half), box_u1).clamp_min(u_start - 1.0)
    index = _INDEX_DTYPE
    return _Rows(
        gaussian=(row_g + g_lo).to(index), v=v.to(index), u_start=u_start.to(index), u_end=u_end.to(index)
    )


@torch.no_grad()
def _open_pixel_tables(stopped: Tensor, width: int) -> tuple[Tensor, Tensor]:
    """For stopped pixels ``[n * W]`` bool (``n`` whole image rows): the nearest open column in the row.

    Returns ``(next_open, prev_open)`` ``[n * W]`` int32: first open column ``>= u``
    (``W`` if none) and last open column ``<= u`` (``-1`` if none).
    """
    grid = stopped.reshape(-1, width)
    cols = torch.arange(width, device=stopped.device, dtype=_INDEX_DTYPE).expand_as(grid)
    is_open = (~grid).to(_INDEX_DTYPE)
    # Arithmetic instead of torch.where (several times slower on CPU): open -> u, stopped -> -1 / W.
    prev_open = ((cols + 1) * is_open - 1).cummax(dim=1).values
    next_open = (width - (width - cols) * is_open).flip(1).cummin(dim=1).values.flip(1)
    return next_open.reshape(-1), prev_open.reshape(-1)


def _sort_by_pixel(pixel: Tensor, num_pixels: int) -> tuple[Tensor, Tensor]:
    """Stable sort of int32 pair pixel ids ``[P]``: ``(sorted ids [P] int32, permutation [P] int64)``.

    Stability keeps the depth order of each pixel's pairs. Narrow keys sort faster
    (torch uses a radix sort for integer keys on CPU).
    """
    if num_pixels <= _INT16_KEY_PIXELS:
        keys, perm = torch.sort((pixel - _INT16_KEY_OFFSET).to(torch.int16), stable=True)
        return keys.to(pixel.dtype) + _INT16_KEY_OFFSET, perm
    return torch.sort(pixel, stable=True)


@torch.no_grad()
def _live_rows(ext: _Extents, g_lo: int, g_hi: int, stopped: Tensor | None, width: int, height: int) -> _Rows:
    """Non-empty rows of candidates ``[g_lo, g_hi)``, trimmed to their first and last open pixel.

    ``stopped [H * W]`` marks pixels that have stopped (None: none yet); stopped
    pixels inside a trimmed interval are masked later by their ``log_t = -inf``.
    """
    rows = _candidate_rows(ext, g_lo, g_hi, width)
    gauss, v, u_start, u_end = rows.gaussian, rows.v, rows.u_start, rows.u_end
    if stopped is not None and len(v) > 0:
        # Tables only for the image rows this slab touches.
        v_first, v_last = int(v.min()), int(v.max())
        next_open, prev_open = _open_pixel_tables(stopped[v_first * width : (v_last + 1) * width], width)
        row_pixel0 = (v - v_first) * width
        u_start = next_open.index_select(0, row_pixel0 + u_start.clamp(0, width - 1))
        u_end = prev_open.index_select(0, row_pixel0 + u_end.clamp(0, width - 1))
    live = torch.nonzero(u_end >= u_start).squeeze(-1)
    return _Rows(*(x.index_select(0, live) for x in (gauss, v, u_start, u_end)))


def _render_slab(
    screen: _Screen,
    ext: _Extents,
    g_lo: int,
    g_hi: int,
    state: _PixelState,
    width: int,
    height: int,
    settings: SplatSettings,
    record: list | None = None,
) -> _PixelState:
    """Composite candidates ``[g_lo, g_hi)`` behind everything in ``state``; returns the new state.
    With ``record``, each pair's (pixel, candidate, weight) is appended to it (``blend_matrix``).

    Pixels that have stopped are skipped (what makes later, farther slabs cheap).
    Pairs are generated row by row (source-major), stably sorted by pixel, and
    evaluated in pixel-major order from per-row terms (small, cache-resident tables).
    """
    num_pixels = width * height
    dtype = screen.mu.dtype
    with torch.no_grad():
        stopped = torch.isinf(state.log_t)
        rows = _live_rows(ext, g_lo, g_hi, stopped if bool(stopped.any()) else None, width, height)
        count = rows.u_end - rows.u_start + 1
        total = int(count.sum())
        if total == 0:
            return state
        device, index = count.device, count.dtype
        zero = count.new_zeros(1)
        row_crow = torch.cat([zero, torch.cumsum(count, 0, dtype=index)])
        row_ids = torch.arange(len(count), device=device, dtype=index)
        row_of_pair = torch.repeat_interleave(row_ids, count, output_size=total)
        row_pixel0 = rows.v * width + rows.u_start
        # Pixels of a row interval are consecutive: pair k of row r is pixel row_pixel0[r] + k - row_crow[r].
        pair_ids = torch.arange(total, device=device, dtype=index)
        pixel_by_source = pair_ids + (row_pixel0 - row_crow[:-1]).index_select(0, row_of_pair)
        pixel, perm = _sort_by_pixel(pixel_by_source, num_pixels)
        row_sorted = row_of_pair.index_select(0, perm)
        pixel_u = screen.pixel_u.index_select(0, pixel)
        pixel_crow = torch.cat(
            [zero, torch.cumsum(torch.bincount(pixel, minlength=num_pixels), 0, dtype=index)]
        )

    gauss = rows.gaussian
    mu_u, mu_v, a, b, c, log_opacity = (x.index_select(0, gauss) for x in screen.columns)
    dy = rows.v.to(dtype) - mu_v
    # Completing the square, -power = a/2 (dx + (b/a) dy)^2 + (ac - b^2)/(2a) dy^2: a sum of two
    # non-negative terms, so power <= 0 holds exactly (3DGS's power > 0 skip cannot trigger) and,
    # unlike the expanded quadratic form, nothing cancels for elongated footprints. Per row that is
    # a centre, a curvature and a constant (with log o folded in): three gathers per pair.
    centre = mu_u - (b / a) * dy
    neg_half_a = -0.5 * a
    constant = log_opacity - 0.5 * (a * c - b * b) / a * dy * dy
    centre, neg_half_a, constant = (t.index_select(0, row_sorted) for t in (centre, neg_half_a, constant))
    offset = pixel_u - centre
    alpha = pair_alpha(torch.addcmul(constant, neg_half_a, offset * offset), settings)
    weight, log_t = composite_weights(alpha, pixel, pixel_crow, settings.transmittance_min, state.log_t)
    if record is not None:
        record.append((pixel, gauss.index_select(0, row_sorted), weight.detach()))
    values = screen.extended.index_select(0, gauss)  # per row, so CSR columns are row ids
    blended = _BlendPairs.apply(
        weight, values, pixel, pixel_crow, row_sorted, row_crow, pixel_by_source, perm
    )
    return _PixelState(image=state.image + blended, log_t=log_t)


def _splat_camera_torch(
    means: Tensor,
    cov3d: Tensor,
    opacities: Tensor,
    features: Tensor,
    camera: PinholeCamera,
    background: Tensor | None,
    settings: SplatSettings,
    record: list | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Torch path for one camera: ``(features [H, W, C], alpha [H, W], depth [H, W])``; with
    ``record``, every pair's (pixel, Gaussian, weight) is appended to it."""
    width, height = camera.width, camera.height
    proj = project_gaussians(means, cov3d, camera, settings)
    gauss = _depth_sorted_candidates(proj.valid, proj.depths, opacities, settings.alpha_min)
    depth = proj.depths.index_select(0, gauss).unsqueeze(-1)
    mu = proj.means2d.index_select(0, gauss)
    conic = proj.conics.index_select(0, gauss)
    opacity = opacities.index_select(0, gauss)
    screen = _Screen(
        mu=mu,
        conic=conic,
        opacity=opacity,
        extended=torch.cat([features.index_select(0, gauss), depth, torch.ones_like(depth)], dim=-1),
        box=pixel_box(mu, proj.radii.index_select(0, gauss), width, height),
        columns=(*(x.contiguous() for x in (*mu.unbind(-1), *conic.unbind(-1))), torch.log(opacity)),
        pixel_u=torch.arange(width, dtype=mu.dtype, device=mu.device).repeat(height),
    )
    state = _PixelState(
        image=screen.extended.new_zeros(width * height, screen.extended.shape[-1]),
        log_t=torch.zeros(width * height, dtype=_SCAN_DTYPE, device=means.device),
    )
    ext = _ellipse_extents(screen, height, settings.alpha_min)
    slab_pairs = max(
        1, min(settings.max_pairs_per_chunk, round(settings.slab_pairs_per_pixel * width * height))
    )
    for g_lo, g_hi in _slabs(ext.estimated_pairs, slab_pairs):
        state = _render_slab(screen, ext, g_lo, g_hi, state, width, height, settings, record)
    if record is not None:  # candidates back to the caller's Gaussian ids
        record[:] = [(pixel, gauss.index_select(0, candidate), weight) for pixel, candidate, weight in record]
    image = state.image.reshape(height, width, -1)
    feats, depth_img, alpha = image[..., :-_EXTRA_CHANNELS], image[..., -2], image[..., -1]
    if background is not None:
        feats = feats + (1.0 - alpha).unsqueeze(-1) * background
    return feats, alpha, depth_img


# ---------------------------------------------------------------------------
# gsplat backend
# ---------------------------------------------------------------------------

# gsplat's compositing constants are compiled in; it is used only when ours match.
_GSPLAT_CONSTANTS = dict(alpha_min=1.0 / 255.0, alpha_max=0.99, transmittance_min=1e-4, fov_clamp=1.3)
# Probe results per CUDA device index: True when gsplat rendered a tiny scene.
_GSPLAT_PROBE: dict[int, bool] = {}
# gsplat samples pixel j at j + 0.5, we sample it at j.
_GSPLAT_PIXEL_CENTRE_SHIFT = 0.5
# Probe scene: one Gaussian at the origin, seen from 1 m by a small camera.
_PROBE_IMAGE = 8
_PROBE_SCALE = 0.1
_PROBE_OPACITY = 0.5


def _import_gsplat():  # noqa: ANN202 - module type
    import gsplat  # noqa: PLC0415 - optional dependency, imported lazily

    return gsplat


def _gsplat_constants_match(settings: SplatSettings) -> bool:
    return all(math.isclose(getattr(settings, k), v, rel_tol=1e-9) for k, v in _GSPLAT_CONSTANTS.items())


def gsplat_available(device: torch.device) -> bool:
    """Whether the gsplat backend works on ``device`` (CUDA, importable, probe render succeeds); cached."""
    if device.type != "cuda" or not torch.cuda.is_available():
        return False
    index = device.index if device.index is not None else torch.cuda.current_device()
    if index not in _GSPLAT_PROBE:
        _GSPLAT_PROBE[index] = _probe_gsplat(torch.device("cuda", index))
    return _GSPLAT_PROBE[index]


def _probe_gsplat(device: torch.device) -> bool:
    """Render one Gaussian with gsplat; any failure (import, build, kernel) means unavailable."""
    try:
        size = _PROBE_IMAGE
        centre = (size - 1) / 2.0
        camera = PinholeCamera.look_at(
            (0.0, 0.0, -1.0),
            (0.0, 0.0, 0.0),
            (0.0, -1.0, 0.0),
            float(size),
            float(size),
            centre,
            centre,
            size,
            size,
        )
        out = _splat_gsplat(
            torch.zeros(1, 3, device=device),
            torch.tensor([[1.0, 0.0, 0.0, 0.0]], device=device),
            torch.full((1, 3), _PROBE_SCALE, device=device),
            torch.full((1,), _PROBE_OPACITY, device=device),
            torch.ones(1, 1, device=device),
            [camera.to(device=device)],
            None,
            SplatSettings(backend="gsplat"),
        )
        torch.cuda.synchronize(device)
        return bool(torch.isfinite(out.features).all()) and float(out.alpha.max()) > 0.0
    except Exception as err:  # noqa: BLE001 - any failure selects the torch path
        warnings.warn(f"gsplat backend unavailable, using the torch rasterizer: {err!r}", stacklevel=2)
        return False


def _splat_gsplat(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    features: Tensor,
    cameras: Sequence[PinholeCamera],
    background: Tensor | None,
    settings: SplatSettings,
) -> SplatOutput:
    """gsplat ``rasterization(rasterize_mode="classic", render_mode="RGB+D")`` on a batch of cameras.

    gsplat samples pixel ``j`` at ``j + 0.5``; shifting the principal point by
    half a pixel maps that onto our integer pixel centres. Background is added
    here as ``(1 - alpha) * background``, as in the torch path.
    """
    gsplat = _import_gsplat()
    width, height = cameras[0].width, cameras[0].height
    dtype, device = means.dtype, means.device
    viewmats, ks = [], []
    for cam in cameras:
        c = cam.to(dtype=dtype, device=device)
        view = torch.eye(4, dtype=dtype, device=device)
        view[:3, :3], view[:3, 3] = c.R, c.t
        k = c.K.clone()
        k[:2, 2] = k[:2, 2] + _GSPLAT_PIXEL_CENTRE_SHIFT
        viewmats.append(view)
        ks.append(k)
    colors, alphas, _ = gsplat.rasterization(
        means,
        quats,
        scales,
        opacities,
        features,
        torch.stack(viewmats),
        torch.stack(ks),
        width,
        height,
        near_plane=settings.near,
        eps2d=settings.eps2d,
        tile_size=settings.tile_size,
        packed=False,
        render_mode="RGB+D",
        rasterize_mode="classic",
    )
    feats, depth, alpha = colors[..., :-1], colors[..., -1], alphas[..., 0]
    if background is not None:
        feats = feats + (1.0 - alpha).unsqueeze(-1) * background
    return SplatOutput(features=feats, alpha=alpha, depth=depth)


def _use_gsplat(settings: SplatSettings, device: torch.device, dtype: torch.dtype) -> bool:
    """Backend choice; "auto" falls back to torch silently, "gsplat" raises if it cannot be honoured."""
    if settings.backend == "torch":
        return False
    # gsplat's kernels are float32-only and its compositing constants are compiled in.
    usable = dtype == torch.float32 and _gsplat_constants_match(settings)
    if settings.backend == "gsplat":
        if not usable:
            raise ValueError(
                f"backend='gsplat' needs float32 inputs and the compositing constants {_GSPLAT_CONSTANTS}"
            )
        if not gsplat_available(device):
            raise RuntimeError("backend='gsplat' requested but gsplat is not usable on this device")
        return True
    return usable and gsplat_available(device)


# ---------------------------------------------------------------------------
# Public entry point
# ---------------------------------------------------------------------------


def _check_inputs(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    features: Tensor,
    cameras: Sequence[PinholeCamera],
    background: Tensor | None,
) -> None:
    n = means.shape[0]
    if means.shape != (n, 3) or quats.shape != (n, 4) or scales.shape != (n, 3) or opacities.shape != (n,):
        raise ValueError("splat expects means [N, 3], quats [N, 4], scales [N, 3], opacities [N]")
    if len(cameras) == 0:
        raise ValueError("splat needs at least one camera")
    if features.dim() == 2:
        if features.shape[0] != n:
            raise ValueError("shared features must be [N, C]")
    elif features.dim() == 3:
        if features.shape[:2] != (len(cameras), n):
            raise ValueError("per-camera features must be [B, N, C] with B = len(cameras)")
    else:
        raise ValueError("features must be [N, C] or [B, N, C]")
    if background is not None and background.shape != (features.shape[-1],):
        raise ValueError("background must be [C]")
    if len({(c.width, c.height) for c in cameras}) != 1:
        raise ValueError("all cameras of a batch must share width and height")


def splat(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    features: Tensor,
    cameras: Sequence[PinholeCamera],
    background: Tensor | None = None,
    settings: SplatSettings | None = None,
) -> SplatOutput:
    """Render Gaussians into each camera (3DGS image formation; see the module docstring).

    Args:
        means: ``[N, 3]`` world-space centres.
        quats: ``[N, 4]`` rotations (w, x, y, z), normalised internally.
        scales: ``[N, 3]`` standard deviations along the rotated axes (not log-scales).
        opacities: ``[N]`` opacities in ``[0, 1]`` (after any sigmoid).
        features: ``[N, C]`` shared or ``[B, N, C]`` per-camera features (e.g. view-dependent
            colour); any number of channels.
        cameras: ``B`` cameras of equal image size.
        background: ``[C]`` added as ``(1 - alpha) * background``; None for zero.
        settings: :class:`SplatSettings`; defaults when None.

    Returns:
        :class:`SplatOutput` with ``features [B, H, W, C]``, ``alpha [B, H, W]``, ``depth [B, H, W]``.
        Differentiable (autograd) in means, quats, scales, opacities, features and background.
    """
    settings = settings or SplatSettings()
    _check_inputs(means, quats, scales, opacities, features, cameras, background)
    if _use_gsplat(settings, means.device, means.dtype):
        return _splat_gsplat(means, quats, scales, opacities, features, cameras, background, settings)
    cov3d = covariance_3d(quats, scales)
    outputs = [
        _splat_camera_torch(
            means,
            cov3d,
            opacities,
            features if features.dim() == 2 else features[b],
            cam,
            background,
            settings,
        )
        for b, cam in enumerate(cameras)
    ]
    feats, alpha, depth = (torch.stack(x) for x in zip(*outputs))
    return SplatOutput(features=feats, alpha=alpha, depth=depth)


@torch.no_grad()
def blend_matrix(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    camera: PinholeCamera,
    settings: SplatSettings | None = None,
) -> Tensor:
    """The torch path's compositing into one camera as a sparse COO matrix ``A [H * W, N]``
    (coalesced): for any features ``f [N, C]``, ``(A @ f).reshape(H, W, C)`` is
    ``splat(means, quats, scales, opacities, f, [camera]).features[0]`` (no background).

    Which pairs exist and their weights ``alpha_k T_k`` depend on geometry and opacity alone, so
    a fit of the features of fixed Gaussians (the light fit) composites once and then only
    multiplies (``uravatar.render.frozen_splat``). Not differentiable."""
    settings = settings or SplatSettings()
    record: list = []
    placeholder = means.new_zeros(len(means), 1)
    _splat_camera_torch(
        means, covariance_3d(quats, scales), opacities, placeholder, camera, None, settings, record
    )
    size = (camera.width * camera.height, len(means))
    if not record:
        return torch.sparse_coo_tensor(
            torch.zeros(2, 0, dtype=torch.long, device=means.device), means.new_zeros(0), size
        ).coalesce()
    pixel, source, weight = (torch.cat(parts) for parts in zip(*record))
    indices = torch.stack([pixel.long(), source.long()])
    return torch.sparse_coo_tensor(indices, weight, size).coalesce()


__all__ = [
    "BACKENDS",
    "DEFAULT_MAX_PAIRS_PER_CHUNK",
    "SplatOutput",
    "SplatSettings",
    "blend_matrix",
    "composite_weights",
    "gsplat_available",
    "pair_alpha",
    "splat",
]
