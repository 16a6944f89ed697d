"""`uravatar run SUBJECT` targets the subject's whole chain, from the sheets config.yaml names."""

from __future__ import annotations

import pytest

from uravatar.cli import subject_targets

HEADER = "subject_id\tsource\tpath\tseed\tenvironment\theldout_environments\n"


def test_run_targets_export_and_the_evaluation_of_each_kind_of_subject(tmp_path):
    (tmp_path / "config").mkdir()
    (tmp_path / "sheets").mkdir()
    (tmp_path / "config" / "config.yaml").write_text(
        "subjects: sheets/phone.tsv\nstudio: sheets/studio.tsv\n"
    )
    (tmp_path / "sheets" / "phone.tsv").write_text(
        HEADER
        + "demo\tsynthetic\t\t7\tsky_sun\tindoor_window\n"
        + "plain\tsynthetic\t\t8\tsky_sun\t\n"
        + "me\tvideo\tclip.mp4\t0\tsky_sun\t\n"
    )
    (tmp_path / "sheets" / "studio.tsv").write_text("subject_id\tsource\tseed\nstudio000\tsynthetic\t1\n")
    assert subject_targets("demo", tmp_path) == [
        "results/subjects/demo/10_export",
        "results/subjects/demo/12_eval",
    ]
    assert subject_targets("plain", tmp_path) == ["results/subjects/plain/10_export"]
    assert subject_targets("me", tmp_path) == [
        "results/subjects/me/10_export",
        "results/subjects/me/12_eval_real",
    ]
    assert subject_targets("studio000", tmp_path) == ["results/studio/studio000/s02_uv"]
    with pytest.raises(SystemExit, match="neither .*sheets/phone.tsv nor .*sheets/studio.tsv"):
        subject_targets("nobody", tmp_path)


def _clean_workdir(tmp_path):
    from pathlib import Path

    work = Path(tmp_path) / "work"
    (work / "config").mkdir(parents=True)
    (work / "config" / "subjects.tsv").write_text(HEADER + "demo\tsynthetic\t\t7\tsky_sun\tindoor_window\n")
    (work / "config" / "studio.tsv").write_text("subject_id\tsource\tseed\nstudio000\tsynthetic\t1\n")
    for stage in (
        "results/subjects/demo/04_mesh_track",
        "results/subjects/demo/05_albedo",
        "results/studio/studio000/s01_track",
    ):
        (work / stage).mkdir(parents=True)
        (work / stage / "manifest.json").write_text("{}")
    outside = Path(tmp_path) / "precious"
    outside.mkdir()
    (outside / "keep.txt").write_text("not the workflow's")
    return work, outside


def test_clean_deletes_one_known_stage_folder_of_a_subject_in_a_sheet(tmp_path, monkeypatch, capsys):
    from uravatar.cli import main

    work, outside = _clean_workdir(tmp_path)
    monkeypatch.chdir(work)
    assert main(["clean", "demo", "--stage", "04_mesh_track"]) == 0
    assert (
        not (work / "results/subjects/demo/04_mesh_track").exists()
        and (work / "results/subjects/demo/05_albedo").is_dir()
    )
    assert (
        main(["clean", "studio000", "--stage", "s01_track"]) == 0
        and not (work / "results/studio/studio000/s01_track").exists()
    )
    assert main(["clean", "demo", "--stage", "06_uv"]) == 0 and "nothing to clean" in capsys.readouterr().out


