"""Stage 02_colmap: pycolmap SfM of the synthetic phone scan against its hidden ground truth,
the triangulation / similarity math on exact references, masks, and bad input.

The scan is made here (module fixture): the tiny preset of config/config.yaml with a shorter
expression segment (the acceptance figures concern the neutral orbit), then ingest and
landmarks, then the step. Only this test reads ground_truth/; the step gets the 00_ingest
and 01_landmarks folders.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pycolmap
import pytest
import yaml

from conftest import REPO, synthesize_phone_scan
from uravatar.capture import similarity as sim
from uravatar.capture import triangulation as tri
from uravatar.capture.colmap_sfm.inputs import read_frame_set, read_landmark_inputs
from uravatar.capture.colmap_sfm.masks import colmap_mask, write_colmap_masks
from uravatar.capture.colmap_sfm.model import normalised_points, opencv_intrinsics, registered_frames
from uravatar.capture.colmap_sfm.reconstruction import camera_params_from_intrinsics, resolve_pairing, run_sfm
from uravatar.capture.colmap_sfm.settings import (
    MASK_HEAD,
    MASK_NONE,
    MASK_STATIC,
    PAIRING_EXHAUSTIVE,
    PAIRING_SEQUENTIAL,
    SfmSettings,
)
from uravatar.config import ScalePreset
from uravatar.geometry.head_template import head_template
from uravatar.io.arrays import save_npz
from uravatar.io.atomic import atomic_write_json
from uravatar.io.errors import StageInputError
from uravatar.io.images import write_png
from uravatar.io.manifest import read_manifest
from uravatar.steps import colmap as colmap_step
from uravatar.steps import ingest, landmarks

SUBJECT = "p1"
SEED = 5
EXPRESSION_FRAMES = 12  # tiny has 30; fewer keeps the test short, the orbit is unchanged
THREADS = 2
# COLMAP's multi-threaded matching and mapping are not deterministic: with 2 threads the same
# inputs once registered 60 of 60 frames at a median 0.22° and once 50 of 60 at 1.14° (a full
# fresh-clone suite). One thread makes the reconstruction the tests judge the same every run.
COLMAP_THREADS = 1


def _tiny_preset() -> ScalePreset:
    config = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    preset = ScalePreset.from_config(config)
    return replace(preset, expression_frames=EXPRESSION_FRAMES)


def _template_args(preset: ScalePreset) -> list[str]:
    return [
        "--template-columns",
        str(preset.template_columns),
        "--template-rows",
        str(preset.template_rows),
        "--eye-segments",
        str(preset.eye_segments),
    ]


def _colmap_args(
    subject: str, ingest_dir: Path, landmarks_dir: Path, out: Path, preset: ScalePreset, *extra: str
) -> list[str]:
    return [
        "--subject",
        subject,
        "--ingest",
        str(ingest_dir),
        "--landmarks",
        str(landmarks_dir),
        "--mask-mode",
        "static",
        "--out",
        str(out),
        "--threads",
        str(COLMAP_THREADS),
        *_template_args(preset),
        *extra,
    ]


@pytest.fixture(scope="module")
def preset() -> ScalePreset:
    return _tiny_preset()


@pytest.fixture(scope="module")
def scan(tmp_path_factory, preset) -> dict:
    """The synthetic scan, its 00_ingest / 01_landmarks and the 02_colmap output."""
    root = tmp_path_factory.mktemp("colmap_world")
    synthesize_phone_scan(root, SUBJECT, SEED, preset, threads=THREADS)
    subject_dir = root / "subjects" / SUBJECT
    ingest_dir, landmarks_dir, out = (
        subject_dir / "00_ingest",
        subject_dir / "01_landmarks",
        subject_dir / "02_colmap",
    )
    max_frames = getattr(preset, "ingest_max_frames", 60)
    ingest.main(
        [
            "--subject",
            SUBJECT,
            "--source-kind",
            "synthetic",
            "--source",
            str(root / "phone" / "capture"),
            "--max-frames",
            str(max_frames),
            "--min-frames",
            "8",
            "--working-pixels",
            "57600",
            "--out",
            str(ingest_dir),
            "--threads",
            str(THREADS),
        ]
    )
    landmarks.main(
        [
            "--subject",
            SUBJECT,
            "--ingest",
            str(ingest_dir),
            "--min-frames",
            "8",
            "--out",
            str(landmarks_dir),
            "--threads",
            str(THREADS),
        ]
    )
    started = time.perf_counter()
    colmap_step.main(_colmap_args(SUBJECT, ingest_dir, landmarks_dir, out, preset, "--mask-mode", "static"))
    wall = time.perf_counter() - started
    print(f"\n02_colmap wall time: {wall:.1f} s")
    return {
        "root": root,
        "truth": root / "phone" / "ground_truth",
        "ingest": ingest_dir,
        "landmarks": landmarks_dir,
        "out": out,
        "wall_s": wall,
    }


def _ground_truth(scan: dict) -> tuple[dict[int, dict], dict[int, str]]:
    """GT camera and segment of every output frame k."""
    truth = json.loads((scan["truth"] / "cameras.json").read_text())["frames"]
    by_index = {int(c["frame"]): c for c in truth}
    table = pd.read_csv(scan["ingest"] / "frames.csv", keep_default_na=False)
    selected = table[table["output"] >= 0]
    cams = {int(k): by_index[int(i)] for k, i in zip(selected["output"], selected["index"])}
    segments = {int(k): str(s) for k, s in zip(selected["output"], selected["segment"])}
    return cams, segments


def _poses(cameras: list[dict], truth: dict[int, dict]) -> tuple[np.ndarray, ...]:
    R = np.array([c["R"] for c in cameras]).reshape(-1, 3, 3)
    t = np.array([c["t"] for c in cameras]).reshape(-1, 3)
    R_gt = np.array([truth[c["output"]]["R"] for c in cameras]).reshape(-1, 3, 3)
    t_gt = np.array([truth[c["output"]]["t"] for c in cameras]).reshape(-1, 3)
    return R, t, R_gt, t_gt


def _errors(
    R: np.ndarray, C: np.ndarray, R_gt: np.ndarray, C_gt: np.ndarray, align: sim.Similarity | None
) -> tuple[np.ndarray, np.ndarray]:
    """Per-camera rotation error (degrees) and centre error (metres), after mapping the
    estimate by ``align`` (a similarity of its frame onto the GT frame) if given."""
    if align is not None:
        C = align.apply(C)
        R = R @ align.R.T  # world→camera rotation in the GT frame
    return tri.rotation_angle_deg(R, R_gt), np.linalg.norm(C - C_gt, axis=1)


# ----------------------------------------------------------------------------- the scan


def test_outputs_follow_the_contract(scan):
    out = scan["out"]
    for name in ("model", "alignment.json", "cameras.json", "report.json", "preview.png", "manifest.json"):
        assert (out / name).exists(), name
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (out / "model" / name).is_file()
    rec = pycolmap.Reconstruction(str(out / "model"))
    cameras = json.loads((out / "cameras.json").read_text())["frames"]
    report = json.loads((out / "report.json").read_text())
    assert rec.num_reg_images() == len(cameras) == report["registered"]
    assert rec.num_cameras() == 1 and report["camera"]["model"] == "SIMPLE_RADIAL"
    assert report["points3D"] == rec.num_points3D() > 500
    assert 0 < report["mean_reprojection_error_px"] < 1.5 and report["mean_track_length"] > 3
    for cam in cameras:
        assert {"output", "K", "dist", "R", "t", "width", "height"} <= set(cam)
        R = np.array(cam["R"])
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) > 0 and len(cam["dist"]) == 5
    alignment = json.loads((out / "alignment.json").read_text())
    assert alignment["scale"] > 0 and np.array(alignment["R"]).shape == (3, 3) and len(alignment["t"]) == 3
    assert alignment["residual_rms_m"] == pytest.approx(report["alignment_residual_rms_m"])
    assert report["face_rotation_disagreement_deg"] < 5.0  # the head held still (3.5 at 48f7515): faces agree
    manifest = read_manifest(out)
    assert manifest["stage"] == "colmap" and manifest["figures"]["registered"] == report["registered"]
    for key in (
        "mean_reprojection_error_px",
        "mean_track_length",
        "points3D",
        "alignment_residual_rms_m",
        "registered_neutral",
    ):
        assert key in manifest["figures"]
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no scratch or temp left


def test_cameras_match_ground_truth(scan, preset):
    """Acceptance on the neutral orbit: >= 95% registered; after a similarity of the registered
    neutral camera centres onto the GT centres (Umeyama), median rotation error <= 1° and
    median centre error <= 2% of the head size; and in the step's own metric head frame
    (no GT used), median rotation <= 5° and centre <= 10% of the head size."""
    out = scan["out"]
    truth, segments = _ground_truth(scan)
    cameras = json.loads((out / "cameras.json").read_text())["frames"]
    size = head_template(preset.template_columns, preset.template_rows, preset.eye_segments).size
    neutral_ids = [k for k, s in segments.items() if s == "neutral_orbit"]
    neutral = [c for c in cameras if segments[c["output"]] == "neutral_orbit"]
    expression = [c for c in cameras if segments[c["output"]] != "neutral_orbit"]
    fraction = len(neutral) / len(neutral_ids)

    R, t, R_gt, t_gt = _poses(neutral, truth)
    C, C_gt = tri.camera_centres(R, t), tri.camera_centres(R_gt, t_gt)
    gt_align = sim.umeyama(C, C_gt)
    rot_a, centre_a = _errors(R, C, R_gt, C_gt, gt_align)
    rot_m, centre_m = _errors(R, C, R_gt, C_gt, None)
    Re, te, Re_gt, te_gt = _poses(expression, truth)
    rot_e, centre_e = _errors(
        Re, tri.camera_centres(Re, te), Re_gt, tri.camera_centres(Re_gt, te_gt), gt_align
    )
    focal_gt = truth[cameras[0]["output"]]["K"][0][0]
    focal = cameras[0]["K"][0][0]
    report = json.loads((out / "report.json").read_text())
    print(
        f"\nregistered {len(cameras)} of {len(truth)} frames: neutral {len(neutral)} of {len(neutral_ids)} ({fraction:.1%}), expression {len(expression)} of {len(truth) - len(neutral_ids)}"
        f"\nneutral, GT-aligned: median rotation {np.median(rot_a):.3f} deg, median centre {np.median(centre_a) * 1000:.2f} mm ({np.median(centre_a) / size:.2%} of head size {size:.3f} m)"
        f"\nneutral, metric head frame (no GT): median rotation {np.median(rot_m):.3f} deg, median centre {np.median(centre_m) * 1000:.2f} mm ({np.median(centre_m) / size:.2%})"
        f"\nexpression, same GT alignment: median rotation {np.median(rot_e) if len(rot_e) else float('nan'):.3f} deg, median centre {np.median(centre_e) * 1000 if len(centre_e) else float('nan'):.2f} mm"
        f"\nfocal {focal:.2f} px vs GT {focal_gt:.2f} px; reprojection {report['mean_reprojection_error_px']:.3f} px, track {report['mean_track_length']:.2f}, "
        f"{report['points3D']} points, alignment rms {report['alignment_residual_rms_m'] * 1000:.2f} mm, colmap wall {scan['wall_s']:.1f} s"
    )
    assert fraction >= 0.95
    assert np.median(rot_a) <= 1.0
    assert np.median(centre_a) <= 0.02 * size
    assert np.median(rot_m) <= 5.0
    assert np.median(centre_m) <= 0.10 * size
    assert focal == pytest.approx(focal_gt, rel=0.05)
    # the expression segment registers on the room alone: looser, but in place
    assert len(expression) >= 0.5 * (len(truth) - len(neutral_ids))
    assert np.median(rot_e) <= 5.0 and np.median(centre_e) <= 0.25 * size


def test_sequential_matching_with_loop_detection(scan, tmp_path):
    """The long-capture path: sequential matching plus COLMAP loop detection against a
    vocabulary tree of the capture's own descriptors closes the orbit too."""
    frames = read_frame_set(SUBJECT, scan["ingest"])
    masks = read_landmark_inputs(SUBJECT, scan["landmarks"], frames).masks
    settings = SfmSettings(pairing=PAIRING_SEQUENTIAL)
    write_colmap_masks(tmp_path / "masks", frames, masks, MASK_STATIC, settings.mask_margin)
    result = run_sfm(scan["ingest"] / "frames", frames, tmp_path / "masks", tmp_path, settings, THREADS)
    assert result.pairing == PAIRING_SEQUENTIAL and result.loop_pairs > 0
    assert result.matched_pairs < len(frames.names) * (len(frames.names) - 1) // 2
    registered = registered_frames(result.reconstruction, frames)
    neutral = frames.neutral()
    assert sum(neutral[f.k] for f in registered) >= 0.95 * neutral.sum()
    truth, _ = _ground_truth(scan)
    reg = [f for f in registered if neutral[f.k]]
    R, t = np.stack([f.R for f in reg]), np.stack([f.t for f in reg])
    R_gt = np.array([truth[f.k]["R"] for f in reg])
    C, C_gt = tri.camera_centres(R, t), tri.camera_centres(R_gt, np.array([truth[f.k]["t"] for f in reg]))
    rot, _ = _errors(R, C, R_gt, C_gt, sim.umeyama(C, C_gt))
    print(
        f"\nsequential + loop detection: {result.matched_pairs} pairs matched, {result.loop_pairs} loop pairs, neutral median rotation error {np.median(rot):.3f} deg"
    )
    assert np.median(rot) <= 1.5


