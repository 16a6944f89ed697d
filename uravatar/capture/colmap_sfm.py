"""Stage 02_colmap: structure from motion over the ingested frames with pycolmap, and the
similarity that puts the model into the metric head frame.

Pipeline (:func:`run_sfm`, :func:`landmark_bundle_adjustment`, then :func:`align_to_template`):

1. COLMAP masks (:func:`colmap_mask`) from the 01_landmarks person masks, per
   :data:`MASK_MODES`: ``static`` (default) keeps everything in the neutral orbit, where the
   head is as still as the room, but the silhouette band (features there straddle two
   depths), and ignores the (dilated) person in the other segments,
   where the face and neck move; ``head`` keeps only the (eroded) person in the neutral orbit
   and ignores the other segments entirely (they then do not register; 03_head_pose tracks
   them by PnP); ``none`` keeps every pixel.
2. SIFT features (``pycolmap.extract_features``; Lowe, IJCV 2004) with one shared camera
   (``CameraMode.SINGLE``, SIMPLE_RADIAL by default; a phone video has one lens and one zoom),
   its focal length initialised from the ingest's provided intrinsics when there are any,
   else at ``SfmSettings.focal_length_factor`` × the longer image side.
3. Matching of a video (``SfmSettings.pairing``): COLMAP's sequential matcher links each
   frame to the next ``sequential_overlap`` frames; loop closure, which COLMAP does with a
   pretrained vocabulary tree we do not have offline, is done either by exhaustive matching
   (captures of at most ``exhaustive_max_frames`` frames: every pair of an orbit is tried,
   so frames far apart in time but close on the orbit are matched for certain), or, for
   longer captures, by sequential matching with COLMAP's own loop detection against a
   vocabulary tree built from this capture's descriptors (``pycolmap.VisualIndex``,
   Nistér & Stewénius, CVPR 2006; Schönberger et al., ACCV 2016).
4. Incremental mapping (``pycolmap.incremental_mapping``; Schönberger & Frahm, "Structure-
   from-Motion Revisited", CVPR 2016) with the shared intrinsics (focal length and
   distortion; principal point optional) refined by bundle adjustment; the largest model
   is kept and refined once more (:func:`refine_model`: tighter outlier filtering and a
   robust global bundle adjustment), then with the neutral orbit's landmarks as extra,
   orbit-long tracks (:func:`landmark_bundle_adjustment`).
5. Alignment to the head frame: the uravatar-70 landmarks of the registered neutral frames
   are triangulated (:mod:`uravatar.capture.triangulation`) and mapped by a robust
   similarity onto the template's 68 skin landmarks.

Pixel conventions: COLMAP puts the centre of the top-left pixel at (0.5, 0.5), OpenCV and
the rest of uravatar at (0, 0). Landmarks get +0.5 before COLMAP unprojects them and
``cameras.json`` gives OpenCV intrinsics (cx, cy − 0.5).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from uravatar.capture import triangulation as tri
from uravatar.capture.ingest_frames import FRAMES_CSV, read_ingested_frames
from uravatar.io.arrays import load_npz
from uravatar.io.errors import StageInputError
from uravatar.io.images import read_png, write_png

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
_DISTORTION = {
    "SIMPLE_PINHOLE": lambda p: [0.0] * 5,
    "PINHOLE": lambda p: [0.0] * 5,
    "SIMPLE_RADIAL": lambda p: [p[3], 0.0, 0.0, 0.0, 0.0],
    "RADIAL": lambda p: [p[3], p[4], 0.0, 0.0, 0.0],
    "OPENCV": lambda p: [p[4], p[5], p[6], p[7], 0.0],
}
CAMERA_MODELS = tuple(_DISTORTION)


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


# ----------------------------------------------------------------------------- inputs


SKIN_LANDMARKS = 68  # the uravatar-70 skin points; the last two (irises) move with the gaze


@dataclass
class LandmarkInputs:
    """What 02_colmap reads from 01_landmarks: points [K, 70, 2] (OpenCV pixels), confidence
    [K, 70], valid [K], and the person masks (K uint8 [H, W], at the frame size)."""

    points: np.ndarray
    confidence: np.ndarray
    valid: np.ndarray
    masks: list[np.ndarray]


def _input_error(subject: str, problem: str, fix: str) -> StageInputError:
    return StageInputError(STAGE, subject, problem, fix)


def read_frame_set(subject: str, ingest_dir: Path) -> FrameSet:
    """The 00_ingest frames and their segments (frames.csv; "" when the capture has none).

    Raises StageInputError when frames are missing or misnumbered, or frames.csv disagrees."""
    ingest_dir = Path(ingest_dir)
    rerun = f"rerun the ingest stage (delete {ingest_dir})"
    frames_dir = ingest_dir / "frames"
    names = sorted(p.name for p in frames_dir.glob("*.png")) if frames_dir.is_dir() else []
    if not names:
        raise _input_error(subject, f"{frames_dir} holds no frames", rerun)
    if names != [f"{k:05d}.png" for k in range(len(names))]:
        raise _input_error(
            subject, f"{frames_dir} does not hold frames named 00000.png..{len(names) - 1:05d}.png", rerun
        )
    segments = [NO_SEGMENT] * len(names)
    ingested = read_ingested_frames(ingest_dir, subject, STAGE)
    if ingested is not None:
        if ingested.count != len(names):
            raise _input_error(
                subject,
                f"{ingest_dir / FRAMES_CSV} lists {ingested.count} written frames but {frames_dir} holds {len(names)}",
                rerun,
            )
        segments = [str(segment) for segment in ingested.segment]
    first = read_png(frames_dir / names[0])
    return FrameSet(names=names, segments=segments, width=int(first.shape[1]), height=int(first.shape[0]))


def read_landmark_inputs(subject: str, landmarks_dir: Path, frames: FrameSet) -> LandmarkInputs:
    """01_landmarks' landmarks.npz and masks/ for the ingested ``frames``.

    Raises StageInputError when they are missing or do not match the frames."""
    landmarks_dir = Path(landmarks_dir)
    rerun = f"rerun the landmarks stage (delete {landmarks_dir})"
    path = landmarks_dir / "landmarks.npz"
    if not path.is_file():
        raise _input_error(subject, f"{path} does not exist", rerun)
    arrays = load_npz(path)
    count = len(frames.names)
    points, confidence, valid = arrays.get("points"), arrays.get("confidence"), arrays.get("valid")
    if (
        points is None
        or points.ndim != 3
        or points.shape[0] != count
        or points.shape[1] < SKIN_LANDMARKS
        or confidence is None
        or confidence.shape != points.shape[:2]
        or valid is None
        or len(valid) != count
    ):
        raise _input_error(
            subject,
            f"{path} does not hold points [{count}, 70, 2], confidence and valid for the {count} ingested frames",
            rerun,
        )
    masks = []
    for name in frames.names:
        mask_path = landmarks_dir / "masks" / name
        if not mask_path.is_file():
            raise _input_error(subject, f"{mask_path} is missing", rerun)
        mask = read_png(mask_path)
        mask = mask[..., 0] if mask.ndim == 3 else mask
        if mask.shape != (frames.height, frames.width):
            mask = cv2.resize(mask, (frames.width, frames.height), interpolation=cv2.INTER_NEAREST)
        masks.append(mask)
    return LandmarkInputs(
        np.asarray(points, np.float64), np.asarray(confidence, np.float64), np.asarray(valid, bool), masks
    )


# ----------------------------------------------------------------------------- masks


def _margin_kernel(width: int, height: int, margin: float) -> np.ndarray | None:
    radius = int(round(margin * max(width, height)))
    return (
        cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1)) if radius > 0 else None
    )


def colmap_mask(person: np.ndarray, neutral: bool, mode: str, margin: float) -> np.ndarray:
    """One COLMAP mask (uint8 [H, W], 0 = no features there) from a person mask (uint8,
    > 0 = person) for a frame of a neutral segment or not, per mask ``mode`` (module docstring).
    In ``static`` mode the neutral frames lose only a band of ``margin`` either side of the
    silhouette: a feature there mixes head and room, two depths, and is no 3D point (on the
    tiny scan such features bent the orbit by up to 2°)."""
    height, width = person.shape[:2]
    fg = (person > 0).astype(np.uint8)
    kernel = _margin_kernel(width, height, margin)
    if mode == MASK_NONE:
        return np.full((height, width), MASK_KEEP, np.uint8)
    if mode == MASK_STATIC and neutral:
        if kernel is None:
            return np.full((height, width), MASK_KEEP, np.uint8)
        band = (cv2.dilate(fg, kernel) > 0) & ~(cv2.erode(fg, kernel) > 0)
        return np.where(band, MASK_IGNORE, MASK_KEEP).astype(np.uint8)
    if mode == MASK_STATIC:
        grown = cv2.dilate(fg, kernel) if kernel is not None else fg
        return np.where(grown > 0, MASK_IGNORE, MASK_KEEP).astype(np.uint8)
    if mode == MASK_HEAD:
        if not neutral:
            return np.full((height, width), MASK_IGNORE, np.uint8)
        shrunk = cv2.erode(fg, kernel) if kernel is not None else fg
        return np.where(shrunk > 0, MASK_KEEP, MASK_IGNORE).astype(np.uint8)
    raise ValueError(f"unknown mask mode {mode!r}; use one of {MASK_MODES}")


def write_colmap_masks(
    mask_dir: Path,
    frames: FrameSet,
    person_masks: Sequence[np.ndarray],
    mode: str,
    margin: float,
    neutral_segments: Sequence[str] = NEUTRAL_SEGMENTS,
) -> None:
    """COLMAP's mask files ``{image name}.png`` in ``mask_dir`` (COLMAP's naming)."""
    neutral = frames.neutral(neutral_segments)
    for name, person, is_neutral in zip(frames.names, person_masks, neutral):
        write_png(mask_dir / f"{name}.png", colmap_mask(person, bool(is_neutral), mode, margin))


# ----------------------------------------------------------------------------- COLMAP run


@dataclass
class SfmResult:
    """A COLMAP run: the largest reconstruction, the number of models found, the matching
    strategy used, and database counts: image pairs matched, verified (at least
    ``min_num_inliers`` inliers), and verified loop pairs (frames more than
    ``sequential_overlap`` apart in time), mean features per image."""

    reconstruction: pycolmap.Reconstruction | None
    models: int
    pairing: str
    matched_pairs: int
    verified_pairs: int
    loop_pairs: int
    features_per_image: float


def camera_params_from_intrinsics(model: str, intrinsics: dict | None, width: int, height: int) -> str:
    """COLMAP's ``camera_params`` string initialising ``model`` from provided pinhole
    intrinsics ``{fx, fy, cx, cy, width, height, plausible}`` (OpenCV pixel centres), or ""
    (COLMAP's own guess: f = 1.2 · max(W, H), centred principal point) when there are none
    usable for this frame size."""
    if not intrinsics or not intrinsics.get("plausible", True):
        return ""
    if int(intrinsics.get("width", width)) != width or int(intrinsics.get("height", height)) != height:
        return ""
    fx, fy = float(intrinsics["fx"]), float(intrinsics["fy"])
    cx, cy = float(intrinsics["cx"]) + COLMAP_PIXEL_OFFSET, float(intrinsics["cy"]) + COLMAP_PIXEL_OFFSET
    f = 0.5 * (fx + fy)
    values = {
        "SIMPLE_PINHOLE": [f, cx, cy],
        "PINHOLE": [fx, fy, cx, cy],
        "SIMPLE_RADIAL": [f, cx, cy, 0.0],
        "RADIAL": [f, cx, cy, 0.0, 0.0],
        "OPENCV": [fx, fy, cx, cy, 0.0, 0.0, 0.0, 0.0],
    }[model]
    return ",".join(f"{v:.6f}" for v in values)


def _extraction_options(settings: SfmSettings, threads: int) -> pycolmap.FeatureExtractionOptions:
    options = pycolmap.FeatureExtractionOptions()
    options.num_threads = threads
    options.use_gpu = False
    options.sift.max_num_features = settings.max_num_features
    options.sift.peak_threshold = settings.peak_threshold
    options.sift.first_octave = settings.first_octave
    return options


def _matching_options(threads: int) -> pycolmap.FeatureMatchingOptions:
    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = threads
    options.use_gpu = False
    return options


def _verification_options(settings: SfmSettings) -> pycolmap.TwoViewGeometryOptions:
    options = pycolmap.TwoViewGeometryOptions()
    options.min_num_inliers = settings.min_num_inliers
    options.ransac.random_seed = settings.seed
    return options


def resolve_pairing(settings: SfmSettings, count: int) -> str:
    """The matching strategy for ``count`` frames (see :class:`SfmSettings`.pairing)."""
    if settings.pairing != PAIRING_AUTO:
        return settings.pairing
    return PAIRING_EXHAUSTIVE if count <= settings.exhaustive_max_frames else PAIRING_SEQUENTIAL


def build_vocab_tree(database_path: Path, out_path: Path, settings: SfmSettings, threads: int) -> int:
    """A vocabulary tree of this capture's own SIFT descriptors (``pycolmap.VisualIndex``),
    written where COLMAP's loop detection reads it; returns its number of visual words."""
    rng = np.random.default_rng(settings.seed)
    chunks = []
    with pycolmap.Database.open(database_path) as db:
        for image in db.read_all_images():
            data = db.read_descriptors(image.image_id).to_float().data
            if len(data):
                chunks.append(np.asarray(data, np.float32))
    if not chunks:
        return 0
    descriptors = np.concatenate(chunks)
    if len(descriptors) > settings.vocab_max_descriptors:
        descriptors = descriptors[
            np.sort(rng.choice(len(descriptors), settings.vocab_max_descriptors, replace=False))
        ]
    words = int(max(16, min(settings.vocab_words, len(descriptors) // 40)))
    index = pycolmap.VisualIndex.create(descriptors.shape[1], 64)
    build = pycolmap.VisualIndex.BuildOptions()
    build.num_visual_words = words
    build.num_threads = threads
    index.build(build, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT, descriptors))
    index.write(out_path)
    return index.num_visual_words()


def verified_pairs(database_path: Path, frames: FrameSet, settings: SfmSettings) -> tuple[int, int, int]:
    """(matched pairs, verified pairs, verified loop pairs) in a COLMAP database."""
    with pycolmap.Database.open(database_path) as db:
        matched = int(db.num_matched_image_pairs())
        index = {
            image.image_id: frames.names.index(image.name)
            for image in db.read_all_images()
            if image.name in frames.names
        }
        pair_ids, inliers = db.read_two_view_geometry_num_inliers()
    verified = loops = 0
    for pair_id, count in zip(pair_ids, inliers):
        if count < settings.min_num_inliers:
            continue
        verified += 1
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        loops += int(abs(index.get(a, 0) - index.get(b, 0)) > settings.sequential_overlap)
    return matched, verified, loops


def _mapping_options(settings: SfmSettings, threads: int) -> pycolmap.IncrementalPipelineOptions:
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = threads
    options.random_seed = settings.seed
    options.multiple_models = True
    options.min_num_matches = settings.min_num_inliers
    options.ba_refine_focal_length = True
    options.ba_refine_extra_params = True
    options.ba_refine_principal_point = settings.refine_principal_point
    options.mapper.init_min_tri_angle = settings.init_min_tri_angle
    options.mapper.random_seed = settings.seed
    options.mapper.num_threads = threads
    options.triangulation.random_seed = settings.seed
    return options


def run_sfm(
    frames_dir: Path,
    frames: FrameSet,
    mask_dir: Path | None,
    work_dir: Path,
    settings: SfmSettings,
    threads: int,
    provided_intrinsics: dict | None = None,
) -> SfmResult:
    """Features, matching and incremental mapping of ``frames`` (module docstring, steps 2-4).

    Args:
        frames_dir: folder holding the images ``frames.names``.
        mask_dir: COLMAP masks (:func:`write_colmap_masks`), or None for none.
        work_dir: scratch folder for the database (and the vocabulary tree).
        threads: CPU threads for every COLMAP stage.
        provided_intrinsics: pinhole intrinsics an importer read (capture.json), to start from.

    Returns:
        The largest reconstruction (None when nothing registered) and counts.
    """
    pycolmap.set_random_seed(settings.seed)
    threads = max(1, int(threads))
    database = work_dir / DATABASE_NAME
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = settings.camera_model
    reader.camera_params = camera_params_from_intrinsics(
        settings.camera_model, provided_intrinsics, frames.width, frames.height
    )
    reader.default_focal_length_factor = settings.focal_length_factor
    if mask_dir is not None:
        reader.mask_path = str(mask_dir)
    pycolmap.extract_features(
        database,
        frames_dir,
        image_names=list(frames.names),
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=_extraction_options(settings, threads),
        device=pycolmap.Device.cpu,
    )
    with pycolmap.Database.open(database) as db:
        keypoints = db.num_keypoints()
        images = max(db.num_images(), 1)
    pairing = resolve_pairing(settings, len(frames.names))
    matching, verification = _matching_options(threads), _verification_options(settings)
    if pairing == PAIRING_EXHAUSTIVE:
        pycolmap.match_exhaustive(
            database, matching_options=matching, verification_options=verification, device=pycolmap.Device.cpu
        )
    else:
        pairs = pycolmap.SequentialPairingOptions()
        pairs.overlap = settings.sequential_overlap
        pairs.quadratic_overlap = True
        pairs.num_threads = threads
        words = build_vocab_tree(database, work_dir / VOCAB_TREE_NAME, settings, threads) if keypoints else 0
        if words:
            pairs.loop_detection = True
            pairs.loop_detection_period = settings.loop_period
            pairs.loop_detection_num_images = settings.loop_num_images
            pairs.vocab_tree_path = str(work_dir / VOCAB_TREE_NAME)
        pycolmap.match_sequential(
            database,
            matching_options=matching,
            pairing_options=pairs,
            verification_options=verification,
            device=pycolmap.Device.cpu,
        )
    matched, verified, loops = verified_pairs(database, frames, settings)
    LOG.info(
        "%d images, %.0f features each, %s matching: %d pairs matched, %d verified (%d loop pairs, over %d frames apart)",
        images,
        keypoints / images,
        pairing,
        matched,
        verified,
        loops,
        settings.sequential_overlap,
    )
    models = (
        pycolmap.incremental_mapping(
            database, frames_dir, work_dir / "sparse", options=_mapping_options(settings, threads)
        )
        if verified
        else {}
    )
    best = max(models.values(), key=lambda r: r.num_reg_images(), default=None)
    if best is not None:
        refine_model(best, settings, threads)
    return SfmResult(best, len(models), pairing, matched, verified, loops, keypoints / images)


def _bundle_options(
    settings: SfmSettings, threads: int, intrinsics: bool = True, poses: bool = True
) -> pycolmap.BundleAdjustmentOptions:
    """Global bundle adjustment with a Cauchy loss of scale ``refine_loss_px``."""
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.refine_focal_length = intrinsics
    options.refine_extra_params = intrinsics
    options.refine_principal_point = intrinsics and settings.refine_principal_point
    options.refine_rig_from_world = poses
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.loss_function_scale = settings.refine_loss_px
    options.ceres.solver_options.num_threads = max(1, int(threads))
    return options


def _global_bundle(
    reconstruction: pycolmap.Reconstruction, options: pycolmap.BundleAdjustmentOptions, fix_gauge: bool = True
) -> None:
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in reconstruction.reg_image_ids():
        config.add_image(image_id)
    if fix_gauge:
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    pycolmap.create_default_bundle_adjuster(options, config, reconstruction).solve()


def _filter_points(reconstruction: pycolmap.Reconstruction, settings: SfmSettings) -> int:
    return int(
        pycolmap.ObservationManager(reconstruction).filter_all_points3D(
            settings.refine_max_error_px, settings.refine_min_tri_angle
        )
    )


def refine_model(reconstruction: pycolmap.Reconstruction, settings: SfmSettings, threads: int = 1) -> None:
    """Robust final refinement (see :class:`SfmSettings`.refine_rounds), in place: filter
    observations and points, then a global bundle adjustment with a Cauchy loss, shared
    intrinsics free, gauge fixed by two cameras."""
    for _ in range(settings.refine_rounds):
        _filter_points(reconstruction, settings)
        _global_bundle(reconstruction, _bundle_options(settings, threads))
    _filter_points(reconstruction, settings)


# ----------------------------------------------------------------------------- reading the model


@dataclass
class RegisteredFrame:
    """One registered frame in COLMAP's frame: output index k, R [3, 3], t [3] world→camera."""

    k: int
    R: np.ndarray
    t: np.ndarray


def registered_frames(
    reconstruction: pycolmap.Reconstruction | None, frames: FrameSet
) -> list[RegisteredFrame]:
    """The registered frames, in k order."""
    if reconstruction is None:
        return []
    index = {name: k for k, name in enumerate(frames.names)}
    out = []
    for image_id in reconstruction.reg_image_ids():
        image = reconstruction.image(image_id)
        if image.name not in index:
            continue
        pose = image.cam_from_world()
        out.append(
            RegisteredFrame(
                index[image.name],
                np.asarray(pose.rotation.matrix(), np.float64),
                np.asarray(pose.translation, np.float64),
            )
        )
    return sorted(out, key=lambda f: f.k)


def shared_camera(reconstruction: pycolmap.Reconstruction) -> pycolmap.Camera:
    """The one camera all images share (CameraMode.SINGLE)."""
    cameras = list(reconstruction.cameras.values())
    if len(cameras) != 1:
        raise ValueError(f"expected one shared camera, the model has {len(cameras)}")
    return cameras[0]


def opencv_intrinsics(camera: pycolmap.Camera) -> tuple[np.ndarray, list[float]]:
    """K [3, 3] in OpenCV pixel coordinates (pixel centres at integers) and distortion in
    OpenCV order [k1, k2, p1, p2, k3] of a COLMAP camera (one of CAMERA_MODELS)."""
    K = np.asarray(camera.calibration_matrix(), np.float64).copy()
    K[0, 2] -= COLMAP_PIXEL_OFFSET
    K[1, 2] -= COLMAP_PIXEL_OFFSET
    return K, [float(v) for v in _DISTORTION[camera.model.name](list(camera.params))]


def normalised_points(camera: pycolmap.Camera, points: np.ndarray) -> np.ndarray:
    """OpenCV pixel coordinates [..., 2] → undistorted normalised camera coordinates
    (NaN stays NaN)."""
    points = np.asarray(points, np.float64)
    flat = points.reshape(-1, 2)
    out = np.full_like(flat, np.nan)
    ok = np.isfinite(flat).all(axis=1)
    if ok.any():
        out[ok] = np.asarray(
            camera.cam_from_img(np.ascontiguousarray(flat[ok] + COLMAP_PIXEL_OFFSET)), np.float64
        )
    return out.reshape(points.shape)


def sparse_points(reconstruction: pycolmap.Reconstruction) -> np.ndarray:
    """[P, 3] the model's 3D points (COLMAP frame)."""
    xyz = [p.xyz for p in reconstruction.points3D.values()]
    return np.asarray(xyz, np.float64).reshape(-1, 3)


# ----------------------------------------------------------------------------- alignment


@dataclass(frozen=True)
class AlignmentSettings:
    """Tunables of the head-frame alignment.

    Fields:
        triangulation: robust triangulation settings; ``max_error`` there is replaced by
            ``max_error_px`` / focal length.
        similarity: robust similarity settings.
        max_error_px: 4 px: a landmark view reprojecting further is an outlier.
        min_views: 3 registered neutral frames with landmarks at least.
        min_landmarks: 20 of the 68 skin landmarks must triangulate.
        max_rms: 0.06 of the template's size: a larger rms residual means the landmarks do not
            form a head (a failed reconstruction), not a subject unlike the template (whose
            face differs from the average by far less).
    """

    triangulation: tri.TriangulationSettings = field(default_factory=tri.TriangulationSettings)
    similarity: tri.SimilaritySettings = field(default_factory=tri.SimilaritySettings)
    max_error_px: float = 4.0
    min_views: int = 3
    min_landmarks: int = 20
    max_rms: float = 0.06


@dataclass
class Alignment:
    """The similarity head ← COLMAP and how it was found.

    Fields:
        transform: x_head = scale · R x_colmap + t.
        landmarks_colmap: [L, 3] triangulated landmarks (COLMAP frame; NaN where it failed).
        triangulated: [L] bool.
        views: number of registered neutral frames used.
        residuals: [L] per-landmark residual after the fit (metres; NaN where not used).
        weights: [L] final robust weights (0 = trimmed or not triangulated).
        rms, median: residual of the kept landmarks (metres).
        reprojection_rms_px: rms reprojection error of the triangulated landmarks.
    """

    transform: tri.Similarity
    landmarks_colmap: np.ndarray
    triangulated: np.ndarray
    views: int
    residuals: np.ndarray
    weights: np.ndarray
    rms: float
    median: float
    reprojection_rms_px: float

    def record(self) -> dict:
        """alignment.json content."""
        kept = self.weights > 0
        return {
            "convention": "x_head = scale * R @ x_colmap + t (metres, head frame of the neutral orbit)",
            "scale": self.transform.scale,
            "R": self.transform.R,
            "t": self.transform.t,
            "residual_rms_m": self.rms,
            "residual_median_m": self.median,
            "landmarks_triangulated": int(self.triangulated.sum()),
            "landmarks_used": int(kept.sum()),
            "views": self.views,
            "landmark_reprojection_rms_px": self.reprojection_rms_px,
            "landmark_residuals_m": [None if not np.isfinite(r) else float(r) for r in self.residuals],
            "landmark_weights": self.weights,
            "landmarks_colmap": [None if not np.isfinite(p).all() else p for p in self.landmarks_colmap],
        }


def _alignment_error(subject: str, problem: str) -> StageInputError:
    return StageInputError(
        STAGE, subject, problem, "the head must be fully in view during the neutral orbit; " + CAPTURE_FIX
    )


def triangulate_neutral_landmarks(
    camera: pycolmap.Camera,
    registered: Sequence[RegisteredFrame],
    neutral: np.ndarray,
    points: np.ndarray,
    confidence: np.ndarray,
    valid: np.ndarray,
    ids: Sequence[int],
    max_error_px: float,
    settings: tri.TriangulationSettings = tri.TriangulationSettings(),
) -> tuple[np.ndarray, list[tri.TriangulatedPoint]]:
    """Robust triangulation (:func:`uravatar.capture.triangulation.triangulate_robust`) of
    landmarks ``ids`` from the registered neutral frames with landmarks.

    Args:
        camera: the shared camera (undistorts the landmarks).
        points, confidence, valid: 01_landmarks arrays ([K, 70, 2] OpenCV pixels, [K, 70], [K]).
        max_error_px: inlier threshold in pixels (replaces ``settings.max_error``).

    Returns:
        ks [V] the output indices of the views used, and one result per landmark id (its
        ``inliers`` index into ks).
    """
    views = [f for f in registered if neutral[f.k] and valid[f.k]]
    ks = np.array([f.k for f in views], dtype=int)
    if len(views) < 2:
        return ks, [
            tri.TriangulatedPoint(np.full(3, np.nan), np.zeros(len(views), bool), float("nan"), 0.0)
            for _ in ids
        ]
    ids = list(ids)
    x = normalised_points(camera, points[ks][:, ids])
    focal = float(camera.mean_focal_length())
    tri_settings = tri.TriangulationSettings(**{**asdict(settings), "max_error": max_error_px / focal})
    R = np.stack([f.R for f in views])
    t = np.stack([f.t for f in views])
    return ks, tri.triangulate_landmarks(R, t, x, confidence[ks][:, ids], tri_settings)


@dataclass
class LandmarkBundleReport:
    """What :func:`landmark_bundle_adjustment` did: landmark tracks and observations added,
    the focal length before and after (px), and the mean SIFT reprojection error after."""

    tracks: int
    observations: int
    focal_before: float
    focal_after: float
    reprojection_error_px: float


def landmark_bundle_adjustment(
    reconstruction: pycolmap.Reconstruction,
    frames: FrameSet,
    neutral: np.ndarray,
    points: np.ndarray,
    confidence: np.ndarray,
    valid: np.ndarray,
    settings: SfmSettings,
    threads: int = 1,
) -> LandmarkBundleReport:
    """Bundle adjustment with the neutral orbit's landmarks as extra tracks, in place.

    In the neutral orbit the head is as still as the room, so each landmark in
    ``settings.landmark_ids`` that triangulates consistently is one more 3D point whose track
    spans the orbit. On a copy of the model the landmark tracks are added (their inlier views
    only) and poses, intrinsics and all points are adjusted ``landmark_rounds`` times (Cauchy
    loss); the poses and intrinsics found are copied back and the model's own SIFT points
    re-adjusted to them (poses and intrinsics fixed) and filtered. The model written keeps
    only COLMAP's SIFT points and observations.
    """
    camera = shared_camera(reconstruction)
    focal_before = float(camera.mean_focal_length())
    registered = registered_frames(reconstruction, frames)
    ks, results = triangulate_neutral_landmarks(
        camera,
        registered,
        neutral,
        points,
        confidence,
        valid,
        settings.landmark_ids,
        settings.landmark_max_error_px,
    )
    work = pycolmap.Reconstruction(reconstruction)
    image_ids = {work.image(i).name: i for i in work.reg_image_ids()}
    tracks = observations = 0
    for j, result in zip(settings.landmark_ids, results):
        if not result.ok:
            continue
        track = pycolmap.Track()
        for v in np.flatnonzero(result.inliers):
            image = work.image(image_ids[frames.names[ks[v]]])
            image.points2D.append(
                pycolmap.Point2D(np.asarray(points[ks[v], j], np.float64) + COLMAP_PIXEL_OFFSET)
            )
            track.add_element(image.image_id, image.num_points2D() - 1)
        work.add_point3D(result.X, track)
        tracks += 1
        observations += int(result.inliers.sum())
    if tracks:
        for _ in range(settings.landmark_rounds):
            _global_bundle(work, _bundle_options(settings, threads))
        for image_id in reconstruction.reg_image_ids():
            reconstruction.image(image_id).frame.rig_from_world = work.image(image_id).frame.rig_from_world
        for camera_id in reconstruction.cameras:
            reconstruction.cameras[camera_id].params = work.cameras[camera_id].params
        _global_bundle(
            reconstruction, _bundle_options(settings, threads, intrinsics=False, poses=False), fix_gauge=False
        )
        _filter_points(reconstruction, settings)
    return LandmarkBundleReport(
        tracks,
        observations,
        focal_before,
        float(shared_camera(reconstruction).mean_focal_length()),
        float(reconstruction.compute_mean_reprojection_error()),
    )


def align_to_template(
    subject: str,
    camera: pycolmap.Camera,
    registered: Sequence[RegisteredFrame],
    neutral: np.ndarray,
    points: np.ndarray,
    confidence: np.ndarray,
    valid: np.ndarray,
    template_landmarks: np.ndarray,
    template_size: float,
    settings: AlignmentSettings = AlignmentSettings(),
) -> Alignment:
    """Triangulate the neutral frames' landmarks and fit head ← COLMAP.

    Args:
        camera: the shared COLMAP camera (undistorts the landmarks).
        registered: registered frames (COLMAP frame).
        neutral: [K] bool, frames of the still head.
        points, confidence, valid: 01_landmarks arrays ([K, 70, 2] OpenCV pixels, [K, 70], [K]).
        template_landmarks: [L, 3] the template's landmarks to align to (the 68 skin ones);
            the first L landmarks of ``points`` correspond.
        template_size: the template's head size (metres), the unit of ``max_rms``.

    Raises:
        StageInputError when too few views or landmarks are usable or the fit is poor.
    """
    count = len(template_landmarks)
    ks, results = triangulate_neutral_landmarks(
        camera,
        registered,
        neutral,
        points,
        confidence,
        valid,
        range(count),
        settings.max_error_px,
        settings.triangulation,
    )
    if len(ks) < settings.min_views:
        raise _alignment_error(
            subject,
            f"only {len(ks)} registered neutral frames have landmarks; at least {settings.min_views} are needed to triangulate them",
        )
    focal = float(camera.mean_focal_length())
    ok = np.array([r.ok for r in results])
    X = np.stack([r.X for r in results])
    if ok.sum() < settings.min_landmarks:
        raise _alignment_error(
            subject,
            f"only {int(ok.sum())} of {count} landmarks triangulate consistently from {len(ks)} registered neutral frames; at least {settings.min_landmarks} are needed",
        )
    rms_px = float(np.sqrt(np.nanmean([r.rms**2 for r in results if r.ok]))) * focal
    try:
        fit = tri.robust_similarity(X, template_landmarks, np.where(ok, 1.0, 0.0), settings.similarity)
    except ValueError as exc:
        raise _alignment_error(
            subject, f"no similarity maps the triangulated landmarks onto the template ({exc})"
        ) from exc
    kept = fit.weights > 0
    median = float(np.median(fit.residuals[kept]))
    if fit.rms > settings.max_rms * template_size:
        raise _alignment_error(
            subject,
            f"the triangulated landmarks do not fit the template head (rms {fit.rms * 1000:.1f} mm, more than {settings.max_rms * template_size * 1000:.1f} mm)",
        )
    return Alignment(fit.transform, X, ok, len(ks), fit.residuals, fit.weights, fit.rms, median, rms_px)


def head_frame_cameras(
    alignment: Alignment, camera: pycolmap.Camera, registered: Sequence[RegisteredFrame], frames: FrameSet
) -> list[dict]:
    """cameras.json ``frames``: every registered frame world→camera in the metric head frame."""
    K, dist = opencv_intrinsics(camera)
    out = []
    for f in registered:
        R, t = alignment.transform.transform_camera(f.R, f.t)
        out.append(
            {
                "output": f.k,
                "name": frames.names[f.k],
                "segment": frames.segments[f.k],
                "K": K,
                "dist": dist,
                "R": R,
                "t": t,
                "width": frames.width,
                "height": frames.height,
            }
        )
    return out


# ----------------------------------------------------------------------------- report


def sfm_report(
    result: SfmResult, registered: Sequence[RegisteredFrame], frames: FrameSet, neutral: np.ndarray
) -> dict:
    """report.json's SfM part: registered frames (all and per segment), reprojection error,
    track length, points, the shared camera."""
    rec = result.reconstruction
    reg = {f.k for f in registered}
    per_segment: dict[str, dict] = {}
    for k, segment in enumerate(frames.segments):
        entry = per_segment.setdefault(segment or "none", {"frames": 0, "registered": 0})
        entry["frames"] += 1
        entry["registered"] += int(k in reg)
    n_neutral = int(neutral.sum())
    reg_neutral = int(sum(neutral[k] for k in reg))
    report = {
        "frames": len(frames.names),
        "registered": len(reg),
        "registered_fraction": len(reg) / max(len(frames.names), 1),
        "neutral_frames": n_neutral,
        "registered_neutral": reg_neutral,
        "registered_neutral_fraction": reg_neutral / max(n_neutral, 1),
        "segments": per_segment,
        "unregistered": [frames.names[k] for k in range(len(frames.names)) if k not in reg],
        "models": result.models,
        "pairing": result.pairing,
        "matched_pairs": result.matched_pairs,
        "verified_pairs": result.verified_pairs,
        "loop_pairs": result.loop_pairs,
        "features_per_image": result.features_per_image,
    }
    if rec is not None:
        camera = shared_camera(rec)
        report.update(
            mean_reprojection_error_px=float(rec.compute_mean_reprojection_error()),
            mean_track_length=float(rec.compute_mean_track_length()),
            points3D=int(rec.num_points3D()),
            mean_observations_per_image=float(rec.compute_mean_observations_per_reg_image()),
            camera={
                "model": camera.model.name,
                "params": list(map(float, camera.params)),
                "focal_px": float(camera.mean_focal_length()),
            },
        )
    return report


def enough_registered(
    registered: Sequence[RegisteredFrame], neutral: np.ndarray, settings: SfmSettings
) -> bool:
    """At least ``min_registered_fraction`` of the neutral frames (and two) registered."""
    need = math.ceil(settings.min_registered_fraction * int(neutral.sum()))
    return int(neutral.sum()) > 0 and int(sum(neutral[f.k] for f in registered)) >= max(need, 2)


def require_registration(
    subject: str, registered: Sequence[RegisteredFrame], neutral: np.ndarray, settings: SfmSettings
) -> None:
    """StageInputError when fewer than ``min_registered_fraction`` of the neutral frames registered."""
    n_neutral = int(neutral.sum())
    reg_neutral = int(sum(neutral[f.k] for f in registered))
    need = math.ceil(settings.min_registered_fraction * n_neutral)
    if n_neutral == 0:
        raise StageInputError(
            STAGE,
            subject,
            "00_ingest holds no frame of a neutral segment",
            "ingest a capture with a neutral orbit of the still head",
        )
    if reg_neutral < max(need, 2):
        raise StageInputError(
            STAGE,
            subject,
            f"structure from motion registered only {reg_neutral} of {n_neutral} neutral-orbit frames ({len(registered)} frames in all); at least {need} are needed",
            CAPTURE_FIX,
        )


def preview_figure(
    path: Path,
    alignment: Alignment,
    cameras: Sequence[dict],
    points_head: np.ndarray,
    template_landmarks: np.ndarray,
    neutral_segments: Sequence[str] = NEUTRAL_SEGMENTS,
) -> None:
    """preview.png: top-down (x–z plane of the head frame) camera centres, viewing directions
    and sparse points, with the template's landmarks."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    R = np.array([c["R"] for c in cameras]).reshape(-1, 3, 3)
    t = np.array([c["t"] for c in cameras]).reshape(-1, 3)
    centres = tri.camera_centres(R, t)
    neutral = np.array(
        [c["segment"] in neutral_segments or c["segment"] == NO_SEGMENT for c in cameras], bool
    )
    fig, ax = plt.subplots(figsize=(6, 6), dpi=110)
    if len(points_head):
        radius = 5.0 * float(np.median(np.linalg.norm(centres, axis=1))) if len(centres) else 1.0
        near = np.linalg.norm(points_head, axis=1) < radius
        ax.scatter(
            points_head[near, 0], points_head[near, 2], s=1, c="0.6", label="sparse points", rasterized=True
        )
    ax.scatter(
        template_landmarks[:, 0], template_landmarks[:, 2], s=6, c="tab:red", label="template landmarks"
    )
    for mask, colour, label in (
        (neutral, "tab:blue", "neutral orbit"),
        (~neutral, "tab:orange", "other segments"),
    ):
        if mask.any():
            ax.plot(centres[mask, 0], centres[mask, 2], "o-", ms=3, lw=0.8, c=colour, label=label)
            forward = R[mask, 2, :]  # camera z axis in the head frame
            ax.quiver(
                centres[mask, 0],
                centres[mask, 2],
                forward[:, 0],
                forward[:, 2],
                color=colour,
                scale=25,
                width=0.003,
            )
    ax.set_xlabel("x (m, subject's left)")
    ax.set_ylabel("z (m, out of the face)")
    ax.set_aspect("equal")
    ax.set_title(f"{len(cameras)} registered cameras, alignment rms {alignment.rms * 1000:.1f} mm")
    ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
