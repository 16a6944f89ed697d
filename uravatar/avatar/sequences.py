"""Animated showcases of an avatar: a turntable (the view orbits) and a driving demo (the avatar
is driven: expression codes transferred from another identity, then a gaze sweep, then a neck
sweep), the uses of URAvatar's Fig. 1 (drivable in real time, relightable, any view).

The expression transfer is the universal prior's: E_exp maps a ΔG map of any identity, in the
shared UV layout and head frame, to a latent code that every identity's decoders read
(Sec. 3.2.2), so codes of a held-out studio subject drive this avatar directly.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from uravatar.avatar.avatar import Avatar
from uravatar.avatar.views import orbit_camera, sweep
from uravatar.geometry.camera import PinholeCamera
from uravatar.geometry.prior_layout import require_prior_layout
from uravatar.io.arrays import load_npz
from uravatar.io.color import linear_to_srgb_uint8
from uravatar.io.errors import StageInputError
from uravatar.model.render import Lighting


@dataclass(frozen=True)
class SequenceSettings:
    """Lengths and ranges of the showcases.

    Fields:
        turntable_frames: 32 frames per loop (~2.7 s at 12 fps: smooth enough to judge the
            geometry, cheap at ~0.1 s a frame on CPU).
        turntable_yaw_deg: 60. The loop swings yaw = ±60° sinusoidally: phone scans see the
            face from about ±65° (docs/personalize.md), so the back of the head is unobserved.
        transfer_steps: 3 frames per transition between consecutive driver codes (linear
            interpolation in latent space), so the transferred expressions read as motion.
        gaze_frames: 12 frames of the gaze sweep.
        gaze_yaw_deg: 25. Both eyes turn from −25° to +25° about y (yaw > 0: towards the
            subject's left, +x), well inside a human eye's ~±45° range.
        neck_frames: 12 frames of the neck sweep.
        neck_angle_rad: 0.5 (≈ 29°). The neck turns about y from −0.5 to +0.5 rad (axis-angle).
        fps: 12 frames per second of the videos.
    """

    turntable_frames: int = 32
    turntable_yaw_deg: float = 60.0
    transfer_steps: int = 3
    gaze_frames: int = 12
    gaze_yaw_deg: float = 25.0
    neck_frames: int = 12
    neck_angle_rad: float = 0.5
    fps: float = 12.0


@dataclass
class DrivingState:
    """One frame's driving signals: code z [D], gaze [2, 3] unit vectors, neck [3] axis-angle,
    and a label for strips."""

    z: Tensor
    gaze: Tensor
    neck: Tensor
    label: str


def turntable_yaws(settings: SequenceSettings) -> np.ndarray:
    """Yaw (degrees) of each turntable frame: A·sin(2πk/N), a closed loop through ±A."""
    k = np.arange(settings.turntable_frames)
    return settings.turntable_yaw_deg * np.sin(2.0 * math.pi * k / settings.turntable_frames)


def gaze_vectors(yaw_deg: float) -> Tensor:
    """[2, 3] both eyes looking ``yaw_deg`` about +y from straight ahead (+z)."""
    yaw = math.radians(yaw_deg)
    return torch.tensor([[math.sin(yaw), 0.0, math.cos(yaw)]] * 2, dtype=torch.float32)


def _transitions(codes: Tensor, steps: int) -> list[tuple[Tensor, str]]:
    """Codes [K, D] with ``steps`` − 1 linear in-betweens after each (the last held alone)."""
    out: list[tuple[Tensor, str]] = []
    for k in range(codes.shape[0]):
        nxt = codes[min(k + 1, codes.shape[0] - 1)]
        count = steps if k + 1 < codes.shape[0] else 1
        for s in range(count):
            t = s / steps
            out.append(((1.0 - t) * codes[k] + t * nxt, f"expr {k}" if s == 0 else ""))
    return out


def driving_states(
    avatar: Avatar, driver_codes: Tensor | None, settings: SequenceSettings
) -> list[DrivingState]:
    """The driving demo: neutral → each driver code (z [K, D], or None: skipped) → neutral, then
    the gaze sweep, then the neck sweep (both with the neutral code)."""
    neutral = avatar.neutral_code()
    ahead, straight = avatar.forward_gaze(), torch.zeros(3)
    states: list[DrivingState] = []
    if driver_codes is not None and len(driver_codes):
        chain = torch.cat([neutral[None], torch.as_tensor(driver_codes, dtype=torch.float32), neutral[None]])
        states += [
            DrivingState(z, ahead, straight, label)
            for z, label in _transitions(chain, settings.transfer_steps)
        ]
    for yaw in sweep(-settings.gaze_yaw_deg, settings.gaze_yaw_deg, settings.gaze_frames):
        states.append(DrivingState(neutral, gaze_vectors(float(yaw)), straight, f"gaze {yaw:+.0f}"))
    for angle in sweep(-settings.neck_angle_rad, settings.neck_angle_rad, settings.neck_frames):
        states.append(
            DrivingState(
                neutral, ahead, torch.tensor([0.0, float(angle), 0.0]), f"neck {math.degrees(angle):+.0f}"
            )
        )
    return states


def render_states(
    avatar: Avatar, states: Sequence[DrivingState], camera: PinholeCamera, lighting: Lighting | None = None
) -> list[np.ndarray]:
    """uint8 sRGB frames of the states from one camera (default lighting: the fitted lights)."""
    return [
        linear_to_srgb_uint8(avatar.render(s.z, s.gaze, s.neck, camera, lighting).image.numpy())
        for s in states
    ]


def turntable(
    avatar: Avatar, size: int, settings: SequenceSettings, lighting: Lighting | None = None
) -> list[np.ndarray]:
    """uint8 sRGB frames of the neutral avatar as the camera swings through ``turntable_yaws``
    (each frame decoded for its own view: the view-dependent decoders see the orbit)."""
    neutral, ahead, straight = avatar.neutral_code(), avatar.forward_gaze(), torch.zeros(3)
    return [
        linear_to_srgb_uint8(
            avatar.render(neutral, ahead, straight, orbit_camera(float(yaw), size), lighting).image.numpy()
        )
        for yaw in turntable_yaws(settings)
    ]


def read_driver_delta_g(uv_dir: Path, subject: str, stage: str) -> np.ndarray:
    """ΔG maps [K, S, S, 3] float32 of a driver: a studio subject's s02_uv (or a phone subject's
    06_uv/prior) ``delta_g.npz``, prior UV layout. Missing or malformed is a ``StageInputError``."""
    path = Path(uv_dir) / "delta_g.npz"
    fix = "pass --driver-uv a studio subject's s02_uv folder (results/studio/<subject>/s02_uv) or rerun its studio_uv"
    try:
        arrays = load_npz(path)
        delta = np.asarray(arrays["delta_g"], np.float32)
    except (OSError, ValueError, KeyError) as exc:
        raise StageInputError(
            stage,
            subject,
            f"driver ΔG maps {path} are missing or unreadable ({type(exc).__name__}: {exc})",
            fix,
        ) from exc
    require_prior_layout(arrays, path, stage, subject, fix)
    if delta.ndim != 4 or delta.shape[-1] != 3 or delta.shape[1] != delta.shape[2] or not len(delta):
        raise StageInputError(
            stage,
            subject,
            f"driver ΔG maps {path} have shape {delta.shape}, not [K, S, S, 3]",
            "pass --driver-uv a folder written by studio_uv or uv_unwrap (prior layout)",
        )
    if not np.isfinite(delta).all():
        raise StageInputError(
            stage, subject, f"driver ΔG maps {path} hold non-finite values", "rerun the driver's UV stage"
        )
    return delta


__all__ = [
    "DrivingState",
    "read_driver_delta_g",
    "SequenceSettings",
    "driving_states",
    "gaze_vectors",
    "render_states",
    "turntable",
    "turntable_yaws",
]