@pytest.mark.parametrize(
    "subject,stage,reason",
    [
        ("demo", "../../../../precious", "is not a stage"),
        ("demo", "04_mesh_track/../../../../precious", "is not a stage"),
        ("demo", "/tmp", "is not a stage"),
        ("demo", "s01_track", "is not a stage"),  # a studio stage asked of a phone subject
        ("../../precious", "04_mesh_track", "in neither"),
        ("nobody", "04_mesh_track", "in neither"),
    ],
)
def test_clean_refuses_traversal_absolute_paths_unknown_stages_and_subjects(
    tmp_path, monkeypatch, capsys, subject, stage, reason
):
    from uravatar.cli import main

    work, outside = _clean_workdir(tmp_path)
    monkeypatch.chdir(work)
    assert main(["clean", subject, "--stage", stage]) == 2
    assert reason in capsys.readouterr().err
    assert (outside / "keep.txt").read_text() == "not the workflow's"
    assert (work / "results/subjects/demo/04_mesh_track/manifest.json").is_file()


def test_clean_refuses_a_stage_folder_that_links_outside_results(tmp_path, monkeypatch, capsys):
    import shutil

    from uravatar.cli import main

    work, outside = _clean_workdir(tmp_path)
    shutil.rmtree(work / "results/subjects/demo/05_albedo")
    (work / "results/subjects/demo/05_albedo").symlink_to(outside, target_is_directory=True)
    monkeypatch.chdir(work)
    assert main(["clean", "demo", "--stage", "05_albedo"]) == 2
    assert "outside the subject's results folder" in capsys.readouterr().err
    assert (outside / "keep.txt").is_file()
    # a subject folder that is itself a link out of results/ is refused too
    shutil.rmtree(work / "results/studio/studio000")
    (work / "results/studio/studio000").symlink_to(outside, target_is_directory=True)
    (outside / "s01_track").mkdir()
    assert main(["clean", "studio000", "--stage", "s01_track"]) == 2
    assert (outside / "s01_track").is_dir()


def test_status_tells_a_running_job_from_a_pending_and_an_interrupted_one(tmp_path):
    """A real Snakemake run of a slow rule: while it runs, its output is 'running'; the other,
    not started, 'pending'; once the run is gone but the marker stays, 'interrupted'."""
    import os
    import shutil
    import signal
    import subprocess
    import sys
    import time

    import pandas as pd

    from uravatar.workflow_status import stage_statuses, started_outputs, workflow_locked

    (tmp_path / "Snakefile").write_text(
        'rule all:\n    input: "results/subjects/demo/04_mesh_track", "results/subjects/demo/05_albedo"\n'
        'rule slow:\n    output: directory("results/subjects/demo/04_mesh_track")\n    shell: "sleep 30 && mkdir -p {output}"\n'
        'rule after:\n    input: "results/subjects/demo/04_mesh_track"\n    output: directory("results/subjects/demo/05_albedo")\n    shell: "mkdir -p {output}"\n'
    )
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "snakemake",
            "-s",
            str(tmp_path / "Snakefile"),
            "-d",
            str(tmp_path),
            "--cores",
            "1",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 60
        while (
            "results/subjects/demo/04_mesh_track" not in started_outputs(tmp_path)
            and time.monotonic() < deadline
        ):
            time.sleep(0.2)
        assert "results/subjects/demo/04_mesh_track" in started_outputs(tmp_path) and workflow_locked(
            tmp_path
        )
        summary = pd.DataFrame(
            [
                ["results/subjects/demo/04_mesh_track", "-", "slow", "", "missing", "update pending"],
                ["results/subjects/demo/05_albedo", "-", "after", "", "missing", "update pending"],
            ],
            columns=["output_file", "date", "rule", "log-file(s)", "status", "plan"],
        )
        states = {s.stage: s.state for s in stage_statuses(summary, tmp_path)}
        assert states == {"04_mesh_track": "running", "05_albedo": "pending"}
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # Snakemake, as a crash would leave it
        proc.wait()
        subprocess.run(
            ["pkill", "-f", "sleep 30 && mkdir -p results/subjects/demo/04_mesh_track"], check=False
        )  # the job's shell, in its own group
    shutil.rmtree(
        tmp_path / ".snakemake" / "locks", ignore_errors=True
    )  # as --unlock does after a killed run
    assert {s.stage: s.state for s in stage_statuses(summary, tmp_path)}["04_mesh_track"] == "interrupted"
