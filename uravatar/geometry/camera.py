"""Pinhole camera model in the OpenCV convention.

Camera frame: x right, y down, z forward (along the optical axis). A world point
``X`` maps to camera coordinates ``x_cam = R @ X + t`` and to pixels
``(u, v) = (K @ x_cam)[:2] / z``. Pixel centres sit at integer coordinates: the
pixel in row ``i`` and column ``j`` is sampled at ``(u, v) = (j, i)``, so the
image spans ``u`` in ``[-0.5, width - 0.5]``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

# Below this norm the projection of `up` onto the image plane is considered
# degenerate (up is parallel to the viewing direction).
_PARALLEL_TOLERANCE = 1e-9
# Offset between the OpenCV pixel-centre convention and pixel-edge coordinates.
_HALF_PIXEL = 0.5


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """OpenCV pinhole camera: ``x_cam = R @ x_world + t``; ``pixel = K @ x_cam / z``.

    Axes: x right, y down, z forward. Pixel centres sit at integer coordinates
    (OpenCV convention): pixel (row i, col j) is sampled at (u=j, v=i).

    Fields:
        K: ``[3, 3]`` intrinsics ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``.
        R: ``[3, 3]`` world-to-camera rotation.
        t: ``[3]`` world-to-camera translation.
        width: image width in pixels.
        height: image height in pixels.
    """

    K: Tensor
    R: Tensor
    t: Tensor
    width: int
    height: int

    def world_to_camera(self, points: Tensor) -> Tensor:
        """Map world points ``[..., 3]`` to camera coordinates ``[..., 3]``."""
        return points @ self.R.transpose(0, 1) + self.t

    def camera_to_world(self, points: Tensor) -> Tensor:
        """Map camera-frame points ``[..., 3]`` back to world coordinates ``[..., 3]``."""
        return (points - self.t) @ self.R

    def project(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Project world points ``[..., 3]``.

        Returns:
            ``(uv, z)``: pixel coordinates ``[..., 2]`` and camera depth ``[..., ]``.
            Points with ``z <= 0`` give meaningless (possibly infinite) ``uv``.
        """
        return self.camera_to_pixels(self.world_to_camera(points))

    def camera_to_pixels(self, points_cam: Tensor) -> tuple[Tensor, Tensor]:
        """Project camera-frame points ``[..., 3]`` to ``(uv [..., 2], z [...])``."""
        z = points_cam[..., 2]
        homogeneous = points_cam @ self.K.transpose(0, 1)
        return homogeneous[..., :2] / z.unsqueeze(-1), z

    def pixel_rays(self, uv: Tensor) -> Tensor:
        """Camera-frame ray directions ``[..., 3]`` through pixels ``uv [..., 2]``, scaled to z = 1."""
        fx, skew, cx = self.K[0, 0], self.K[0, 1], self.K[0, 2]
        fy, cy = self.K[1, 1], self.K[1, 2]
        y = (uv[..., 1] - cy) / fy
        x = (uv[..., 0] - cx - skew * y) / fx
        return torch.stack([x, y, torch.ones_like(x)], dim=-1)

    @property
    def center(self) -> Tensor:
        """Camera centre in world coordinates ``[3]`` (``-R^T t``)."""
        return -(self.R.transpose(0, 1) @ self.t)

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> PinholeCamera:
        """Return a copy with ``K, R, t`` cast to ``dtype`` and/or moved to ``device``."""
        return PinholeCamera(
            K=self.K.to(device=device, dtype=dtype),
            R=self.R.to(device=device, dtype=dtype),
            t=self.t.to(device=device, dtype=dtype),
            width=self.width,
            height=self.height,
        )

    @staticmethod
    def look_at(
        eye: Tensor | Sequence[float],
        target: Tensor | Sequence[float],
        up: Tensor | Sequence[float],
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        width: int,
        height: int,
        dtype: torch.dtype = torch.float32,
    ) -> PinholeCamera:
        """Camera at ``eye`` looking at ``target``.

        ``up`` is a world vector that appears pointing up (towards negative v) in
        the image; only its component orthogonal to the viewing direction matters.

        Raises:
            ValueError: if ``eye == target`` or ``up`` is parallel to the view direction.
        """
        eye_t = torch.as_tensor(eye, dtype=torch.float64)
        forward = torch.as_tensor(target, dtype=torch.float64) - eye_t
        up_t = torch.as_tensor(up, dtype=torch.float64)
        if float(forward.norm()) < _PARALLEL_TOLERANCE:
            raise ValueError("look_at: eye and target coincide")
        z_axis = forward / forward.norm()
        # Image y points down, so the camera y axis is -up with its forward component removed.
        down = -(up_t - (up_t @ z_axis) * z_axis)
        if float(down.norm()) < _PARALLEL_TOLERANCE:
            raise ValueError("look_at: up is parallel to the viewing direction")
        y_axis = down / down.norm()
        x_axis = torch.linalg.cross(y_axis, z_axis)
        R = torch.stack([x_axis, y_axis, z_axis])
        t = -(R @ eye_t)
        K = torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)
        return PinholeCamera(
            K=K.to(dtype), R=R.to(dtype), t=t.to(dtype), width=int(width), height=int(height)
        )

    def scaled(self, factor: float) -> PinholeCamera:
        """Camera for the image resized by ``factor``.

        Focal lengths (and skew) scale by ``factor``; the principal point maps as
        ``c' = (c + 0.5) * factor - 0.5`` because pixel edges, not centres, scale.
        Width and height are rounded to the nearest integer.
        """
        K = self.K.clone()
        K[0, 0] = K[0, 0] * factor
        K[0, 1] = K[0, 1] * factor
        K[1, 1] = K[1, 1] * factor
        K[0, 2] = (K[0, 2] + _HALF_PIXEL) * factor - _HALF_PIXEL
        K[1, 2] = (K[1, 2] + _HALF_PIXEL) * factor - _HALF_PIXEL
        return PinholeCamera(
            K=K,
            R=self.R.clone(),
            t=self.t.clone(),
            width=int(round(self.width * factor)),
            height=int(round(self.height * factor)),
        )

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly dict: ``K``, ``R`` (nested lists), ``t`` (list), ``width``, ``height``."""
        return {
            "K": self.K.detach().cpu().tolist(),
            "R": self.R.detach().cpu().tolist(),
            "t": self.t.detach().cpu().tolist(),
            "width": int(self.width),
            "height": int(self.height),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], dtype: torch.dtype = torch.float32) -> PinholeCamera:
        """Inverse of :meth:`as_dict`."""
        return cls(
            K=torch.tensor(d["K"], dtype=dtype).reshape(3, 3),
            R=torch.tensor(d["R"], dtype=dtype).reshape(3, 3),
            t=torch.tensor(d["t"], dtype=dtype).reshape(3),
            width=int(d["width"]),
            height=int(d["height"]),
        )


def intrinsics_from_fov(
    fov_y_deg: float, width: int, height: int, dtype: torch.dtype = torch.float32
) -> Tensor:
    """Intrinsics ``[3, 3]`` with square pixels and a vertical field of view ``fov_y_deg``.

    The field of view spans the full image height from edge to edge
    (``v = -0.5`` to ``v = height - 0.5``); ``cx = (W - 1) / 2``, ``cy = (H - 1) / 2``.
    """
    focal = (height / 2.0) / math.tan(math.radians(fov_y_deg) / 2.0)
    cx = (width - 1) / 2.0
    cy = (height - 1) / 2.0
    return torch.tensor([[focal, 0.0, cx], [0.0, focal, cy], [0.0, 0.0, 1.0]], dtype=dtype)
