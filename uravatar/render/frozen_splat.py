"""Splatting of Gaussians whose geometry and opacity are fixed: only their features change.

A fit of per-Gaussian colours alone (08_light_fit: the prior is frozen, the lights are the only
unknowns) renders the same pairs with the same weights at every step. ``FrozenSplat`` asks the
rasterizer for its compositing once (``uravatar.render.splatting.blend_matrix``, the sparse
``A [H * W, N]`` of weights ``alpha_k T_k``), and a render is then ``A @ features`` with the
backward ``A^T @ grad``: two sparse products instead of projection, binning, sorting and the
transmittance scan at every step.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
from torch import Tensor

from uravatar.geometry.camera import PinholeCamera
from uravatar.render.splatting import SplatSettings, blend_matrix


def _product(matrix: Tensor, dense: Tensor) -> Tensor:
    with warnings.catch_warnings():
        # torch flags sparse CSR as beta; CSR @ dense is stable on CPU (MKL) and CUDA (cuSPARSE).
        warnings.simplefilter("ignore", UserWarning)
        return matrix @ dense


class _FixedBlend(torch.autograd.Function):
    """``A @ values`` with the transposed product as its backward (torch's own autograd through
    a sparse product is far slower)."""

    @staticmethod
    def forward(
        ctx: torch.autograd.function.FunctionCtx, values: Tensor, blend: Tensor, transposed: Tensor
    ) -> Tensor:
        ctx.transposed = transposed
        return _product(blend, values)

    @staticmethod
    def backward(ctx: torch.autograd.function.FunctionCtx, grad: Tensor) -> tuple[Tensor | None, None, None]:
        return _product(ctx.transposed, grad.contiguous()), None, None


@dataclass(frozen=True)
class FrozenSplat:
    """One camera's compositing of fixed Gaussians: ``blend`` ``[H * W, N]`` and its transpose
    (sparse CSR), and the image size."""

    blend: Tensor
    transposed: Tensor
    height: int
    width: int

    @classmethod
    def build(
        cls,
        means: Tensor,
        quats: Tensor,
        scales: Tensor,
        opacities: Tensor,
        camera: PinholeCamera,
        settings: SplatSettings | None = None,
    ) -> FrozenSplat:
        coo = blend_matrix(means, quats, scales, opacities, camera, settings)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            return cls(coo.to_sparse_csr(), coo.t().coalesce().to_sparse_csr(), camera.height, camera.width)

    def render(self, features: Tensor) -> Tensor:
        """``[H, W, C]`` the Gaussians with ``features [N, C]``, composited on black (equal to the
        rasterizer's torch path); differentiable in the features."""
        image = _FixedBlend.apply(features.to(self.blend.dtype), self.blend, self.transposed)
        return image.reshape(self.height, self.width, -1)