def test_head_mask_mode_maps_the_head_alone(scan, tmp_path):
    """mask mode head: features only on the (eroded) person in the neutral orbit; the other
    segments get none and stay unregistered."""
    frames = read_frame_set(SUBJECT, scan["ingest"])
    masks = read_landmark_inputs(SUBJECT, scan["landmarks"], frames).masks
    settings = SfmSettings()
    write_colmap_masks(tmp_path / "masks", frames, masks, MASK_HEAD, settings.mask_margin)
    result = run_sfm(scan["ingest"] / "frames", frames, tmp_path / "masks", tmp_path, settings, THREADS)
    registered = registered_frames(result.reconstruction, frames)
    neutral = frames.neutral()
    print(
        f"\nhead mask mode: {sum(neutral[f.k] for f in registered)} of {neutral.sum()} neutral frames registered, {result.reconstruction.num_points3D()} points"
    )
    assert all(neutral[f.k] for f in registered)
    assert sum(neutral[f.k] for f in registered) >= 0.5 * neutral.sum()


def test_bad_capture_fails_without_output(tmp_path, preset):
    """Identical blank frames: no features, nothing registers → StageInputError, no folder."""
    k, width, height = 10, 90, 160
    ingest_dir, landmarks_dir = tmp_path / "00_ingest", tmp_path / "01_landmarks"
    blank = np.full((height, width, 3), 128, np.uint8)
    for i in range(k):
        write_png(ingest_dir / "frames" / f"{i:05d}.png", blank)
        write_png(landmarks_dir / "masks" / f"{i:05d}.png", np.zeros((height, width), np.uint8))
    pd.DataFrame(
        {
            "index": range(k),
            "timestamp_s": np.arange(k) / 30,
            "sharpness": 0.0,
            "selected": True,
            "reason": "sharpest_in_bin",
            "output": range(k),
            "segment": "neutral_orbit",
        }
    ).to_csv(ingest_dir / "frames.csv", index=False)
    atomic_write_json(ingest_dir / "capture.json", {"width": width, "height": height, "selected_count": k})
    points = np.tile(
        np.stack([np.linspace(20, 70, 70), np.linspace(40, 120, 70)], axis=1)[None], (k, 1, 1)
    ).astype(np.float32)
    save_npz(
        landmarks_dir / "landmarks.npz",
        points=points,
        confidence=np.ones((k, 70), np.float32),
        valid=np.ones(k, bool),
        source=np.array("provided"),
    )
    out = tmp_path / "02_colmap"
    with pytest.raises(StageInputError) as info:
        colmap_step.main(_colmap_args("blank", ingest_dir, landmarks_dir, out, preset))
    assert (
        info.value.subject == "blank"
        and "registered only 0" in info.value.problem
        and "texture" in info.value.fix
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "00_ingest",
        "01_landmarks",
    ]  # no output, no scratch

    # the command line reports it in one line with exit status 2
    cmd = [
        sys.executable,
        "-m",
        "uravatar.steps.colmap",
        *_colmap_args("blank", ingest_dir, landmarks_dir, out, preset),
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=120)
    assert (
        done.returncode == 2 and "[colmap] subject 'blank'" in done.stderr and "Traceback" not in done.stderr
    )
    assert not out.exists()


