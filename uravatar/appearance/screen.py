"""Per-frame screen-space geometry of the tracked mesh: which surface point every pixel sees.

Inputs follow the mesh-tracking contract: head-frame vertices, head → camera rotation and
translation (x_cam = R x_head + t, metres, OpenCV axes) and intrinsics. Everything here is
expressed in the head frame, so normals are directly the arguments of head-frame SH lighting.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from uravatar.geometry.camera import PinholeCamera
from uravatar.geometry.rasterizer import rasterize


def camera_from_pose(
    head_R: np.ndarray, head_t: np.ndarray, K: np.ndarray, width: int, height: int
) -> PinholeCamera:
    """PinholeCamera (float64) whose "world" is the head frame: R [3, 3], t [3], K [3, 3]."""
    as_t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64))  # noqa: E731
    return PinholeCamera(
        K=as_t(K), R=as_t(head_R), t=as_t(head_t).reshape(3), width=int(width), height=int(height)
    )


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, weld: np.ndarray | None = None) -> np.ndarray:
    """[V, 3] area-weighted unit vertex normals; ``weld [V]`` (canonical vertex ids) averages them
    across UV seams and poles so seams do not show in shading."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    ids = np.arange(v.shape[0]) if weld is None else np.asarray(weld, dtype=np.int64)
    face_normals = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    acc = np.zeros_like(v)
    for k in range(3):
        np.add.at(acc, ids[f[:, k]], face_normals)
    acc = acc[ids]
    return acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-20)


@dataclass
class ScreenGeometry:
    """What one frame's pixels see of the tracked mesh (all numpy, head frame).

    Fields:
        triangle: [H, W] int64 face index, -1 on background.
        barycentrics: [H, W, 3] perspective-correct barycentrics (0 on background).
        depth: [H, W] camera depth in metres (+inf on background).
        position: [H, W, 3] surface point.
        normal: [H, W, 3] unit interpolated normal, turned toward the viewer at silhouettes.
        view_cos: [H, W] n · v (cosine between normal and the direction to the camera), 0 on
            background.
        silhouette_distance: [H, W] distance in pixels to the nearest pixel outside the
            foreground (mesh coverage ∧ person mask); 0 on background.
        foreground: [H, W] bool, mesh coverage ∧ person mask.
    """

    triangle: np.ndarray
    barycentrics: np.ndarray
    depth: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    view_cos: np.ndarray
    silhouette_distance: np.ndarray
    foreground: np.ndarray


def screen_geometry(
    vertices: np.ndarray,
    faces: np.ndarray,
    camera: PinholeCamera,
    normals: np.ndarray | None = None,
    mask: np.ndarray | None = None,
) -> ScreenGeometry:
    """Rasterizes one frame's mesh and interpolates its geometry at every pixel.

    Args:
        vertices: [V, 3] head-frame vertices of the frame.
        faces: [F, 3] template faces.
        camera: head → camera (``camera_from_pose``).
        normals: [V, 3] vertex normals (default ``vertex_normals`` without weld).
        mask: [H, W] person mask (0/1); default all foreground.
    """
    verts = torch.as_tensor(np.asarray(vertices, dtype=np.float64))
    faces_t = torch.as_tensor(np.asarray(faces, dtype=np.int64))
    normals = vertex_normals(vertices, faces) if normals is None else np.asarray(normals, np.float64)
    with torch.no_grad():
        frag = rasterize(verts, faces_t, camera.to(torch.float64))
    triangle = frag.triangle_id.numpy()
    bary = frag.barycentrics.numpy()
    covered = triangle >= 0
    corners = np.asarray(faces)[np.where(covered, triangle, 0)]  # [H, W, 3]
    position = np.einsum("hwk,hwkc->hwc", bary, np.asarray(vertices, np.float64)[corners])
    normal = np.einsum("hwk,hwkc->hwc", bary, normals[corners])
    centre = camera.center.numpy()
    view = centre - position
    view /= np.maximum(np.linalg.norm(view, axis=-1, keepdims=True), 1e-20)
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-20)
    facing = (normal * view).sum(-1, keepdims=True)
    # Interpolated normals can face away at silhouettes; reflect them toward the viewer.
    normal = np.where(facing < 0, normal - 2.0 * facing * view, normal)
    view_cos = np.where(covered, np.clip((normal * view).sum(-1), 0.0, 1.0), 0.0)
    foreground = covered if mask is None else covered & (np.asarray(mask) > 0.5)
    distance = cv2.distanceTransform(foreground.astype(np.uint8), cv2.DIST_L2, 3)
    zero3 = np.zeros_like(position)
    return ScreenGeometry(
        triangle=triangle,
        barycentrics=bary,
        depth=frag.depth.numpy(),
        position=np.where(covered[..., None], position, zero3),
        normal=np.where(covered[..., None], normal, zero3),
        view_cos=view_cos,
        silhouette_distance=distance.astype(np.float64),
        foreground=foreground,
    )


def frame_geometries(
    vertices: np.ndarray,
    faces: np.ndarray,
    head_R: np.ndarray,
    head_t: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    masks: np.ndarray | None = None,
    weld: np.ndarray | None = None,
) -> list[ScreenGeometry]:
    """``screen_geometry`` of every tracked frame (rasterize once, share between stages).

    Args:
        vertices: [K, V, 3] head-frame vertices; faces: [F, 3].
        head_R: [K, 3, 3], head_t: [K, 3] head → camera; K: [K, 3, 3] intrinsics.
        width, height: frame size.
        masks: [K, H, W] person masks (0/1 or 0/255), or None.
        weld: [V] canonical vertex ids for seam-free normals.
    """
    masks = None if masks is None else np.asarray(masks, np.float64)
    if masks is not None and masks.max() > 1.0:
        masks = masks / 255.0
    out = []
    for k in range(len(vertices)):
        cam = camera_from_pose(head_R[k], head_t[k], K[k], width, height)
        normals = vertex_normals(vertices[k], faces, weld)
        out.append(screen_geometry(vertices[k], faces, cam, normals, None if masks is None else masks[k]))
    return out
