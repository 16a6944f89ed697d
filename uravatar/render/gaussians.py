"""3D Gaussian covariances and their EWA projection to the image plane.

A Gaussian primitive has a world-space mean ``mu``, a rotation ``q`` (unit
quaternion, w first) and per-axis standard deviations ``s``; its covariance is
``Sigma = R S S^T R^T`` with ``R = R(q)``, ``S = diag(s)`` (3DGS: Kerbl et al.
2023, Sec. 4). Projection follows EWA splatting (Zwicker et al. 2001): the
perspective map is linearised at the camera-space mean with its Jacobian ``J``,
giving the screen-space covariance ``Sigma' = J W Sigma W^T J^T`` (``W`` the
world-to-camera rotation), to which a low-pass filter adds ``eps2d`` pixels^2 on
the diagonal (3DGS's 0.3 px^2 dilation, the EWA reconstruction/anti-alias
filter).

Conventions are those of :class:`uravatar.geometry.camera.PinholeCamera`:
OpenCV axes (x right, y down, z forward) and pixel centres at integer
coordinates, so pixel (row ``i``, column ``j``) is sampled at ``(u, v) = (j, i)``.
3DGS samples pixel ``j`` at ``j + 0.5`` in its own coordinates; here a Gaussian
whose projected mean is ``(j, i)`` is centred exactly on pixel (i, j).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from uravatar.geometry.camera import PinholeCamera

if TYPE_CHECKING:  # pragma: no cover - typing only; splatting imports this module
    from uravatar.render.splatting import SplatSettings

# The screen footprint of a Gaussian is the square of half-width RADIUS_SIGMAS
# standard deviations along its major axis: 3 sigma, the ~99% confidence extent
# 3DGS bins Gaussians by (Kerbl et al. 2023, Sec. 6).
RADIUS_SIGMAS = 3.0
# Substituted for the depth of Gaussians in front of the near plane so that the
# (discarded) projections of culled Gaussians stay finite and their zero
# gradients do not turn into NaN (0 * inf) during backward.
_SAFE_DEPTH = 1.0


@dataclass
class ProjectedGaussians:
    """Screen-space Gaussians for one camera (entries of invalid Gaussians are finite but meaningless).

    Fields:
        means2d: ``[N, 2]`` projected means ``(u, v)`` in pixels (unclamped projection of the mean).
        cov2d: ``[N, 2, 2]`` screen covariance ``J W Sigma W^T J^T + eps2d I`` in pixels^2.
        conics: ``[N, 3]`` inverse of ``cov2d`` as ``(a, b, c)``: ``cov2d^-1 = [[a, b], [b, c]]``.
        depths: ``[N]`` camera-space z of the means.
        radii: ``[N]`` screen radius in pixels, ``RADIUS_SIGMAS`` standard deviations along
            the major axis (``3 sqrt(lambda_max(cov2d))``); not differentiable, real-valued
            (3DGS rounds it up to whole pixels; here the box test is exact).
        valid: ``[N]`` bool: in front of the near plane, non-degenerate, and the box
            ``|u - mu_u| <= r, |v - mu_v| <= r`` contains at least one pixel centre.
    """

    means2d: Tensor
    cov2d: Tensor
    conics: Tensor
    depths: Tensor
    radii: Tensor
    valid: Tensor


def quaternion_to_rotation(quats: Tensor) -> Tensor:
    """Rotation matrices ``[..., 3, 3]`` of quaternions ``[..., 4]`` (w, x, y, z).

    Quaternions are normalised here, so any non-zero 4-vector is accepted (3DGS
    optimises unnormalised quaternions the same way).
    """
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z),
        2 * (x * y - w * z),
        2 * (x * z + w * y),
        2 * (x * y + w * z),
        1 - 2 * (x * x + z * z),
        2 * (y * z - w * x),
        2 * (x * z - w * y),
        2 * (y * z + w * x),
        1 - 2 * (x * x + y * y),
    )
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def covariance_3d(quats: Tensor, scales: Tensor) -> Tensor:
    """World covariances ``[N, 3, 3] = R S S^T R^T`` from quats ``[N, 4]`` (w, x, y, z) and scales ``[N, 3]``.

    ``scales`` are standard deviations along the rotated axes (3DGS, Eq. 6).
    """
    m = quaternion_to_rotation(quats) * scales.unsqueeze(-2)  # R S: scales multiply the columns
    return m @ m.transpose(-1, -2)


def tan_half_fov(camera: PinholeCamera) -> tuple[float, float]:
    """``(tan(fov_x / 2), tan(fov_y / 2))`` = ``(width / (2 fx), height / (2 fy))``.

    As in 3DGS the field of view is taken symmetric about the optical axis
    (exact when the principal point is the image centre).
    """
    fx, fy = float(camera.K[0, 0]), float(camera.K[1, 1])
    return camera.width / (2.0 * fx), camera.height / (2.0 * fy)


def perspective_jacobian(means_cam: Tensor, camera: PinholeCamera, fov_clamp: float) -> Tensor:
    """Jacobian ``[N, 2, 3]`` of ``x -> (K x)[:2] / x_z`` at camera-space means ``[N, 3]``.

    Before forming ``J`` the ray slopes ``x/z`` and ``y/z`` are clamped to
    ``+-fov_clamp * tan(fov/2)`` (3DGS's 1.3 guard band, Kerbl et al. 2023): the
    affine EWA approximation (Zwicker et al. 2001) degrades far outside the
    frustum and would otherwise blow up footprints of off-screen Gaussians.
    Includes the skew term of ``K``. Depths must be positive.
    """
    tan_x, tan_y = tan_half_fov(camera)
    z = means_cam[..., 2:3]
    slope_x = (means_cam[..., 0:1] / z).clamp(-fov_clamp * tan_x, fov_clamp * tan_x)
    slope_y = (means_cam[..., 1:2] / z).clamp(-fov_clamp * tan_y, fov_clamp * tan_y)
    ray = torch.cat([slope_x, slope_y, torch.ones_like(z)], dim=-1)  # clamped t / t_z
    k2 = camera.K[:2].to(means_cam)
    # d/dt (K2 t / t_z) = (K2 - (K2 t / t_z) e_z^T) / t_z
    image_of_ray = ray @ k2.transpose(0, 1)  # [N, 2]
    jac = k2.expand(*means_cam.shape[:-1], 2, 3).clone()
    jac[..., 2] = jac[..., 2] - image_of_ray
    return jac / z.unsqueeze(-1)


def project_covariance(cov3d: Tensor, jacobian: Tensor, world_to_camera: Tensor, eps2d: float) -> Tensor:
    """Screen covariances ``[N, 2, 2] = J W Sigma W^T J^T + eps2d I`` (Zwicker et al. 2001; 3DGS Eq. 5).

    Args:
        cov3d: ``[N, 3, 3]`` world covariances.
        jacobian: ``[N, 2, 3]`` perspective Jacobians (:func:`perspective_jacobian`).
        world_to_camera: ``[3, 3]`` rotation ``W``.
        eps2d: low-pass dilation in pixels^2 (3DGS uses 0.3).
    """
    t = jacobian @ world_to_camera.to(jacobian)
    cov2d = t @ cov3d @ t.transpose(-1, -2)
    return cov2d + eps2d * torch.eye(2, dtype=cov2d.dtype, device=cov2d.device)


def conic_from_cov2d(cov2d: Tensor) -> tuple[Tensor, Tensor]:
    """``(conics [N, 3], det [N])``: the inverse ``[[a, b], [b, c]]`` of ``cov2d [N, 2, 2]`` and its determinant.

    Entries where ``det <= 0`` are garbage (callers mark them invalid).
    """
    sxx, sxy, syy = cov2d[..., 0, 0], cov2d[..., 0, 1], cov2d[..., 1, 1]
    det = sxx * syy - sxy * sxy
    safe = torch.where(det > 0, det, torch.ones_like(det))
    return torch.stack([syy / safe, -sxy / safe, sxx / safe], dim=-1), det


def screen_radius(cov2d: Tensor) -> Tensor:
    """``[N]`` radius ``RADIUS_SIGMAS * sqrt(lambda_max)`` of ``cov2d [N, 2, 2]`` in pixels (no gradient).

    Uses the exact larger eigenvalue (3DGS floors the discriminant at 0.1,
    slightly enlarging near-isotropic footprints).
    """
    cov = cov2d.detach()
    mid = 0.5 * (cov[..., 0, 0] + cov[..., 1, 1])
    det = cov[..., 0, 0] * cov[..., 1, 1] - cov[..., 0, 1] * cov[..., 1, 0]
    lam_max = mid + (mid * mid - det).clamp_min(0.0).sqrt()
    return RADIUS_SIGMAS * lam_max.clamp_min(0.0).sqrt()


def pixel_box(means2d: Tensor, radii: Tensor, width: int, height: int) -> Tensor:
    """Inclusive pixel ranges ``[N, 4]`` int64 ``(u_min, u_max, v_min, v_max)`` of each footprint.

    The footprint is the square of pixel centres with ``mu - r <= (u, v) <= mu + r``,
    clipped to the image; it is empty when ``u_min > u_max`` or ``v_min > v_max``.
    """
    centre = means2d.detach()
    r = radii.detach().unsqueeze(-1)
    low = torch.ceil(centre - r)
    high = torch.floor(centre + r)
    size = torch.tensor([width - 1, height - 1], dtype=centre.dtype, device=centre.device)
    # Clamping in float first keeps far-away boxes from overflowing int64.
    low = torch.maximum(low, torch.zeros_like(low)).minimum(size + 1)
    high = torch.minimum(high, size).maximum(torch.full_like(high, -1.0))
    return torch.stack([low[..., 0], high[..., 0], low[..., 1], high[..., 1]], dim=-1).long()


def project_gaussians(
    means: Tensor, cov3d: Tensor, camera: PinholeCamera, settings: SplatSettings
) -> ProjectedGaussians:
    """EWA-project Gaussians ``means [N, 3]``, ``cov3d [N, 3, 3]`` into ``camera``.

    Uses ``settings.near`` (Gaussians with camera z < near are invalid),
    ``settings.fov_clamp`` (Jacobian guard band) and ``settings.eps2d``
    (low-pass dilation). Differentiable in ``means`` and ``cov3d`` (and the
    camera tensors); see :class:`ProjectedGaussians` for the fields.
    """
    cam = camera.to(dtype=means.dtype, device=means.device)
    means_cam = cam.world_to_camera(means)
    depths = means_cam[..., 2]
    in_front = depths >= settings.near
    safe_cam = torch.where(in_front.unsqueeze(-1), means_cam, means_cam.new_tensor([0.0, 0.0, _SAFE_DEPTH]))
    means2d, _ = cam.camera_to_pixels(safe_cam)
    jac = perspective_jacobian(safe_cam, cam, settings.fov_clamp)
    cov2d = project_covariance(cov3d, jac, cam.R, settings.eps2d)
    conics, det = conic_from_cov2d(cov2d)
    radii = screen_radius(cov2d)
    box = pixel_box(means2d, radii, cam.width, cam.height)
    on_screen = (box[:, 0] <= box[:, 1]) & (box[:, 2] <= box[:, 3])
    finite = torch.isfinite(means2d.detach()).all(-1) & torch.isfinite(radii)
    valid = in_front & (det.detach() > 0) & on_screen & finite
    return ProjectedGaussians(means2d, cov2d, conics, depths, radii, valid)


__all__ = [
    "RADIUS_SIGMAS",
    "ProjectedGaussians",
    "conic_from_cov2d",
    "covariance_3d",
    "pixel_box",
    "perspective_jacobian",
    "project_covariance",
    "project_gaussians",
    "quaternion_to_rotation",
    "screen_radius",
    "tan_half_fov",
]
