"""Stage 03_head_pose: head poses, intrinsics, gaze and neck, against a synthetic scan's truth.

A synthetic phone subject (the `tiny` preset of config/config.yaml with fewer neutral and
expression frames, and cheaper shading: one sample per pixel, four lights, small shadow maps
and textures; geometry, cameras, landmark noise and frame size are tiny's) goes through
00_ingest and 01_landmarks (the bundle's noisy uravatar-70 landmarks). The 02_colmap input is
written here from the ground-truth cameras of the neutral frames, perturbed by small noise,
which is exactly the cameras.json contract; a second run has no COLMAP at all. Only this file
reads ground_truth/.

Targets (the issue): head rotation median ≤ 2°, translation median ≤ 3 % of the head size,
over all frames and over the expression segment; gaze median ≤ 5° per eye; neck median ≤ 3°
over the expression segment (the neutral orbit's neck is zero by construction).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import yaml
from scipy.spatial.transform import Rotation

from conftest import REPO, synthesize_phone_scan
from uravatar.capture import gaze as gz
from uravatar.capture import pose_angles
from uravatar.capture.background_alignment import _pyramid, align_rotation
from uravatar.capture.focal_search import choose_intrinsics
from uravatar.capture.head_pose_inputs import HeadPoseInputs
from uravatar.capture.head_pose_settings import (
    INTRINSICS_COLMAP,
    INTRINSICS_ESTIMATED,
    INTRINSICS_PROVIDED,
    IRISES,
    SKIN,
    SOURCE_COLMAP,
    SOURCE_INTERPOLATED,
    SOURCE_PNP,
    SOURCES,
    STAGE,
    WORLD_BACKGROUND,
    WORLD_COLMAP,
    BackgroundSettings,
    HeadPoseSettings,
)
from uravatar.capture.landmark_pnp import solve_frame_pnp
from uravatar.capture.pose_geometry import (
    centred_intrinsics,
    intrinsics_matrix,
    project,
    rotation_angle_deg,
    similarity,
)
from uravatar.capture.pose_smoothing import ici_smooth
from uravatar.config import ScalePreset
from uravatar.geometry.head_template import head_template
from uravatar.headmodel import topology as tpl
from uravatar.headmodel.rig import EXPRESSIONS, Pose, neck_rotation, pose_rig
from uravatar.io.arrays import load_npz, save_npz
from uravatar.io.atomic import atomic_write_json
from uravatar.io.errors import StageInputError
from uravatar.io.manifest import read_manifest
from uravatar.steps import head_pose as head_pose_step
from uravatar.steps import ingest, landmarks
from uravatar.synth.cheap_shading import CHEAP_SHADING

SEED = 5
SUBJECT = "hp1"
# tiny's sizes, fewer frames, cheaper shading (none of which moves a landmark or a camera)
PRESET_CHANGES = dict(neutral_frames=16, expression_frames=24, **CHEAP_SHADING)
COLMAP_NOISE = (0.2, 0.001)  # degrees per axis, metres per axis
TARGETS = dict(rotation_deg=2.0, translation_fraction=0.03, gaze_deg=5.0, neck_deg=3.0)
INVALID_FRAMES = (3, 25)  # frames whose landmarks the no-COLMAP run loses (neutral, expression)
FIGURES: dict[str, dict] = {}


@pytest.fixture(scope="module")
def preset() -> ScalePreset:
    base = ScalePreset.from_config(yaml.safe_load((REPO / "config" / "config.yaml").read_text()))
    assert base.name == "tiny"
    return dataclasses.replace(base, **PRESET_CHANGES)


@pytest.fixture(scope="module")
def template(preset):
    return head_template(preset.template_columns, preset.template_rows, preset.eye_segments)


@dataclasses.dataclass
class Scan:
    root: Path
    ingest: Path
    landmarks: Path
    truth: Path


@pytest.fixture(scope="module")
def scan(tmp_path_factory, preset) -> Scan:
    root = tmp_path_factory.mktemp("head_pose_world")
    synthesize_phone_scan(root, SUBJECT, SEED, preset)
    subject_dir = root / "subjects" / SUBJECT
    ingest.main(
        [
            "--subject",
            SUBJECT,
            "--source-kind",
            "synthetic",
            "--source",
            str(root / "phone" / "capture"),
            "--max-frames",
            str(preset.ingest_max_frames),
            "--min-frames",
            "8",
            "--working-pixels",
            "57600",
            "--out",
            str(subject_dir / "00_ingest"),
            "--threads",
            "2",
        ]
    )
    landmarks.main(
        [
            "--subject",
            SUBJECT,
            "--ingest",
            str(subject_dir / "00_ingest"),
            "--min-frames",
            "8",
            "--out",
            str(subject_dir / "01_landmarks"),
            "--threads",
            "2",
        ]
    )
    return Scan(
        root, subject_dir / "00_ingest", subject_dir / "01_landmarks", root / "phone" / "ground_truth"
    )


@dataclasses.dataclass
class Truth:
    """Per output frame k: head → camera (R [K,3,3], t [K,3]), world → camera, K, neck
    rotation [K,3,3], gaze [K,2,3] (head frame), neutral [K]."""

    head_R: np.ndarray
    head_t: np.ndarray
    world_R: np.ndarray
    world_t: np.ndarray
    K: np.ndarray
    neck: np.ndarray
    gaze: np.ndarray
    neutral: np.ndarray
    size: tuple[int, int]


def _truth_gaze(row: pd.Series, rig) -> np.ndarray:
    """Gaze directions [2, 3] as the synthetic world poses the eyes: iris − eyeball centre."""
    gaze = np.array([[row.gaze_left_yaw, row.gaze_left_pitch], [row.gaze_right_yaw, row.gaze_right_pitch]])
    _, irises = pose_rig(rig, Pose(np.zeros(len(EXPRESSIONS)), gaze, np.zeros(3)))
    direction = irises - rig.eye_centres
    return direction / np.linalg.norm(direction, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def truth(scan, template) -> Truth:
    cameras = json.loads((scan.truth / "cameras.json").read_text())["frames"]
    poses = pd.read_csv(scan.truth / "poses.csv")
    table = pd.read_csv(scan.ingest / "frames.csv", keep_default_na=False)
    selected = table[table["selected"]].sort_values("output")
    rows = {name: [] for name in ("head_R", "head_t", "world_R", "world_t", "K", "neck", "gaze", "neutral")}
    pivot = tpl.NECK_PIVOT
    for index in selected["index"]:
        cam, pose = cameras[int(index)], poses.iloc[int(index)]
        Rw, tw = np.array(cam["R"]), np.array(cam["t"])
        N = neck_rotation(np.array([pose.neck_yaw, pose.neck_pitch, pose.neck_roll]))
        # head → world: x_w = N (x − pivot) + pivot; head → camera = world → camera ∘ that
        rows["head_R"].append(Rw @ N)
        rows["head_t"].append(Rw @ (pivot - N @ pivot) + tw)
        rows["world_R"].append(Rw)
        rows["world_t"].append(tw)
        rows["K"].append(np.array(cam["K"]))
        rows["neck"].append(N)
        rows["gaze"].append(_truth_gaze(pose, template.rig))
        rows["neutral"].append(pose.segment == "neutral_orbit")
    arrays = {k: np.array(v) for k, v in rows.items()}
    return Truth(**arrays, size=(cameras[0]["width"], cameras[0]["height"]))


def _write_colmap(folder: Path, truth: Truth) -> Path:
    """cameras.json (02_colmap contract) for the neutral frames: truth plus small noise."""
    rng = np.random.default_rng(SEED)
    frames = []
    for k in np.flatnonzero(truth.neutral):
        R = (
            Rotation.from_rotvec(rng.normal(0.0, np.radians(COLMAP_NOISE[0]), 3)).as_matrix()
            @ truth.world_R[k]
        )
        t = truth.world_t[k] + rng.normal(0.0, COLMAP_NOISE[1], 3)
        frames.append(
            {
                "output": int(k),
                "K": truth.K[k].tolist(),
                "dist": [],
                "R": R.tolist(),
                "t": t.tolist(),
                "width": truth.size[0],
                "height": truth.size[1],
            }
        )
    atomic_write_json(folder / "cameras.json", {"frames": frames})
    return folder


def _run(
    scan: Scan,
    out: Path,
    preset: ScalePreset,
    landmarks_dir: Path | None = None,
    colmap: Path | None = None,
    min_frames: int = 8,
) -> None:
    argv = [
        "--subject",
        SUBJECT,
        "--ingest",
        str(scan.ingest),
        "--landmarks",
        str(landmarks_dir or scan.landmarks),
        "--template-columns",
        str(preset.template_columns),
        "--template-rows",
        str(preset.template_rows),
        "--eye-segments",
        str(preset.eye_segments),
        "--min-frames",
        str(min_frames),
        "--out",
        str(out),
        "--threads",
        "2",
    ]
    if colmap is not None:
        argv += ["--colmap", str(colmap)]
    head_pose_step.main(argv)


@pytest.fixture(scope="module")
def with_colmap(scan, truth, preset, tmp_path_factory) -> Path:
    colmap = _write_colmap(tmp_path_factory.mktemp("colmap") / "02_colmap", truth)
    out = scan.root / "subjects" / SUBJECT / "03_head_pose"
    _run(scan, out, preset, colmap=colmap)
    return out


@pytest.fixture(scope="module")
def without_colmap(scan, preset, tmp_path_factory) -> Path:
    """No COLMAP, and two frames whose face the landmark stage missed."""
    lm_dir = tmp_path_factory.mktemp("landmarks_lost") / "01_landmarks"
    shutil.copytree(scan.landmarks, lm_dir)
    arrays = load_npz(lm_dir / "landmarks.npz")
    for k in INVALID_FRAMES:
        arrays["valid"][k] = False
        arrays["points"][k] = np.nan
        arrays["confidence"][k] = 0.0
    save_npz(lm_dir / "landmarks.npz", **arrays)
    out = tmp_path_factory.mktemp("no_colmap") / "03_head_pose"
    _run(scan, out, preset, landmarks_dir=lm_dir)
    return out


def _errors(out: Path, truth: Truth, size: float) -> dict[str, np.ndarray]:
    poses = load_npz(out / "poses.npz")
    neck = Rotation.from_rotvec(poses["neck"]).as_matrix()
    return {
        "rotation_deg": rotation_angle_deg(truth.head_R, poses["head_R"]),
        "translation_fraction": np.linalg.norm(truth.head_t - poses["head_t"], axis=1) / size,
        "neck_deg": rotation_angle_deg(truth.neck, neck),
        "gaze_deg": np.degrees(np.arccos(np.clip(np.sum(truth.gaze * poses["gaze"], axis=-1), -1.0, 1.0))),
    }


def _summary(errors: dict[str, np.ndarray], neutral: np.ndarray) -> dict[str, dict[str, float]]:
    out = {}
    for name, frames in (("all", np.ones_like(neutral)), ("neutral", neutral), ("expression", ~neutral)):
        e = {k: v[frames] for k, v in errors.items()}
        out[name] = {
            "rotation_deg": float(np.median(e["rotation_deg"])),
            "rotation_max_deg": float(np.max(e["rotation_deg"])),
            "translation_pct": 100 * float(np.median(e["translation_fraction"])),
            "translation_max_pct": 100 * float(np.max(e["translation_fraction"])),
            "neck_deg": float(np.median(e["neck_deg"])),
            "gaze_left_deg": float(np.median(e["gaze_deg"][:, 0])),
            "gaze_right_deg": float(np.median(e["gaze_deg"][:, 1])),
        }
    return out


def _check_targets(summary: dict[str, dict[str, float]]) -> list[str]:
    missed = []
    for part in ("all", "expression"):
        s = summary[part]
        if s["rotation_deg"] > TARGETS["rotation_deg"]:
            missed.append(f"{part}: rotation {s['rotation_deg']:.2f}°")
        if s["translation_pct"] > 100 * TARGETS["translation_fraction"]:
            missed.append(f"{part}: translation {s['translation_pct']:.2f}%")
        for eye in ("left", "right"):
            if s[f"gaze_{eye}_deg"] > TARGETS["gaze_deg"]:
                missed.append(f"{part}: {eye} gaze {s[f'gaze_{eye}_deg']:.2f}°")
    if summary["expression"]["neck_deg"] > TARGETS["neck_deg"]:
        missed.append(f"expression: neck {summary['expression']['neck_deg']:.2f}°")
    return missed


# ----------------------------------------------------------------------------- the stage


def test_outputs_follow_the_contract(with_colmap, truth):
    poses = load_npz(with_colmap / "poses.npz")
    count = len(truth.neutral)
    assert poses["head_R"].shape == (count, 3, 3) and poses["head_t"].shape == (count, 3)
    assert (
        poses["K"].shape == (count, 3, 3)
        and poses["neck"].shape == (count, 3)
        and poses["gaze"].shape == (count, 2, 3)
    )
    assert poses["source"].shape == (count,) and poses["valid"].dtype == bool and poses["valid"].all()
    np.testing.assert_allclose(
        poses["head_R"] @ np.swapaxes(poses["head_R"], 1, 2), np.tile(np.eye(3), (count, 1, 1)), atol=1e-9
    )
    np.testing.assert_allclose(np.linalg.det(poses["head_R"]), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(poses["gaze"], axis=-1), 1.0, atol=1e-9)
    assert set(poses["source"]) <= set(SOURCES)
    assert (poses["source"][truth.neutral] == SOURCE_COLMAP).all()
    assert np.mean(poses["source"][~truth.neutral] == SOURCE_PNP) >= 0.9  # the rest: outliers, interpolated
    np.testing.assert_allclose(poses["K"], truth.K, rtol=1e-9)  # COLMAP's shared camera
    assert np.all(poses["neck"][truth.neutral] == 0.0) and np.abs(poses["neck"][~truth.neutral]).max() > 0.05
    assert (poses["head_t"][:, 2] > 0).all()

    report = json.loads((with_colmap / "report.json").read_text())
    assert report["intrinsics"]["source"] == INTRINSICS_COLMAP
    assert report["frames"]["colmap_registered"] == int(truth.neutral.sum())
    for key in ("template_pnp_vs_colmap", "subject_pnp_vs_colmap"):
        c = report["consistency"][key]
        assert (
            c["frames"] == int(truth.neutral.sum())
            and c["rotation_median_deg"] < 3.0
            and c["translation_median_m"] < 0.02
        )
    # fitting the subject's own landmarks brings PnP closer to COLMAP than the average head
    sub, avg = report["consistency"]["subject_pnp_vs_colmap"], report["consistency"]["template_pnp_vs_colmap"]
    assert sub["translation_median_m"] < avg["translation_median_m"]
    assert report["subject_landmarks"]["source"] == "colmap" and all(report["eyeballs"]["fitted"])
    assert report["world_cameras"].get(WORLD_BACKGROUND, 0) >= 0.8 * (~truth.neutral).sum()

    manifest = read_manifest(with_colmap)
    assert manifest["stage"] == STAGE and manifest["figures"]["frames"] == count
    assert manifest["figures"]["colmap_frames"] == int(truth.neutral.sum())
    assert manifest["figures"]["median_reprojection_px"] < 2.0
    assert set(manifest["outputs"]) == {"poses.npz", "report.json", "poses.png"}
    image = cv2.imread(str(with_colmap / "poses.png"))
    assert image is not None and image.shape[0] > 200


def test_poses_gaze_and_neck_meet_the_targets_with_colmap(with_colmap, truth, template):
    summary = _summary(_errors(with_colmap, truth, template.size), truth.neutral)
    FIGURES["with_colmap"] = summary
    print("with COLMAP:", json.dumps(summary, indent=1))
    missed = _check_targets(summary)
    assert not missed, f"targets missed: {missed}; figures {summary}"


def test_without_colmap_the_focal_is_estimated_and_lost_frames_interpolated(without_colmap, truth, template):
    poses = load_npz(without_colmap / "poses.npz")
    report = json.loads((without_colmap / "report.json").read_text())
    assert report["intrinsics"]["source"] == INTRINSICS_ESTIMATED
    focal = poses["K"][0, 0, 0]
    FIGURES["focal_error_pct"] = float(100 * (focal / truth.K[0, 0, 0] - 1))
    assert abs(focal / truth.K[0, 0, 0] - 1) < 0.06
    assert report["consistency"]["subject_pnp_vs_colmap"]["frames"] == 0
    assert (
        set(poses["source"][list(INVALID_FRAMES)]) == {SOURCE_INTERPOLATED}
        and poses["valid"][list(INVALID_FRAMES)].all()
    )
    assert (
        poses["source"][[k for k in range(len(truth.neutral)) if k not in INVALID_FRAMES]] != SOURCE_COLMAP
    ).all()
    assert np.all(poses["neck"][truth.neutral] == 0.0)

    errors = _errors(without_colmap, truth, template.size)
    summary = _summary(errors, truth.neutral)
    FIGURES["without_colmap"] = summary
    print("without COLMAP:", json.dumps(summary, indent=1))
    # an interpolated frame stays close to the truth
    assert errors["rotation_deg"][list(INVALID_FRAMES)].max() < 3 * TARGETS["rotation_deg"]
    missed = _check_targets(summary)
    assert not missed, f"targets missed: {missed}; figures {summary}"


def test_colmap_cameras_of_expression_frames_give_the_world(scan, truth, preset, template, tmp_path):
    """A COLMAP that registered every frame (on the room): expression frames keep PnP for the
    head but take COLMAP's camera as their world pose, so the neck is head → camera against
    that camera."""
    cameras = [
        {
            "output": int(k),
            "K": truth.K[k].tolist(),
            "dist": [],
            "R": truth.world_R[k].tolist(),
            "t": truth.world_t[k].tolist(),
            "width": truth.size[0],
            "height": truth.size[1],
        }
        for k in range(len(truth.neutral))
    ]
    atomic_write_json(tmp_path / "02_colmap" / "cameras.json", {"frames": cameras})
    out = tmp_path / "03_head_pose"
    _run(scan, out, preset, colmap=tmp_path / "02_colmap")
    poses = load_npz(out / "poses.npz")
    assert (poses["world_source"] == WORLD_COLMAP).all()
    assert (poses["source"][truth.neutral] == SOURCE_COLMAP).all() and SOURCE_COLMAP not in set(
        poses["source"][~truth.neutral]
    )
    neck = _errors(out, truth, template.size)["neck_deg"][~truth.neutral]
    FIGURES["neck_with_colmap_world_deg"] = float(np.median(neck))
    assert np.median(neck) < TARGETS["neck_deg"]


def test_provided_intrinsics_are_rescaled_to_the_frames():
    inputs = HeadPoseInputs(
        points=np.zeros((1, 70, 2)),
        confidence=np.ones((1, 70)),
        valid=np.ones(1, bool),
        width=180,
        height=320,
        timestamps=np.zeros(1),
        segment=np.array([""]),
        static=np.ones(1, bool),
        provided_intrinsics={
            "fx": 1440.0,
            "fy": 1440.0,
            "cx": 539.5,
            "cy": 959.5,
            "width": 1080,
            "height": 1920,
        },
    )
    intrinsics = choose_intrinsics(inputs, np.zeros((70, 3)), HeadPoseSettings())
    assert intrinsics.source == INTRINSICS_PROVIDED
    np.testing.assert_allclose(intrinsics.K, intrinsics_matrix(240.0, 240.0, 89.5, 159.5), atol=1e-9)


def test_too_few_valid_frames_fail_without_output(scan, preset, tmp_path):
    lm_dir = tmp_path / "01_landmarks"
    shutil.copytree(scan.landmarks, lm_dir)
    arrays = load_npz(lm_dir / "landmarks.npz")
    arrays["valid"][:] = False
    arrays["valid"][:5] = True
    save_npz(lm_dir / "landmarks.npz", **arrays)
    out = tmp_path / "03_head_pose"
    with pytest.raises(StageInputError) as caught:
        _run(scan, out, preset, landmarks_dir=lm_dir, min_frames=8)
    assert caught.value.stage == STAGE and "only 5 of" in caught.value.problem
    assert sorted(p.name for p in tmp_path.iterdir()) == ["01_landmarks"]  # no output, no temp folder

    # the command line reports it in one line with exit status 2
    cmd = [
        sys.executable,
        "-m",
        "uravatar.steps.head_pose",
        "--subject",
        SUBJECT,
        "--ingest",
        str(scan.ingest),
        "--landmarks",
        str(lm_dir),
        "--template-columns",
        str(preset.template_columns),
        "--template-rows",
        str(preset.template_rows),
        "--eye-segments",
        str(preset.eye_segments),
        "--min-frames",
        "8",
        "--out",
        str(out),
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=120)
    assert done.returncode == 2 and "[head_pose]" in done.stderr and "Traceback" not in done.stderr
    assert not out.exists()


def test_missing_colmap_cameras_is_a_stage_input_error(scan, preset, tmp_path):
    with pytest.raises(StageInputError, match="cameras.json"):
        _run(scan, tmp_path / "03_head_pose", preset, colmap=tmp_path / "02_colmap")
    assert not (tmp_path / "03_head_pose").exists()


# ----------------------------------------------------------------------------- the pieces


def test_ray_sphere_hits_the_near_side_and_takes_the_closest_point_on_a_miss():
    centres = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    directions = np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 1.0]])  # the second misses (radius 0.1)
    points, hit = gz.ray_sphere(directions, centres, 0.1)
    np.testing.assert_allclose(points[0], [0.0, 0.0, 0.9], atol=1e-12)
    assert hit.tolist() == [True, False]
    d = directions[1] / np.linalg.norm(directions[1])
    closest = (d @ centres[1]) * d
    np.testing.assert_allclose(
        points[1],
        centres[1] + 0.1 * (closest - centres[1]) / np.linalg.norm(closest - centres[1]),
        atol=1e-12,
    )
    np.testing.assert_allclose(np.linalg.norm(points - centres, axis=1), 0.1, atol=1e-12)


def test_gaze_and_pnp_are_exact_on_noise_free_projections(template):
    """The template posed by the synthetic rig (gaze turned, head seen obliquely): PnP returns
    the pose and the ray-sphere gaze returns the rig's gaze."""
    rng = np.random.default_rng(0)
    K = centred_intrinsics(260.0, 180, 320)
    settings = HeadPoseSettings()
    for _ in range(5):
        yaw_pitch = rng.uniform(-0.35, 0.35, (2, 2))
        _, irises = pose_rig(template.rig, Pose(np.zeros(len(EXPRESSIONS)), yaw_pitch, np.zeros(3)))
        model = template.landmarks.copy()
        model[IRISES] = irises
        R = pose_angles.FRONTAL @ Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
        t = np.array([rng.normal(0, 0.02), rng.normal(0, 0.02), rng.uniform(0.35, 0.5)])
        uv = project(model, R, t, K)
        pose = solve_frame_pnp(uv[SKIN], np.ones(68, bool), template.landmarks[SKIN], K, 3.0, settings)
        assert pose.ok and rotation_angle_deg(pose.R, R) < 1e-4 and np.linalg.norm(pose.t - t) < 1e-6
        gaze, valid, spread = gz.gaze_directions(
            uv[None, IRISES],
            np.ones((1, 2), bool),
            R[None],
            t[None],
            K,
            np.zeros(0),
            template.eye_centres,
            template.eye_radius,
        )
        truth = (irises - template.eye_centres) / template.eye_radius
        np.testing.assert_allclose(gaze[0], truth, atol=1e-6)
        assert valid.all() and np.all(spread > 0)
        np.testing.assert_allclose(pose_angles.gaze_yaw_pitch(truth), yaw_pitch, atol=1e-9)
        np.testing.assert_allclose(pose_angles.gaze_from_yaw_pitch(yaw_pitch), truth, atol=1e-9)


