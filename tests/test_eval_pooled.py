"""eval_pooled: the Table 1 evaluation pooled over the subjects of a split."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from uravatar.evaluation.relighting import BASELINE, OURS, OURS_ORACLE
from uravatar.io.errors import StageInputError
from uravatar.io.manifest import read_manifest
from uravatar.steps import eval_pooled


def _metrics(folder, offset: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    rows = []
    for method, base in ((BASELINE, 0.05), (OURS, 0.05 + offset), (OURS_ORACLE, 0.04 + offset)):
        for frame in range(4):
            for view in range(3):
                mae = base + rng.normal(scale=0.002)
                rows.append(
                    {"environment": "sky_sun", "view": view, "frame": frame, "method": method, "MAE": mae}
                    | {"MSE": mae**2, "SSIM": 1 - 5 * mae, "LPIPS": "unavailable", "face_pixels": 100}
                )
    folder.mkdir(parents=True)
    pd.DataFrame(rows).to_csv(folder / "metrics.csv", index=False)


def test_pooling_two_subjects(tmp_path):
    _metrics(tmp_path / "a" / "eval", -0.01, 0)
    _metrics(tmp_path / "b" / "eval", -0.02, 1)
    out = tmp_path / "pooled"
    eval_pooled.main(
        [
            "--split",
            "test",
            "--eval",
            f"a={tmp_path / 'a' / 'eval'}",
            "--eval",
            f"b={tmp_path / 'b' / 'eval'}",
            "--out",
            str(out),
        ]
    )
    table = pd.read_csv(out / "table.csv").set_index("Method")
    assert table.loc[OURS, "images"] == 24 and table.loc[OURS, "MAE"] == pytest.approx(0.035, abs=2e-3)
    differences = pd.read_csv(out / "differences.csv")
    ours = differences[
        (differences["first"] == OURS)
        & (differences["second"] == BASELINE)
        & (differences["metric"] == "MAE")
    ].iloc[0]
    # pooled over the 24 images of both subjects: ours 0.015 lower, the interval excluding zero
    assert ours["pairs"] == 24 and ours["mean_difference"] == pytest.approx(-0.015, abs=2e-3)
    assert ours["ci_high"] < 0 and ours["favours"] == OURS
    subjects = pd.read_csv(out / "subjects.csv")
    assert set(subjects["subject"]) == {"a", "b"} and (subjects["images"] == 12).all()
    text = (out / "table.md").read_text()
    assert "2 synthetic subjects (a, b)" in text and "- b: MAE ours" in text
    assert read_manifest(out / "manifest.json")["figures"]["mae_ratio_ours_to_baseline"] == pytest.approx(
        0.7, abs=0.05
    )


def test_an_evaluation_without_the_pipeline_rows_is_refused(tmp_path):
    folder = tmp_path / "old" / "eval"
    folder.mkdir(parents=True)
    pd.DataFrame([{"environment": "e", "view": 0, "frame": 0, "method": "Ours", "MAE": 0.1}]).to_csv(
        folder / "metrics.csv", index=False
    )
    with pytest.raises(StageInputError, match="rerun the evaluate step"):
        eval_pooled.main(["--split", "test", "--eval", f"old={folder}", "--out", str(tmp_path / "out")])
    assert not (tmp_path / "out").exists()


def test_the_pooled_evaluation_warns_where_ours_loses(tmp_path):
    """Ours 0.01 worse than the baseline on every image: the warning names the split, the
    figure and the likely cause; a win warns nothing."""
    _metrics(tmp_path / "a" / "eval", +0.01, 0)
    _metrics(tmp_path / "b" / "eval", -0.01, 1)
    for name, expected in (("a", 1), ("b", 0)):
        out = tmp_path / f"pooled_{name}"
        eval_pooled.main(
            ["--split", "test", "--eval", f"{name}={tmp_path / name / 'eval'}", "--out", str(out)]
        )
        warnings = read_manifest(out / "manifest.json")["figures"]["warnings"]
        assert len(warnings) == expected, warnings
        if expected:
            assert warnings[0].startswith("the test split: ours relights the held-out captures worse")
            assert "95 % interval" in warnings[0] and "larger preset" in warnings[0]
