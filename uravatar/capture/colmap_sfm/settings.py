"""The COLMAP stage's settings, names and constants: mask modes, pairings, camera models, the frame set it reconstructs, COLMAP's log level."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pycolmap

LOG = logging.getLogger(__name__)


STAGE = "colmap"


MASK_STATIC, MASK_HEAD, MASK_NONE = "static", "head", "none"


MASK_MODES = (MASK_STATIC, MASK_HEAD, MASK_NONE)


PAIRING_AUTO, PAIRING_EXHAUSTIVE, PAIRING_SEQUENTIAL = "auto", "exhaustive", "sequential_loop"


PAIRINGS = (PAIRING_AUTO, PAIRING_EXHAUSTIVE, PAIRING_SEQUENTIAL)


# Segment names of a still head: the synthetic world's orbit and Goliath's neutral scan.
NEUTRAL_SEGMENTS = ("neutral_orbit", "NeutralScan")


NO_SEGMENT = ""  # frames of a capture without segments: treated as the neutral orbit


COLMAP_PIXEL_OFFSET = 0.5  # COLMAP pixel-centre coordinate minus OpenCV's


MASK_KEEP, MASK_IGNORE = 255, 0


DATABASE_NAME = "database.db"


VOCAB_TREE_NAME = "vocab_tree.bin"


CAPTURE_FIX = (
    "capture again with more texture in the room and more overlap between frames (a slower, steadier orbit)"
)


# OpenCV distortion order [k1, k2, p1, p2, k3] from each supported COLMAP model's params.
DISTORTION = {
    "SIMPLE_PINHOLE": lambda p: [0.0] * 5,
    "PINHOLE": lambda p: [0.0] * 5,
    "SIMPLE_RADIAL": lambda p: [p[3], 0.0, 0.0, 0.0, 0.0],
    "RADIAL": lambda p: [p[3], p[4], 0.0, 0.0, 0.0],
    "OPENCV": lambda p: [p[4], p[5], p[6], p[7], 0.0],
}


CAMERA_MODELS = tuple(DISTORTION)


@dataclass(frozen=True)
class SfmSettings:
    """Tunables of the COLMAP run (pycolmap option names in brackets).

    Fields:
        camera_model: "SIMPLE_RADIAL" (f, cx, cy, k): one focal length and one radial term is
            what a phone's main camera needs at video resolution; OPENCV adds fx≠fy and
            tangential terms, which small frames cannot constrain. One of CAMERA_MODELS.
        max_num_features: 8192 SIFT features per image [sift.max_num_features].
        peak_threshold: 0.002, a third of COLMAP's 0.0067, so that small, smoothly textured
            video frames still give a few hundred features each (the tiny preset's 180×320
            frames: ~100-250 at the default, too few to register the whole orbit)
            [sift.peak_threshold].
        first_octave: -1: SIFT starts on the image upsampled twice, which small frames need
            [sift.first_octave].
        mask_margin: 0.02 of the longer image side: the person mask is dilated by this much
            where the person is ignored (``static``, moving segments), eroded where only the
            person is kept (``head``), and a band this wide either side of the silhouette is
            ignored in the neutral orbit (``static``), so features straddling the silhouette
            (half head, half room, not one 3D point) are dropped.
        pairing: "auto" (exhaustive up to exhaustive_max_frames frames, else sequential with
            vocabulary-tree loop detection), "exhaustive" or "sequential_loop".
        exhaustive_max_frames: 150 frames; exhaustive matching costs K²/2 pairs (11k at 150
            frames, a few minutes of CPU at video resolution).
        sequential_overlap: 10 following frames matched to each frame [overlap], quadratic
            overlap on [quadratic_overlap]: also frames 2^i ahead.
        loop_period: 1: every frame is a loop-detection query [loop_detection_period]; with
            every 5th (COLMAP's 10) the tiny scan's orbit closed too loosely (2° median
            rotation error against 0.5° with exhaustive matching).
        loop_num_images: 30 most similar frames matched to each query
            [loop_detection_num_images]: on the tiny scan, 60% of exhaustive matching's pairs
            and the same accuracy.
        vocab_words: 4096 visual words at most in the capture's own vocabulary tree, and at
            most one per 40 descriptors (its k-means wants about 40 training points per
            centre).
        vocab_max_descriptors: 200000 descriptors sampled to build the tree.
        min_num_inliers: 15 verified matches for an image pair to count [min_num_inliers].
        init_min_tri_angle: 8°: the first pair needs this much parallax; COLMAP's 16° is for
            photo collections, neighbouring frames of an orbit have a few degrees
            [mapper.init_min_tri_angle].
        focal_length_factor: 0.8: without provided intrinsics the focal length starts at
            0.8 × the longer image side, a phone main camera's (about 60° across the long
            side; COLMAP's 1.2 assumes a 45° lens). Bundle adjustment of an orbit around a
            small object barely constrains the focal length, so the start matters: from 1.2
            the tiny scan converged 10% long [default_focal_length_factor].
        refine_principal_point: False: the principal point of a phone is near the centre and
            poorly constrained by an orbit [ba_refine_principal_point].
        refine_rounds: 4 rounds of (drop observations reprojecting beyond refine_max_error_px
            or points under refine_min_tri_angle, then a global bundle adjustment with a Cauchy
            loss of scale refine_loss_px, intrinsics free) after COLMAP's mapper, whose own
            filter (4 px) keeps the mismatches that bias small frames (on the tiny scan this
            halved both the focal length error and the camera rotation error).
        refine_max_error_px: 2.0 px.
        refine_min_tri_angle: 1.0°.
        refine_loss_px: 1.0 px.
        landmark_bundle: True: a last bundle adjustment that adds the neutral orbit's
            landmark tracks (:func:`landmark_bundle_adjustment`). SIFT tracks on small frames
            are short (5 frames on average on the tiny scan), which leaves the orbit free to
            bend a little (focal length, radius and rotation trade off: up to 1-3° camera
            rotation error, varying with the seed); landmark tracks span the whole orbit
            (±65°) and pin it (0.1-0.8° on the tiny scans, focal length within 2%). Turn off
            for captures whose landmarks are poor.
        landmark_ids: 17..67, the uravatar-70 points used as tracks: brows, nose, eyes and
            mouth, which are skin points; the jaw contour (0-16) is where a detector puts the
            silhouette, which slides over the skin as the view turns, and the irises move with
            the gaze.
        landmark_max_error_px: 4 px: a landmark view reprojecting further (after robust
            triangulation) is left out of the track.
        landmark_rounds: 2 bundle adjustments (Cauchy loss, refine_loss_px) with the landmarks.
        seed: 0, COLMAP's random seed (RANSAC, initial pair sampling).
        min_registered_fraction: 0.5: fewer registered neutral-orbit frames fail the stage.
    """

    camera_model: str = "SIMPLE_RADIAL"
    max_num_features: int = 8192
    peak_threshold: float = 0.002
    first_octave: int = -1
    mask_margin: float = 0.02
    pairing: str = PAIRING_AUTO
    exhaustive_max_frames: int = 150
    sequential_overlap: int = 10
    loop_period: int = 1
    loop_num_images: int = 30
    vocab_words: int = 4096
    vocab_max_descriptors: int = 200_000
    min_num_inliers: int = 15
    init_min_tri_angle: float = 8.0
    focal_length_factor: float = 0.8
    refine_principal_point: bool = False
    refine_rounds: int = 4
    refine_max_error_px: float = 2.0
    refine_min_tri_angle: float = 1.0
    refine_loss_px: float = 1.0
    landmark_bundle: bool = True
    landmark_ids: tuple[int, ...] = tuple(range(17, 68))
    landmark_max_error_px: float = 4.0
    landmark_rounds: int = 2
    seed: int = 0
    min_registered_fraction: float = 0.5

    def problems(self) -> list[str]:
        """What is wrong with these settings ([] when usable)."""
        out = []
        if self.camera_model not in CAMERA_MODELS:
            out.append(f"camera model {self.camera_model!r} is not one of {', '.join(CAMERA_MODELS)}")
        if self.pairing not in PAIRINGS:
            out.append(f"pairing {self.pairing!r} is not one of {', '.join(PAIRINGS)}")
        if self.sequential_overlap < 1:
            out.append("sequential_overlap must be at least 1")
        if not 0.0 < self.min_registered_fraction <= 1.0:
            out.append("min_registered_fraction must lie in (0, 1]")
        return out


@dataclass
class FrameSet:
    """The ingested frames COLMAP sees.

    Fields:
        names: K image names ``{k:05d}.png`` (relative to the frames folder).
        segments: K segment names ("" when the capture has none).
        width, height: frame size.
    """

    names: list[str]
    segments: list[str]
    width: int
    height: int

    def neutral(self, neutral_segments: Sequence[str] = NEUTRAL_SEGMENTS) -> np.ndarray:
        """[K] bool: frames of a still head (a neutral segment, or no segment at all)."""
        return np.array([s in neutral_segments or s == NO_SEGMENT for s in self.segments], bool)

    def labels_orbit(self, neutral_segments: Sequence[str] = NEUTRAL_SEGMENTS) -> bool:
        """Whether the capture names a still-head segment (a bundle's labels, not a plain video)."""
        return any(s in neutral_segments for s in self.segments)


COLMAP_LOG_LEVELS = {"info": 0, "warning": 1, "error": 2}  # glog severities


def set_colmap_log_level(name: str) -> None:
    """Lowest severity COLMAP logs to stderr: ``info`` (every mapper step), ``warning`` or ``error``."""
    pycolmap.logging.minloglevel = COLMAP_LOG_LEVELS[name]
