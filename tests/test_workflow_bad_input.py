"""Bad phone input through the workflow: the failing job names subject, stage and cause, exits
non-zero, and leaves no stage output that a rerun would trust; other subjects are unaffected
with --keep-going. A faceless clip stops at 00_ingest, the first stage (its capture checks);
the good subject beside the bad ones is the real selfie clip of ../shared/data/real (the tests
that need a finished subject skip where it is absent)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import REPO, make_workdir, run_snakemake

GOOD_CLIP = REPO.parent / "shared" / "data" / "real" / "selfie_turns.mp4"
needs_good = pytest.mark.skipif(not GOOD_CLIP.is_file(), reason=f"{GOOD_CLIP} is absent")

pytestmark = pytest.mark.workflow


def _faceless_video(path: Path, frames: int = 30) -> Path:
    """A moving pan over a textured wall: sharp, varied frames, no person."""
    rng = np.random.default_rng(3)
    wall = cv2.GaussianBlur((rng.random((400, 700, 3)) * 255).astype(np.uint8), (0, 0), 3)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (180, 320))
    for i in range(frames):
        writer.write(np.ascontiguousarray(wall[40:360, 10 + 12 * i : 190 + 12 * i]))
    writer.release()
    return path


@pytest.fixture(scope="module")
def failed_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad_input")
    faceless = _faceless_video(root / "wall.mp4")
    truncated = root / "cut.mp4"
    truncated.write_bytes(faceless.read_bytes()[:2000])
    two = root / "two"
    two.mkdir()
    for i in range(2):
        cv2.imwrite(str(two / f"{i}.png"), np.full((64, 48, 3), 40 * (i + 1), np.uint8))
    subjects = [
        ("faceless", "video", faceless),
        ("truncated", "video", truncated),
        ("two_frames", "frames", two),
    ]
    if GOOD_CLIP.is_file():
        subjects.append(("good", "video", GOOD_CLIP))
    sheet = "subject_id\tsource\tpath\tseed\tenvironment\theldout_environments\n" + "".join(
        f"{name}\t{kind}\t{path}\t0\tsky_sun\t\n" for name, kind, path in subjects
    )
    work = make_workdir(root, subjects=sheet)
    targets = [f"results/subjects/{s}/01_landmarks" for s, _, _ in subjects]
    result = run_snakemake(work, "--cores", "2", "--keep-going", *targets)
    return work, result


@pytest.mark.parametrize(
    "subject, stage, cause",
    [
        ("faceless", "ingest", "a face was found on 0 of"),
        ("truncated", "ingest", "cannot open"),
        ("two_frames", "ingest", "only 2 usable frames"),
    ],
)
def test_each_bad_subject_fails_with_its_stage_and_cause(failed_run, subject, stage, cause):
    work, result = failed_run
    assert result.returncode != 0
    log = (work / "logs" / stage / f"{subject}.log").read_text()
    assert f"[{stage}] subject '{subject}'" in log and "Fix:" in log and cause in log, log[-800:]
    stage_dir = {"ingest": "00_ingest", "landmarks": "01_landmarks"}[stage]
    folder = work / "results" / "subjects" / subject
    assert not (folder / stage_dir).exists()
    if folder.exists():
        assert not [p for p in folder.iterdir() if stage_dir in p.name], "a partial stage folder was left"


@needs_good
def test_rerun_retries_only_the_failed_jobs(failed_run):
    work, _ = failed_run
    dry = run_snakemake(
        work,
        "-n",
        "--cores",
        "2",
        "results/subjects/good/01_landmarks",
        "results/subjects/faceless/01_landmarks",
    )
    text = dry.stdout + dry.stderr
    assert dry.returncode == 0, text[-1500:]
    # the failed subject's chain is planned again from its failed job; the good one's not at all
    assert "wildcards: subject=faceless" in text and "wildcards: subject=good" not in text, text[-1500:]


def test_the_run_ends_with_a_per_subject_failure_summary(failed_run):
    _, result = failed_run
    text = result.stderr
    assert "uravatar: 3 job(s) failed for 3 subject(s):" in text, text[-2000:]
    assert "  faceless: ingest: [ingest] subject 'faceless'" in text and "cannot make an avatar" in text
    assert "  truncated: ingest: [ingest] subject 'truncated'" in text and "cannot open" in text
    assert "  two_frames: ingest: [ingest] subject 'two_frames'" in text


@needs_good
def test_status_shows_done_failed_and_pending_stages_then_stale_after_a_parameter_change(failed_run, repo):
    import subprocess
    import sys

    import yaml

    from conftest import snakemake_env

    work, _ = failed_run

    def status() -> dict[tuple[str, str], tuple[str, str]]:
        result = subprocess.run(
            [sys.executable, "-m", "uravatar.cli", "--snakefile", str(repo / "Snakefile"), "status"],
            capture_output=True,
            text=True,
            cwd=work,
            env=snakemake_env(),
        )
        rows = {}
        for line in result.stdout.splitlines()[1:]:
            subject, stage, state, *detail = line.split(None, 3)
            rows[(subject, stage)] = (state, detail[0] if detail else "")
        assert result.returncode == 1, result.stdout + result.stderr  # failures exit 1
        return rows

    rows = status()
    assert rows[("good", "00_ingest")][0] == "done" and rows[("good", "01_landmarks")][0] == "done"
    assert rows[("faceless", "00_ingest")][0] == "failed" and "face" in rows[("faceless", "00_ingest")][1]
    assert rows[("faceless", "01_landmarks")][0] == "pending"
    assert (
        rows[("truncated", "00_ingest")][0] == "failed"
        and "cannot open" in rows[("truncated", "00_ingest")][1]
    )
    assert rows[("truncated", "01_landmarks")][0] == "pending"
    config = work / "config" / "config.yaml"
    original = config.read_text()
    cfg = yaml.safe_load(original)
    cfg["ingest"]["min_frames"] = 9
    config.write_text(yaml.safe_dump(cfg))
    try:
        assert status()[("good", "00_ingest")][0] == "stale"
    finally:
        config.write_text(original)
