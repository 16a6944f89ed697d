"""The workflow on a real Slurm cluster: the synthetic demo subject's first stages submitted
through snakemake-executor-plugin-slurm to a one-node cluster started for this module
(tests/slurm_cluster.py), checked against a local run of the same targets.

Micro sizes (conftest.MICRO_PRESET in place of `tiny`) keep it to six jobs of four rules,
each a real Slurm job: the three procedural environments, the phone capture rendered in them,
frame selection and landmarks (the next stage, colmap, finds too few features at micro sizes,
and at `tiny` the phone render alone takes minutes). The submission uses workflow/profiles/slurm with only what a
one-node test cluster needs changed (its partition, memory capped to the node, no GPU keys, no
retries, squeue for job state since the cluster keeps no accounting). Skips with the reason
where the cluster cannot run: Slurm/munge missing and not installable, not root, a daemon that
does not start, or the plugin not installed."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from conftest import MICRO_PRESET, REPO, make_workdir, run_snakemake
from slurm_cluster import ClusterUnavailable, SlurmCluster, start_cluster

pytestmark = pytest.mark.workflow

SLURM_PROFILE = REPO / "workflow" / "profiles" / "slurm" / "config.yaml"
TARGET = "results/subjects/demo/01_landmarks"
# Snakemake jobs the target needs: rule -> count (demo: sky_sun, heldouts indoor_window, studio_colored).
EXPECTED_JOBS = {"synth_environment": 3, "synth_phone": 1, "ingest": 1, "landmarks": 1}
# Manifest fields that record when and from which commit a stage ran, not what it made.
RUN_FIELDS = ("started_utc", "wall_time_s", "git")
SUBMITTED = re.compile(r"Job (\d+) has been submitted with SLURM jobid (\d+) \(log: (.+?)\)\.")
GPU_KEYS = ("gpu", "gpu_model", "gres", "gpus", "slurm_partition", "cpus_per_task")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    if importlib.util.find_spec("snakemake_executor_plugin_slurm") is None:
        pytest.skip("snakemake-executor-plugin-slurm is not installed (see requirements-nodeps.txt)")
    started = time.monotonic()
    try:
        running = start_cluster(tmp_path_factory.mktemp("slurm_cluster"))
    except ClusterUnavailable as why:
        pytest.skip(f"no test Slurm cluster: {why}")
    print(
        f"\n[slurm] one-node cluster up in {time.monotonic() - started:.1f} s (node {running.node}, {running.cpus} CPUs)"
    )
    yield running
    running.stop()


def _micro_config(cluster: SlurmCluster) -> dict:
    """The default config at micro sizes, with no more threads per job than the node has."""
    presets = yaml.safe_load((REPO / "config" / "config.yaml").read_text())["presets"]
    presets["tiny"] = dict(MICRO_PRESET)
    return {"presets": presets, "threads": min(2, cluster.cpus)}


def _test_profile(folder: Path, cluster: SlurmCluster) -> Path:
    """workflow/profiles/slurm with what the test cluster needs: its one partition, memory
    capped to its node, no GPU requests, no retries, squeue for job state, kept sbatch logs."""
    profile = yaml.safe_load(SLURM_PROFILE.read_text())
    cap = cluster.real_memory_mb // 2

    def fit(table: dict) -> dict:
        table = {k: v for k, v in table.items() if k not in GPU_KEYS}
        if "mem_mb" in table:
            table["mem_mb"] = f"min({table['mem_mb']}, {cap})"
        return table

    default = fit(profile["default-resources"])
    default.update(slurm_partition=f"'{cluster.partition}'", cpus_per_task="threads")
    profile["default-resources"] = default
    profile["set-resources"] = {rule: fit(table) for rule, table in profile.get("set-resources", {}).items()}
    profile.update(
        {
            "retries": 0,
            "latency-wait": 10,
            "jobs": 10,
            "slurm-status-command": "squeue",
            "slurm-init-seconds-before-status-checks": 5,
            "slurm-no-account": True,
            "slurm-keep-successful-logs": True,
        }
    )
    folder.mkdir(parents=True)
    (folder / "config.yaml").write_text(yaml.safe_dump(profile, sort_keys=False))
    return folder


def _artifacts(work: Path) -> dict[str, bytes | dict]:
    """Every file under results/ but the benchmarks: bytes, manifests without their run fields."""
    found = {}
    for path in sorted((work / "results").rglob("*")):
        rel = path.relative_to(work).as_posix()
        if not path.is_file() or rel.startswith("results/benchmarks/") or path.name == ".snakemake_timestamp":
            continue
        if path.name.endswith("manifest.json"):
            manifest = json.loads(path.read_text())
            found[rel] = {k: v for k, v in manifest.items() if k not in RUN_FIELDS}
        else:
            found[rel] = path.read_bytes()
    return found


@pytest.fixture(scope="module")
def local_run(cluster, tmp_path_factory):
    work = make_workdir(tmp_path_factory.mktemp("slurm_local"), _micro_config(cluster))
    started = time.monotonic()
    result = run_snakemake(work, "--cores", "2", "--workflow-profile", "none", TARGET, timeout=900)
    assert result.returncode == 0, result.stderr[-4000:]
    print(f"\n[slurm] local run of {TARGET}: {time.monotonic() - started:.1f} s")
    return work


@pytest.fixture(scope="module")
def slurm_run(cluster, tmp_path_factory):
    root = tmp_path_factory.mktemp("slurm_submit")
    work = make_workdir(root, _micro_config(cluster))
    profile = _test_profile(root / "profile", cluster)
    # The cluster's environment (SLURM_CONF, its client wrappers first on PATH), and this
    # interpreter's bin next so that jobs run the test venv's Snakemake and `python`.
    env = dict(
        cluster.env,
        PATH=os.pathsep.join(
            [str(cluster.bin), str(Path(sys.executable).parent), os.environ.get("PATH", "")]
        ),
    )
    cmd = [
        sys.executable,
        "-m",
        "snakemake",
        "-s",
        str(REPO / "Snakefile"),
        "-d",
        str(work),
        "--profile",
        str(profile),
        "--workflow-profile",
        "none",
        TARGET,
    ]
    started = time.monotonic()
    # cwd=work: the plugin puts its log folder and each job's working directory (sbatch -D)
    # under the directory Snakemake starts in.
    try:
        result = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True, timeout=900)
    except subprocess.TimeoutExpired as timeout:
        cluster.run("scancel", "--partition", cluster.partition, timeout=10)
        pytest.fail(
            f"Slurm run timed out:\n{cluster.run('squeue', '-t', 'all').stdout}\n{cluster.logs()}\n{timeout.stderr}"
        )
    elapsed = time.monotonic() - started
    output = result.stdout + result.stderr
    assert result.returncode == 0, (
        f"{output[-6000:]}\n{cluster.run('squeue', '-t', 'all').stdout}\n{cluster.logs()}"
    )
    print(f"[slurm] Slurm run of {TARGET}: {elapsed:.1f} s")
    return work, output


def test_jobs_ran_as_slurm_jobs(cluster, slurm_run):
    work, output = slurm_run
    submitted = SUBMITTED.findall(output)
    assert submitted, f"no job was submitted to Slurm:\n{output[-4000:]}"
    per_rule: dict[str, int] = {}
    slurmd_log = (cluster.root / "slurmd.log").read_text(errors="replace")
    for _, slurm_id, log in submitted:
        rule = re.search(r"/rule_(\w+)/", log).group(1)
        per_rule[rule] = per_rule.get(rule, 0) + 1
        job = cluster.job(slurm_id)  # MinJobAge keeps finished jobs in slurmctld
        assert job.get("JobState") == "COMPLETED" and job.get("ExitCode") == "0:0", (slurm_id, job)
        assert job["Partition"] == cluster.partition and job["NodeList"] == cluster.node, job
        assert job.get("WorkDir") == str(work), job
        assert f"Launching batch job {slurm_id} " in slurmd_log, f"slurmd did not run job {slurm_id}"
        log_path = Path(log)
        assert log_path.is_file() and log_path.is_relative_to(work / "logs" / "slurm"), log
        assert f"Finished jobid: 0 (Rule: {rule})" in log_path.read_text(), log  # the job's own Snakemake
    assert per_rule == EXPECTED_JOBS, per_rule
    # No GPU asked for: the jobs' trackable resources are CPUs, memory and the node.
    for _, slurm_id, _ in submitted:
        assert "gres" not in cluster.job(slurm_id).get("TRES", ""), cluster.job(slurm_id)


def test_slurm_run_makes_what_a_local_run_makes(local_run, slurm_run):
    work, _ = slurm_run
    local, remote = _artifacts(local_run), _artifacts(work)
    assert sorted(remote) == sorted(local)
    assert any(p.endswith(".exr") for p in local) and any(p.endswith(".png") for p in local)
    differ = [p for p in local if local[p] != remote[p]]
    assert not differ, f"Slurm and local runs differ in {differ}"
    for rule in EXPECTED_JOBS:
        assert any((work / "logs" / rule).iterdir()), f"{rule} wrote no log"
