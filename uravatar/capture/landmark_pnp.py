"""Per-frame PnP of the 2D landmarks against 3D landmarks, and the subject's own 3D landmarks
triangulated from the static-head frames and regularised toward the template (a MAP estimate)."""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from uravatar.capture import landmark_layouts as layouts
from uravatar.capture.head_pose_inputs import HeadPoseInputs
from uravatar.capture.head_pose_settings import IRISES, SKIN, SOURCE_COLMAP, SOURCE_PNP, HeadPoseSettings
from uravatar.capture.pose_geometry import project, similarity


@dataclass
class FramePose:
    """One frame's PnP: R [3, 3], t [3] head → camera, ok, inliers [L] bool over the model's
    points, rms_px over the inliers, and the pose's standard deviations (radians, metres)."""

    R: np.ndarray
    t: np.ndarray
    ok: bool
    inliers: np.ndarray
    rms_px: float
    sigma_rot: float = float("inf")
    sigma_trans: float = float("inf")


def _scale_px(settings_px: float, width: int, height: int) -> float:
    """A pixel tolerance given at 180 px short side, at this frame size."""
    return settings_px * min(width, height) / 180.0


def pnp_landmark_ids(settings: HeadPoseSettings) -> np.ndarray:
    """The skin landmarks PnP uses (uravatar-70 indices)."""
    ids = SKIN
    if settings.exclude_jaw_contour:
        ids = np.array([i for i in ids if i not in layouts.JAW])
    return ids


def solve_frame_pnp(
    points: np.ndarray,
    observed: np.ndarray,
    model: np.ndarray,
    K: np.ndarray,
    threshold_px: float,
    settings: HeadPoseSettings,
    stable: np.ndarray | None = None,
) -> FramePose:
    """PnP of one frame: cv2.solvePnPRansac (SQPnP minimal sets) on the observed `stable`
    points (those expressions do not move; all points when too few are observed), then
    cv2.solvePnPRefineLM on every point within `threshold_px` of that pose, twice.

    points [L, 2] pixels (undistorted), observed [L] bool, model [L, 3] head-frame points, K,
    stable [L] bool (default all).
    """
    fail = FramePose(np.eye(3), np.zeros(3), False, np.zeros(len(points), bool), float("nan"))
    idx = np.flatnonzero(observed & np.isfinite(points).all(1))
    if len(idx) < settings.min_points:
        return fail
    obj = np.ascontiguousarray(model[idx], np.float64)
    img = np.ascontiguousarray(points[idx], np.float64)
    core = np.ones(len(idx), bool) if stable is None else np.asarray(stable, bool)[idx]
    if core.sum() < settings.min_points:
        core[:] = True
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        obj[core],
        img[core],
        K,
        None,
        iterationsCount=settings.ransac_iterations,
        reprojectionError=threshold_px,
        confidence=settings.ransac_confidence,
        flags=cv2.SOLVEPNP_SQPNP,
    )
    if not ok or inl is None or len(inl) < max(6, settings.min_inlier_fraction * core.sum()):
        return fail
    core_ids = np.flatnonzero(core)[inl.ravel()]
    rvec, tvec = cv2.solvePnPRefineLM(obj[core_ids], img[core_ids], K, None, rvec, tvec)
    inliers = np.zeros(len(idx), bool)
    for _ in range(3):
        R = cv2.Rodrigues(rvec)[0]
        err = np.linalg.norm(project(obj, R, tvec.ravel(), K) - img, axis=1)
        new = err < threshold_px
        if new.sum() < 6 or np.array_equal(new, inliers):
            break
        inliers = new
        rvec, tvec = cv2.solvePnPRefineLM(obj[inliers], img[inliers], K, None, rvec, tvec)
    R, t = cv2.Rodrigues(rvec)[0], tvec.ravel()
    err = np.linalg.norm(project(obj, R, t, K) - img, axis=1)
    if t[2] <= 0 or inliers.sum() < max(6, settings.min_inlier_fraction * len(idx)):
        return fail
    full = np.zeros(len(points), bool)
    full[idx[inliers]] = True
    rms = float(np.sqrt(np.mean(err[inliers] ** 2)))
    sigma_rot, sigma_trans = _pose_spread(obj[inliers], rvec, tvec, K, rms)
    return FramePose(R, t, True, full, rms, sigma_rot, sigma_trans)


