"""Settings and names of stage 03_head_pose (``uravatar.capture.head_pose``): the pose sources,
world sources and intrinsics sources a report names, and the tunables of every step."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from uravatar.capture import landmark_layouts as layouts

STAGE = "head_pose"


SOURCE_COLMAP = "colmap"


SOURCE_PNP = "pnp"


SOURCE_INTERPOLATED = "interpolated"


SOURCES = (SOURCE_COLMAP, SOURCE_PNP, SOURCE_INTERPOLATED)


WORLD_COLMAP = "colmap"


WORLD_STATIC_HEAD = "static_head"


WORLD_BACKGROUND = "background"


WORLD_HELD = "held"


WORLD_FIXED = "fixed_camera"


INTRINSICS_COLMAP = "colmap"


INTRINSICS_PROVIDED = "provided"


INTRINSICS_ESTIMATED = "estimated"


FRAME_NAME = "{k:05d}.png"


SKIN = np.arange(layouts.IBUG_POINTS)


IRISES = np.array([layouts.LEFT_IRIS, layouts.RIGHT_IRIS])


@dataclass(frozen=True)
class HeadPoseSettings:
    """Tunables of the head-pose stage.

    Fields:
        min_confidence: 0.1; a landmark counts as observed above this confidence (as in
            01_landmarks).
        iris_min_confidence: 0.3 for the iris centres (an occluded iris is a guess).
        min_points: 8 observed skin landmarks for a frame's PnP (6 is the minimum of the
            solvers; a couple more keeps RANSAC meaningful).
        exclude_jaw_contour: False; drop the jaw contour (iBUG 0–16) from PnP. Detectors put
            those points on the silhouette, not on fixed skin; enable for detector landmarks
            whose contour slides. The synthetic world's contour is fixed skin.
        stable_landmarks: the points expressions barely move, which RANSAC samples from:
            the jaw contour above the mouth (0–3, 13–16), the nose (27–35) and the eye corners
            (36, 39, 42, 45). An open jaw moves a third of the 68 points coherently, enough
            to win a RANSAC vote over all of them.
        detector_ransac_threshold: 0.04 of the short side for detector landmarks (MediaPipe on
            a real face): the average template's proportions differ from a real face's by a
            few percent of the face, more than 0.02 allows (measured on the real selfie).
        ransac_threshold: 0.02 of the image's short side as the RANSAC inlier threshold
            (detector noise scales with resolution; 3.6 px at 180 px).
        ransac_iterations: 300; ransac_confidence: 0.999.
        min_inlier_fraction: 0.5; fewer inliers than this fraction of the observed points
            rejects the frame's PnP (then it is interpolated).
        focal_range: (0.5, 1.6) × the long image side, the focal search interval when no
            calibration exists; focal_steps: 12 log-spaced candidates, then
            focal_refinements: 8 golden-section steps around the best.
        focal_frames: 24 frames (evenly spread static-head frames) score each candidate.
        shape_iterations: 3 alternations of PnP and triangulation without COLMAP cameras.
        shape_prior_m: 0.006; σ of the template prior in the landmark triangulation (the
            synthetic identities and real adults differ from the mean by a few millimetres).
        landmark_sigma_px: 1.0 at 180 px short side; assumed σ of detector landmarks, scaled
            with the image (weighs observations against the prior).
        min_shape_frames: 6 static-head frames with PnP are needed to fit subject landmarks;
            fewer keeps the template.
        huber_px: 2.0 at 180 px; robust loss scale of triangulation residuals.
        smoothing: True; robust adaptive temporal smoothing of the poses (`smooth_poses`).
        bandwidths: (0, 0.5, 1, 2, 4) frame spacings (the median time between selected
            frames) tried by the ICI rule; ici_gamma: 2.0, the width of its intervals;
            smoothing_degree: 2, local quadratic fits (an orbit accelerates; local-linear
            fits would flatten its turns).
        outlier_rotation_deg: 6.0 and outlier_translation: 0.04 of the head size; a pose
            further than this (or than half the motion between its neighbours) from the
            interpolation of its neighbours is an outlier.
        static_segment_pattern: "neutral"; segments whose name matches (case-insensitive)
            hold a still head (the neutral orbit; Goliath's NeutralScan). A capture without
            segments counts as one static-head orbit.
        detector_landmarks: False; True for a face detector's landmarks (set by
            for_landmark_source): their eye corners bracket the iris at rest.
        gaze_segment_pattern: "gaze"; static-head segments whose name also matches have the
            eyes moving (Goliath's NeutralScanGaze): their iris centres are not triangulated
            (the eyeball fit assumes the eyes look straight ahead, uravatar.capture.gaze).
    """

    min_confidence: float = 0.1
    iris_min_confidence: float = 0.3
    min_points: int = 8
    exclude_jaw_contour: bool = False
    stable_landmarks: tuple[int, ...] = (
        0,
        1,
        2,
        3,
        13,
        14,
        15,
        16,
        27,
        28,
        29,
        30,
        31,
        32,
        33,
        34,
        35,
        36,
        39,
        42,
        45,
    )
    ransac_threshold: float = 0.02
    detector_ransac_threshold: float = 0.04
    ransac_iterations: int = 300
    ransac_confidence: float = 0.999
    min_inlier_fraction: float = 0.5
    focal_range: tuple[float, float] = (0.5, 1.6)
    focal_steps: int = 12
    focal_refinements: int = 8
    focal_frames: int = 24
    shape_iterations: int = 3
    shape_prior_m: float = 0.006
    landmark_sigma_px: float = 1.0
    min_shape_frames: int = 6
    huber_px: float = 2.0
    smoothing: bool = True
    bandwidths: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 4.0)
    ici_gamma: float = 2.0
    smoothing_degree: int = 2
    outlier_rotation_deg: float = 6.0
    outlier_translation: float = 0.04
    static_segment_pattern: str = "neutral"
    gaze_segment_pattern: str = "gaze"
    detector_landmarks: bool = False

    def for_landmark_source(self, source: str) -> "HeadPoseSettings":
        """The settings for landmarks from `source` (01_landmarks' `source`): detector landmarks
        put the jaw contour on the silhouette, where it slides, and fit the template less
        tightly, so PnP drops the contour and widens its inlier threshold."""
        if source != "mediapipe":
            return self
        return replace(
            self,
            exclude_jaw_contour=True,
            ransac_threshold=self.detector_ransac_threshold,
            detector_landmarks=True,
        )


@dataclass(frozen=True)
class BackgroundSettings:
    """Camera rotations of frames COLMAP did not register, from the room (the static scene).

    Each such frame is aligned to the nearest frame with a world pose (a COLMAP camera, or a
    static-head frame whose head pose is its world pose) by direct photometric alignment of
    the background (outside the dilated person masks) under a rotation-only warp
    x' = K R K⁻¹ x (Gauss–Newton, coarse to fine, Huber weights on intensity residuals). The
    camera centre is held at the reference frame's: the translation of a hand-held phone
    between the two (centimetres) against a room metres away biases the rotation by about
    translation / depth (≈ 1.5° for 6 cm at 2.2 m). Frames that fail to align keep the
    reference's world pose (the shoulders fixed relative to the camera since then).

    Fields:
        enabled: True.
        mask_dilation: 0.03 of the short side; the person mask grows by this so the moving
            silhouette and its blur stay out.
        levels: 3 pyramid levels; iterations: 20 Gauss–Newton steps per level.
        blur_px: 0.8, Gaussian pre-blur σ (pixels at full resolution).
        min_gradient: 0.01 (intensity per pixel, 0..1 images); only textured pixels enter.
        huber: 0.04 intensity; robust scale of the photometric residual.
        min_pixels: 150 background pixels (per 180 × 320 frame, scaled by area) must overlap.
        max_rms: 0.08; a larger final photometric RMS rejects the alignment.
        max_rotation_deg: 30.0; a larger rotation from the reference rejects it.
    """

    enabled: bool = True
    mask_dilation: float = 0.03
    levels: int = 3
    iterations: int = 20
    blur_px: float = 0.8
    min_gradient: float = 0.01
    huber: float = 0.04
    min_pixels: int = 150
    max_rms: float = 0.08
    max_rotation_deg: float = 30.0
