"""The head+neck+shoulders template: topology, UVs, regions, landmarks (the pipeline's and the
synthetic world's).

The surface is a cylindrical grid (azimuth around the vertical axis × height), closed at the
crown and open below the shoulders. The UV seam runs down the back of the head, where hair
hides it. Head frame: metres, y up, z out of the face, x to the subject's left (image right in
a frontal view); origin near the head centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import PchipInterpolator

# Meridian profile: (v, height y, half-width rx, half-depth rz, forward offset zc), crown to
# shoulders. Values are an average adult head in metres.
_PROFILE_KEYS = np.array(
    [
        [0.00, 0.125, 0.000, 0.000, 0.000],
        [0.05, 0.121, 0.036, 0.044, 0.000],
        [0.15, 0.097, 0.066, 0.083, 0.000],
        [0.28, 0.052, 0.078, 0.096, 0.000],
        [0.40, 0.006, 0.079, 0.098, 0.002],
        [0.52, -0.040, 0.072, 0.095, 0.006],
        [0.62, -0.080, 0.060, 0.088, 0.010],
        [0.68, -0.106, 0.050, 0.076, 0.012],
        [0.73, -0.124, 0.052, 0.056, -0.004],
        [0.78, -0.140, 0.055, 0.052, -0.012],
        [0.88, -0.195, 0.060, 0.056, -0.015],
        [0.94, -0.235, 0.130, 0.080, -0.020],
        [1.00, -0.270, 0.190, 0.100, -0.020],
    ]
)

EYE_HEIGHT = 0.010
EYE_AZIMUTH = 0.34
MOUTH_HEIGHT = -0.058
NECK_PIVOT = np.array([0.0, -0.130, -0.010])

# Named surface anchors (azimuth rad, height m) of a 68-point iBUG-style layout; the iris
# centres (two more points) come from the eyeballs, not the skin.
_JAW = [(-1.15 + 2.3 * i / 16, -0.005 - 0.100 * np.sin(np.pi * i / 16) ** 0.8) for i in range(17)]
_BROWS = [(-0.62 + 0.11 * i, 0.030 + 0.006 * np.sin(np.pi * i / 4)) for i in range(5)] + [
    (0.18 + 0.11 * i, 0.030 + 0.006 * np.sin(np.pi * i / 4)) for i in range(5)
]
_NOSE = [(0.0, 0.010 - 0.012 * i) for i in range(4)] + [(-0.16 + 0.08 * i, -0.043) for i in range(5)]


def _eye_ring(azimuth: float) -> list[tuple[float, float]]:
    angles = np.linspace(0.0, 2.0 * np.pi, 6, endpoint=False)
    return [(azimuth - 0.11 * np.cos(a), EYE_HEIGHT + 0.0045 * np.sin(a)) for a in angles]


def _mouth() -> list[tuple[float, float]]:
    outer = np.linspace(0.0, 2.0 * np.pi, 12, endpoint=False)
    inner = np.linspace(0.0, 2.0 * np.pi, 8, endpoint=False)
    return [(-0.26 * np.cos(a), MOUTH_HEIGHT + 0.010 * np.sin(a)) for a in outer] + [
        (-0.17 * np.cos(a), MOUTH_HEIGHT + 0.003 * np.sin(a)) for a in inner
    ]


LANDMARK_ANCHORS: tuple[tuple[float, float], ...] = tuple(
    _JAW + _BROWS + _NOSE + _eye_ring(-EYE_AZIMUTH) + _eye_ring(EYE_AZIMUTH) + _mouth()
)
NUM_SKIN_LANDMARKS = len(LANDMARK_ANCHORS)
NUM_LANDMARKS = NUM_SKIN_LANDMARKS + 2


@dataclass(frozen=True)
class TemplateTopology:
    """Grid topology of the head surface.

    Fields:
        columns: vertices around (the seam column is duplicated for UV continuity).
        rows: vertices from crown to shoulders.
        faces: [F, 3] int64, counter-clockwise seen from outside.
        uv: [V, 2] float, u around (0.5 = front), v down (0 = crown).
        weld: [V] int64, canonical vertex of each vertex (seam duplicates and the crown
            pole map to one), used for smooth normals and mesh diffusion.
    """

    columns: int
    rows: int
    faces: np.ndarray
    uv: np.ndarray
    weld: np.ndarray

    @property
    def num_vertices(self) -> int:
        return self.uv.shape[0]

    @property
    def azimuth(self) -> np.ndarray:
        """[V] azimuth in radians, 0 at the front."""
        return 2.0 * np.pi * (self.uv[:, 0] - 0.5)

    @property
    def parameter_v(self) -> np.ndarray:
        return self.uv[:, 1]


def build_topology(columns: int, rows: int) -> TemplateTopology:
    """Grid of `rows` × (`columns` + 1) vertices; the extra column closes the seam."""
    u = np.linspace(0.0, 1.0, columns + 1)
    v = np.linspace(0.0, 1.0, rows)
    uu, vv = np.meshgrid(u, v)
    uv = np.stack([uu.ravel(), vv.ravel()], axis=1)
    width = columns + 1
    idx = np.arange(rows * width).reshape(rows, width)
    a, b = idx[:-1, :-1], idx[:-1, 1:]
    c, d = idx[1:, :-1], idx[1:, 1:]
    # Azimuth grows toward +x (the subject's left) and v grows downward, so (a, c, b) and
    # (b, c, d) are counter-clockwise seen from outside.
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    weld = idx.copy()
    weld[:, -1] = idx[:, 0]
    weld[0, :] = idx[0, 0]
    return TemplateTopology(columns, rows, faces.astype(np.int64), uv, weld.ravel().astype(np.int64))


def profile_at(v: np.ndarray) -> np.ndarray:
    """[N] → [N, 4] (y, rx, rz, zc) of the average meridian profile."""
    return PchipInterpolator(_PROFILE_KEYS[:, 0], _PROFILE_KEYS[:, 1:], axis=0)(v)


def surface_point(
    azimuth: np.ndarray, y: np.ndarray, rx: np.ndarray, rz: np.ndarray, zc: np.ndarray
) -> np.ndarray:
    """Point on an elliptic cross-section at the given azimuth: [N] each → [N, 3]."""
    radius = 1.0 / np.sqrt(
        (np.sin(azimuth) / np.maximum(rx, 1e-9)) ** 2 + (np.cos(azimuth) / np.maximum(rz, 1e-9)) ** 2
    )
    radius = np.where((rx < 1e-9) | (rz < 1e-9), 0.0, radius)
    return np.stack([radius * np.sin(azimuth), y, radius * np.cos(azimuth) + zc], axis=1)


def landmark_vertex_ids(topology: TemplateTopology, heights: np.ndarray) -> np.ndarray:
    """Nearest template vertex to each anchor in (azimuth, height): [NUM_SKIN_LANDMARKS].

    `heights` are the neutral vertex heights of the subject, so the anchors follow identity.
    """
    az = topology.azimuth
    ids = []
    for anchor_az, anchor_y in LANDMARK_ANCHORS:
        # 0.1 m per radian puts azimuth and height on comparable scales at the face.
        d2 = (0.1 * (az - anchor_az)) ** 2 + (heights - anchor_y) ** 2
        ids.append(int(np.argmin(d2)))
    return np.asarray(ids, dtype=np.int64)


@dataclass(frozen=True)
class EyeballTopology:
    """UV sphere for one eyeball, iris toward +z. uv: u around the optical axis, v from the
    pupil (0) to the back (1); faces [F, 3]; local unit positions [V, 3]."""

    unit_positions: np.ndarray
    faces: np.ndarray
    uv: np.ndarray


def build_eyeball(segments: int) -> EyeballTopology:
    rings = max(segments // 2, 4)
    polar = np.linspace(0.0, np.pi, rings + 1)
    around = np.linspace(0.0, 2.0 * np.pi, segments + 1)
    pp, aa = np.meshgrid(polar, around, indexing="ij")
    pos = np.stack([np.sin(pp) * np.cos(aa), np.sin(pp) * np.sin(aa), np.cos(pp)], -1).reshape(-1, 3)
    uv = np.stack([aa.ravel() / (2.0 * np.pi), pp.ravel() / np.pi], axis=1)
    width = segments + 1
    idx = np.arange((rings + 1) * width).reshape(rings + 1, width)
    a, b = idx[:-1, :-1], idx[:-1, 1:]
    c, d = idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    return EyeballTopology(pos, faces.astype(np.int64), uv)