def test_neck_is_head_to_world_and_follows_the_synthetic_convention():
    rng = np.random.default_rng(1)
    angles = rng.uniform(-0.3, 0.3, (4, 3))
    N = np.stack([neck_rotation(a) for a in angles])
    world = Rotation.from_rotvec(rng.normal(0, 0.5, (4, 3))).as_matrix()
    neck = pose_angles.neck_rotations(world @ N, world, np.array([False, False, False, True]))
    np.testing.assert_allclose(Rotation.from_rotvec(neck[:3]).as_matrix(), N[:3], atol=1e-9)
    assert np.all(neck[3] == 0.0)
    np.testing.assert_allclose(pose_angles.yaw_pitch_roll(N), angles, atol=1e-9)


def test_similarity_recovers_scale_rotation_translation():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(20, 3))
    R = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    dst = 1.7 * src @ R.T + [0.1, -0.2, 0.3]
    s, R_est, t_est = similarity(src, dst)
    assert abs(s - 1.7) < 1e-9 and rotation_angle_deg(R_est, R) < 1e-6
    np.testing.assert_allclose(t_est, [0.1, -0.2, 0.3], atol=1e-9)


def test_ici_smoothing_averages_steady_stretches_and_keeps_a_step():
    rng = np.random.default_rng(3)
    times = np.arange(60) / 30.0
    clean = np.where(np.arange(60) < 30, 0.0, 1.0)[:, None]
    noisy = clean + rng.normal(0.0, 0.05, clean.shape)
    smoothed, bandwidth = ici_smooth(times, noisy, np.ones(60, bool), (0.0, 0.5, 1.0, 2.0, 4.0, 8.0), 2.0)
    steady = np.r_[0:25, 35:60]
    assert np.abs(smoothed - clean)[steady].mean() < 0.5 * np.abs(noisy - clean)[steady].mean()
    assert np.abs(smoothed - clean)[[29, 30]].max() < 0.2  # the step is not smeared
    assert bandwidth[steady].mean() > bandwidth[[29, 30]].mean()
    missing = np.ones(60, bool)
    missing[10] = False
    filled, _ = ici_smooth(times, noisy, missing, (0.0, 1.0, 2.0), 2.0)
    assert abs(filled[10, 0]) < 0.1


