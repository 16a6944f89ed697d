"""Small rigid-camera helpers of the head-pose stage: projection, inversion, similarity alignment,
undistortion, intrinsics matrices and rotation angles (OpenCV camera, x_cam = R x + t)."""

from __future__ import annotations

import cv2
import numpy as np


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle in degrees of Ra^T Rb ([..., 3, 3] each)."""
    rel = np.swapaxes(Ra, -1, -2) @ Rb
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def project(points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels [N, 2] of points [N, 3] under x_cam = R x + t."""
    cam = points @ R.T + t
    uv = cam @ K.T
    return uv[:, :2] / uv[:, 2:3]


def invert(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of x' = R x + t ([..., 3, 3], [..., 3])."""
    Rt = np.swapaxes(R, -1, -2)
    return Rt, -np.einsum("...ij,...j->...i", Rt, t)


def similarity(
    source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None
) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama: s, R, t minimising Σ w ‖s R source + t − target‖² ([N, 3] each)."""
    w = np.ones(len(source)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    mu_s, mu_t = w @ source, w @ target
    a, b = source - mu_s, target - mu_t
    cov = (b * w[:, None]).T @ a
    U, S, Vt = np.linalg.svd(cov)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    var = float(w @ (a * a).sum(1))
    s = float(np.trace(np.diag(S) @ D) / max(var, 1e-12))
    return s, R, mu_t - s * R @ mu_s


def undistort(points: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Pixels [..., 2] without lens distortion (OpenCV coefficient order), same K."""
    if dist is None or not np.any(dist):
        return points
    flat = points.reshape(-1, 1, 2).astype(np.float64)
    finite = np.isfinite(flat).all(axis=2)[:, 0]
    out = flat.copy()
    out[finite] = cv2.undistortPoints(flat[finite], K, dist, P=K)
    return out.reshape(points.shape)


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def centred_intrinsics(focal: float, width: int, height: int) -> np.ndarray:
    """Square pixels, principal point at the image centre (OpenCV pixel centres)."""
    return intrinsics_matrix(focal, focal, (width - 1) / 2.0, (height - 1) / 2.0)


def scaled_intrinsics(K: np.ndarray, factor: float) -> np.ndarray:
    """K of the image resized by `factor` (pixel edges scale: c' = (c + ½) f − ½)."""
    Ks = K.astype(np.float64).copy()
    Ks[0, 0] *= factor
    Ks[1, 1] *= factor
    Ks[0, 1] *= factor
    Ks[:2, 2] = (K[:2, 2] + 0.5) * factor - 0.5
    return Ks


def cropped_pixel(coordinate: float, start: float, scale: float) -> float:
    """A pixel coordinate (OpenCV centres) of a frame in the crop starting at ``start`` and
    resampled by ``scale`` (pixel edges scale: c' = (c + ½ − start) · scale − ½)."""
    return (coordinate + 0.5 - start) * scale - 0.5


def recorded_camera(capture: dict) -> tuple[tuple[float, float] | None, float | None]:
    """(principal point, long side) of the recorded picture in the frames' pixels, from
    capture.json's crop (box in source pixels, scale) and source size; (None, None) without a
    crop. The recorded picture's centre is where a phone's optical axis meets it."""
    crop, width, height = capture.get("crop"), capture.get("source_width"), capture.get("source_height")
    if not crop or not width or not height:
        return None, None
    x0, y0 = (float(v) for v in crop["box"][:2])
    scale = float(crop["scale"])
    centre = (cropped_pixel((width - 1) / 2.0, x0, scale), cropped_pixel((height - 1) / 2.0, y0, scale))
    return centre, max(float(width), float(height)) * scale


def recorded_camera_intrinsics(capture: dict, focal_factor: float) -> dict | None:
    """Starting pinhole intrinsics of the cropped frames for a camera with no provided ones: the
    principal point at the recorded picture's centre, f = ``focal_factor`` x its long side (in
    the frames' pixels), as capture.json's provided_intrinsics would be written; None when
    00_ingest did not crop or kept the whole picture (the frames' centre is then the picture's)."""
    centre, long_side = recorded_camera(capture)
    if centre is None or long_side is None:
        return None
    if list(capture["crop"]["box"]) == [0, 0, capture["source_width"], capture["source_height"]]:
        return None
    f = focal_factor * long_side
    return {
        "fx": f,
        "fy": f,
        "cx": centre[0],
        "cy": centre[1],
        "width": capture["width"],
        "height": capture["height"],
    }