def test_missing_landmarks_is_input_error(tmp_path, preset):
    ingest_dir = tmp_path / "00_ingest"
    write_png(ingest_dir / "frames" / "00000.png", np.zeros((16, 16, 3), np.uint8))
    with pytest.raises(StageInputError, match="landmarks.npz"):
        colmap_step.main(_colmap_args("t", ingest_dir, tmp_path / "01_landmarks", tmp_path / "out", preset))


# ----------------------------------------------------------------------------- math


def _ring_cameras(n: int, radius: float = 0.4, yaw_deg: float = 60.0) -> tuple[np.ndarray, np.ndarray]:
    """n cameras on an arc around the origin looking at it (world→camera)."""
    R, C = [], []
    for a in np.radians(np.linspace(-yaw_deg, yaw_deg, n)):
        c = radius * np.array([np.sin(a), 0.1, np.cos(a)])
        z = -c / np.linalg.norm(c)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        R.append(np.stack([x, np.cross(z, x), z]))
        C.append(c)
    R = np.stack(R)
    return R, -np.einsum("nij,nj->ni", R, np.stack(C))


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q *= np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def test_dlt_is_exact_on_noise_free_views():
    R, t = _ring_cameras(5)
    X = np.array([0.03, -0.02, 0.05])
    x, depth = tri.project(tri.projection_matrices(R, t), X)
    assert (depth > 0).all()
    np.testing.assert_allclose(tri.triangulate_dlt(tri.projection_matrices(R, t), x), X, atol=1e-12)