def test_background_alignment_recovers_a_camera_rotation():
    """A textured room seen by a rotating camera (pure rotation: an exact homography)."""
    rng = np.random.default_rng(4)
    K = centred_intrinsics(200.0, 160, 200)
    texture = cv2.GaussianBlur(rng.uniform(0, 1, (200, 160)).astype(np.float32), (0, 0), 2.0)
    texture = (texture - texture.min()) / np.ptp(texture)
    R_true = Rotation.from_rotvec(np.radians([1.5, -4.0, 1.0])).as_matrix()
    H = K @ R_true @ np.linalg.inv(K)  # reference pixel → target pixel
    target = cv2.warpPerspective(
        texture, H, (160, 200), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
    )
    settings = BackgroundSettings()
    mask = np.ones(texture.shape, bool)
    mask[60:140, 50:110] = False  # a "person" in the middle
    R, pixels, rms = align_rotation(
        _pyramid(texture, mask, settings), _pyramid(target, mask, settings), K, np.eye(3), settings
    )
    assert rotation_angle_deg(R, R_true) < 0.1 and pixels > 1000 and rms < 0.02


def test_the_principal_point_is_the_recorded_pictures_centre_carried_through_the_face_crop():
    """A face cropped off-centre from a 1280x720 frame: the optical axis still meets the
    picture at its centre, which the crop moves to the crop's left and below its middle; the
    focal range is in units of the recorded picture's long side at the crop's scale."""
    from uravatar.capture.capture_check import CropPlan, crop_intrinsics
    from uravatar.capture.pose_geometry import recorded_camera, recorded_camera_intrinsics

    plan = CropPlan(box=(443, 3, 1006, 566), width=240, height=240, scale=240 / 563)
    capture = {
        "crop": {"box": list(plan.box), "scale": plan.scale},
        "source_width": 1280,
        "source_height": 720,
    }
    (cx, cy), long_side = recorded_camera(capture)
    centred = {"fx": 1000.0, "fy": 1000.0, "cx": 639.5, "cy": 359.5}
    moved = crop_intrinsics(centred, plan, 1280, 720)  # the convention provided intrinsics follow
    assert cx == pytest.approx(moved["cx"]) and cy == pytest.approx(moved["cy"])
    assert cx < 100 and cy > 140 and long_side == pytest.approx(1280 * plan.scale)
    assert recorded_camera({"crop": None}) == (None, None)
    start = recorded_camera_intrinsics(capture | {"width": 240, "height": 240}, 0.8)  # COLMAP's
    assert start["cx"] == pytest.approx(cx) and start["fx"] == pytest.approx(0.8 * long_side)
    whole = {"crop": {"box": [0, 0, 512, 512], "scale": 0.47}, "source_width": 512, "source_height": 512}
    assert recorded_camera_intrinsics(whole | {"width": 240, "height": 240}, 0.8) is None