def _pose_spread(
    obj: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, K: np.ndarray, rms_px: float
) -> tuple[float, float]:
    """Standard deviations (radians, metres; per component, averaged over axes) of a PnP pose
    from the Gauss–Newton covariance σ² (JᵀJ)⁻¹, σ² the per-axis residual variance."""
    _, jac = cv2.projectPoints(obj, rvec, tvec, K, None)
    J = jac[:, :6]
    dof = max(J.shape[0] - 6, 1)
    var = (rms_px**2) * obj.shape[0] / dof / 2.0  # per image axis
    try:
        cov = var * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return float("inf"), float("inf")
    return float(np.sqrt(np.trace(cov[:3, :3]) / 3.0)), float(np.sqrt(np.trace(cov[3:, 3:]) / 3.0))


def observed_mask(inputs: HeadPoseInputs, settings: HeadPoseSettings) -> np.ndarray:
    """[K, 70] bool: landmark observed (confident, finite) in a valid frame."""
    obs = (inputs.confidence > settings.min_confidence) & np.isfinite(inputs.points).all(2)
    return obs & inputs.valid[:, None]


def solve_all(
    points: np.ndarray,
    observed: np.ndarray,
    model: np.ndarray,
    K: np.ndarray,
    ids: np.ndarray,
    threshold_px: float,
    settings: HeadPoseSettings,
    frames: Sequence[int] | None = None,
) -> list[FramePose | None]:
    """PnP of `frames` (default all) with the landmarks `ids` of `model` [70, 3]."""
    frames = range(len(points)) if frames is None else frames
    stable = np.isin(ids, settings.stable_landmarks)
    out: list[FramePose | None] = [None] * len(points)
    for k in frames:
        out[k] = solve_frame_pnp(
            points[k, ids], observed[k, ids], model[ids], K, threshold_px, settings, stable
        )
    return out


def triangulate_landmarks(
    points: np.ndarray,
    observed: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    prior: np.ndarray,
    prior_sigma_m: float,
    sigma_px: float,
    huber_px: float,
    iterations: int = 12,
) -> tuple[np.ndarray, np.ndarray]:
    """MAP 3D landmarks from posed views: Σ_f ρ(‖π_f(X) − u_f‖) / σ_px² + ‖X − prior‖² / σ_prior².

    points [F, L, 2], observed [F, L], R [F, 3, 3], t [F, 3] world → camera, K [3, 3], prior
    [L, 3]. Gauss–Newton with Huber weights, all landmarks at once. Returns X [L, 3] and the
    number of inlying views per landmark [L].
    """
    X = prior.astype(np.float64).copy()
    fx, fy = K[0, 0], K[1, 1]
    obs = observed & np.isfinite(points).all(2)
    u = np.where(obs[..., None], points, 0.0)
    w_prior = 1.0 / prior_sigma_m**2
    for _ in range(iterations):
        cam = np.einsum("fij,lj->fli", R, X) + t[:, None, :]  # [F, L, 3]
        z = np.maximum(cam[..., 2], 1e-6)
        proj = np.stack([fx * cam[..., 0] / z + K[0, 2], fy * cam[..., 1] / z + K[1, 2]], -1)
        r = proj - u  # [F, L, 2]
        norm = np.linalg.norm(r, axis=-1)
        w = np.where(norm <= huber_px, 1.0, huber_px / np.maximum(norm, 1e-12)) * obs / sigma_px**2
        # d proj / d cam, then chain with R
        J_cam = np.zeros((*cam.shape[:2], 2, 3))
        J_cam[..., 0, 0] = fx / z
        J_cam[..., 0, 2] = -fx * cam[..., 0] / z**2
        J_cam[..., 1, 1] = fy / z
        J_cam[..., 1, 2] = -fy * cam[..., 1] / z**2
        J = np.einsum("flab,fbc->flac", J_cam, R)  # [F, L, 2, 3]
        H = np.einsum("fl,flai,flaj->lij", w, J, J) + w_prior * np.eye(3)
        g = np.einsum("fl,flai,fla->li", w, J, r) + w_prior * (X - prior)
        step = np.linalg.solve(H, g[..., None])[..., 0]
        X = X - step
        if np.abs(step).max() < 1e-7:
            break
    cam = np.einsum("fij,lj->fli", R, X) + t[:, None, :]
    proj = cam[..., :2] / np.maximum(cam[..., 2:3], 1e-6) * np.array([fx, fy]) + K[:2, 2]
    inlying = (np.linalg.norm(proj - u, axis=-1) <= 2.0 * huber_px) & obs
    return X, inlying.sum(0)


@dataclass
class SubjectLandmarks:
    """The subject's 3D landmarks [70, 3] in the head frame (skin points, then the iris
    centres), where they came from ("template", "colmap" or "pnp"), the static frames used,
    the similarity scale that aligned them (1 with COLMAP) and the final fitting cost per
    observation (`_map_cost`; inf when not fitted by alternation)."""

    landmarks: np.ndarray
    source: str
    frames: int
    scale: float = 1.0
    cost: float = float("inf")


