"""Dense brute-force Gaussian splatting: every Gaussian against every pixel.

The ground truth for :func:`uravatar.render.splatting.splat`. It shares only
the EWA projection (:func:`uravatar.render.gaussians.project_gaussians`, tested
on its own) and evaluates the 3DGS compositing rules (Kerbl et al. 2023) on
dense ``[pixels, N]`` matrices with the Gaussians sorted by depth, using a
cumulative *product* for transmittance instead of the fast path's segmented
log-sum scan. Run it in float64 for ground truth; it also runs in float32
(for timing). Cost and memory are O(pixels x N), so it is chunked over rows.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from uravatar.geometry.camera import PinholeCamera
from uravatar.render.gaussians import covariance_3d, project_gaussians
from uravatar.render.splatting import SplatOutput, SplatSettings

# Dense matrix entries evaluated at once (per chunk of image rows).
DEFAULT_MAX_ELEMENTS = 2**24


def _render_rows(
    proj_means2d: Tensor,
    conics: Tensor,
    radii: Tensor,
    opacities: Tensor,
    extended: Tensor,
    rows: Tensor,
    width: int,
    settings: SplatSettings,
) -> Tensor:
    """Composite depth-sorted Gaussians over the pixels of image ``rows``.

    ``extended [N, C + 1]`` holds the features and the depth; returns ``[len(rows) * W, C + 2]``
    (composited features, depth, then alpha = 1 - T_final).
    """
    dtype = proj_means2d.dtype
    vv, uu = torch.meshgrid(
        rows.to(dtype), torch.arange(width, dtype=dtype, device=rows.device), indexing="ij"
    )
    u, v = uu.reshape(-1, 1), vv.reshape(-1, 1)  # [P, 1]
    mu_u, mu_v = proj_means2d[:, 0], proj_means2d[:, 1]  # [N]
    r = radii.detach()
    in_box = (u >= mu_u - r) & (u <= mu_u + r) & (v >= mu_v - r) & (v <= mu_v + r)
    dx, dy = u - mu_u, v - mu_v
    a, b, c = conics.unbind(-1)
    power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
    alpha = torch.clamp(opacities * torch.exp(power), max=settings.alpha_max)
    contributes = in_box & (power <= 0) & (alpha >= settings.alpha_min)
    alpha = torch.where(contributes, alpha, torch.zeros_like(alpha))
    survive = 1.0 - alpha
    test_t = torch.cumprod(survive, dim=1)  # T after including each Gaussian
    t_before = torch.cat([torch.ones_like(test_t[:, :1]), test_t[:, :-1]], dim=1)
    # 3DGS stops at the first Gaussian with test_T < T_min; test_T is non-increasing,
    # so the included Gaussians are exactly those with test_T >= T_min.
    included = test_t.detach() >= settings.transmittance_min
    weight = torch.where(included, alpha * t_before, torch.zeros_like(alpha))
    t_final = torch.where(included, survive, torch.ones_like(survive)).prod(dim=1, keepdim=True)
    return torch.cat([weight @ extended, 1.0 - t_final], dim=-1)


def splat_bruteforce(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    features: Tensor,
    cameras: Sequence[PinholeCamera],
    background: Tensor | None = None,
    settings: SplatSettings | None = None,
    *,
    row_range: tuple[int, int] | None = None,
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> SplatOutput:
    """Same inputs and outputs as :func:`uravatar.render.splatting.splat`, by dense evaluation.

    Extra keyword-only arguments:
        row_range: render only image rows ``[r0, r1)`` (outputs are ``[B, r1 - r0, W, ...]``),
            for timing a subset of a large image.
        max_elements: dense ``pixels x N`` entries per chunk of rows (bounds memory).

    ``settings.backend`` is ignored; ``T_final`` is the product of ``1 - alpha``
    over the included Gaussians.
    """
    settings = settings or SplatSettings()
    cov3d = covariance_3d(quats, scales)
    width, height = cameras[0].width, cameras[0].height
    r0, r1 = row_range if row_range is not None else (0, height)
    feats_out, alpha_out, depth_out = [], [], []
    for b, cam in enumerate(cameras):
        feat = features if features.dim() == 2 else features[b]
        proj = project_gaussians(means, cov3d, cam, settings)
        idx = torch.nonzero(proj.valid).squeeze(-1)
        idx = idx[torch.sort(proj.depths.detach()[idx], stable=True).indices]
        depths = proj.depths[idx]
        extended = torch.cat([feat[idx], depths.unsqueeze(-1)], dim=-1)
        rows_per_chunk = max(1, max_elements // max(1, width * len(idx)))
        chunks = [
            _render_rows(
                proj.means2d[idx],
                proj.conics[idx],
                proj.radii[idx],
                opacities[idx],
                extended,
                torch.arange(lo, min(lo + rows_per_chunk, r1), device=means.device),
                width,
                settings,
            )
            for lo in range(r0, r1, rows_per_chunk)
        ]
        image = torch.cat(chunks).reshape(r1 - r0, width, -1)
        feats, depth, alpha = image[..., :-2], image[..., -2], image[..., -1]
        if background is not None:
            feats = feats + (1.0 - alpha).unsqueeze(-1) * background
        feats_out.append(feats)
        alpha_out.append(alpha)
        depth_out.append(depth)
    return SplatOutput(
        features=torch.stack(feats_out), alpha=torch.stack(alpha_out), depth=torch.stack(depth_out)
    )


__all__ = ["DEFAULT_MAX_ELEMENTS", "splat_bruteforce"]
