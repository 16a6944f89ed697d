"""Synthetic phone scans: a hand-held orbit around a still head, then an expression segment
(``orbit``, the paper's protocol); or a phone held still in front of a head that turns, talks and
looks around (``still_camera``, most selfie videos), with no segment labels, as a real clip.

What a phone records goes to the capture bundle (an mp4, provided noisy landmarks and masks,
capture.json without any camera calibration); what the world knows goes to ground truth
(cameras, meshes, poses, exact landmarks and masks, lights, exposure). Held-out relighting
captures of the same subject under other environments are written for evaluation.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch

from uravatar.config import ScalePreset
from uravatar.geometry.camera import PinholeCamera, intrinsics_from_fov
from uravatar.headmodel.rig import EXPRESSIONS, Pose
from uravatar.render.latlong import sample_latlong
from uravatar.synth.background import Room, build_room
from uravatar.synth.light_transport import FrameRenderer, LightTransport
from uravatar.synth.subject import Subject, auto_exposure, project_landmarks

HEAD_CENTRE = np.array([0.0, 0.0, 0.01])
CAPTURE_ORBIT, CAPTURE_STILL = "orbit", "still_camera"
CAPTURES = (CAPTURE_ORBIT, CAPTURE_STILL)


@dataclass(frozen=True)
class PhoneScanSettings:
    """Phone scan geometry and sensor.

    Fields:
        fov_y_deg: vertical field of view of the portrait frame (a phone's main camera held
            upright, about 62°).
        distance: camera-to-head distance in metres at arm's length.
        orbit_pitch_deg: amplitude of the pitch wobble during the orbit.
        shake_deg: hand-shake amplitude (look-at jitter and roll).
        exposure_target: metered median luminance of the subject (linear).
        read_noise, shot_noise: sensor noise in linear units (σ = read + shot·sqrt(x)).
        landmark_noise_px: σ of the provided landmarks at 180 px frame width (scales with
            width), as a detector would have.
        room_texture_size: wall texture resolution.
        capture: "orbit" or "still_camera" (CAPTURES).
        light_transport: the renderer of every frame (light_transport.py; rasterized by
            default, path_traced for a ground truth that a BRDF on a mesh cannot represent).
    """

    fov_y_deg: float = 62.0
    distance: float = 0.42
    orbit_pitch_deg: float = 8.0
    shake_deg: float = 0.6
    exposure_target: float = 0.2
    read_noise: float = 0.002
    shot_noise: float = 0.006
    landmark_noise_px: float = 0.8
    room_texture_size: int = 512
    capture: str = "orbit"
    light_transport: LightTransport = LightTransport()


def _smooth_noise(rng: np.random.Generator, n: int, knots: int) -> np.ndarray:
    grid = np.linspace(0.0, 1.0, knots)
    values = rng.standard_normal(knots)
    return np.interp(np.linspace(0.0, 1.0, n), grid, values)


def orbit_cameras(
    preset: ScalePreset, settings: PhoneScanSettings, rng: np.random.Generator
) -> list[PinholeCamera]:
    """Cameras of the neutral orbit then the expression segment, looking at the head."""
    n_orbit, n_expr = preset.neutral_frames, preset.expression_frames
    t = np.linspace(0.0, 1.0, n_orbit)
    yaw = np.radians(preset.orbit_yaw_deg) * np.sin(2.0 * np.pi * t)
    pitch = np.radians(5.0 + settings.orbit_pitch_deg * np.sin(4.0 * np.pi * t))
    te = np.linspace(0.0, 1.0, max(n_expr, 1))[:n_expr]
    yaw = np.concatenate([yaw, np.radians(8.0) * np.sin(2.0 * np.pi * te)])
    pitch = np.concatenate([pitch, np.radians(3.0) * np.ones(n_expr)])
    n = n_orbit + n_expr
    shake = np.radians(settings.shake_deg)
    jitter = np.stack([_smooth_noise(rng, n, max(n // 6, 2)) for _ in range(4)]) * shake
    distance = settings.distance * (1.0 + 0.03 * _smooth_noise(rng, n, max(n // 10, 2)))
    K = intrinsics_from_fov(settings.fov_y_deg, preset.phone_width, preset.phone_height, dtype=torch.float64)
    cams = []
    for i in range(n):
        direction = np.array(
            [np.sin(yaw[i]) * np.cos(pitch[i]), np.sin(pitch[i]), np.cos(yaw[i]) * np.cos(pitch[i])]
        )
        eye = HEAD_CENTRE + distance[i] * direction
        target = HEAD_CENTRE + distance[i] * np.array([jitter[0, i], jitter[1, i], 0.0])
        up = np.array([np.sin(jitter[2, i]), np.cos(jitter[2, i]), 0.0])
        cams.append(
            PinholeCamera.look_at(
                eye,
                target,
                up,
                float(K[0, 0]),
                float(K[1, 1]),
                float(K[0, 2]),
                float(K[1, 2]),
                preset.phone_width,
                preset.phone_height,
                dtype=torch.float64,
            )
        )
    return cams


def still_cameras(preset: ScalePreset, settings: PhoneScanSettings) -> list[PinholeCamera]:
    """One camera for every frame: in front of the head, 5° above it, on a stand."""
    n = preset.neutral_frames + preset.expression_frames
    K = intrinsics_from_fov(settings.fov_y_deg, preset.phone_width, preset.phone_height, dtype=torch.float64)
    pitch = np.radians(5.0)
    eye = HEAD_CENTRE + settings.distance * np.array([0.0, np.sin(pitch), np.cos(pitch)])
    cam = PinholeCamera.look_at(
        eye,
        HEAD_CENTRE,
        np.array([0.0, 1.0, 0.0]),
        float(K[0, 0]),
        float(K[1, 1]),
        float(K[0, 2]),
        float(K[1, 2]),
        preset.phone_width,
        preset.phone_height,
        dtype=torch.float64,
    )
    return [cam] * n


def talking_poses(count: int) -> list[Pose]:
    """A head turning both ways (±29° yaw, ±9° pitch, a little roll, each a whole number of
    periods, so the clip's mean neck rotation is about zero), talking (jaw bumps), smiling and
    raising the brows between still neutral spans, blinking, and looking at the lens (the eyes
    counter-rotate most of the neck's turn) with one gaze sweep away from it."""
    poses = []
    for t in np.linspace(0.0, 1.0, count, endpoint=False):
        expr = np.zeros(len(EXPRESSIONS))
        expr[0] = sum(0.6 * _bump(t, c, 0.02) for c in (0.12, 0.18, 0.46, 0.52, 0.80))
        expr[1] = 0.7 * _bump(t, 0.30, 0.04)
        expr[2] = 0.8 * _bump(t, 0.66, 0.03)
        expr[3] = _bump(t, 0.40, 0.01) + _bump(t, 0.90, 0.01)
        expr[4] = _bump(t, 0.40, 0.01)
        neck = np.array(
            [
                0.5 * np.sin(2.0 * np.pi * t),
                0.15 * np.sin(4.0 * np.pi * t + 0.5),
                0.05 * np.sin(2.0 * np.pi * t + 1.0),
            ]
        )
        sweep = 0.3 * np.sin(2.0 * np.pi * (t - 0.55) / 0.2) * (0.55 < t < 0.75)
        gaze_one = np.array([-0.8 * neck[0] + sweep, -0.8 * neck[1]])
        poses.append(Pose(np.clip(expr, 0.0, 1.0), np.stack([gaze_one, gaze_one]), neck))
    return poses


def _bump(t: np.ndarray, centre: float, width: float) -> np.ndarray:
    return np.exp(-0.5 * ((t - centre) / width) ** 2)


def expression_poses(n_orbit: int, n_expr: int) -> list[Pose]:
    """Neutral during the orbit; then jaw open, smile, brow raise, blinks, a gaze sweep and
    neck rotation, each peaking at its own time so every one appears in the segment."""
    poses = [Pose.neutral() for _ in range(n_orbit)]
    for t in np.linspace(0.0, 1.0, max(n_expr, 1))[:n_expr]:
        expr = np.zeros(len(EXPRESSIONS))
        expr[0] = 0.9 * _bump(t, 0.12, 0.06)
        expr[1] = 0.8 * _bump(t, 0.30, 0.06)
        expr[2] = 0.9 * _bump(t, 0.45, 0.05)
        expr[3] = _bump(t, 0.56, 0.02) + 0.9 * _bump(t, 0.92, 0.02)
        expr[4] = _bump(t, 0.56, 0.02)
        sweep = np.clip((t - 0.6) / 0.3, 0.0, 1.0)
        gaze_yaw = 0.35 * np.sin(2.0 * np.pi * sweep) * (0.6 < t < 0.9)
        gaze_pitch = 0.2 * _bump(t, 0.75, 0.04)
        gaze = np.array([[gaze_yaw, gaze_pitch], [gaze_yaw, gaze_pitch]])
        neck = np.array(
            [
                0.25 * np.sin(2.0 * np.pi * t),
                0.10 * np.sin(4.0 * np.pi * t),
                0.05 * np.sin(2.0 * np.pi * t + 1.0),
            ]
        )
        poses.append(Pose(np.clip(expr, 0.0, 1.0), gaze, neck))
    return poses


@dataclass
class PhoneFrame:
    """One rendered phone frame: linear rgb [H, W, 3] (exposed, before noise), alpha [H, W],
    camera, pose, 2D landmarks [L, 2] and their visibility [L]."""

    index: int
    segment: str
    rgb: np.ndarray
    alpha: np.ndarray
    camera: PinholeCamera
    pose: Pose
    landmarks: np.ndarray
    landmarks_visible: np.ndarray
    vertices: np.ndarray


def render_phone_scan(
    subject: Subject, env: np.ndarray, preset: ScalePreset, settings: PhoneScanSettings, seed: int
) -> Iterator[PhoneFrame]:
    """Yields the phone scan's frames in order (so callers can stream them to a video)."""
    rng = np.random.default_rng(seed * 4099 + 11)
    if settings.capture not in CAPTURES:
        raise ValueError(f"capture must be one of {CAPTURES}, got {settings.capture!r}")
    still = settings.capture == CAPTURE_STILL
    cams = still_cameras(preset, settings) if still else orbit_cameras(preset, settings, rng)
    poses = (
        talking_poses(len(cams))
        if still
        else expression_poses(preset.neutral_frames, preset.expression_frames)
    )
    renderer = FrameRenderer(subject.maps, env, preset, settings.light_transport)
    room = build_room(
        seed, settings.room_texture_size, brightness=np.median(env.reshape(-1, 3), axis=0) * 1.5
    )
    exposure = None
    lit = None
    for i, (cam, pose) in enumerate(zip(cams, poses)):
        neutral = i < preset.neutral_frames and not still
        if lit is None or not neutral:
            mesh, landmarks3d = subject.scene(pose)
            lit = renderer.light(mesh)
        result = renderer.render(lit, cam, room.radiance)
        if exposure is None:
            exposure = auto_exposure(result.rgb, result.alpha, settings.exposure_target)
        lm, vis = project_landmarks(lit.mesh, landmarks3d, cam)
        label = "" if still else ("neutral_orbit" if neutral else "expression")
        yield PhoneFrame(i, label, result.rgb * exposure, result.alpha, cam, pose, lm, vis, lit.mesh.vertices)


def sensor_noise(rgb: np.ndarray, settings: PhoneScanSettings, rng: np.random.Generator) -> np.ndarray:
    sigma = settings.read_noise + settings.shot_noise * np.sqrt(np.clip(rgb, 0.0, None))
    return np.clip(rgb + sigma * rng.standard_normal(rgb.shape), 0.0, 1.0)


def heldout_cameras(preset: ScalePreset) -> list[PinholeCamera]:
    """Evaluation views spread over ±35° yaw at 0.6 m, framing head and shoulders."""
    yaws = (
        np.radians(np.linspace(-35.0, 35.0, preset.heldout_views))
        if preset.heldout_views > 1
        else np.zeros(1)
    )
    K = intrinsics_from_fov(40.0, preset.studio_width, preset.studio_height, dtype=torch.float64)
    cams = []
    for yaw in yaws:
        eye = HEAD_CENTRE + 0.6 * np.array([np.sin(yaw), 0.05, np.cos(yaw)])
        cams.append(
            PinholeCamera.look_at(
                eye,
                HEAD_CENTRE - np.array([0.0, 0.03, 0.0]),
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


# Held-out expressions the phone scan never shows: the scan's segment has each expression alone,
# one after the other (expression_poses); these mix two or three at once (jaw_open, smile,
# brow_raise, blink_left, blink_right).
HELDOUT_EXPRESSIONS = (
    (0.6, 0.5, 0.0, 0.0, 0.0),
    (0.5, 0.0, 0.7, 0.0, 0.0),
    (0.0, 0.6, 0.6, 0.0, 0.0),
    (0.8, 0.3, 0.4, 0.0, 0.0),
    (0.3, 0.7, 0.0, 0.6, 0.0),
    (0.4, 0.0, 0.5, 0.0, 0.7),
)


def heldout_poses(count: int) -> list[Pose]:
    """Neutral first; then mixes of expressions the scan shows only one at a time
    (HELDOUT_EXPRESSIONS, cycled), each with its own head turn: yaw over ±20°, pitch ±8° and a
    little roll, beyond the scan's expression segment (±14° yaw, ±6° pitch); the gaze follows
    the turn half-way back toward the cameras."""
    poses = [Pose.neutral()]
    for k in range(1, count):
        phase = 2.0 * np.pi * (k - 1) / max(count - 1, 1)
        neck = np.radians([20.0 * np.sin(phase), 8.0 * np.cos(1.7 * phase), 4.0 * np.sin(0.5 * phase)])
        gaze = np.tile(-0.5 * neck[:2], (2, 1))
        expression = np.asarray(HELDOUT_EXPRESSIONS[(k - 1) % len(HELDOUT_EXPRESSIONS)], np.float64)
        poses.append(Pose(expression, gaze, neck))
    return poses[:count]


@dataclass
class HeldoutFrame:
    """One held-out image: view, frame, linear rgb, alpha, camera, pose, GT vertices, and the 2D
    landmarks [L, 2] with their visibility [L] (the capture provides perturbed copies, as a phone
    scan does)."""

    view: int
    frame: int
    rgb: np.ndarray
    alpha: np.ndarray
    camera: PinholeCamera
    pose: Pose
    vertices: np.ndarray
    landmarks: np.ndarray
    landmarks_visible: np.ndarray


def render_heldout(
    subject: Subject,
    env: np.ndarray,
    preset: ScalePreset,
    exposure_target: float,
    transport: LightTransport = LightTransport(),
) -> tuple[list[HeldoutFrame], float]:
    """All views × frames of one held-out environment, with the environment as background.
    Returns the frames and the exposure applied (a camera setting the capture records)."""
    renderer = FrameRenderer(subject.maps, env, preset, transport)
    background = lambda origin, dirs: sample_latlong(env, dirs)  # noqa: E731
    frames: list[HeldoutFrame] = []
    exposure = None
    for f, pose in enumerate(heldout_poses(preset.heldout_frames)):
        mesh, landmarks3d = subject.scene(pose)
        lit = renderer.light(mesh)
        for v, cam in enumerate(heldout_cameras(preset)):
            result = renderer.render(lit, cam, background)
            if exposure is None:
                exposure = auto_exposure(result.rgb, result.alpha, exposure_target)
            lm, vis = project_landmarks(lit.mesh, landmarks3d, cam)
            frames.append(
                HeldoutFrame(v, f, result.rgb * exposure, result.alpha, cam, pose, mesh.vertices, lm, vis)
            )
    return frames, float(exposure if exposure is not None else 1.0)


__all__ = [
    "CAPTURES",
    "CAPTURE_ORBIT",
    "CAPTURE_STILL",
    "still_cameras",
    "talking_poses",
    "PhoneScanSettings",
    "render_phone_scan",
    "render_heldout",
    "sensor_noise",
    "Room",
]
