"""Reading a COLMAP model: registered frames, the shared camera, OpenCV intrinsics, sparse points."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap

from uravatar.capture.colmap_sfm.settings import COLMAP_PIXEL_OFFSET, DISTORTION, FrameSet


@dataclass
class RegisteredFrame:
    """One registered frame in COLMAP's frame: output index k, R [3, 3], t [3] world→camera."""

    k: int
    R: np.ndarray
    t: np.ndarray


def registered_frames(
    reconstruction: pycolmap.Reconstruction | None, frames: FrameSet
) -> list[RegisteredFrame]:
    """The registered frames, in k order."""
    if reconstruction is None:
        return []
    index = {name: k for k, name in enumerate(frames.names)}
    out = []
    for image_id in reconstruction.reg_image_ids():
        image = reconstruction.image(image_id)
        if image.name not in index:
            continue
        pose = image.cam_from_world()
        out.append(
            RegisteredFrame(
                index[image.name],
                np.asarray(pose.rotation.matrix(), np.float64),
                np.asarray(pose.translation, np.float64),
            )
        )
    return sorted(out, key=lambda f: f.k)


def shared_camera(reconstruction: pycolmap.Reconstruction) -> pycolmap.Camera:
    """The one camera all images share (CameraMode.SINGLE)."""
    cameras = list(reconstruction.cameras.values())
    if len(cameras) != 1:
        raise ValueError(f"expected one shared camera, the model has {len(cameras)}")
    return cameras[0]


def opencv_intrinsics(camera: pycolmap.Camera) -> tuple[np.ndarray, list[float]]:
    """K [3, 3] in OpenCV pixel coordinates (pixel centres at integers) and distortion in
    OpenCV order [k1, k2, p1, p2, k3] of a COLMAP camera (one of CAMERA_MODELS)."""
    K = np.asarray(camera.calibration_matrix(), np.float64).copy()
    K[0, 2] -= COLMAP_PIXEL_OFFSET
    K[1, 2] -= COLMAP_PIXEL_OFFSET
    return K, [float(v) for v in DISTORTION[camera.model.name](list(camera.params))]


def normalised_points(camera: pycolmap.Camera, points: np.ndarray) -> np.ndarray:
    """OpenCV pixel coordinates [..., 2] → undistorted normalised camera coordinates
    (NaN stays NaN)."""
    points = np.asarray(points, np.float64)
    flat = points.reshape(-1, 2)
    out = np.full_like(flat, np.nan)
    ok = np.isfinite(flat).all(axis=1)
    if ok.any():
        out[ok] = np.asarray(
            camera.cam_from_img(np.ascontiguousarray(flat[ok] + COLMAP_PIXEL_OFFSET)), np.float64
        )
    return out.reshape(points.shape)


def sparse_points(reconstruction: pycolmap.Reconstruction) -> np.ndarray:
    """[P, 3] the model's 3D points (COLMAP frame)."""
    xyz = [p.xyz for p in reconstruction.points3D.values()]
    return np.asarray(xyz, np.float64).reshape(-1, 3)
