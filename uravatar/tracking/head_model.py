"""The tracked head of a phone scan: template + position-map offsets, rigid eyeballs turned by
the measured gaze, shoulders posed by the measured neck rotation (linear blend skinning with
the template's neck weights, URAvatar Sec. 3.2.1), and per-frame refinements of the head pose.

Frames: vertices are built in the head frame (the template's: metres, y up, z out of the face)
and mapped to camera k by x_cam = R_k (exp(δω_k)(x − c) + c) + t_k + δt_k, with (R_k, t_k)
from 03_head_pose and c the head's centre, so a small δω turns the head in place.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from uravatar.geometry.head_template import HeadTemplate
from uravatar.headmodel import topology as tpl
from uravatar.model.skinning import axis_angle_to_matrix
from uravatar.tracking.position_maps import PositionMapGeometry, PositionMapSettings


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation ``[3, 3]`` taking unit vector a to unit vector b."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(np.dot(a, b))
    if c < -1 + 1e-9:
        return np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def gaze_rotations(gaze: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """``gaze [K, 2, 3]`` unit directions (head frame) → eyeball rotations ``[K, 2, 3, 3]``
    turning the template's forward (+z) eye onto them; invalid gaze keeps the eye forward."""
    forward = np.array([0.0, 0.0, 1.0])
    out = np.tile(np.eye(3), (*gaze.shape[:2], 1, 1))
    for k in range(gaze.shape[0]):
        for e in range(2):
            g = gaze[k, e]
            if (valid is None or valid[k, e]) and np.all(np.isfinite(g)) and np.linalg.norm(g) > 0.5:
                out[k, e] = rotation_between(forward, g)
    return out


def neck_to_head_frame(neck: np.ndarray) -> np.ndarray:
    """``neck [K, 3]`` axis-angle (head relative to shoulders) → ``[K, 3, 3]`` rotations that
    carry the shoulders into the head frame (the inverse of the neck rotation)."""
    import cv2

    return np.stack([cv2.Rodrigues(np.asarray(n, np.float64).reshape(3, 1))[0].T for n in neck])


