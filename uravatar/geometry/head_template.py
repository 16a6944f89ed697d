"""The pipeline's generic head template: the synthetic world's average head.

Tracking stages fit this template (like the mean of a morphable model) to any subject; it
holds no subject's ground truth. Its shape is the average identity of uravatar.headmodel.rig
(every identity multiplier at 1), its topology and UVs those of the template grid, and its
landmarks the uravatar-70 layout (68 skin points, then the left and right iris centres).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from uravatar.headmodel import topology as tpl
from uravatar.headmodel.rig import EYEBALL_RADIUS, HeadRig, Identity, Pose, build_rig, landmarks_3d, pose_rig


@dataclass(frozen=True)
class HeadTemplate:
    """vertices [V, 3] (head then both eyeballs, metres, head frame: y up, z out of the
    face), faces [F, 3], uv [V, 2], face_material [F] (0 skin, 1 eye), landmarks [70, 3],
    landmark_ids [68] skin landmark vertices, eye_centres [2, 3] (left = +x), eye_radius,
    num_head_vertices, rig (for skinning and expression deltas)."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    face_material: np.ndarray
    landmarks: np.ndarray
    landmark_ids: np.ndarray
    eye_centres: np.ndarray
    eye_radius: float
    num_head_vertices: int
    rig: HeadRig

    @property
    def size(self) -> float:
        """Head size in metres (bounding-box diagonal of the head above the neck), the unit of
        the tracking tolerances."""
        head = self.vertices[: self.num_head_vertices]
        head = head[head[:, 1] > tpl.NECK_PIVOT[1]]
        return float(np.linalg.norm(head.max(0) - head.min(0)))


def average_identity() -> Identity:
    return Identity(
        seed=0,
        head_scale=(1.0, 1.0, 1.0),
        jaw_width=1.0,
        nose_height=1.0,
        nose_length=1.0,
        brow=1.0,
        cheek=1.0,
        lips=1.0,
        chin=1.0,
        ear=1.0,
        eye_spacing=tpl.EYE_AZIMUTH,
        skin_tone=0.5,
        redness=0.5,
        freckles=0.0,
        hair_color=(0.1, 0.06, 0.03),
        iris_color=(0.1, 0.1, 0.1),
        shirt_color=(0.3, 0.3, 0.3),
        hairline=0.0,
        asymmetry_seed=0,
    )


@lru_cache(maxsize=4)
def head_template(columns: int, rows: int, eye_segments: int) -> HeadTemplate:
    """The template at a grid resolution (use the scale preset's template sizes)."""
    rig = build_rig(average_identity(), tpl.build_topology(columns, rows), tpl.build_eyeball(eye_segments))
    vertices, irises = pose_rig(rig, Pose.neutral())
    return HeadTemplate(
        vertices=vertices,
        faces=rig.faces,
        uv=rig.uv,
        face_material=rig.face_material,
        landmarks=landmarks_3d(rig, vertices, irises),
        landmark_ids=rig.landmark_ids,
        eye_centres=rig.eye_centres.copy(),
        eye_radius=EYEBALL_RADIUS,
        num_head_vertices=rig.num_head_vertices,
        rig=rig,
    )
