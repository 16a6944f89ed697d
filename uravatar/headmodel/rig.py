"""The parametric head model: identity parameters, the expression rig, gaze and neck skinning.

A head is the template grid (``uravatar.headmodel.topology``) displaced by facial features
(nose, brows, sockets, lips, chin, ears) whose sizes an ``Identity`` sets, two explicit
eyeballs, linear expression deltas (smile, brow raise, blinks), a jaw rotation, and two-bone
linear blend skinning for the neck. The pipeline's generic template is its average identity
(``uravatar.geometry.head_template``); the synthetic world draws seeded identities of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uravatar.headmodel import topology as tpl

EYEBALL_RADIUS = 0.0120
# How far the eyeball's front sits behind the undented skin: the socket dent reveals it.
EYEBALL_RECESS = 0.004
SOCKET_DEPTH = 0.014
SOCKET_SIGMA = (0.012, 0.0065)  # metres across, metres up
# A closed lid bulges this far beyond the undented skin so it covers the eyeball.
LID_BULGE = 0.003
JAW_PIVOT = np.array([0.0, -0.012, -0.022])
JAW_MAX_ANGLE = 0.24  # radians at jaw_open = 1
EXPRESSIONS = ("jaw_open", "smile", "brow_raise", "blink_left", "blink_right")
# Neck skinning: the head bone's weight ramps from 0 to 1 between these heights.
NECK_BLEND = (-0.200, -0.125)


@dataclass(frozen=True)
class Identity:
    """Seeded identity parameters; every multiplier is 1 for the average head.

    Fields: head_scale (x, y, z), jaw_width, nose_height, nose_length, brow, cheek, lips,
    chin, ear, eye_spacing (radians of azimuth), skin_tone (0 light .. 1 dark), redness,
    freckles (density 0..1), hair_color and iris_color and shirt_color (linear RGB),
    hairline (metres of shift), asymmetry_seed (seeds the low-frequency shape noise).
    """

    seed: int
    head_scale: tuple[float, float, float]
    jaw_width: float
    nose_height: float
    nose_length: float
    brow: float
    cheek: float
    lips: float
    chin: float
    ear: float
    eye_spacing: float
    skin_tone: float
    redness: float
    freckles: float
    hair_color: tuple[float, float, float]
    iris_color: tuple[float, float, float]
    shirt_color: tuple[float, float, float]
    hairline: float
    asymmetry_seed: int


@dataclass(frozen=True)
class Pose:
    """One frame's animation state.

    Fields: expression [5] in [0, 1] in the order of EXPRESSIONS; gaze [2, 2] per eye
    (left, right) yaw and pitch in radians (positive yaw toward the subject's left, positive
    pitch up); neck [3] yaw, pitch, roll in radians of the head about the neck pivot.
    """

    expression: np.ndarray
    gaze: np.ndarray
    neck: np.ndarray

    @staticmethod
    def neutral() -> "Pose":
        return Pose(np.zeros(len(EXPRESSIONS)), np.zeros((2, 2)), np.zeros(3))

    def as_row(self) -> dict[str, float]:
        row = {name: float(v) for name, v in zip(EXPRESSIONS, self.expression)}
        for e, eye in enumerate(("left", "right")):
            row[f"gaze_{eye}_yaw"] = float(self.gaze[e, 0])
            row[f"gaze_{eye}_pitch"] = float(self.gaze[e, 1])
        row.update(
            neck_yaw=float(self.neck[0]), neck_pitch=float(self.neck[1]), neck_roll=float(self.neck[2])
        )
        return row


@dataclass(frozen=True)
class HeadRig:
    """A subject's neutral geometry and rig.

    Fields:
        topology: the template grid; eyeball: the eyeball sphere topology.
        neutral: [V, 3] neutral head vertices (head frame, metres).
        outward: [V, 3] horizontal outward directions used for displacements.
        expression_deltas: [E, V, 3] linear deltas (jaw_open's entry holds only the mouth
            cavity; its rotation is applied separately with jaw_weight).
        jaw_weight: [V]; head_weight: [V] neck skinning weight of the head bone.
        eye_centres: [2, 3] (left = +x, right = -x).
        landmark_ids: [NUM_SKIN_LANDMARKS] head vertex of each skin landmark.
    """

    identity: Identity
    topology: tpl.TemplateTopology
    eyeball: tpl.EyeballTopology
    neutral: np.ndarray
    outward: np.ndarray
    expression_deltas: np.ndarray
    jaw_weight: np.ndarray
    head_weight: np.ndarray
    eye_centres: np.ndarray
    landmark_ids: np.ndarray

    @property
    def num_head_vertices(self) -> int:
        return self.neutral.shape[0]

    @property
    def faces(self) -> np.ndarray:
        """[F, 3] faces of head, left eye, right eye (in that vertex order)."""
        n_head, n_eye = self.num_head_vertices, self.eyeball.unit_positions.shape[0]
        return np.concatenate(
            [self.topology.faces, self.eyeball.faces + n_head, self.eyeball.faces + n_head + n_eye]
        )

    @property
    def face_material(self) -> np.ndarray:
        """[F] 0 for skin/hair/clothes, 1 for eyeballs."""
        n_eye_faces = 2 * self.eyeball.faces.shape[0]
        return np.concatenate(
            [np.zeros(self.topology.faces.shape[0], np.int64), np.ones(n_eye_faces, np.int64)]
        )

    @property
    def uv(self) -> np.ndarray:
        return np.concatenate([self.topology.uv, self.eyeball.uv, self.eyeball.uv]).astype(np.float32)

    @property
    def weld(self) -> np.ndarray:
        """[V_total] canonical vertex ids (eyeballs weld their own seams and poles)."""
        n_head = self.num_head_vertices
        eye_weld = _sphere_weld(self.eyeball)
        n_eye = eye_weld.shape[0]
        return np.concatenate([self.topology.weld, eye_weld + n_head, eye_weld + n_head + n_eye])


def _sphere_weld(eyeball: tpl.EyeballTopology) -> np.ndarray:
    pos = np.round(eyeball.unit_positions, 6)
    _, first, inverse = np.unique(pos, axis=0, return_index=True, return_inverse=True)
    return first[inverse.ravel()].astype(np.int64)


def _gauss(x: np.ndarray, mu: float, sigma: float) -> np.ndarray:
    return np.exp(-0.5 * ((x - mu) / sigma) ** 2)


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _rotation_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rotation_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def neck_rotation(neck: np.ndarray) -> np.ndarray:
    """[3] yaw, pitch, roll → [3, 3]. Positive pitch tilts the face up (about -x)."""
    return _rotation_y(neck[0]) @ _rotation_x(-neck[1]) @ _rotation_z(neck[2])


def _base_surface(identity: Identity, topology: tpl.TemplateTopology) -> tuple[np.ndarray, np.ndarray]:
    v = topology.parameter_v
    prof = tpl.profile_at(v)
    sx, sy, sz = identity.head_scale
    y, rx, rz, zc = prof[:, 0] * sy, prof[:, 1] * sx, prof[:, 2] * sz, prof[:, 3]
    rx = rx * (1.0 + (identity.jaw_width - 1.0) * _gauss(v, 0.64, 0.06))
    base = tpl.surface_point(topology.azimuth, y, rx, rz, zc)
    az = topology.azimuth
    outward = np.stack([np.sin(az), np.zeros_like(az), np.cos(az)], axis=1)
    return base, outward


def _socket_field(az: np.ndarray, y: np.ndarray, eye_azimuth: float) -> np.ndarray:
    across = (az - eye_azimuth) * 0.09  # radians → metres at the eye's radius
    return _gauss(across, 0.0, SOCKET_SIGMA[0]) * _gauss(y, tpl.EYE_HEIGHT, SOCKET_SIGMA[1])


def _feature_displacement(
    identity: Identity, az: np.ndarray, y: np.ndarray, include_sockets: bool
) -> np.ndarray:
    """Outward displacement [V] in metres from the facial features."""
    i = identity
    front = _smoothstep(1.5, 1.1, np.abs(az))
    nose_tip_y = -0.034 * i.nose_length
    d = 0.010 * i.nose_height * _gauss(y, -0.004, 0.016) * _gauss(az, 0.0, 0.055)
    d += 0.018 * i.nose_height * _gauss(y, nose_tip_y, 0.010) * _gauss(az, 0.0, 0.10)
    d += 0.005 * (_gauss(az, -0.15, 0.05) + _gauss(az, 0.15, 0.05)) * _gauss(y, nose_tip_y - 0.006, 0.007)
    d += 0.005 * i.brow * _gauss(y, 0.028, 0.010) * _gauss(az, 0.0, 0.55)
    d += 0.006 * i.cheek * _gauss(y, -0.018, 0.014) * _gauss(np.abs(az), 0.62, 0.14)
    d += 0.005 * i.lips * _gauss(y, tpl.MOUTH_HEIGHT + 0.007, 0.005) * _gauss(az, 0.0, 0.22)
    d += 0.006 * i.lips * _gauss(y, tpl.MOUTH_HEIGHT - 0.008, 0.005) * _gauss(az, 0.0, 0.20)
    d -= 0.003 * _gauss(y, tpl.MOUTH_HEIGHT, 0.0022) * _gauss(az, 0.0, 0.25)
    d += 0.007 * i.chin * _gauss(y, -0.094, 0.010) * _gauss(az, 0.0, 0.30)
    d = d * front
    d += 0.014 * i.ear * _gauss(y, 0.0, 0.022) * _gauss(np.abs(az), np.pi / 2, 0.12)
    if include_sockets:
        for eye_az in (identity.eye_spacing, -identity.eye_spacing):
            d -= SOCKET_DEPTH * _socket_field(az, y, eye_az)
    return d


def _asymmetry(identity: Identity, az: np.ndarray, y: np.ndarray) -> np.ndarray:
    rng = np.random.default_rng(identity.asymmetry_seed)
    d = np.zeros_like(az)
    for _ in range(6):
        fa, fy, pa, py = (
            rng.uniform(1, 4),
            rng.uniform(10, 40),
            rng.uniform(0, 2 * np.pi),
            rng.uniform(0, 2 * np.pi),
        )
        d += 0.0006 * np.sin(fa * az + pa) * np.sin(fy * y + py)
    return d


def build_rig(identity: Identity, topology: tpl.TemplateTopology, eyeball: tpl.EyeballTopology) -> HeadRig:
    """Builds a subject's neutral head, expression deltas, skinning weights and eyes."""
    base, outward = _base_surface(identity, topology)
    az, y = topology.azimuth, base[:, 1]
    skin_without_sockets = (
        base
        + outward * (_feature_displacement(identity, az, y, False) + _asymmetry(identity, az, y))[:, None]
    )
    socket_fields = [_socket_field(az, y, e) for e in (identity.eye_spacing, -identity.eye_spacing)]
    neutral = skin_without_sockets - SOCKET_DEPTH * outward * (socket_fields[0] + socket_fields[1])[:, None]

    eye_centres = []
    for eye_az in (identity.eye_spacing, -identity.eye_spacing):
        nearest = np.argmin(0.01 * (az - eye_az) ** 2 + (y - tpl.EYE_HEIGHT) ** 2 + 10.0 * (np.abs(az) > 1.0))
        surface = skin_without_sockets[nearest]
        direction = outward[nearest]
        eye_centres.append(surface - direction * (EYEBALL_RECESS + EYEBALL_RADIUS))
    eye_centres = np.stack(eye_centres)

    front = _smoothstep(1.4, 1.0, np.abs(az))
    deltas = np.zeros((len(EXPRESSIONS), *neutral.shape))
    deltas[0] = -0.010 * (
        outward * (_gauss(y, tpl.MOUTH_HEIGHT, 0.004) * _gauss(az, 0.0, 0.2) * front)[:, None]
    )
    for side in (1.0, -1.0):
        corner = _gauss(az, side * 0.26, 0.12) * _gauss(y, tpl.MOUTH_HEIGHT, 0.012)
        deltas[1, :, 1] += 0.006 * corner
        deltas[1, :, 0] += side * 0.003 * corner
        deltas[1] -= 0.002 * outward * corner[:, None]
        cheek = _gauss(az, side * 0.45, 0.12) * _gauss(y, -0.030, 0.012)
        deltas[1] += 0.003 * outward * cheek[:, None]
        deltas[1, :, 1] += 0.003 * cheek
    deltas[2, :, 1] = 0.006 * _gauss(y, 0.030, 0.014) * _gauss(az, 0.0, 0.6)
    for k, field in enumerate(socket_fields):
        deltas[3 + k] = (SOCKET_DEPTH + LID_BULGE) * outward * field[:, None]

    jaw_weight = (
        _smoothstep(tpl.MOUTH_HEIGHT + 0.002, tpl.MOUTH_HEIGHT - 0.008, y)
        * front
        * _smoothstep(-0.165, -0.130, y)
    )
    head_weight = _smoothstep(NECK_BLEND[0], NECK_BLEND[1], y)
    landmark_ids = tpl.landmark_vertex_ids(topology, y)
    return HeadRig(
        identity,
        topology,
        eyeball,
        neutral,
        outward,
        deltas,
        jaw_weight,
        head_weight,
        eye_centres,
        landmark_ids,
    )


