"""Gaze and neck of every phone frame: inputs of URAvatar's decoders.

URAvatar conditions its decoders on per-frame gaze (the eyes are separate, explicitly rotated
eyeballs; Sec. 3.1) and poses the head on the body by linear blend skinning with a neck
rotation. Both are measured here from the tracked head (uravatar.capture.head_pose):

- Eyeball centres (`fit_eyeball_centres`): the template's are the average head's. When the
  subject's iris centres were triangulated from the static-head frames, and the subject looked
  straight ahead there (the neutral-orbit protocol: gaze = the head's +z), each eyeball
  centre is the iris centre moved back by the eyeball radius along −z.
- Gaze (`gaze_directions`): the camera ray through the iris landmark meets the eyeball sphere
  (centre under the frame's own PnP head pose, the template's eyeball radius) at its nearest
  intersection, or at the sphere point closest to the ray where it misses; gaze =
  normalize(hit − centre), rotated into the head frame. Per eye, [K, 2, 3] (left = the
  subject's left, +x). Each measurement's noise grows with foreshortening; both eyes are
  then smoothed together over time (`smooth_binocular`: version and vergence, adaptive ICI
  windows), which also fills eyes the landmarks missed.
- Neck (`neck_rotations`): head → world = inverse(world → camera) ∘ (head → camera), with the
  shoulders fixed in the world; its rotation about the template's neck pivot, as an axis-angle
  [3], is what the skinning applies. Zero in the static-head segments by construction.

Angle conventions follow the synthetic world (uravatar.headmodel.rig): gaze yaw/pitch with
direction = R_y(yaw) R_x(−pitch) e_z; neck yaw/pitch/roll with R = R_y(yaw) R_x(−pitch) R_z(roll).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uravatar.capture.head_pose import TrackedHead
from uravatar.capture.head_pose_inputs import HeadPoseInputs
from uravatar.capture.head_pose_settings import IRISES, SOURCE_COLMAP, SOURCE_PNP, HeadPoseSettings
from uravatar.capture.pose_angles import neck_rotations, smooth_rotvecs
from uravatar.capture.pose_geometry import undistort
from uravatar.capture.pose_smoothing import ici_smooth
from uravatar.geometry.head_template import HeadTemplate

# Foreshortening cap of the gaze spread: a grazing view (cos → 0) counts as cos = 0.2.
MIN_COS = 0.2


@dataclass(frozen=True)
class GazeSettings:
    """Tunables of gaze measurement.

    Fields:
        min_confidence: 0.3; an iris landmark counts as observed above this confidence
            (higher than for skin points: an occluded iris says nothing about the gaze).
        neutral_gaze_forward: True; the subject looked straight ahead during the static-head
            segment, so the triangulated iris centres fit the eyeball centres. False keeps
            the template's eyeball centres.
        max_centre_shift_m: 0.008; a fitted eyeball centre further than this from the
            template's is not trusted (triangulation failed) and the template's is kept (the
            corner-anchored centres of a plain clip move by the template's 4 mm offset and the
            subject's own few millimetres).
        binocular: True; smooth the eyes' common direction (version) and their slowly varying
            vergence offsets separately (`smooth_binocular`).
        bandwidths: (0, 0.5, 1, 2, 4, 8) frame spacings tried by the adaptive ICI smoothing
            (`uravatar.capture.pose_smoothing.ici_smooth`); ici_gamma: 2.0, its interval width.
    """

    min_confidence: float = 0.3
    neutral_gaze_forward: bool = True
    max_centre_shift_m: float = 0.008
    binocular: bool = True
    bandwidths: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0)
    ici_gamma: float = 2.0


def fit_eyeball_centres(
    template_centres: np.ndarray, iris_centres: np.ndarray | None, radius: float, settings: GazeSettings
) -> tuple[np.ndarray, np.ndarray]:
    """Eyeball centres [2, 3] in the head frame and, per eye, whether they were fitted [2].

    iris_centres [2, 3]: the subject's triangulated iris centres (left, right), or None."""
    centres = template_centres.astype(np.float64).copy()
    fitted = np.zeros(2, bool)
    if iris_centres is None or not settings.neutral_gaze_forward:
        return centres, fitted
    candidate = iris_centres - np.array([0.0, 0.0, radius])
    ok = np.isfinite(candidate).all(1) & (
        np.linalg.norm(candidate - template_centres, axis=1) <= settings.max_centre_shift_m
    )
    centres[ok] = candidate[ok]
    return centres, ok


EYE_CORNERS = ((42, 45), (36, 39))  # (left eye, right eye) corner pairs of uravatar-70


def corner_anchored_centres(
    template_landmarks: np.ndarray,
    template_centres: np.ndarray,
    subject_landmarks: np.ndarray,
    settings: GazeSettings,
    detector: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Eyeball centres [2, 3] placed where the template has them relative to the midpoint of
    each eye's corners, on the subject's triangulated corners, and whether each was moved [2].
    Needs no assumption on where the subject looked (a plain clip has no gaze-forward segment);
    a shift beyond max_centre_shift_m from the reference keeps the reference.

    With a detector's landmarks (``detector``) the subject's centre keeps only the depth of the
    template's behind the corners, not its sideways offset, and the reference (what a shift is
    measured from, and what an untrusted eye keeps) is the point that far behind the middle of
    the template's corners: a real eye at rest has its iris in the middle of the opening between
    the corners, where a detector's corners put it, while the synthetic template's corners sit
    4 mm to the side of its eyeball. Measured from the template's eyeball, the real clips'
    centres moved 4-9 mm, past the limit, and the eyes kept there diverged by about 32 degrees
    (two of nine clips). Landmarks in the template's own layout (the synthetic world's) keep
    the whole offset and the template's eyeball as the reference."""
    centres = template_centres.astype(np.float64).copy()
    moved = np.zeros(2, bool)
    for e, (a, b) in enumerate(EYE_CORNERS):
        template_mid = 0.5 * (template_landmarks[a] + template_landmarks[b])
        subject_mid = 0.5 * (subject_landmarks[a] + subject_landmarks[b])
        if detector:
            behind = template_centres[e, 2] - template_mid[2]
            reference = template_mid + np.array([0.0, 0.0, behind])
            candidate = subject_mid + np.array([0.0, 0.0, behind])
        else:
            reference = centres[e].copy()
            candidate = subject_mid + (template_centres[e] - template_mid)
        centres[e] = reference
        if (
            np.isfinite(candidate).all()
            and np.linalg.norm(candidate - reference) <= settings.max_centre_shift_m
        ):
            centres[e], moved[e] = candidate, True
    return centres, moved


