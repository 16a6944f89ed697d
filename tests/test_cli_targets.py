"""`uravatar run SUBJECT` targets the subject's whole chain, from the sheets config.yaml names."""

from __future__ import annotations

import pytest

from uravatar.cli import subject_targets

HEADER = "subject_id\tsource\tpath\tseed\tenvironment\theldout_environments\n"


def test_run_targets_export_and_the_evaluation_of_each_kind_of_subject(tmp_path):
    (tmp_path / "config").mkdir()
    (tmp_path / "sheets").mkdir()
    (tmp_path / "config" / "config.yaml").write_text("subjects: sheets/phone.tsv\nstudio: sheets/studio.tsv\n")
    (tmp_path / "sheets" / "phone.tsv").write_text(
        HEADER + "demo\tsynthetic\t\t7\tsky_sun\tindoor_window\n" + "plain\tsynthetic\t\t8\tsky_sun\t\n" + "me\tvideo\tclip.mp4\t0\tsky_sun\t\n"
    )
    (tmp_path / "sheets" / "studio.tsv").write_text("subject_id\tsource\tseed\nstudio000\tsynthetic\t1\n")
    assert subject_targets("demo", tmp_path) == ["results/subjects/demo/10_export", "results/subjects/demo/eval"]
    assert subject_targets("plain", tmp_path) == ["results/subjects/plain/10_export"]
    assert subject_targets("me", tmp_path) == ["results/subjects/me/10_export", "results/subjects/me/eval_real"]
    assert subject_targets("studio000", tmp_path) == ["results/studio/studio000/02_uv"]
    with pytest.raises(SystemExit, match="neither .*sheets/phone.tsv nor .*sheets/studio.tsv"):
        subject_targets("nobody", tmp_path)
