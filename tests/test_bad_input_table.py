"""Rows of docs/bad_input.md that no other test covered: sheet and config mistakes (each
rejected before any job, with one line naming the file, row, column and what is allowed) and
environment files. All run in well under a few seconds."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import REPO, make_workdir, run_snakemake
from uravatar.io.errors import StageInputError
from uravatar.workflow_validation import ConfigurationError, read_sheet, validate_config

SCHEMAS = REPO / "workflow" / "schemas"
SUBJECTS = SCHEMAS / "subjects.schema.yaml"


def _sheet_error(tmp_path, text: str) -> str:
    path = tmp_path / "subjects.tsv"
    path.write_text(text)
    with pytest.raises(ConfigurationError) as caught:
        read_sheet(path, SUBJECTS)
    return str(caught.value)


@pytest.mark.parametrize(
    "sheet, expected",
    [
        (
            "subject_id\tsource\nmy subject\tsynthetic\n",
            ["line 2 (subject_id 'my subject')", "column 'subject_id'", "letters, digits, '_' and '-'"],
        ),
        (
            "subject_id\tseed\ndemo\t1\n",
            ["line 2 (subject_id 'demo')", "column 'source' is required but missing"],
        ),
        (
            "source\tseed\nsynthetic\t1\n",
            ["line 2 (subject_id '?')", "column 'subject_id' is required but missing"],
        ),
        (
            "subject_id\tsource\nclip\tvideo\n",
            ["line 2 (subject_id 'clip')", "column 'path' is required but missing"],
        ),
        ("subject_id\tsource\na\tsynthetic\na\tsynthetic\n", ["subject_id 'a' appears more than once"]),
        (
            "subject_id\tsource\trole\na\tsynthetic\ttrain\n",
            ["unknown key(s): 'role'", "allowed keys: capture, environment"],
        ),
        (
            "subject_id\tsource\tsplit\na\tsynthetic\ttrain\n",
            ["column 'split' 'train' is not allowed", "'validation', 'test'"],
        ),
        (
            "subject_id\tsource\tpath\na\tcamera\t/x.mp4\n",
            ["column 'source' 'camera' is not allowed", "'goliath_phone'"],
        ),
        (
            "subject_id\tsource\tenvironment\na\tsynthetic\troom.png\n",
            ["column 'environment' 'room.png' is not allowed", ".exr/.hdr"],
        ),
        ("subject_id\tsource\n", ["lists no subjects"]),
    ],
    ids=[
        "space_in_id",
        "no_source_column",
        "no_id_column",
        "no_path_for_video",
        "duplicate_id",
        "unknown_column",
        "unknown_split",
        "unknown_source",
        "environment_not_exr",
        "empty_sheet",
    ],
)
def test_sheet_mistakes_are_named(tmp_path, sheet, expected):
    message = _sheet_error(tmp_path, sheet)
    assert str(tmp_path / "subjects.tsv") in message
    for part in expected:
        assert part in message, message


def test_missing_preset_is_named(repo):
    import yaml

    cfg = yaml.safe_load((repo / "config" / "config.yaml").read_text())
    del cfg["presets"]["small"]
    with pytest.raises(ConfigurationError, match=r"field 'presets.small' is required but missing"):
        validate_config(cfg, SCHEMAS / "config.schema.yaml")


def test_missing_environment_file_stops_the_plan(tmp_path):
    gone = tmp_path / "gone.exr"
    sheet = f"subject_id\tsource\tseed\tenvironment\theldout_environments\nme\tsynthetic\t3\t{gone}\t\n"
    work = make_workdir(tmp_path, subjects=sheet)
    result = run_snakemake(work, "-n", "--cores", "1")
    message = result.stderr + result.stdout
    assert result.returncode != 0
    assert "Missing input files for rule synth_phone" in message and str(gone) in message
    assert not (work / "results").exists()


def test_unreadable_environment_file_fails_in_synth_phone(tmp_path):
    from uravatar.steps import synth_phone

    empty = tmp_path / "empty.exr"
    empty.write_bytes(b"")
    with pytest.raises(StageInputError) as caught:
        synth_phone._load_environment("s", "empty", empty)
    assert "[synth_phone] subject 's': cannot read environment 'empty'" in str(caught.value)
    assert "Fix:" in str(caught.value)


def test_non_finite_environment_is_rejected(tmp_path):
    from uravatar.io.images import write_exr
    from uravatar.steps import synth_phone

    env = np.ones((8, 16, 3), np.float32)
    env[2, 3] = np.nan
    write_exr(tmp_path / "nan.exr", env)
    with pytest.raises(
        StageInputError, match=r"\[synth_phone\] subject 's'.*1 pixels that are NaN or infinite.*Fix:"
    ):
        synth_phone._load_environment("s", "nan", tmp_path / "nan.exr")
