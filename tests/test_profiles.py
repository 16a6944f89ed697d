"""The Snakemake profiles in workflow/profiles/: they parse, name only rules that exist, and
plan the default config (dry runs only; nothing is submitted or executed)."""

from __future__ import annotations

import importlib.util
import re

import pytest
import yaml

from conftest import REPO, make_workdir, run_snakemake

PROFILES = REPO / "workflow" / "profiles"
DEFAULT = PROFILES / "default" / "config.yaml"
SLURM = PROFILES / "slurm" / "config.yaml"
HEAVY_RULES = ("synth_phone", "synth_studio", "colmap", "mesh_track")


def _load(path):
    profile = yaml.safe_load(path.read_text())
    assert isinstance(profile, dict) and profile, f"{path} is not a YAML mapping"
    return profile


def _rules(tmp_path) -> set[str]:
    result = run_snakemake(make_workdir(tmp_path), "--list-rules")
    assert result.returncode == 0, result.stderr
    return {line.strip() for line in result.stdout.splitlines() if re.fullmatch(r"\s*\w+\s*", line)}


def _without_plugin_keys(profile: dict) -> dict:
    """The SLURM profile as the local executor accepts it: no executor, no slurm-* settings."""
    return {k: v for k, v in profile.items() if k != "executor" and not k.startswith("slurm-")}


def test_both_profiles_load():
    default, slurm = _load(DEFAULT), _load(SLURM)
    assert default["cores"] == "all"
    assert slurm["executor"] == "slurm" and slurm["retries"] == 2
    for key in ("jobs", "latency-wait", "rerun-incomplete", "keep-going", "printshellcmds"):
        assert key in slurm, key
    assert {"slurm_partition", "runtime", "mem_mb", "cpus_per_task"} <= set(slurm["default-resources"])


def test_slurm_profile_names_only_existing_rules(tmp_path):
    rules = _rules(tmp_path)
    assert set(HEAVY_RULES) <= rules
    named = set(_load(SLURM).get("set-resources", {})) | set(_load(SLURM).get("set-threads", {}) or {})
    assert named <= rules, f"profile names rules the workflow lacks: {sorted(named - rules)}"
    assert set(HEAVY_RULES) <= named


def test_slurm_resources_grow_with_attempt():
    """Each resource string is a Python expression of `attempt` (and `threads`), evaluated by
    Snakemake per job; a retry must ask for more memory and time than the first try."""
    profile = _load(SLURM)
    tables = {"default": profile["default-resources"], **profile["set-resources"]}

    def value(expr, attempt):
        return eval(str(expr), {"attempt": attempt, "threads": 2})  # as Snakemake's namespace

    for name, table in tables.items():
        for key in ("mem_mb", "runtime"):
            if key in table:
                first, second, third = (value(table[key], a) for a in (1, 2, 3))
                assert isinstance(first, int) and 0 < first < second < third, (name, key)
    heavy = profile["set-resources"]
    assert all(
        value(heavy[r]["mem_mb"], 1) > value(profile["default-resources"]["mem_mb"], 1) for r in HEAVY_RULES
    )


def test_dry_run_with_default_profile(tmp_path):
    work = make_workdir(tmp_path)
    result = run_snakemake(work, "-n", "--workflow-profile", str(DEFAULT.parent))
    assert result.returncode == 0, result.stderr + result.stdout
    assert "workflow specific profile" in result.stderr
    assert "rule mesh_track" in result.stdout and "rule synth_studio" in result.stdout
    assert not (work / "results").exists()


def test_slurm_resources_evaluate_in_a_dry_run(tmp_path):
    """Snakemake itself parses the profile's resources (all keys but the plugin's), and the
    plan shows the per-rule values for attempt 1."""
    local = tmp_path / "slurm_local"
    local.mkdir()
    (local / "config.yaml").write_text(yaml.safe_dump(_without_plugin_keys(_load(SLURM))))
    work = make_workdir(tmp_path)
    result = run_snakemake(work, "-n", "--cores", "8", "--profile", str(local), "--workflow-profile", "none")
    assert result.returncode == 0, result.stderr + result.stdout
    plan = result.stdout
    blocks = {m.group(1): m.group(2) for m in re.finditer(r"rule (\w+):\n(.*?)(?:\n\n|\Z)", plan, re.S)}
    assert "mem_mb=16000" in blocks["synth_studio"] and "runtime=480" in blocks["synth_studio"]
    assert "mem_mb=2000" in blocks["synth_environment"] and "slurm_partition=cpu" in blocks["ingest"]
    assert "cpus_per_task=1" in blocks["mesh_track"]  # follows threads (config threads: 1)
    assert "cpus_per_task=8" in blocks["prior_train"]  # the profile's own value for the GPU rule


@pytest.mark.skipif(
    importlib.util.find_spec("snakemake_executor_plugin_slurm") is None,
    reason="snakemake-executor-plugin-slurm is not installed",
)
def test_slurm_profile_dry_run_with_plugin(tmp_path):
    work = make_workdir(tmp_path)
    result = run_snakemake(work, "-n", "--profile", str(SLURM.parent), "--workflow-profile", "none")
    assert result.returncode == 0, result.stderr + result.stdout
    assert "rule mesh_track" in result.stdout
