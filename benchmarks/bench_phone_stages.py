"""Benchmark: wall time and peak memory of every phone-scan stage on the tiny synthetic scan
(issues 4 and 5: capture → tracked geometry → albedo, UV and light init).

Runs the workflow (this checkout's Snakefile, tiny preset, one synthetic subject) in a scratch
folder up to the last phone stage built, then reads the Snakemake benchmark file of each job
(wall seconds, CPU seconds, max RSS) and prints one table with each stage's share of the chain.
Also times the mesh tracker's rigid-only baseline (``--stages rigid``) on the same inputs,
side by side with the full tracker.

Usage::

    python benchmarks/bench_phone_stages.py [--cores 2] [--keep DIR]
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

REPO = Path(__file__).resolve().parents[1]
SUBJECT = "demo"
STAGES = [
    ("synth_phone", "results/benchmarks/synth_phone/{s}.tsv"),
    ("ingest", "results/benchmarks/ingest/{s}.tsv"),
    ("landmarks", "results/benchmarks/landmarks/{s}.tsv"),
    ("colmap", "results/benchmarks/colmap/{s}.tsv"),
    ("head_pose", "results/benchmarks/head_pose/{s}.tsv"),
    ("mesh_track", "results/benchmarks/mesh_track/{s}.tsv"),
    ("uv_atlas", "results/benchmarks/uv_atlas/96x72x16_512.tsv"),
    ("albedo", "results/benchmarks/albedo/{s}.tsv"),
    ("uv_unwrap", "results/benchmarks/uv_unwrap/{s}.tsv"),
    ("light_init", "results/benchmarks/light_init/{s}.tsv"),
]
TARGETS = [f"results/subjects/{SUBJECT}/06_uv", f"results/subjects/{SUBJECT}/07_light_init"]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    return env


def run_chain(work: Path, cores: int) -> None:
    shutil.copytree(REPO / "config", work / "config")
    cmd = [
        sys.executable,
        "-m",
        "snakemake",
        "--snakefile",
        str(REPO / "Snakefile"),
        "--directory",
        str(work),
        "--cores",
        str(cores),
        *TARGETS,
    ]
    result = subprocess.run(cmd, cwd=work, env=_env(), capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"workflow failed:\n{result.stderr[-3000:]}")


def rigid_baseline(work: Path, cores: int) -> float:
    s = work / "results" / "subjects" / SUBJECT
    cmd = [
        sys.executable,
        "-m",
        "uravatar.steps.mesh_track",
        "--subject",
        SUBJECT,
        "--ingest",
        str(s / "00_ingest"),
        "--landmarks",
        str(s / "01_landmarks"),
        "--head-pose",
        str(s / "03_head_pose"),
        "--template-columns",
        "96",
        "--template-rows",
        "72",
        "--eye-segments",
        "16",
        "--stages",
        "rigid",
        "--iterations-scale",
        "1.0",
        "--min-frames",
        "8",
        "--out",
        str(work / "rigid"),
        "--threads",
        str(cores),
    ]
    start = time.perf_counter()
    subprocess.run(cmd, cwd=REPO, env=_env(), check=True, capture_output=True)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cores", type=int, default=2)
    parser.add_argument("--keep", type=Path, default=None, help="run here and keep the results")
    args = parser.parse_args()
    work = args.keep or Path(tempfile.mkdtemp(prefix="uravatar_bench_"))
    work.mkdir(parents=True, exist_ok=True)
    run_chain(work, args.cores)
    rows = []
    for stage, pattern in STAGES:
        table = pd.read_csv(work / pattern.format(s=SUBJECT), sep="\t")
        rows.append(
            {
                "stage": stage,
                "wall_s": float(table["s"].iloc[-1]),
                "cpu_s": float(table["cpu_time"].iloc[-1]),
                "max_rss_mb": float(table["max_rss"].iloc[-1]),
            }
        )
    frame = pd.DataFrame(rows)
    frame["share"] = frame["wall_s"] / frame["wall_s"].sum()
    rigid = rigid_baseline(work, args.cores)
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} CPUs, python {platform.python_version()}, cores given {args.cores}"
    )
    print(f"tiny synthetic scan ({SUBJECT}), one run per stage\n")
    print(f"{'stage':12s} {'wall s':>8s} {'cpu s':>8s} {'max RSS MB':>11s} {'share':>6s}")
    for r in frame.itertuples():
        print(f"{r.stage:12s} {r.wall_s:8.1f} {r.cpu_s:8.1f} {r.max_rss_mb:11.0f} {100 * r.share:5.1f}%")
    print(f"{'chain':12s} {frame['wall_s'].sum():8.1f}")
    full = float(frame.loc[frame["stage"] == "mesh_track", "wall_s"].iloc[0])
    print(
        f"\nmesh_track full {full:.1f} s vs rigid-only baseline {rigid:.1f} s (process wall, incl. start): {full / rigid:.1f}x"
    )
    if args.keep is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
