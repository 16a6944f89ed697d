"""Neck linear blend skinning and gaze rotations of the guide mesh (URAvatar Sec. 3.2.3).

"We further expand the geometry to encompass the shoulder region and use predefined linear
blend skinning to model neck rotations." The skinning is the template rig's two-bone LBS
(``uravatar.headmodel.rig.pose_rig``): a fixed shoulder bone and a head bone rotating by R(r_n)
about the neck pivot,

    v' = (1 − w) v + w (R (v − p) + p),

with per-vertex head weights w from the rig (0 on the shoulders, 1 on the head, a smooth ramp on
the neck); the eyeballs are rigid with the head (w = 1). Gaze rotations follow the same rig:
direction = R_y(yaw) R_x(−pitch) e_z, the eyeball's iris axis being +z.
"""

from __future__ import annotations

import torch
from torch import Tensor

_SMALL_ANGLE = 1e-6  # below this |r| (radians) Rodrigues' coefficients use their Taylor series


def axis_angle_to_matrix(rotvec: Tensor) -> Tensor:
    """Rodrigues: axis-angle [..., 3] (angle = norm) → rotation matrices [..., 3, 3].

    R = I + a K + b K², a = sin θ / θ, b = (1 − cos θ) / θ²; a and b switch to their Taylor series
    near θ = 0, so the map and its gradient are finite at zero rotation.
    """
    theta_sq = (rotvec * rotvec).sum(-1, keepdim=True)
    small = theta_sq < _SMALL_ANGLE**2
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta_sq), theta_sq))
    a = torch.where(small, 1.0 - theta_sq / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta_sq / 24.0, (1.0 - torch.cos(theta)) / (theta * theta))
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*rotvec.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand_as(skew)
    return eye + a[..., None] * skew + b[..., None] * (skew @ skew)


def gaze_rotation(direction: Tensor) -> Tensor:
    """Eyeball rotation [..., 3, 3] taking +z to the unit gaze direction [..., 3] without roll.

    R = R_y(yaw) R_x(−pitch) with yaw = atan2(x, z), pitch = asin(y): the rig's convention
    (``uravatar.headmodel.rig``), so posed eyeballs match the synthetic world's.
    """
    d = direction / direction.norm(dim=-1, keepdim=True)
    yaw = torch.atan2(d[..., 0], d[..., 2])
    pitch = torch.asin(d[..., 1].clamp(-1.0, 1.0))
    cy, sy, cp, sp = torch.cos(yaw), torch.sin(yaw), torch.cos(pitch), torch.sin(pitch)
    zero = torch.zeros_like(cy)
    rows = (cy, -sy * sp, sy * cp, zero, cp, sp, -sy, -cy * sp, cy * cp)
    return torch.stack(rows, dim=-1).reshape(*d.shape[:-1], 3, 3)


def neck_skinning(vertices: Tensor, weights: Tensor, pivot: Tensor, neck: Tensor) -> Tensor:
    """Two-bone LBS of the neck: v' = v + w (R(r_n)(v − p) + p − v).

    Args:
        vertices: [B, V, 3] canonical vertices (head frame, metres).
        weights: [V] head-bone weights in [0, 1] (the rig's ``head_weight``; 1 for eyeballs).
        pivot: [3] neck pivot p.
        neck: [B, 3] axis-angle r_n of the head relative to the shoulders.

    Returns:
        [B, V, 3] skinned vertices.
    """
    rotation = axis_angle_to_matrix(neck)  # [B, 3, 3]
    pivot = pivot.to(vertices)
    rigid = (vertices - pivot) @ rotation.transpose(-1, -2) + pivot
    return vertices + weights.to(vertices)[None, :, None] * (rigid - vertices)


def rigid_neck(points: Tensor, pivot: Tensor, neck: Tensor) -> Tensor:
    """Points [B, ..., 3] carried rigidly by the head bone (w = 1): R(r_n)(x − p) + p."""
    rotation = axis_angle_to_matrix(neck)
    pivot = pivot.to(points)
    flat = (points.reshape(points.shape[0], -1, 3) - pivot) @ rotation.transpose(-1, -2) + pivot
    return flat.reshape(points.shape)
