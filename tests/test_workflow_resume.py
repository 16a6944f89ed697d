"""kill -9 in the middle of a stage, then rerun: finished stages are not recomputed, the
interrupted stage restarts (training resumes from its last checkpoint) and no partial artifact
is ever taken as complete.

The workflow runs at micro sizes (conftest.MICRO_PRESET in place of `tiny`) on a two-subject
studio corpus, so each kill-and-rerun takes well under a minute. The whole Snakemake process
group is killed with SIGKILL, as a lost node or an OOM kill would; the rerun follows the
operator's recovery: `--unlock` (the dead run's lock stays behind), then the run again
(the default profile adds `--rerun-incomplete`)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from conftest import MICRO_PRESET, REPO, make_workdir, run_snakemake, snakemake_env
from uravatar.io.manifest import read_manifest

pytestmark = pytest.mark.workflow

STUDIO = "subject_id\tsource\tpath\tseed\tsplit\nstudio_a\tsynthetic\t\t1000\ttrain\nstudio_b\tsynthetic\t\t1001\theldout\n"
PROFILE = ["--workflow-profile", str(REPO / "workflow" / "profiles" / "default"), "--cores", "2"]


def _workdir(tmp_path: Path) -> Path:
    presets = yaml.safe_load((REPO / "config" / "config.yaml").read_text())["presets"]
    presets["tiny"] = dict(MICRO_PRESET)
    changes = {
        "presets": presets,
        "studio_track": {"iterations_scale": 0.1},
        "prior_train": {
            "steps": 60,
            "batch_size": 2,
            "lr": 5e-4,
            "checkpoint_every": 5,
            "lr_final_fraction": 0.05,
            "ssim_weight": 0.2,
            "processes": 1,
            "gpus": 0,
            "gaussian_map_size": None,
        },
    }
    return make_workdir(tmp_path, changes, studio=STUDIO)


def _kill_when(work: Path, target: str, ready, timeout: float = 600.0) -> None:
    """Start Snakemake on ``target``, SIGKILL its whole process group once ``ready()`` holds."""
    cmd = [
        sys.executable,
        "-m",
        "snakemake",
        "-s",
        str(REPO / "Snakefile"),
        "-d",
        str(work),
        *PROFILE,
        target,
    ]
    process = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=snakemake_env(), start_new_session=True
    )
    deadline = time.time() + timeout
    try:
        while not ready():
            if process.poll() is not None:
                pytest.fail(f"snakemake ended (status {process.returncode}) before the kill point")
            if time.time() > deadline:
                pytest.fail("the kill point was not reached in time")
            time.sleep(0.1)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
        process.wait()


def _rerun(work: Path, target: str) -> subprocess.CompletedProcess[str]:
    unlock = run_snakemake(work, "--unlock")
    assert unlock.returncode == 0, unlock.stderr[-2000:]
    result = run_snakemake(work, *PROFILE, target)
    assert result.returncode == 0, result.stderr[-3000:]
    return result


def _partial(studio: Path, folder: str) -> list[Path]:
    return list(studio.glob(f".{folder}*")) if studio.exists() else []


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    """One working directory for the module's kills, in order: studio_a's studio_track,
    studio_b's studio_uv, then the training (which needs both subjects)."""
    return _workdir(tmp_path_factory.mktemp("resume"))


@pytest.mark.parametrize(
    "subject, stage, folder", [("studio_a", "studio_track", "s01_track"), ("studio_b", "studio_uv", "s02_uv")]
)
def test_a_killed_stage_restarts_and_earlier_stages_are_kept(work, subject, stage, folder):
    """The kill lands while the step writes its output (its temp folder exists)."""
    target = f"results/studio/{subject}/s02_uv"
    studio = work / "results" / "studio" / subject
    _kill_when(work, target, lambda: bool(_partial(studio, folder)))
    assert not (studio / folder).exists(), "the killed stage's folder appeared"
    assert _partial(studio, folder), "the kill came after the stage finished"
    synth = work / "results" / "synthetic" / "studio" / subject / "manifest.json"
    before = synth.stat().st_mtime_ns
    finished_before = {p.name: p.stat().st_mtime_ns for p in studio.iterdir() if not p.name.startswith(".")}
    result = _rerun(work, target)
    assert synth.stat().st_mtime_ns == before, "the synthetic capture was recomputed"
    for name, mtime in finished_before.items():
        assert (studio / name).stat().st_mtime_ns == mtime, f"{name} was recomputed"
    text = result.stdout + result.stderr
    assert f"rule {stage}" in text and "rule synth_studio" not in text
    assert read_manifest(studio / folder / "manifest.json")["stage"] == stage
    assert not _partial(studio, folder), "the dead run's temp folder was left behind"


def test_a_killed_training_resumes_from_its_last_checkpoint(work):
    target = "results/prior/train"
    checkpoint = work / "results" / "cache" / "prior_train" / "checkpoint.pt"
    tracks = {
        s: (work / "results" / "studio" / s / "s02_uv").stat().st_mtime_ns
        for s in ("studio_a", "studio_b")
        if (work / "results" / "studio" / s / "s02_uv").exists()
    }
    _kill_when(work, target, checkpoint.is_file)
    assert not (work / target).exists(), "the killed training left its output folder"
    _rerun(work, target)
    figures = read_manifest(work / target / "manifest.json")["figures"]
    assert figures["steps"] == 60 and figures["resumed_from"] is not None and figures["resumed_from"] >= 5
    for subject, mtime in tracks.items():
        assert (work / "results" / "studio" / subject / "s02_uv").stat().st_mtime_ns == mtime, (
            f"{subject} was recomputed"
        )