def test_robust_triangulation_rejects_outlying_views():
    rng = np.random.default_rng(0)
    R, t = _ring_cameras(12)
    X = rng.normal(size=(20, 3)) * 0.05
    P = tri.projection_matrices(R, t)
    x, _ = tri.project(P, X)  # [12, 20, 2]
    x = x + rng.normal(size=x.shape) * 1e-3
    x[2, 4] += 0.2
    x[9, 4] -= 0.3
    confidence = np.ones(x.shape[:2])
    confidence[5, 7] = 0.0  # ignored view
    results = tri.triangulate_landmarks(R, t, x, confidence)
    errors = np.array([np.linalg.norm(r.X - X[j]) for j, r in enumerate(results)])
    assert errors.max() < 2e-3
    assert not results[4].inliers[2] and not results[4].inliers[9] and results[4].inliers.sum() == 10
    assert not results[7].inliers[5]
    few = tri.triangulate_robust(P[:2], x[:2, 0], np.ones(2))  # two views cannot reject outliers
    assert not few.ok


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(1)
    truth = sim.Similarity(2.7, _random_rotation(rng), rng.normal(size=3))
    src = rng.normal(size=(15, 3))
    fit = sim.umeyama(src, truth.apply(src))
    assert fit.scale == pytest.approx(truth.scale, rel=1e-12)
    np.testing.assert_allclose(fit.R, truth.R, atol=1e-12)
    np.testing.assert_allclose(fit.t, truth.t, atol=1e-12)
    np.testing.assert_allclose(fit.inverse().apply(truth.apply(src)), src, atol=1e-12)
    mirrored = truth.apply(src) * np.array([-1.0, 1.0, 1.0])
    assert np.linalg.det(sim.umeyama(src, mirrored).R) > 0  # never a reflection


