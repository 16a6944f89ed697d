"""Energy terms of the mesh tracker: landmark reprojection, silhouette against the mask's
signed distance, photometric consistency with a jointly fitted texture, and the regularizers
(mesh Laplacian of the offsets, temporal smoothness). Each is a small pure function."""

from __future__ import annotations

import cv2
import numpy as np
import scipy.sparse as sp
import torch
from torch import Tensor
from torch.nn import functional as F


def project(points_cam: Tensor, K: Tensor) -> Tensor:
    """Pinhole projection of camera-frame ``points [B, N, 3]`` with ``K [B, 3, 3]`` → ``[B, N, 2]``."""
    z = points_cam[..., 2:3].clamp(min=1e-4)
    xy = points_cam[..., :2] / z
    return xy @ K[:, :2, :2].transpose(1, 2) + K[:, None, :2, 2]


def huber(residual: Tensor, delta: float) -> Tensor:
    """Elementwise Huber of a residual norm (quadratic below ``delta``, linear above)."""
    a = residual.abs()
    return torch.where(a < delta, 0.5 * a * a, delta * (a - 0.5 * delta))


def landmark_loss(projected: Tensor, observed: Tensor, weights: Tensor, huber_px: float) -> Tensor:
    """Weighted robust reprojection error (pixels²): ``projected/observed [B, L, 2]``, ``weights [B, L]``."""
    distance = torch.linalg.norm(projected - observed, dim=-1)
    return (weights * huber(distance, huber_px)).sum() / weights.sum().clamp(min=1e-6)


def signed_distance(mask: np.ndarray) -> np.ndarray:
    """``mask [H, W]`` bool → signed distance in pixels to its outline (> 0 outside), at most
    the image diagonal: an empty (or full) mask has no outline, and OpenCV then returns a
    huge distance whose square overflows float32."""
    inside = mask.astype(np.uint8)
    outside = cv2.distanceTransform(1 - inside, cv2.DIST_L2, 5)
    inner = cv2.distanceTransform(inside, cv2.DIST_L2, 5)
    diagonal = float(np.hypot(*mask.shape))
    signed = outside - inner + np.where(inside > 0, 0.5, -0.5)
    return np.clip(signed, -diagonal, diagonal).astype(np.float32)


def sample_image(maps: Tensor, pixels: Tensor) -> Tensor:
    """Bilinear lookup of ``maps [B, C, H, W]`` at pixel coordinates ``[B, N, 2]`` → ``[B, N, C]``
    (OpenCV convention: pixel centres at integers)."""
    h, w = maps.shape[-2:]
    grid = torch.stack([(pixels[..., 0] + 0.5) / w * 2 - 1, (pixels[..., 1] + 0.5) / h * 2 - 1], -1)
    values = F.grid_sample(
        maps, grid[:, :, None], mode="bilinear", padding_mode="border", align_corners=False
    )
    return values[..., 0].transpose(1, 2)


def inside_loss(sdf: Tensor, pixels: Tensor, in_view: Tensor) -> Tensor:
    """Every projected vertex lies inside the person mask: mean of relu(sdf)² over vertices in
    view (``pixels [B, V, 2]``, ``in_view [B, V]`` bool, ``sdf [B, 1, H, W]``)."""
    d = sample_image(sdf, pixels)[..., 0]
    return torch.where(in_view, torch.relu(d) ** 2, 0.0).sum() / in_view.sum().clamp(min=1)


def contour_loss(
    sdf: Tensor, pixels: Tensor, weights: Tensor, huber_px: float, one_sided: bool = False
) -> Tensor:
    """The rendered outline lies on the mask's outline: robust sdf² at the projections
    ``pixels [B, N, 2]`` of surface points on the rendered silhouette (``weights [B, N]``).
    ``one_sided``: only outline points outside the mask count (the mask may extend beyond
    what the mesh models: hair)."""
    d = sample_image(sdf, pixels)[..., 0]
    if one_sided:
        d = torch.relu(d)
    return (weights * huber(d, huber_px)).sum() / weights.sum().clamp(min=1)


def uniform_laplacian(faces: np.ndarray, weld: np.ndarray, count: int) -> torch.Tensor:
    """Sparse ``[V, V]`` uniform graph Laplacian (I − D⁻¹A) over the welded mesh, so seam
    duplicates count as one vertex's neighbours; vertices without edges get an empty row."""
    canon = np.asarray(weld)[np.asarray(faces)]
    edges = np.concatenate([canon[:, [0, 1]], canon[:, [1, 2]], canon[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    edges = edges[edges[:, 0] != edges[:, 1]]
    adjacency = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(count, count)).tocsr()
    adjacency.data[:] = 1.0
    degree = np.asarray(adjacency.sum(1)).ravel()
    inv = sp.diags(np.where(degree > 0, 1.0 / np.maximum(degree, 1), 0.0))
    # Seam duplicates have no edges of their own (the weld maps them onto their canonical
    # vertex); their rows stay empty instead of penalising the offset itself.
    laplacian = (sp.diags((degree > 0).astype(float)) - inv @ adjacency).tocoo()
    indices = torch.as_tensor(np.vstack([laplacian.row, laplacian.col]), dtype=torch.long)
    return torch.sparse_coo_tensor(
        indices, torch.as_tensor(laplacian.data, dtype=torch.float32), (count, count), check_invariants=False
    ).coalesce()


def laplacian_loss(laplacian: Tensor, offsets: Tensor) -> Tensor:
    """Mean squared Laplacian of per-vertex ``offsets [B, V, 3]`` (metres²)."""
    b, v, c = offsets.shape
    flat = offsets.permute(1, 0, 2).reshape(v, b * c)
    return (torch.sparse.mm(laplacian, flat) ** 2).sum() / (b * v)


def temporal_loss(values: Tensor, gaps: Tensor) -> Tensor:
    """Squared differences of consecutive frames' ``values [K, C]`` divided by their time gaps
    ``gaps [K-1]`` (frames far apart in time may differ more)."""
    diff = values[1:] - values[:-1]
    return ((diff**2).sum(-1) / gaps).mean()


def photometric_loss(rendered: Tensor, target: Tensor, weight: Tensor) -> Tensor:
    """L1 between ``rendered`` and ``target [B, H, W, 3]`` over ``weight [B, H, W]`` pixels, on
    a gamma-compressed scale so dark and bright skin count alike."""
    gamma = 1.0 / 2.2
    r = rendered.clamp(min=0) + 1e-4
    t = target.clamp(min=0) + 1e-4
    diff = (r**gamma - t**gamma).abs().sum(-1)
    return (weight * diff).sum() / weight.sum().clamp(min=1)