def ray_sphere(directions: np.ndarray, centres: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest intersection of rays from the camera origin with spheres.

    directions [N, 3] (any length), centres [N, 3], radius. Where a ray misses, the sphere
    point closest to the ray. Returns points [N, 3] and hit [N] bool."""
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    along = np.einsum("ni,ni->n", d, centres)
    closest = along[:, None] * d  # point of the ray nearest the centre
    off2 = np.sum((centres - closest) ** 2, axis=1)
    hit = off2 <= radius**2
    depth = along - np.sqrt(np.maximum(radius**2 - off2, 0.0))
    points = depth[:, None] * d
    towards = closest - centres
    norm = np.linalg.norm(towards, axis=1, keepdims=True)
    miss_points = centres + radius * towards / np.maximum(norm, 1e-12)
    return np.where(hit[:, None], points, miss_points), hit


def gaze_directions(
    iris_points: np.ndarray,
    observed: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    centres: np.ndarray,
    radius: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit gaze [K, 2, 3] in the head frame, validity [K, 2] and angular spread [K, 2]
    (radians of gaze per pixel of iris error: 1 / (eyeball radius in pixels · cos of the
    angle between the eyeball's surface normal and the view ray), large for a foreshortened
    eye).

    iris_points [K, 2, 2] pixels (left, right iris), observed [K, 2], head → camera R [K, 3, 3]
    and t [K, 3], intrinsics K [3, 3] with distortion `dist`, eyeball centres [2, 3] (head
    frame), radius. Unobserved eyes get the head's forward direction (+z) and valid False."""
    n = len(iris_points)
    pts = undistort(np.nan_to_num(iris_points), K, dist)
    Kinv = np.linalg.inv(K)
    gaze = np.tile(np.array([0.0, 0.0, 1.0]), (n, 2, 1))
    spread = np.full((n, 2), np.inf)
    valid = observed & np.isfinite(iris_points).all(2)
    focal = np.sqrt(K[0, 0] * K[1, 1])
    for e in range(2):
        rays = np.concatenate([pts[:, e], np.ones((n, 1))], axis=1) @ Kinv.T
        centre_cam = np.einsum("kij,j->ki", R, centres[e]) + t
        hits, _ = ray_sphere(rays, centre_cam, radius)
        direction_cam = (hits - centre_cam) / radius
        cos = np.abs(np.einsum("ki,ki->k", direction_cam, rays / np.linalg.norm(rays, axis=1, keepdims=True)))
        radius_px = focal * radius / np.maximum(centre_cam[:, 2], 1e-6)
        direction = np.einsum("kji,kj->ki", R, direction_cam)  # R^T: camera → head
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        gaze[valid[:, e], e] = direction[valid[:, e]]
        spread[valid[:, e], e] = 1.0 / (radius_px[valid[:, e]] * np.maximum(cos[valid[:, e]], MIN_COS))
    return gaze, valid, spread


def _normalise(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def smooth_binocular(
    gaze: np.ndarray,
    valid: np.ndarray,
    spread: np.ndarray,
    times: np.ndarray,
    groups: np.ndarray,
    settings: GazeSettings,
) -> np.ndarray:
    """Temporal smoothing of both eyes' gaze [K, 2, 3] (valid [K, 2], spread [K, 2] from
    `gaze_directions`, the relative noise of each measurement) within each group, with the
    adaptive ICI rule (`ici_smooth`); eyes without a measurement are filled from neighbours.

    With `binocular`, the eyes move together (Hering's law of equal innervation): each eye's
    direction is split into the binocular version (the precision-weighted mean direction)
    and its own vergence offset; the offsets change slowly and the version is seen by both
    eyes, so each is smoothed on its own and they are recombined. Otherwise each eye is
    smoothed alone."""
    out = gaze.copy()
    bandwidths, gamma = settings.bandwidths, settings.ici_gamma
    for g in np.unique(groups):
        f = np.flatnonzero(groups == g)
        G, V, S, T = gaze[f], valid[f], np.where(valid[f], spread[f], np.inf), times[f]
        if not V.any():
            continue
        both = V.all(1)
        if settings.binocular and both.sum() >= 3:
            w = np.where(V, 1.0 / S**2, 0.0)
            version_obs = _normalise((G * w[..., None]).sum(1) / np.maximum(w.sum(1), 1e-12)[:, None])
            pair = np.sqrt(S[:, 0] ** 2 + S[:, 1] ** 2)
            # local constant: the offsets drift slowly and must not be extrapolated into gaps
            offsets = np.stack(
                [
                    ici_smooth(
                        T,
                        G[:, e] - version_obs,
                        both,
                        bandwidths,
                        gamma,
                        scale=np.where(both, pair, 1.0),
                        degree=0,
                    )[0]
                    for e in range(2)
                ],
                1,
            )
            offsets = np.nan_to_num(offsets)
            version = ((G - offsets) * w[..., None]).sum(1) / np.maximum(w.sum(1), 1e-12)[:, None]
            version_scale = np.where(V.any(1), 1.0 / np.sqrt(np.maximum(w.sum(1), 1e-12)), 1.0)
            smoothed, _ = ici_smooth(T, version, V.any(1), bandwidths, gamma, scale=version_scale)
            result = smoothed[:, None] + offsets
        else:
            result = np.stack(
                [
                    ici_smooth(T, G[:, e], V[:, e], bandwidths, gamma, scale=np.where(V[:, e], S[:, e], 1.0))[
                        0
                    ]
                    for e in range(2)
                ],
                1,
            )
        result = np.where(np.isfinite(result), result, G)
        out[f] = _normalise(result)
    return out


def gaze_convergence(
    gaze: np.ndarray, R_head_cam: np.ndarray, t_head_cam: np.ndarray, centres: np.ndarray, valid: np.ndarray
) -> dict:
    """Ground-truth-free plausibility of binocular gaze, in each frame's camera frame: the
    angle between each eye's gaze and its ray to the camera (a selfie looks at or near the
    lens); the signed vergence (positive where the rays turn toward each other, as eyes fixing
    a point in front do; negative where they diverge); the share of frames that converge; and
    the median distance at which converging rays pass closest."""
    both = valid.all(1)
    if not both.any():
        return {
            "frames": 0,
            "to_camera_deg_median": None,
            "vergence_deg_median": None,
            "converging_fraction": None,
            "convergence_distance_m_median": None,
        }
    origin = np.einsum("kij,ej->kei", R_head_cam, centres) + t_head_cam[:, None]
    direction = np.einsum("kij,kej->kei", R_head_cam, gaze)
    to_camera = -origin / np.linalg.norm(origin, axis=-1, keepdims=True)
    off = np.degrees(np.arccos(np.clip((direction * to_camera).sum(-1), -1.0, 1.0)))[both]
    d0, d1 = direction[both, 0], direction[both, 1]
    w = origin[both, 0] - origin[both, 1]  # from the right eye to the left
    angle = np.degrees(np.arccos(np.clip((d0 * d1).sum(-1), -1.0, 1.0)))
    signed = np.where(((d0 - d1) * w).sum(-1) < 0, angle, -angle)
    a, b, c = (d0 * d0).sum(-1), (d0 * d1).sum(-1), (d1 * d1).sum(-1)
    d, e = (d0 * w).sum(-1), (d1 * w).sum(-1)
    den = np.maximum(a * c - b * b, 1e-12)
    s0, s1 = (b * e - c * d) / den, (a * e - b * d) / den
    meet = (signed > 0) & (s0 > 0) & (s1 > 0)
    return {
        "frames": int(both.sum()),
        "to_camera_deg_median": float(np.median(off)),
        "vergence_deg_median": float(np.median(signed)),
        "converging_fraction": float((signed > 0).mean()),
        "convergence_distance_m_median": float(np.median(0.5 * (s0[meet] + s1[meet])))
        if meet.any()
        else None,
    }


@dataclass
class GazeAndNeck:
    """Per-frame decoder inputs: gaze [K, 2, 3] unit directions (head frame; left, right),
    gaze_valid [K, 2] (an observed iris; others are filled from neighbours), neck [K, 3]
    axis-angle, eye_centres [2, 3] used, eye_fitted [2]."""

    gaze: np.ndarray
    gaze_valid: np.ndarray
    neck: np.ndarray
    eye_centres: np.ndarray
    eye_fitted: np.ndarray


def measure_gaze_and_neck(
    inputs: HeadPoseInputs,
    tracked: TrackedHead,
    template: HeadTemplate,
    settings: GazeSettings,
    pose_settings: HeadPoseSettings,
) -> GazeAndNeck:
    """Gaze and neck of every frame from the tracked head (module docstring)."""
    # The iris centres fit the eyeballs only where the subject is known to look straight ahead
    # (a labelled still-head segment); a plain clip keeps the template's eyeballs.
    iris = (
        tracked.subject.landmarks[IRISES]
        if tracked.subject.source in (SOURCE_COLMAP, SOURCE_PNP) and inputs.labelled
        else None
    )
    centres, fitted = fit_eyeball_centres(template.eye_centres, iris, template.eye_radius, settings)
    if iris is None and tracked.subject.source in (SOURCE_COLMAP, SOURCE_PNP):
        centres, fitted = corner_anchored_centres(
            template.landmarks,
            template.eye_centres,
            tracked.subject.landmarks,
            settings,
            detector=pose_settings.detector_landmarks,
        )
    observed = (
        (inputs.confidence[:, IRISES] > settings.min_confidence)
        & inputs.valid[:, None]
        & tracked.track.valid[:, None]
    )
    # Each frame's own PnP pose, not the smoothed or COLMAP one: the eyeball must sit where
    # this frame's landmarks put it (a millimetre off is about 5 degrees of gaze).
    # tracked.points are already free of lens distortion.
    R, t = tracked.track.raw_R, tracked.track.raw_t
    gaze, valid, spread = gaze_directions(
        tracked.points[:, IRISES],
        observed,
        R,
        t,
        tracked.intrinsics.K,
        np.zeros(0),
        centres,
        template.eye_radius,
    )
    gaze = smooth_binocular(gaze, valid, spread, inputs.timestamps, inputs.segment, settings)
    neck = neck_rotations(tracked.track.R, tracked.world_R, inputs.static)
    moving = ~inputs.static
    if pose_settings.smoothing:
        smoothed = smooth_rotvecs(
            neck,
            inputs.timestamps,
            np.where(moving, inputs.segment, "\0static"),
            pose_settings.bandwidths,
            pose_settings.ici_gamma,
        )
        neck = np.where(moving[:, None], smoothed, 0.0)
    return GazeAndNeck(gaze, valid, neck, centres, fitted)


__all__ = [
    "GazeAndNeck",
    "measure_gaze_and_neck",
    "GazeSettings",
    "IRISES",
    "fit_eyeball_centres",
    "ray_sphere",
    "gaze_directions",
    "smooth_binocular",
    "gaze_convergence",
]