def test_robust_similarity_trims_outliers_and_tolerates_shape_noise():
    rng = np.random.default_rng(2)
    truth = sim.Similarity(0.01, _random_rotation(rng), np.array([0.1, -0.2, 0.3]))
    src = rng.normal(size=(68, 3)) * 5.0
    dst = truth.apply(src) + rng.normal(size=(68, 3)) * 1e-3  # the subject is not the template
    dst[:5] += 0.05  # five gross outliers
    fit = sim.robust_similarity(src, dst)
    assert not fit.kept[:5].any() and fit.kept[5:].mean() > 0.9
    assert fit.transform.scale == pytest.approx(truth.scale, rel=5e-3)
    assert tri.rotation_angle_deg(fit.transform.R, truth.R) < 0.2
    assert fit.rms < 3e-3
    plain = sim.umeyama(src, dst)
    assert abs(plain.scale - truth.scale) > abs(fit.transform.scale - truth.scale)
    with pytest.raises(ValueError):
        sim.robust_similarity(src[:4], dst[:4])


def test_cameras_follow_the_similarity():
    """A camera moved by transform_camera sees the mapped points at the same pixels, with
    camera coordinates scaled by the similarity's scale (metric depths)."""
    rng = np.random.default_rng(3)
    s = sim.Similarity(0.2, _random_rotation(rng), rng.normal(size=3))
    R, t = _ring_cameras(3)
    X = rng.normal(size=(10, 3)) * 0.05
    for Ri, ti in zip(R, t):
        R2, t2 = s.transform_camera(Ri, ti)
        np.testing.assert_allclose(s.apply(X) @ R2.T + t2, s.scale * (X @ Ri.T + ti), atol=1e-12)
        np.testing.assert_allclose(
            tri.camera_centres(R2[None], t2[None])[0],
            s.apply(tri.camera_centres(Ri[None], ti[None]))[0],
            atol=1e-12,
        )


