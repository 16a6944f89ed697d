"""Running COLMAP through pycolmap: feature extraction, matching (exhaustive, sequential, vocabulary tree), verification, incremental mapping, bundle adjustment."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from uravatar.capture.colmap_sfm.settings import (
    COLMAP_PIXEL_OFFSET,
    DATABASE_NAME,
    LOG,
    PAIRING_AUTO,
    PAIRING_EXHAUSTIVE,
    PAIRING_SEQUENTIAL,
    VOCAB_TREE_NAME,
    FrameSet,
    SfmSettings,
)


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


def _match(
    database: Path, work_dir: Path, pairing: str, settings: SfmSettings, threads: int, keypoints: int
) -> None:
    """Feature matching into ``database``: exhaustive, or sequential with loop detection through a
    vocabulary tree built on the capture's own features (when it has any)."""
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
    _match(database, work_dir, pairing, settings, threads, keypoints)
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


def bundle_options(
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


def global_bundle(
    reconstruction: pycolmap.Reconstruction, options: pycolmap.BundleAdjustmentOptions, fix_gauge: bool = True
) -> None:
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in reconstruction.reg_image_ids():
        config.add_image(image_id)
    if fix_gauge:
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    pycolmap.create_default_bundle_adjuster(options, config, reconstruction).solve()


def filter_points(reconstruction: pycolmap.Reconstruction, settings: SfmSettings) -> int:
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
        filter_points(reconstruction, settings)
        global_bundle(reconstruction, bundle_options(settings, threads))
    filter_points(reconstruction, settings)
