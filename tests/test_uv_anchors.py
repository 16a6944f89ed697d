"""UV texel anchors: coverage, positions and tangent frames against analytic cases."""

from __future__ import annotations

import numpy as np
import torch

from uravatar.geometry.uv_anchors import anchor_frames, anchor_positions, build_uv_anchors
from uravatar.headmodel import topology as tpl


def _grid(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    topo = tpl.build_topology(n, n + 1)
    return torch.as_tensor(topo.uv), torch.as_tensor(topo.faces)


def test_plane_anchors_sit_at_their_texel_centres():
    uv, faces = _grid(6)
    # A plane whose 3D position is (u, -v, 0) × 2: texel centres map back analytically.
    vertices = torch.stack([2 * uv[:, 0], -2 * uv[:, 1], torch.zeros(len(uv), dtype=uv.dtype)], -1)
    size = 16
    anchors = build_uv_anchors(uv, faces, size)
    assert anchors.count == size * size, "a layout covering the square anchors every texel"
    pos = anchor_positions(anchors, vertices, faces)
    rows, cols = (anchors.texel // size).double(), (anchors.texel % size).double()
    assert torch.allclose(pos[:, 0], 2 * (cols + 0.5) / size, atol=1e-9)
    assert torch.allclose(pos[:, 1], -2 * (rows + 0.5) / size, atol=1e-9)
    frames = anchor_frames(anchors, vertices, faces, uv)
    assert torch.allclose(
        frames[:, :, 0], torch.tensor([1.0, 0.0, 0.0], dtype=frames.dtype).expand(anchors.count, 3), atol=1e-9
    )
    assert torch.allclose(
        frames.transpose(1, 2) @ frames,
        torch.eye(3, dtype=frames.dtype).expand(anchors.count, 3, 3),
        atol=1e-9,
    )
    values = torch.arange(anchors.count, dtype=torch.float64)[:, None]
    assert torch.equal(anchors.gather(anchors.scatter(values)), values)


def test_positions_follow_deformation_differentiably():
    uv, faces = _grid(4)
    vertices = torch.stack([uv[:, 0], uv[:, 1], torch.zeros(len(uv), dtype=uv.dtype)], -1).requires_grad_(
        True
    )
    anchors = build_uv_anchors(uv, faces, 8)
    anchor_positions(anchors, vertices, faces)[:, 2].sum().backward()
    # Each anchor's barycentrics sum to one, so the gradient totals the anchor count.
    assert np.isclose(float(vertices.grad[:, 2].sum()), anchors.count)