def fit_subject_landmarks(
    inputs: HeadPoseInputs,
    template_landmarks: np.ndarray,
    K: np.ndarray,
    settings: HeadPoseSettings,
    points: np.ndarray | None = None,
) -> SubjectLandmarks:
    """Subject landmarks from the static-head frames (module docstring, step 3).

    With COLMAP cameras for at least `min_shape_frames` static frames: one triangulation in
    COLMAP's metric head frame. Otherwise PnP and triangulation alternate
    (`shape_iterations`), the result similarity-aligned to the template each time.
    """
    points = inputs.points if points is None else points
    observed = observed_mask(inputs, settings)
    moving_eyes = (
        np.array([bool(re.search(settings.gaze_segment_pattern, n, re.IGNORECASE)) for n in inputs.segment])
        if settings.gaze_segment_pattern
        else np.zeros(inputs.count, bool)
    )
    observed[np.ix_(moving_eyes, IRISES)] = False
    observed[:, IRISES] &= inputs.confidence[:, IRISES] > settings.iris_min_confidence
    if settings.exclude_jaw_contour:
        # A detector's jaw contour is the silhouette, a different skin line in every view: not
        # one 3D point to triangulate (on the real selfie it pulled the jaw 30 mm off).
        observed[:, list(layouts.JAW)] = False
    static = np.flatnonzero(inputs.rigid_frames & inputs.valid)
    sigma = _scale_px(settings.landmark_sigma_px, inputs.width, inputs.height)
    huber = _scale_px(settings.huber_px, inputs.width, inputs.height)
    threshold = settings.ransac_threshold * min(inputs.width, inputs.height)
    registered = [k for k in static if k in inputs.colmap]
    if len(registered) >= settings.min_shape_frames:
        R = np.stack([inputs.colmap[k]["R"] for k in registered])
        t = np.stack([inputs.colmap[k]["t"] for k in registered])
        X, _ = triangulate_landmarks(
            points[registered],
            observed[registered],
            R,
            t,
            K,
            template_landmarks,
            settings.shape_prior_m,
            sigma,
            huber,
        )
        return SubjectLandmarks(X, SOURCE_COLMAP, len(registered))
    if len(static) < settings.min_shape_frames:
        return SubjectLandmarks(template_landmarks.copy(), "template", 0)
    ids = pnp_landmark_ids(settings)
    X = template_landmarks.copy()
    scale, used, cost = 1.0, 0, float("inf")
    for _ in range(settings.shape_iterations):
        poses = solve_all(points, observed, X, K, ids, threshold, settings, frames=static)
        good = [k for k in static if poses[k] is not None and poses[k].ok]
        if len(good) < settings.min_shape_frames:
            break
        used = len(good)
        R = np.stack([poses[k].R for k in good])
        t = np.stack([poses[k].t for k in good])
        inl = np.stack([poses[k].inliers for k in good])
        obs = observed[good].copy()
        obs[:, ids] &= inl  # inliers run over `ids`; RANSAC outliers (expression, mislocated points) leave
        new, _ = triangulate_landmarks(
            points[good], obs, R, t, K, template_landmarks, settings.shape_prior_m, sigma, huber
        )
        cost = _map_cost(
            points[good], obs, R, t, K, new, template_landmarks, settings.shape_prior_m, sigma, huber
        )
        # The template fixes the head frame and scale (gauge of monocular reconstruction).
        s, Rs, ts = similarity(new[SKIN], template_landmarks[SKIN])
        X = new @ Rs.T * s + ts
        scale *= s
    return SubjectLandmarks(X, SOURCE_PNP if used else "template", used, scale, cost)


def _map_cost(
    points: np.ndarray,
    observed: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    K: np.ndarray,
    X: np.ndarray,
    prior: np.ndarray,
    prior_sigma_m: float,
    sigma_px: float,
    huber_px: float,
) -> float:
    """The objective `triangulate_landmarks` minimises (robust reprojection cost in units of
    σ_px² plus the template prior), per observation."""
    cam = np.einsum("fij,lj->fli", R, X) + t[:, None, :]
    proj = cam[..., :2] / np.maximum(cam[..., 2:3], 1e-6) * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    r = np.linalg.norm(np.where(observed[..., None], proj - np.nan_to_num(points), 0.0), axis=-1)
    huber = np.where(r <= huber_px, r**2, 2 * huber_px * r - huber_px**2)
    data = float(np.sum(huber * observed)) / sigma_px**2
    return (data + float(np.sum((X - prior) ** 2)) / prior_sigma_m**2) / max(int(observed.sum()), 1)
