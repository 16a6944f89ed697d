"""The world pose of every camera of a phone capture: COLMAP's where registered, the head in
static-head frames, elsewhere the rotation found by aligning the room behind the person with the
nearest posed frame (``align_rotation``), or the camera held there where that fails."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from uravatar.capture.capture_mode import MODE_STILL_CAMERA
from uravatar.capture.head_pose_inputs import HeadPoseInputs
from uravatar.capture.head_pose_settings import (
    FRAME_NAME,
    SOURCE_INTERPOLATED,
    SOURCE_PNP,
    WORLD_BACKGROUND,
    WORLD_COLMAP,
    WORLD_FIXED,
    WORLD_HELD,
    WORLD_STATIC_HEAD,
    BackgroundSettings,
)
from uravatar.capture.pose_geometry import invert, rotation_angle_deg, scaled_intrinsics
from uravatar.capture.pose_smoothing import PoseTrack
from uravatar.io.images import read_png


def _background_mask(
    masks_dir: Path | None, k: int, width: int, height: int, settings: BackgroundSettings
) -> np.ndarray:
    """bool [H, W], True where the room may be seen (outside the dilated person mask)."""
    path = None if masks_dir is None else masks_dir / FRAME_NAME.format(k=k)
    if path is None or not path.is_file():
        return np.ones((height, width), bool)
    person = read_png(path)
    person = person[..., 0] if person.ndim == 3 else person
    radius = max(1, int(round(settings.mask_dilation * min(width, height))))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    return cv2.dilate((person > 127).astype(np.uint8), kernel) == 0


def _grey(path: Path) -> np.ndarray:
    rgb = read_png(path)
    grey = cv2.cvtColor(rgb[..., :3], cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
    return grey.astype(np.float32) / 255.0


@dataclass
class _Pyramid:
    images: list[np.ndarray]
    masks: list[np.ndarray]


def _pyramid(image: np.ndarray, mask: np.ndarray, settings: BackgroundSettings) -> _Pyramid:
    images = [cv2.GaussianBlur(image, (0, 0), settings.blur_px)]
    masks = [mask]
    for _ in range(settings.levels - 1):
        images.append(cv2.pyrDown(images[-1]))
        h, w = images[-1].shape
        # a coarse pixel is background only if its whole footprint is
        masks.append(cv2.resize(masks[-1].astype(np.uint8), (w, h), interpolation=cv2.INTER_AREA) >= 1)
    return _Pyramid(images, masks)


def align_rotation(
    reference: _Pyramid, target: _Pyramid, K: np.ndarray, R0: np.ndarray, settings: BackgroundSettings
) -> tuple[np.ndarray, int, float]:
    """Rotation R (reference camera → target camera, x_t ~ K R K⁻¹ x_r) aligning the target's
    background to the reference's, from the initial R0. Returns R, the overlapping pixel count
    and the photometric RMS at the finest level."""
    R = R0.copy()
    count, rms = 0, float("inf")
    for level in reversed(range(settings.levels)):
        Ks = scaled_intrinsics(K, 0.5**level)
        I0, I1 = reference.images[level], target.images[level]
        gx = cv2.Sobel(I1, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        gy = cv2.Sobel(I1, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        g0 = (
            np.hypot(cv2.Sobel(I0, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(I0, cv2.CV_32F, 0, 1, ksize=3)) / 8.0
        )
        ys, xs = np.nonzero(reference.masks[level] & (g0 > settings.min_gradient))
        if len(xs) < 10:
            continue
        rays = np.stack([xs, ys, np.ones(len(xs))], 1) @ np.linalg.inv(Ks).T
        i0 = I0[ys, xs]
        h, w = I1.shape
        for _ in range(settings.iterations):
            X = rays @ R.T
            z = X[:, 2]
            u = Ks[0, 0] * X[:, 0] / z + Ks[0, 2]
            v = Ks[1, 1] * X[:, 1] / z + Ks[1, 2]
            inside = (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
            ok = inside.copy()
            ok[inside] = target.masks[level][np.round(v[inside]).astype(int), np.round(u[inside]).astype(int)]
            if ok.sum() < 10:
                break
            mx, my = u[ok].astype(np.float32)[:, None], v[ok].astype(np.float32)[:, None]
            r = cv2.remap(I1, mx, my, cv2.INTER_LINEAR).ravel() - i0[ok]
            ex = cv2.remap(gx, mx, my, cv2.INTER_LINEAR).ravel()
            ey = cv2.remap(gy, mx, my, cv2.INTER_LINEAR).ravel()
            Xo, zo = X[ok], z[ok]
            # d(intensity)/d(camera point), then a left perturbation R ← exp([δ]×) R moves
            # X by δ × X, so d r / d δ = X × (d intensity / d X).
            dI = np.stack(
                [
                    ex * Ks[0, 0] / zo,
                    ey * Ks[1, 1] / zo,
                    -(ex * Ks[0, 0] * Xo[:, 0] + ey * Ks[1, 1] * Xo[:, 1]) / zo**2,
                ],
                1,
            )
            J = np.cross(Xo, dI)
            wts = np.where(np.abs(r) <= settings.huber, 1.0, settings.huber / np.maximum(np.abs(r), 1e-12))
            H = (J * wts[:, None]).T @ J + 1e-9 * np.eye(3)
            step = -np.linalg.solve(H, (J * wts[:, None]).T @ r)
            R = Rotation.from_rotvec(step).as_matrix() @ R
            count, rms = int(ok.sum()), float(np.sqrt(np.mean(r**2)))
            if np.linalg.norm(step) < 1e-6:
                break
    return R, count, rms


def _posed_frames(
    inputs: HeadPoseInputs, track: PoseTrack
) -> tuple[dict[int, tuple[np.ndarray, np.ndarray]], np.ndarray, np.ndarray, np.ndarray]:
    """The frames whose world → camera is known before any alignment (COLMAP's, the static
    head's PnP, else the first tracked frame as the rest pose): (those poses, R [K, 3, 3] and
    t [K, 3] with them filled in, the source [K])."""
    count = inputs.count
    world: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    source = np.full(count, WORLD_HELD, dtype=object)
    for k in range(count):
        if k in inputs.colmap:
            world[k] = (inputs.colmap[k]["R"], inputs.colmap[k]["t"])
            source[k] = WORLD_COLMAP
        elif inputs.static[k] and track.source[k] == SOURCE_PNP:
            world[k] = (track.R[k], track.t[k])
            source[k] = WORLD_STATIC_HEAD
    R = np.tile(np.eye(3), (count, 1, 1))
    t = np.zeros((count, 3))
    for k, (Rk, tk) in world.items():
        R[k], t[k] = Rk, tk
    if not world and track.valid.any():
        # No static head and no COLMAP: the head's pose in the first tracked frame is the rest
        # pose (the world), and the neck is measured from there.
        first = (
            int(np.flatnonzero(track.source == SOURCE_PNP)[0])
            if (track.source == SOURCE_PNP).any()
            else int(np.flatnonzero(track.valid)[0])
        )
        world[first] = (track.R[first], track.t[first])
        source[first] = WORLD_STATIC_HEAD
        R[first], t[first] = world[first]
    return world, R, t, source


def world_cameras(
    inputs: HeadPoseInputs, track: PoseTrack, K: np.ndarray, settings: BackgroundSettings
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World → camera of every frame (module docstring, step 6), in the head frame of the
    static segment. Returns R [K, 3, 3], t [K, 3] and the source [K] (WORLD_*)."""
    count = inputs.count
    if inputs.capture_mode == MODE_STILL_CAMERA and not inputs.static.any():
        return (*fixed_world(track), np.full(count, WORLD_FIXED, dtype=object))
    world, R, t, source = _posed_frames(inputs, track)
    posed = np.array(sorted(world), int)
    if len(posed) == 0:
        return R, t, source
    usable = settings.enabled and inputs.frames_dir is not None and inputs.frames_dir.is_dir()
    pyramids: dict[int, _Pyramid] = {}

    def pyramid(k: int) -> _Pyramid:
        if k not in pyramids:
            image = _grey(inputs.frames_dir / FRAME_NAME.format(k=k))
            pyramids[k] = _pyramid(
                image, _background_mask(inputs.masks_dir, k, inputs.width, inputs.height, settings), settings
            )
        return pyramids[k]

    area = inputs.width * inputs.height / (180.0 * 320.0)
    relative: dict[int, np.ndarray] = {}  # solved frame -> rotation from its reference
    unposed = [k for k in range(count) if k not in world]
    refs = {
        k: int(posed[np.argmin(np.abs(inputs.timestamps[posed] - inputs.timestamps[k]))]) for k in unposed
    }
    # nearest to their reference first, so each starts from an already solved neighbour
    for k in sorted(unposed, key=lambda j: abs(inputs.timestamps[j] - inputs.timestamps[refs[j]])):
        ref = refs[k]
        Rw, tw = world[ref]
        centre = invert(Rw, tw)[1]
        located = None
        if usable:
            solved = [j for j in relative if refs[j] == ref]
            init = (
                relative[min(solved, key=lambda j: abs(inputs.timestamps[j] - inputs.timestamps[k]))]
                if solved
                else np.eye(3)
            )
            Rrel, pixels, rms = align_rotation(pyramid(ref), pyramid(k), K, init, settings)
            if (
                pixels >= settings.min_pixels * area
                and rms <= settings.max_rms
                and rotation_angle_deg(Rrel, np.eye(3)) <= settings.max_rotation_deg
            ):
                located = Rrel
        if located is not None:
            relative[k] = located
            R[k] = located @ Rw
            source[k] = WORLD_BACKGROUND
        else:
            R[k] = Rw
            source[k] = WORLD_HELD
        t[k] = -R[k] @ centre  # camera centre held at the reference's
    return R, t, source


def fixed_world(track: PoseTrack) -> tuple[np.ndarray, np.ndarray]:
    """World → camera of a still camera: the same for every frame, the head's rest pose (the
    chordal mean of the measured head rotations, projected onto SO(3), and the median
    translation), so the neck is the head's rotation away from where it mostly faces."""
    use = (
        track.valid & (track.source != SOURCE_INTERPOLATED)
        if (track.source != SOURCE_INTERPOLATED).any()
        else track.valid
    )
    U, _, Vt = np.linalg.svd(track.R[use].mean(0))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    t = np.median(track.t[use], axis=0)
    count = len(track.R)
    return np.tile(R, (count, 1, 1)), np.tile(t, (count, 1))