def _gaze_rotation(gaze: np.ndarray) -> np.ndarray:
    return _rotation_y(gaze[0]) @ _rotation_x(-gaze[1])


def gaze_directions(gaze: np.ndarray) -> np.ndarray:
    """Unit gaze directions [2, 3] in the head frame (+z straight ahead) of a pose's per-eye
    yaw and pitch [2, 2]."""
    return np.stack([_gaze_rotation(np.asarray(g, np.float64)) @ np.array([0.0, 0.0, 1.0]) for g in gaze])


def pose_rig(rig: HeadRig, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """Posed vertices [V_total, 3] (head, left eye, right eye) and iris centres [2, 3]."""
    e = np.clip(pose.expression, 0.0, 1.0)
    head = rig.neutral + np.tensordot(e, rig.expression_deltas, axes=1)
    jaw = _rotation_x(JAW_MAX_ANGLE * e[0])
    rotated = (head - JAW_PIVOT) @ jaw.T + JAW_PIVOT
    head = head + rig.jaw_weight[:, None] * (rotated - head)

    eyes, irises = [], []
    for k in range(2):
        rot = _gaze_rotation(pose.gaze[k])
        eyes.append(rig.eye_centres[k] + EYEBALL_RADIUS * rig.eyeball.unit_positions @ rot.T)
        irises.append(rig.eye_centres[k] + EYEBALL_RADIUS * rot[:, 2])
    eyes_arr = np.concatenate(eyes)
    irises_arr = np.stack(irises)

    neck = neck_rotation(pose.neck)
    head_rigid = (head - tpl.NECK_PIVOT) @ neck.T + tpl.NECK_PIVOT
    head = head + rig.head_weight[:, None] * (head_rigid - head)
    eyes_arr = (eyes_arr - tpl.NECK_PIVOT) @ neck.T + tpl.NECK_PIVOT
    irises_arr = (irises_arr - tpl.NECK_PIVOT) @ neck.T + tpl.NECK_PIVOT
    return np.concatenate([head, eyes_arr]), irises_arr


def landmarks_3d(rig: HeadRig, vertices: np.ndarray, irises: np.ndarray) -> np.ndarray:
    """[NUM_LANDMARKS, 3]: the skin landmarks followed by the left and right iris centres."""
    return np.concatenate([vertices[rig.landmark_ids], irises])
