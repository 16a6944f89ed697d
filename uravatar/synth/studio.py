"""Synthetic studio captures: calibrated multi-view frames under time-multiplexed point lights.

As in the paper's capture system (and Goliath's), every third frame has all lights on and
the others light groups of 5 random lights; the subject moves through expressions, gaze and
neck rotations across frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from uravatar.config import ScalePreset
from uravatar.geometry.camera import PinholeCamera, intrinsics_from_fov
from uravatar.headmodel.rig import EXPRESSIONS, Pose
from uravatar.synth.render_gt import GroundTruthRenderer, Lights, RenderSettings
from uravatar.synth.subject import Subject, auto_exposure, project_landmarks

HEAD_CENTRE = np.array([0.0, -0.02, 0.01])
FULL_ON_PERIOD = 3
GROUP_SIZE = 5


@dataclass(frozen=True)
class StudioSettings:
    """Studio rig geometry.

    Fields:
        camera_distance: metres from the head centre.
        fov_y_deg: vertical field of view framing head and shoulders.
        yaw_range_deg: cameras spread over ± this yaw.
        light_distance: radius of the light sphere in metres.
        min_light_elevation_deg: no lights below this elevation (the floor).
        rig_power: total radiant intensity of all lights (split evenly).
        exposure_target: metered median luminance of the subject in a full-on frame.
    """

    camera_distance: float = 1.0
    fov_y_deg: float = 26.0
    yaw_range_deg: float = 70.0
    light_distance: float = 1.4
    min_light_elevation_deg: float = -35.0
    rig_power: float = 16.0
    exposure_target: float = 0.3


def studio_cameras(preset: ScalePreset, settings: StudioSettings) -> list[PinholeCamera]:
    """Views on two rings (eye level and above/below alternately) over the front."""
    n = preset.studio_views
    yaws = (
        np.radians(np.linspace(-settings.yaw_range_deg, settings.yaw_range_deg, n)) if n > 1 else np.zeros(1)
    )
    pitches = np.radians(
        np.where(np.arange(n) % 2 == 0, 0.0, 22.0) * np.where(np.arange(n) % 4 == 3, -1.0, 1.0)
    )
    K = intrinsics_from_fov(
        settings.fov_y_deg, preset.studio_width, preset.studio_height, dtype=torch.float64
    )
    cams = []
    for yaw, pitch in zip(yaws, pitches):
        d = np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)])
        cams.append(
            PinholeCamera.look_at(
                HEAD_CENTRE + settings.camera_distance * d,
                HEAD_CENTRE,
                [0.0, 1.0, 0.0],
                float(K[0, 0]),
                float(K[1, 1]),
                float(K[0, 2]),
                float(K[1, 2]),
                preset.studio_width,
                preset.studio_height,
                dtype=torch.float64,
            )
        )
    return cams


def light_rig(count: int, settings: StudioSettings) -> tuple[np.ndarray, np.ndarray]:
    """Positions [N, 3] on a Fibonacci sphere above the minimum elevation, intensities [N, 3]."""
    golden = np.pi * (3.0 - np.sqrt(5.0))
    min_y = np.sin(np.radians(settings.min_light_elevation_deg))
    # A Fibonacci sphere ordered top to bottom: grow it until `count` points clear the floor.
    total = count
    while True:
        k = np.arange(total)
        y = 1.0 - 2.0 * (k + 0.5) / total
        if int((y >= min_y).sum()) >= count:
            break
        total += 1
    k, y = k[:count], y[:count]
    r = np.sqrt(1.0 - y * y)
    unit = np.stack([r * np.sin(golden * k), y, r * np.cos(golden * k)], axis=1)
    positions = HEAD_CENTRE + settings.light_distance * unit
    intensity = np.full((count, 3), settings.rig_power / count)
    return positions, intensity


def light_patterns(frames: int, lights: int, rng: np.random.Generator) -> tuple[list[list[int]], list[int]]:
    """Patterns (pattern 0 = all on) and each frame's pattern index."""
    patterns: list[list[int]] = [list(range(lights))]
    per_frame = []
    for f in range(frames):
        if f % FULL_ON_PERIOD == 0:
            per_frame.append(0)
        else:
            chosen = sorted(int(i) for i in rng.choice(lights, size=min(GROUP_SIZE, lights), replace=False))
            patterns.append(chosen)
            per_frame.append(len(patterns) - 1)
    return patterns, per_frame


def studio_poses(frames: int, rng: np.random.Generator) -> list[Pose]:
    """Frame 0 neutral; later frames draw expressions, gaze and neck rotation at random."""
    poses = [Pose.neutral()]
    for _ in range(1, frames):
        expr = np.clip(rng.uniform(-0.6, 1.0, len(EXPRESSIONS)), 0.0, 1.0)
        if rng.uniform() < 0.7:
            expr[3:] = 0.0
        gaze = np.tile(rng.uniform([-0.3, -0.2], [0.3, 0.2]), (2, 1))
        neck = rng.uniform([-0.3, -0.15, -0.08], [0.3, 0.15, 0.08])
        poses.append(Pose(expr, gaze, neck))
    return poses


@dataclass
class StudioFrame:
    frame: int
    view: int
    rgb: np.ndarray
    alpha: np.ndarray
    landmarks: np.ndarray
    landmarks_visible: np.ndarray


@dataclass
class StudioCapture:
    cameras: list[PinholeCamera]
    light_positions: np.ndarray
    light_intensity: np.ndarray
    patterns: list[list[int]]
    frame_patterns: list[int]
    poses: list[Pose]
    vertices: np.ndarray  # [F, V, 3]
    exposure: float
    frames: list[StudioFrame]


def render_studio(
    subject: Subject, preset: ScalePreset, settings: StudioSettings, seed: int
) -> StudioCapture:
    rng = np.random.default_rng(seed * 6151 + 29)
    cams = studio_cameras(preset, settings)
    positions, intensity = light_rig(preset.studio_lights, settings)
    patterns, per_frame = light_patterns(preset.studio_frames, preset.studio_lights, rng)
    poses = studio_poses(preset.studio_frames, rng)
    renderer = GroundTruthRenderer(
        subject.maps, RenderSettings(supersample=preset.supersample, shadow_map_size=preset.shadow_map_size)
    )
    exposure = None
    out: list[StudioFrame] = []
    vertices = []
    for f, pose in enumerate(poses):
        mesh, landmarks3d = subject.scene(pose)
        vertices.append(mesh.vertices.astype(np.float32))
        on = np.asarray(patterns[per_frame[f]])
        lit = renderer.light(mesh, Lights("point", positions[on], intensity[on]))
        for v, cam in enumerate(cams):
            result = renderer.render(lit, cam, None)
            if exposure is None:
                exposure = auto_exposure(result.rgb, result.alpha, settings.exposure_target)
            lm, vis = project_landmarks(mesh, landmarks3d, cam)
            out.append(StudioFrame(f, v, result.rgb * exposure, result.alpha, lm, vis))
    return StudioCapture(
        cams, positions, intensity, patterns, per_frame, poses, np.stack(vertices), float(exposure), out
    )