class TrackedHead(nn.Module):
    """Per-frame guide-mesh vertices of one subject.

    Args:
        template: the generic head (topology, UVs, neck weights, eyeballs).
        head_R ``[K, 3, 3]``, head_t ``[K, 3]``: initial head → camera poses (03_head_pose).
        neck ``[K, 3]``: axis-angle of the head relative to the shoulders.
        gaze ``[K, 2, 3]``, gaze_valid ``[K, 2]``: eye directions in the head frame.
        settings: position-map sizes.
        code_index ``[K]``: the code row of each frame (views of one time share it); None is
            one code per frame.

    Parameters: ``geometry`` (identity map, expression decoder), ``codes [C, code_size]``,
    ``eye_offsets [2, 3]`` (identity), ``rotation_deltas [K, 3]``, ``translation_deltas [K, 3]``.
    """

    def __init__(
        self,
        template: HeadTemplate,
        head_R: np.ndarray,
        head_t: np.ndarray,
        neck: np.ndarray,
        gaze: np.ndarray,
        gaze_valid: np.ndarray,
        settings: PositionMapSettings,
        code_index: np.ndarray | None = None,
    ) -> None:
        super().__init__()
        count = head_R.shape[0]
        n_head = template.num_head_vertices
        self.num_head_vertices = n_head
        f32 = dict(dtype=torch.float32)
        self.register_buffer("template_vertices", torch.as_tensor(template.vertices, **f32), persistent=False)
        self.register_buffer("eye_centres", torch.as_tensor(template.eye_centres, **f32), persistent=False)
        self.register_buffer(
            "head_weight", torch.as_tensor(template.rig.head_weight, **f32), persistent=False
        )
        self.register_buffer("pivot", torch.as_tensor(tpl.NECK_PIVOT, **f32), persistent=False)
        head = template.vertices[:n_head]
        self.register_buffer(
            "centre", torch.as_tensor(head[head[:, 1] > tpl.NECK_PIVOT[1]].mean(0), **f32), persistent=False
        )
        self.register_buffer("base_R", torch.as_tensor(head_R, **f32), persistent=False)
        self.register_buffer("base_t", torch.as_tensor(head_t, **f32), persistent=False)
        self.register_buffer("shoulder_R", torch.as_tensor(neck_to_head_frame(neck), **f32), persistent=False)
        self.register_buffer(
            "gaze_R", torch.as_tensor(gaze_rotations(gaze, gaze_valid), **f32), persistent=False
        )
        self.register_buffer(
            "landmark_ids", torch.as_tensor(template.landmark_ids, dtype=torch.long), persistent=False
        )
        eye_count = (template.vertices.shape[0] - n_head) // 2
        self.eye_vertex_count = eye_count
        self.geometry = PositionMapGeometry(template.uv[:n_head], template.rig.topology.weld, settings)
        rows = np.arange(count) if code_index is None else np.asarray(code_index, np.int64)
        self.register_buffer("code_index", torch.as_tensor(rows), persistent=False)
        self.codes = nn.Parameter(torch.zeros(int(rows.max()) + 1 if rows.size else 0, settings.code_size))
        self.eye_offsets = nn.Parameter(torch.zeros(2, 3))
        self.rotation_deltas = nn.Parameter(torch.zeros(count, 3))
        self.translation_deltas = nn.Parameter(torch.zeros(count, 3))
        self.eye_radius = float(template.eye_radius)

    @property
    def count(self) -> int:
        return int(self.code_index.shape[0])

    def head_frame(self, frames: Tensor, with_expression: bool = True) -> tuple[Tensor, Tensor]:
        """Vertices ``[B, V, 3]`` and iris centres ``[B, 2, 3]`` of ``frames [B]`` in the head frame."""
        n_head = self.num_head_vertices
        offsets = self.geometry(self.codes[self.code_index[frames]], with_expression)
        head = self.template_vertices[:n_head] + offsets
        # Neck LBS: the head bone is the frame itself; the shoulders turn by the inverse neck.
        shoulders = (head - self.pivot) @ self.shoulder_R[frames].transpose(1, 2) + self.pivot
        w = self.head_weight[None, :, None]
        head = w * head + (1 - w) * shoulders

        eyes, irises = [], []
        for e in range(2):
            lo = n_head + e * self.eye_vertex_count
            local = self.template_vertices[lo : lo + self.eye_vertex_count] - self.eye_centres[e]
            centre = self.eye_centres[e] + self.eye_offsets[e]
            rot = self.gaze_R[frames, e]
            eyes.append(centre + local @ rot.transpose(1, 2))
            irises.append(centre + self.eye_radius * rot[:, :, 2])
        return torch.cat([head, *eyes], dim=1), torch.stack(irises, dim=1)

    def poses(self, frames: Tensor) -> tuple[Tensor, Tensor]:
        """Refined head → camera ``R [B, 3, 3]``, ``t [B, 3]``: x_cam = R x + t."""
        delta = axis_angle_to_matrix(self.rotation_deltas[frames])
        R = self.base_R[frames] @ delta
        t = (
            self.base_t[frames]
            + self.translation_deltas[frames]
            + (self.base_R[frames] @ (self.centre - delta @ self.centre)[..., None])[..., 0]
        )
        return R, t

    def camera_frame(self, frames: Tensor, with_expression: bool = True) -> tuple[Tensor, Tensor]:
        """Vertices ``[B, V, 3]`` and landmarks ``[B, 70, 3]`` in each frame's camera frame."""
        vertices, irises = self.head_frame(frames, with_expression)
        R, t = self.poses(frames)
        vertices = vertices @ R.transpose(1, 2) + t[:, None]
        irises = irises @ R.transpose(1, 2) + t[:, None]
        landmarks = torch.cat([vertices[:, self.landmark_ids], irises], dim=1)
        return vertices, landmarks
