"""The studio chain (studio_track, studio_uv) against the synthetic world's ground truth, and the
prior's training step: exact resume after kill -9, 2-process DDP against 1 process, evaluation.

Two studio subjects at the tiny preset's sizes with fewer cameras and frames (4 × 6), so the
module runs in about two minutes on 2 cores."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from scipy.spatial import cKDTree

from uravatar.appearance.face_region import template_face_region
from uravatar.config import ScalePreset
from uravatar.geometry.head_template import head_template
from uravatar.geometry.prior_layout import PRIOR_LAYOUT
from uravatar.io.arrays import load_npz
from uravatar.io.images import read_exr
from uravatar.io.manifest import read_manifest
from uravatar.training.curves import read_loss_csv

REPO = Path(__file__).resolve().parents[1]
SUBJECTS = {"studio_a": 1000, "studio_b": 1001}
TEMPLATE = ("96", "72", "16")
UV_SIZE = "64"


def _env() -> dict[str, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    return env


def _step(name: str, *args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(
        [sys.executable, "-m", f"uravatar.steps.{name}", *args],
        capture_output=True,
        text=True,
        env=_env(),
        cwd=REPO,
    )
    if check:
        assert result.returncode == 0, result.stderr[-3000:]
    return result


def _template_args() -> list[str]:
    return ["--template-columns", TEMPLATE[0], "--template-rows", TEMPLATE[1], "--eye-segments", TEMPLATE[2]]


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("studio")
    tiny = ScalePreset.from_config(
        __import__("yaml").safe_load((REPO / "config" / "config.yaml").read_text())
    )
    preset = replace(tiny, name="studio-test", studio_views=4, studio_frames=6)

    def chain(subject: str, seed: int) -> None:
        # One thread per subject, both subjects at once: the steps scale poorly past one thread.
        _step(
            "synth_studio",
            "--subject",
            subject,
            "--seed",
            str(seed),
            "--preset-json",
            preset.to_json(),
            "--out",
            str(root / "synthetic" / subject),
            "--threads",
            "1",
        )
        capture = root / "synthetic" / subject / "capture"
        _step(
            "studio_track",
            "--subject",
            subject,
            "--capture",
            str(capture),
            *_template_args(),
            "--iterations-scale",
            "1.0",
            "--out",
            str(root / subject / "s01_track"),
            "--threads",
            "1",
        )
        _step(
            "studio_uv",
            "--subject",
            subject,
            "--capture",
            str(capture),
            "--track",
            str(root / subject / "s01_track"),
            *_template_args(),
            "--uv-size",
            UV_SIZE,
            "--out",
            str(root / subject / "s02_uv"),
        )

    with ThreadPoolExecutor(len(SUBJECTS)) as pool:
        for done in [pool.submit(chain, subject, seed) for subject, seed in SUBJECTS.items()]:
            done.result()
    return root


def _subject_args(root: Path, *subjects: str) -> list[str]:
    out = []
    for s in subjects:
        out += [
            "--subject",
            s,
            str(root / "synthetic" / s / "capture"),
            str(root / s / "s01_track"),
            str(root / s / "s02_uv"),
        ]
    return out


def _surface_errors(root: Path, subject: str) -> tuple[np.ndarray, np.ndarray]:
    """Face-region distances (fraction of head size) of the tracked mesh and of the template
    placed at the same head pose, to the ground-truth surface in the world."""
    template = head_template(*(int(x) for x in TEMPLATE))
    face, size = template_face_region(template), template.size
    track, poses = (
        load_npz(root / subject / "s01_track" / "tracking.npz"),
        load_npz(root / subject / "s01_track" / "poses.npz"),
    )
    truth = load_npz(root / "synthetic" / subject / "ground_truth" / "meshes.npz")
    skin = truth["faces"][truth["face_material"] == 0]
    bary = np.array([[1, 1, 1], [4, 1, 1], [1, 4, 1], [1, 1, 4], [1, 1, 0], [0, 1, 1], [1, 0, 1]], float)
    bary /= bary.sum(1, keepdims=True)
    tracked, rigid = [], []
    for f in range(truth["vertices"].shape[0]):
        o = int(np.flatnonzero(track["frame_of"] == f)[0])
        ours = track["vertices"][o] @ poses["R"][f].T + poses["t"][f]
        base = template.vertices @ poses["R"][f].T + poses["t"][f]
        gt = truth["vertices"][f]
        tree = cKDTree(np.concatenate([gt, np.einsum("bj,fjc->fbc", bary, gt[skin]).reshape(-1, 3)]))
        tracked.append(tree.query(ours[face])[0])
        rigid.append(tree.query(base[face])[0])
    return np.concatenate(tracked) / size, np.concatenate(rigid) / size


@pytest.mark.parametrize("subject", list(SUBJECTS))
def test_studio_tracking_fits_the_ground_truth_surface_better_than_the_template(corpus, subject):
    tracked, rigid = _surface_errors(corpus, subject)
    print(
        f"{subject}: surface median {100 * np.median(tracked):.3f} % (template {100 * np.median(rigid):.3f} %), p90 {100 * np.percentile(tracked, 90):.3f} % ({100 * np.percentile(rigid, 90):.3f} %)"
    )
    assert np.median(tracked) <= 0.008
    assert np.median(tracked) < np.median(rigid) and np.percentile(tracked, 90) < np.percentile(rigid, 90)
    poses = load_npz(corpus / subject / "s01_track" / "poses.npz")
    assert poses["valid"].all()


@pytest.mark.parametrize("subject", list(SUBJECTS))
def test_t_mean_correlates_with_the_ground_truth_albedo(corpus, subject):
    import cv2

    t_mean = read_exr(corpus / subject / "s02_uv" / "t_mean.exr")[..., :3]
    truth = read_exr(corpus / "synthetic" / subject / "ground_truth" / "albedo.exr")[..., :3]
    truth = cv2.resize(truth, t_mean.shape[:2][::-1], interpolation=cv2.INTER_AREA)
    # the truth's texture is in the template grid's UVs; T_mean in the prior's stretched layout
    size = t_mean.shape[0]
    centres = (np.arange(size) + 0.5) / size
    grid = PRIOR_LAYOUT.inverse(np.stack(np.meshgrid(centres, centres), -1)) * size - 0.5
    truth = cv2.remap(
        truth, grid[..., 0].astype(np.float32), grid[..., 1].astype(np.float32), cv2.INTER_LINEAR
    )
    correlation = [np.corrcoef(t_mean[..., c].ravel(), truth[..., c].ravel())[0, 1] for c in range(3)]
    print(f"{subject}: T_mean vs ground-truth albedo correlation {np.round(correlation, 3)}")
    assert min(correlation) >= 0.8


def test_sample_table_covers_every_view_with_the_pattern_lights(corpus):
    table = load_npz(corpus / "studio_a" / "s02_uv" / "samples.npz")
    lights = json.loads((corpus / "synthetic" / "studio_a" / "capture" / "lights.json").read_text())
    exposure = json.loads((corpus / "synthetic" / "studio_a" / "capture" / "capture.json").read_text())[
        "exposure"
    ]
    assert table["frame"].size == 6 * 4
    for entry in lights["frames"]:
        lit = set(lights["patterns"][entry["pattern"]]["lights"])
        intensity = table["pattern_intensity"][table["frame_pattern"][entry["frame"]]]
        assert set(np.flatnonzero(intensity.sum(-1) > 0)) == lit
        np.testing.assert_allclose(
            intensity[sorted(lit)],
            np.asarray([lights["lights"][i]["intensity"] for i in sorted(lit)]) * exposure,
        )
    assert table["full_on"][0] and not table["full_on"][1]


def test_studio_steps_read_no_ground_truth(corpus):
    for stage in ("s01_track", "s02_uv"):
        inputs = read_manifest(corpus / "studio_a" / stage / "manifest.json")["inputs"]
        assert inputs and not any("ground_truth" in str(entry) for entry in json.dumps(inputs).split(","))


def test_one_camera_calibration_fails_without_output(corpus, tmp_path):
    import shutil

    capture = tmp_path / "capture"
    shutil.copytree(corpus / "synthetic" / "studio_a" / "capture", capture)
    calibration = json.loads((capture / "calibration.json").read_text())
    calibration["cameras"] = calibration["cameras"][:1]
    (capture / "calibration.json").write_text(json.dumps(calibration))
    result = _step(
        "studio_track",
        "--subject",
        "studio_a",
        "--capture",
        str(capture),
        *_template_args(),
        "--iterations-scale",
        "1.0",
        "--out",
        str(tmp_path / "out"),
        check=False,
    )
    assert result.returncode == 2
    assert "[studio_track] subject 'studio_a'" in result.stderr and "2 calibrated views" in result.stderr
    assert not (tmp_path / "out").exists()


def _train_args(root: Path, work: Path, out: Path, steps: int, batch: int = 2) -> list[str]:
    return [
        "--model-preset",
        "tiny",
        *_subject_args(root, *SUBJECTS),
        *_template_args(),
        "--steps",
        str(steps),
        "--batch-size",
        str(batch),
        "--lr",
        "5e-4",
        "--checkpoint-every",
        "3",
        "--ssim-weight",
        "0.2",
        "--lr-final-fraction",
        "1.0",
        "--work",
        str(work),
        "--out",
        str(out),
        "--threads",
        "1",
    ]


@pytest.fixture(scope="module")
def trained(corpus, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("prior")
    _step("prior_train", *_train_args(corpus, root / "work", root / "out", 9))
    return root


def test_training_writes_the_prior_and_its_curves(trained):
    out = trained / "out"
    for name in ("model.pt", "model.json", "loss.csv", "loss.png", "preview.png", "manifest.json"):
        assert (out / name).is_file(), name
    rows = read_loss_csv(out / "loss.csv")
    assert [int(r["step"]) for r in rows] == list(range(1, 10))
    assert all(np.isfinite(float(r["loss"])) for r in rows)


def test_a_killed_training_resumes_from_its_checkpoint_and_ends_identical(corpus, trained, tmp_path):
    work, out = tmp_path / "work", tmp_path / "out"
    args = [sys.executable, "-m", "uravatar.steps.prior_train", *_train_args(corpus, work, out, 9)]
    process = subprocess.Popen(
        args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_env(), cwd=REPO
    )
    deadline = time.time() + 300
    while not (work / "checkpoint.pt").exists() and process.poll() is None and time.time() < deadline:
        time.sleep(0.2)
    assert process.poll() is None, "training ended before its first checkpoint"
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert not out.exists()
    _step("prior_train", *_train_args(corpus, work, out, 9))
    manifest = read_manifest(out / "manifest.json")
    assert manifest["figures"]["resumed_from"] >= 3
    ours = torch.load(out / "model.pt", weights_only=True)
    reference = torch.load(trained / "out" / "model.pt", weights_only=True)
    assert ours.keys() == reference.keys()
    assert all(torch.equal(ours[k], reference[k]) for k in ours)


def test_two_process_ddp_follows_the_single_process_trajectory(corpus, trained, tmp_path):
    work, out = tmp_path / "work", tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        "-m",
        "uravatar.steps.prior_train",
        *_train_args(corpus, work, out, 9),
    ]
    result = subprocess.run(cmd, capture_output=True, text=True, env=_env(), cwd=REPO)
    assert result.returncode == 0, result.stderr[-3000:]
    assert read_manifest(out / "manifest.json")["figures"]["processes"] == 2
    ddp = pd.read_csv(out / "loss.csv")["loss"].to_numpy()
    single = pd.read_csv(trained / "out" / "loss.csv")["loss"].to_numpy()
    print("loss 1 process:", np.round(single, 5), "\nloss 2 processes:", np.round(ddp, 5))
    np.testing.assert_allclose(ddp, single, rtol=1e-4)


def test_evaluation_compares_the_prior_with_both_baselines(corpus, trained, tmp_path):
    out = tmp_path / "evaluation"
    _step(
        "prior_evaluate",
        "--prior",
        str(trained / "out"),
        *_subject_args(corpus, "studio_b"),
        "--out",
        str(out),
    )
    summary = pd.read_csv(out / "summary.csv")
    assert set(summary["method"]) == {"prior", "lambertian_mesh", "prior_no_identity"}
    assert set(summary["lighting"]) == {"all", "full_on", "partial"}
    assert np.isfinite(summary[["mae", "mse", "psnr", "ssim"]].to_numpy()).all()
    assert (out / "comparison.png").is_file() and (out / "expression_transfer.png").is_file()
    assert "| all | prior |" in (out / "summary.md").read_text()


def _copied_capture(corpus: Path, tmp_path: Path) -> Path:
    import shutil

    capture = tmp_path / "capture"
    shutil.copytree(corpus / "synthetic" / "studio_a" / "capture", capture)
    return capture


def test_landmarks_that_triangulate_into_no_pose_fail_without_output(corpus, tmp_path):
    capture = _copied_capture(corpus, tmp_path)
    marks = load_npz(capture / "landmarks.npz")
    np.savez(capture / "landmarks.npz", points=marks["points"], confidence=np.zeros_like(marks["confidence"]))
    result = _step(
        "studio_track",
        "--subject",
        "studio_a",
        "--capture",
        str(capture),
        *_template_args(),
        "--iterations-scale",
        "1.0",
        "--out",
        str(tmp_path / "out"),
        check=False,
    )
    assert (
        result.returncode == 2
        and "frames have enough landmarks triangulated for a head pose" in result.stderr
    )
    assert not (tmp_path / "out").exists()


def test_a_capture_without_fully_lit_frames_fails_in_studio_uv(corpus, tmp_path):
    capture = _copied_capture(corpus, tmp_path)
    lights = json.loads((capture / "lights.json").read_text())
    lights["patterns"][0]["lights"] = lights["patterns"][0]["lights"][1:]
    (capture / "lights.json").write_text(json.dumps(lights))
    result = _step(
        "studio_uv",
        "--subject",
        "studio_a",
        "--capture",
        str(capture),
        "--track",
        str(corpus / "studio_a" / "s01_track"),
        *_template_args(),
        "--uv-size",
        UV_SIZE,
        "--out",
        str(tmp_path / "out"),
        check=False,
    )
    assert result.returncode == 2 and "tracked views have all lights on" in result.stderr
    assert not (tmp_path / "out").exists()


def test_evaluating_a_missing_prior_names_the_rule_to_rerun(corpus, tmp_path):
    (tmp_path / "prior").mkdir()
    result = _step(
        "prior_evaluate",
        "--prior",
        str(tmp_path / "prior"),
        *_subject_args(corpus, "studio_b"),
        "--out",
        str(tmp_path / "out"),
        check=False,
    )
    assert (
        result.returncode == 2
        and "holds no readable trained prior" in result.stderr
        and "rerun prior_train" in result.stderr
    )
    assert not (tmp_path / "out").exists()


def test_the_workflow_sizes_the_prior_maps_like_the_model():
    from uravatar.config import PRIOR_MAP_SIZES
    from uravatar.model.config import from_preset_name

    for name, size in PRIOR_MAP_SIZES.items():
        config = from_preset_name(name)
        assert size == max(config.gaussian_map_size, config.expression_input_size), name