# ----------------------------------------------------------------------------- masks and cameras


def test_colmap_masks_per_mode():
    person = np.zeros((100, 60), np.uint8)
    person[30:70, 20:40] = 255
    margin = 0.05  # 5 px
    for neutral in (True, False):
        assert (colmap_mask(person, neutral, MASK_NONE, margin) == 255).all()
    neutral_static = colmap_mask(person, True, MASK_STATIC, margin)
    assert neutral_static[50, 30] == 255 and neutral_static[5, 5] == 255  # head and room kept
    assert (
        neutral_static[50, 20] == 0 and neutral_static[50, 17] == 0 and neutral_static[50, 23] == 0
    )  # silhouette band
    assert (colmap_mask(person, True, MASK_STATIC, 0.0) == 255).all()
    static = colmap_mask(person, False, MASK_STATIC, margin)
    assert (
        static[50, 30] == 0 and static[50, 17] == 0 and static[50, 10] == 255 and static[5, 5] == 255
    )  # dilated person ignored
    head = colmap_mask(person, True, MASK_HEAD, margin)
    assert head[50, 30] == 255 and head[50, 21] == 0 and head[5, 5] == 0  # eroded person kept
    assert (colmap_mask(person, False, MASK_HEAD, margin) == 0).all()
    with pytest.raises(ValueError):
        colmap_mask(person, True, "everything", margin)


