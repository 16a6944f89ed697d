"""The workflow's plan, lint, and rejection of bad configs and sheets before any job runs."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from conftest import make_workdir, run_snakemake
from uravatar.workflow_validation import ConfigurationError, read_sheet, validate_config

SCHEMAS = Path(__file__).resolve().parents[1] / "workflow" / "schemas"


def test_dry_run_plans_demo_subject_and_studio_corpus(tmp_path):
    work = make_workdir(tmp_path)
    result = run_snakemake(work, "-n", "--cores", "2")
    assert result.returncode == 0, result.stderr + result.stdout
    plan = result.stdout
    assert "results/synthetic/phone/demo/manifest.json" in plan
    for i in range(10):
        assert f"results/synthetic/studio/studio_{i:03d}/manifest.json" in plan
        assert f"results/studio/studio_{i:03d}/s02_uv" in plan
    assert "synth_environment" in plan and "synth_phone" in plan and "synth_studio" in plan
    assert "results/prior/train" in plan and "results/prior/evaluation" in plan
    assert not (work / "results").exists(), "a dry run must not create results"


def test_resized_gaussian_maps_reach_prior_train_and_the_prior_map_makers(tmp_path):
    prior_train = yaml.safe_load(
        (Path(__file__).resolve().parents[1] / "config" / "config.yaml").read_text()
    )["prior_train"]
    work = make_workdir(tmp_path, {"prior_train": {**prior_train, "gaussian_map_size": 128}})
    result = run_snakemake(work, "-n", "-p", "--cores", "2")
    assert result.returncode == 0, result.stderr + result.stdout
    plan = result.stdout
    assert plan.count("--gaussian-map-size 128") == 1  # prior_train only: later stages read model.json
    assert plan.count("studio_uv --subject") == plan.count("--uv-size 128 ") == 10
    assert "--prior-uv-size 128" in plan
    rejected = run_snakemake(
        make_workdir(tmp_path / "bad", {"prior_train": {**prior_train, "gaussian_map_size": 96}}),
        "-n",
        "--cores",
        "1",
    )
    assert rejected.returncode != 0 and "gaussian_map_size" in rejected.stderr + rejected.stdout


def test_no_command_carries_the_checkouts_path(tmp_path):
    """Snakemake reruns a job whose command changed; with the checkout's path in the commands,
    a results folder would be remade from scratch when the code moves (a fresh clone)."""
    result = run_snakemake(make_workdir(tmp_path), "-n", "-p", "--cores", "2")
    assert result.returncode == 0, result.stderr + result.stdout
    commands = [line for line in (result.stdout + result.stderr).splitlines() if "uravatar.steps." in line]
    assert any("python -m uravatar.steps.synth_phone --subject demo" in line for line in commands)
    checkout = str(Path(__file__).resolve().parents[1])
    assert not [line for line in commands if checkout in line]


def test_lint_is_clean(tmp_path):
    result = run_snakemake(make_workdir(tmp_path), "--lint")
    assert result.returncode == 0, result.stdout + result.stderr


def test_broken_config_is_rejected_with_field_and_allowed_values(tmp_path):
    work = make_workdir(tmp_path, {"scale": "huge"})
    result = run_snakemake(work, "-n", "--cores", "1")
    assert result.returncode != 0
    message = result.stderr + result.stdout
    assert "field 'scale'" in message and "'huge'" in message
    assert "'tiny', 'small', 'paper'" in message
    assert not (work / "results").exists() and not (work / "logs").exists()


def test_subject_id_that_is_a_path_is_rejected(tmp_path):
    sheet = "subject_id\tsource\tseed\tenvironment\n../x\tsynthetic\t1\tsky_sun\n"
    work = make_workdir(tmp_path, subjects=sheet)
    result = run_snakemake(work, "-n", "--cores", "1")
    assert result.returncode != 0
    message = result.stderr + result.stdout
    assert "subjects.tsv line 2" in message and "'../x'" in message
    assert "column 'subject_id'" in message and "letters, digits" in message
    assert not (work / "results").exists()


def test_config_defaults_are_filled():
    cfg = {"presets": {"tiny": {}, "small": {}, "paper": {}}}
    with pytest.raises(ConfigurationError, match=r"field 'presets.paper.ingest_max_frames' is required"):
        validate_config(cfg, SCHEMAS / "config.schema.yaml")
    assert cfg["scale"] == "tiny" and cfg["threads"] == 1


def test_unknown_config_key_and_wrong_type_are_named(repo):
    import yaml

    cfg = yaml.safe_load((repo / "config" / "config.yaml").read_text())
    cfg["scael"] = "tiny"
    with pytest.raises(ConfigurationError, match=r"unknown key\(s\): 'scael'"):
        validate_config(cfg, SCHEMAS / "config.schema.yaml")
    cfg = yaml.safe_load((repo / "config" / "config.yaml").read_text())
    cfg["presets"]["tiny"]["studio_lights"] = 3
    with pytest.raises(ConfigurationError, match=r"presets.tiny.studio_lights.*groups of 5"):
        validate_config(cfg, SCHEMAS / "config.schema.yaml")


def test_a_batch_the_data_parallel_workers_cannot_share_is_named(repo):
    import yaml

    for section in ("prior_train", "finetune"):
        cfg = yaml.safe_load((repo / "config" / "config.yaml").read_text())
        cfg[section]["processes"], cfg[section]["batch_size"] = 2, 3
        with pytest.raises(
            ConfigurationError,
            match=rf"'{section}.batch_size' is 3, not a multiple of '{section}.processes' \(2\)",
        ):
            validate_config(cfg, SCHEMAS / "config.schema.yaml")


def test_the_finetune_runs_data_parallel_when_asked(tmp_path):
    finetune = yaml.safe_load((Path(__file__).resolve().parents[1] / "config" / "config.yaml").read_text())[
        "finetune"
    ]
    for processes, launcher in (
        (2, "torch.distributed.run --standalone --nproc_per_node 2 -m uravatar.steps.finetune"),
        (1, "python -m uravatar.steps.finetune"),
    ):
        work = make_workdir(tmp_path / str(processes), {"finetune": {**finetune, "processes": processes}})
        result = run_snakemake(work, "-n", "-p", "--cores", "2")
        assert result.returncode == 0, result.stderr + result.stdout
        commands = [line for line in result.stdout.splitlines() if "uravatar.steps.finetune" in line]
        assert commands and all(launcher in line for line in commands), commands[:1]
        assert all(("torch.distributed.run" in line) == (processes > 1) for line in commands)


def test_sheet_rules(tmp_path):
    sheet = tmp_path / "s.tsv"
    sheet.write_text("subject_id\tsource\tsplit\na\tsynthetic\ttrain\na\tsynthetic\theldout\n")
    with pytest.raises(ConfigurationError, match="appears more than once"):
        read_sheet(sheet, SCHEMAS / "studio.schema.yaml")
    sheet.write_text("subject_id\tsource\tsplit\na\tsynthetic\tvalidation\n")
    with pytest.raises(ConfigurationError, match=r"column 'split'.*allowed values: 'train', 'heldout'"):
        read_sheet(sheet, SCHEMAS / "studio.schema.yaml")
    sheet.write_text("subject_id\tsource\tsplit\nok_1\tsynthetic\ttrain\n")
    table = read_sheet(sheet, SCHEMAS / "studio.schema.yaml")
    assert table.loc["ok_1", "seed"] == "0"
    with pytest.raises(ConfigurationError, match="does not exist"):
        read_sheet(tmp_path / "missing.tsv", SCHEMAS / "studio.schema.yaml")
    sheet.write_text("subject_id\tsource\tsplit\ngoliath_a\tgoliath_studio\ttrain\n")
    with pytest.raises(ConfigurationError, match="path"):
        read_sheet(sheet, SCHEMAS / "studio.schema.yaml")  # an import needs the capture's folder


def test_user_environment_file_replaces_procedural_generation(tmp_path):
    import numpy as np

    from uravatar.io.images import write_exr

    env = tmp_path / "my_room.exr"
    write_exr(env, np.ones((8, 16, 3), np.float32))
    sheet = f"subject_id\tsource\tseed\tenvironment\theldout_environments\nme\tsynthetic\t3\t{env}\tstudio_colored\n"
    work = make_workdir(tmp_path, subjects=sheet)
    result = run_snakemake(work, "-n", "-p", "--cores", "1", "results/synthetic/phone/me/manifest.json")
    assert result.returncode == 0, result.stderr
    assert f"my_room={env}" in result.stdout
    assert "results/synthetic/environments/studio_colored.exr" in result.stdout
    assert "results/synthetic/environments/sky_sun.exr" not in result.stdout
