"""The face region of the template: skin in front of the ears, between chin and forehead.

Used wherever the pipeline needs "the face" on the template rather than in an image: coverage
and accuracy of the unwrapped albedo (T_mean), the light fit's face-region loss (URAvatar Eq. 10,
Sec. 3.3.1), evaluation. Defined from the template's own landmarks (uravatar-70 layout, iBUG-68
order: jaw contour 0–16 from ear to ear, brows 17–26), so it follows any template and identity:
the polygon of the jaw contour closed over the top by the brows raised by a forehead margin, in
cylindrical coordinates (azimuth about the vertical axis, height) of the head frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from matplotlib.path import Path as PolygonPath

JAW = slice(0, 17)
BROWS = slice(17, 27)
CHIN = 8


@dataclass(frozen=True)
class FaceRegionSettings:
    """Fields:
    forehead_fraction: the brows are raised by this fraction of the brow-to-chin height to
        close the region over the forehead; default 0.15 (stays below a typical hairline).
    front_limit_deg: vertices further than this azimuth from the face's front are never face
        (guards the polygon test against the azimuth wrap at the back); default 90.
    min_mask_fraction: a texel belongs to the face when the barycentric interpolation of
        the vertex mask is at least this; default 0.5.
    """

    forehead_fraction: float = 0.15
    front_limit_deg: float = 90.0
    min_mask_fraction: float = 0.5


def _cylindrical(points: np.ndarray) -> np.ndarray:
    """[..., 3] head-frame points → [..., 2] (azimuth about +y from +z, height y)."""
    return np.stack([np.arctan2(points[..., 0], points[..., 2]), points[..., 1]], axis=-1)


def face_polygon(landmarks: np.ndarray, settings: FaceRegionSettings | None = None) -> np.ndarray:
    """[27, 2] closed polygon (azimuth, height) of the face from skin landmarks [≥ 27, 3]."""
    settings = settings or FaceRegionSettings()
    coords = _cylindrical(np.asarray(landmarks, dtype=np.float64))
    jaw = coords[JAW]
    brows = coords[BROWS][::-1].copy()
    lift = settings.forehead_fraction * (brows[:, 1].mean() - coords[CHIN, 1])
    brows[:, 1] += lift
    return np.concatenate([jaw, brows])


def face_region_vertices(
    vertices: np.ndarray,
    landmarks: np.ndarray,
    skin: np.ndarray,
    settings: FaceRegionSettings | None = None,
) -> np.ndarray:
    """[V] bool: vertices of the face region.

    Args:
        vertices: [V, 3] head-frame vertices (the template's neutral shape).
        landmarks: [≥ 27, 3] skin landmarks in the uravatar-70 / iBUG-68 order.
        skin: [V] bool, vertices on skin faces of the head (not eyeballs).
        settings: polygon options.
    """
    settings = settings or FaceRegionSettings()
    coords = _cylindrical(np.asarray(vertices, dtype=np.float64))
    inside = PolygonPath(face_polygon(landmarks, settings)).contains_points(coords)
    front = np.abs(coords[:, 0]) <= np.radians(settings.front_limit_deg)
    return inside & front & np.asarray(skin, bool)


def skin_vertices(
    faces: np.ndarray, face_material: np.ndarray, num_vertices: int, num_head_vertices: int
) -> np.ndarray:
    """[V] bool: head vertices used by skin faces (face_material 0)."""
    mask = np.zeros(num_vertices, bool)
    mask[np.asarray(faces)[np.asarray(face_material) == 0].ravel()] = True
    mask[num_head_vertices:] = False
    return mask


def template_face_region(template, settings: FaceRegionSettings | None = None) -> np.ndarray:
    """[V] bool face-region vertices of a ``uravatar.geometry.head_template.HeadTemplate``."""
    skin = skin_vertices(
        template.faces, template.face_material, template.vertices.shape[0], template.num_head_vertices
    )
    return face_region_vertices(template.vertices, template.landmarks[:27], skin, settings)


def face_region_texels(
    texel_face: np.ndarray,
    texel_barycentrics: np.ndarray,
    faces: np.ndarray,
    vertex_mask: np.ndarray,
    settings: FaceRegionSettings | None = None,
) -> np.ndarray:
    """[S, S] bool face-region texels of a UV map.

    Args:
        texel_face: [S, S] template face of each texel, -1 where the atlas is empty.
        texel_barycentrics: [S, S, 3] barycentrics of each texel in its face.
        faces: [F, 3] template faces.
        vertex_mask: [V] bool from ``face_region_vertices``.
    """
    settings = settings or FaceRegionSettings()
    covered = texel_face >= 0
    corners = np.asarray(faces)[np.where(covered, texel_face, 0)]
    value = (np.asarray(vertex_mask, np.float64)[corners] * texel_barycentrics).sum(-1)
    return covered & (value >= settings.min_mask_fraction)