def test_a_detectors_eyeballs_sit_behind_the_middle_of_its_eye_corners(template):
    """Real clips: a detector puts an eye's corners either side of the iris at rest, while the
    synthetic template's corners sit 4 mm to the side of its eyeball. The eyeballs move onto the
    subject's corners; one whose corners are implausibly far keeps the point behind the middle
    of the template's corners, never the template's eyeball (whose irises, kept there, made the
    eyes of two real clips diverge by 32 degrees)."""
    settings = gz.GazeSettings()
    lm = template.landmarks
    mids = np.array([0.5 * (lm[a] + lm[b]) for a, b in gz.EYE_CORNERS])
    behind = template.eye_centres[:, 2] - mids[:, 2]
    reference = mids + np.stack([np.zeros(2), np.zeros(2), behind], axis=1)
    assert np.all(np.abs(reference[:, 0]) > np.abs(template.eye_centres[:, 0]) + 0.003)

    subject = lm.copy()
    subject[[a for a, _ in gz.EYE_CORNERS] + [b for _, b in gz.EYE_CORNERS]] += [0.002, -0.001, 0.003]
    centres, moved = gz.corner_anchored_centres(lm, template.eye_centres, subject, settings, detector=True)
    np.testing.assert_allclose(centres, reference + [0.002, -0.001, 0.003], atol=1e-12)
    assert moved.all()

    far = lm.copy()
    far[list(gz.EYE_CORNERS[0])] += [0.0, 0.0, 0.02]  # the left corners triangulated 2 cm off
    centres, moved = gz.corner_anchored_centres(lm, template.eye_centres, far, settings, detector=True)
    assert moved.tolist() == [False, True]
    np.testing.assert_allclose(centres[0], reference[0], atol=1e-12)

    # the template's own layout keeps the template's offsets and eyeballs
    centres, moved = gz.corner_anchored_centres(lm, template.eye_centres, lm, settings, detector=False)
    np.testing.assert_allclose(centres, template.eye_centres, atol=1e-12)
    assert moved.all()
