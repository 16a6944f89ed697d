"""Shared fixtures: the repository, a micro scale preset for fast synthetic-world tests, and
helpers that run Snakemake the way an operator does."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from uravatar.config import ScalePreset

REPO = Path(__file__).resolve().parents[1]
REAL_DATA = REPO.parent / "shared" / "data" / "real"

# Smaller than `tiny` so unit tests of the synthetic world take seconds; same code paths.
MICRO_PRESET = dict(
    ingest_max_frames=16,
    phone_width=90,
    phone_height=160,
    phone_fps=30,
    neutral_frames=10,
    expression_frames=6,
    orbit_yaw_deg=65,
    studio_subjects=2,
    studio_views=3,
    studio_frames=4,
    studio_width=64,
    studio_height=64,
    studio_lights=8,
    heldout_views=2,
    heldout_frames=2,
    template_columns=48,
    template_rows=40,
    eye_segments=12,
    texture_size=128,
    eye_texture_size=64,
    environment_width=64,
    environment_lights=4,
    shadow_map_size=128,
    supersample=1,
)


# The longest test files (their fixtures run the workflow or a cluster), started first so that
# side-by-side workers (bin/run-tests, pytest-xdist --dist loadfile) do not end on one of them.
LONGEST_FIRST = (
    "test_workflow_e2e.py",
    "test_slurm_cluster.py",
    "test_workflow_resume.py",
    "test_studio_prior.py",
    "test_mesh_track.py",
    "test_colmap.py",
    "test_workflow_bad_input.py",
)


def pytest_collection_modifyitems(session, config, items) -> None:
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: file order kept otherwise


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture(scope="session")
def micro_preset() -> ScalePreset:
    return ScalePreset.from_dict("micro", MICRO_PRESET)


def snakemake_env() -> dict[str, str]:
    """Environment with this interpreter's bin first, so rules' `python` is the test venv."""
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    return env


def run_snakemake(workdir: Path, *args: str, timeout: float = 1800) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "snakemake", "-s", str(REPO / "Snakefile"), "-d", str(workdir), *args]
    return subprocess.run(cmd, capture_output=True, text=True, env=snakemake_env(), timeout=timeout)


def synthesize_environment(folder: Path, name: str, width: int) -> Path:
    """The synthetic world's environment ``name`` as its rule writes it: folder/name.exr, with the
    .png preview and .json manifest beside it."""
    from uravatar.steps import synth_environment

    exr = folder / f"{name}.exr"
    synth_environment.main(
        [
            "--name", name, "--seed", "0", "--width", str(width), "--exr", str(exr),
            "--preview", str(folder / f"{name}.png"), "--manifest", str(folder / f"{name}.json"),
        ]
    )  # fmt: skip
    return exr


def synthesize_phone_scan(
    root: Path, subject: str, seed: int, preset: ScalePreset, threads: int = 2, capture: str = "orbit"
) -> Path:
    """sky_sun under ``root`` and one synthetic phone scan of ``subject`` under it in root/phone
    (``capture``: orbit or still_camera), made by the synth steps as the workflow runs them;
    returns the environment's EXR."""
    from uravatar.steps import synth_phone

    env = synthesize_environment(root, "sky_sun", preset.environment_width)
    synth_phone.main(
        [
            "--subject", subject, "--seed", str(seed), "--capture", capture, "--environment", f"sky_sun={env}",
            "--light-transport", "rasterized", "--path-traced-spp", "64",
            "--preset-json", preset.to_json(), "--out", str(root / "phone"), "--threads", str(threads),
        ]
    )  # fmt: skip
    return env


def make_workdir(
    tmp_path: Path, config_changes: dict | None = None, subjects: str | None = None, studio: str | None = None
) -> Path:
    """A working directory holding a copy of config/, optionally edited."""
    work = tmp_path / "work"
    shutil.copytree(REPO / "config", work / "config")
    if config_changes:
        cfg_path = work / "config" / "config.yaml"
        cfg = yaml.safe_load(cfg_path.read_text())
        cfg.update(config_changes)
        cfg_path.write_text(yaml.safe_dump(cfg))
    if subjects is not None:
        (work / "config" / "subjects.tsv").write_text(subjects)
    if studio is not None:
        (work / "config" / "studio.tsv").write_text(studio)
    return work