def test_intrinsics_conversions():
    camera = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 300.0, 180, 320)
    camera.params = [300.0, 90.5, 160.0, -0.05]
    K, dist = opencv_intrinsics(camera)
    np.testing.assert_allclose(K, [[300.0, 0.0, 90.0], [0.0, 300.0, 159.5], [0.0, 0.0, 1.0]])
    assert dist == [-0.05, 0.0, 0.0, 0.0, 0.0]
    # OpenCV pixel (cx, cy) is the optical axis; a radially distorted point unprojects as OpenCV's would
    np.testing.assert_allclose(normalised_points(camera, np.array([[90.0, 159.5]])), [[0.0, 0.0]], atol=1e-12)
    normalised = np.array([[0.2, -0.4], [-0.1, 0.3]])
    pixels, _ = cv2.projectPoints(np.c_[normalised, np.ones(2)], np.zeros(3), np.zeros(3), K, np.array(dist))
    np.testing.assert_allclose(normalised_points(camera, pixels.reshape(-1, 2)), normalised, atol=1e-9)
    assert np.isnan(normalised_points(camera, np.full((1, 2), np.nan))).all()
    assert (
        camera_params_from_intrinsics(
            "SIMPLE_RADIAL",
            {"fx": 250, "fy": 252, "cx": 89.5, "cy": 159.5, "width": 180, "height": 320, "plausible": True},
            180,
            320,
        )
        == "251.000000,90.000000,160.000000,0.000000"
    )
    assert (
        camera_params_from_intrinsics(
            "SIMPLE_RADIAL",
            {"fx": 250, "fy": 252, "cx": 89.5, "cy": 159.5, "width": 360, "height": 640},
            180,
            320,
        )
        == ""
    )
    assert camera_params_from_intrinsics("OPENCV", None, 180, 320) == ""


def test_settings_problems_and_pairing():
    assert SfmSettings().problems() == []
    assert SfmSettings(camera_model="FISHEYE", pairing="random").problems()
    assert resolve_pairing(SfmSettings(exhaustive_max_frames=100), 100) == PAIRING_EXHAUSTIVE
    assert resolve_pairing(SfmSettings(exhaustive_max_frames=100), 101) == PAIRING_SEQUENTIAL
    assert resolve_pairing(SfmSettings(pairing=PAIRING_SEQUENTIAL), 10) == PAIRING_SEQUENTIAL


def test_faces_that_turn_away_from_colmaps_cameras_are_measured():
    """face_check: frames whose landmarks are the template seen by the cameras agree with them to
    numerical precision; cameras turned by 20 degrees about the ear-to-ear axis (a head that
    nodded while COLMAP's room stood still) disagree by 20."""
    from scipy.spatial.transform import Rotation

    from uravatar.capture.colmap_sfm.face_check import face_rotation_disagreement_deg
    from uravatar.capture.pose_angles import FRONTAL
    from uravatar.capture.pose_geometry import project

    template = head_template(48, 36, 8)
    K = np.array([[200.0, 0.0, 90.0], [0.0, 200.0, 160.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(1)
    cameras, points = [], []
    for k in range(6):
        R = Rotation.from_rotvec(rng.normal(0, 0.2, 3)).as_matrix() @ FRONTAL
        t = np.array([0.0, 0.0, 0.45])
        points.append(project(template.landmarks, R, t, K))
        cameras.append(
            {"output": k, "K": K, "dist": np.zeros(5), "R": R, "t": t, "width": 180, "height": 320}
        )
    points = np.stack(points)
    confidence, valid = np.ones(points.shape[:2]), np.ones(len(points), bool)
    agree, compared = face_rotation_disagreement_deg(cameras, points, confidence, valid, template.landmarks)
    assert compared == 6 and agree < 1e-3
    nod = Rotation.from_euler("x", 20, degrees=True).as_matrix()
    turned = [dict(c, R=c["R"] @ nod) for c in cameras]
    differ, _ = face_rotation_disagreement_deg(turned, points, confidence, valid, template.landmarks)
    assert differ == pytest.approx(20.0, abs=1e-3)
