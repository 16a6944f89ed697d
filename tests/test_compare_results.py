"""scripts/compare_results.py: two results trees compared file by file, manifests aside."""

import subprocess
import sys

from conftest import REPO

SCRIPT = REPO / "scripts" / "compare_results.py"


def _tree(root, **files):
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


def _compare(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True)


def test_identical_results_pass_whatever_their_manifests_say(tmp_path):
    files = {"subjects/demo/06_uv/t_mean.exr": "maps", "prior/train/model.pt": "weights"}
    a = _tree(
        tmp_path / "a",
        **files,
        **{"subjects/demo/06_uv/manifest.json": "{'at': 1}", "benchmarks/x.tsv": "1 s"},
    )
    b = _tree(
        tmp_path / "b",
        **files,
        **{"subjects/demo/06_uv/manifest.json": "{'at': 2}", "benchmarks/x.tsv": "2 s"},
    )
    result = _compare(a, b)
    assert result.returncode == 0 and result.stdout.startswith("2 identical, 0 differing"), result.stdout


def test_a_changed_or_missing_output_fails_and_is_named(tmp_path):
    a = _tree(
        tmp_path / "a",
        **{"subjects/demo/12_eval/table.md": "0.05", "subjects/demo/10_export/avatar.ply": "ply"},
    )
    b = _tree(
        tmp_path / "b",
        **{"subjects/demo/12_eval/table.md": "0.06", "subjects/demo/10_export/relit.png": "png"},
    )
    result = _compare(a, b)
    assert result.returncode == 1
    assert "differing: subjects/demo/12_eval/table.md" in result.stdout
    assert (
        "subjects/demo/10_export/avatar.ply" in result.stdout
        and "subjects/demo/10_export/relit.png" in result.stdout
    )
    assert (
        _compare(
            a, b, "--ignore", "subjects/demo/12_eval/*", "--ignore", "subjects/demo/10_export/*"
        ).returncode
        == 0
    )


def test_a_loss_curve_that_differs_only_in_wall_clock_is_the_same_result(tmp_path):
    a = _tree(tmp_path / "a", **{"prior/train/loss.csv": "step,loss,seconds\n1,0.5,1.2\n"})
    b = _tree(tmp_path / "b", **{"prior/train/loss.csv": "step,loss,seconds\n1,0.5,1.9\n"})
    assert _compare(a, b).returncode == 0
    c = _tree(tmp_path / "c", **{"prior/train/loss.csv": "step,loss,seconds\n1,0.6,1.2\n"})
    assert _compare(a, c).returncode == 1
