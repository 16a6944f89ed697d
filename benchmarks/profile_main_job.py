"""Profile the main job: per stage wall time, CPU time, peak memory and the functions the time goes to.

Runs the workflow (this checkout's Snakefile and config/, the default target unless --target is
given) in a scratch folder with URAVATAR_PROFILE_DIR set, so every step process writes a
cProfile of its main (``uravatar.steps._common.run_cli``), then reads

* each job's Snakemake benchmark file (results/benchmarks/<rule>/*.tsv: wall s, cpu_time, max_rss),
  summed per rule (jobs, wall, CPU, the largest peak RSS);
* the profiles, merged per step module: the top functions by own time ("tottime") with their
  cumulative time, so a speed-up is chosen by measurement.

It prints one markdown report and writes it to --out (default <workdir>/profile.md). The run's
own wall time (Snakemake start to end) is printed beside the sum of the jobs' walls; cProfile
adds overhead to Python-heavy steps (their wall is then an upper bound), not to time spent in
torch kernels.

Usage::

    python benchmarks/profile_main_job.py [--workdir DIR] [--cores 2] [--target RULE_OR_FILE ...]
        [--config KEY=VALUE ...] [--top 8] [--aggregate-only] [--out FILE]

``--aggregate-only`` re-reads a finished --workdir without running anything.
"""

from __future__ import annotations

import argparse
import os
import platform
import pstats
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

REPO = Path(__file__).resolve().parents[1]
PROFILE_ENV = (
    "URAVATAR_PROFILE_DIR"  # uravatar.steps._common.PROFILE_ENV (not imported: no torch start-up here)
)


def run_workflow(work: Path, cores: int, targets: list[str], config: list[str]) -> float:
    if not (work / "config").exists():
        shutil.copytree(REPO / "config", work / "config")
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env[PROFILE_ENV] = str(work / "profiles")
    cmd = [
        sys.executable,
        "-m",
        "snakemake",
        "--snakefile",
        str(REPO / "Snakefile"),
        "--directory",
        str(work),
        "--workflow-profile",
        str(REPO / "workflow" / "profiles" / "default"),
        "--cores",
        str(cores),
        *targets,
    ]
    if config:
        cmd += ["--config", *config]
    start = time.perf_counter()
    result = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    (work / "snakemake.log").write_text(result.stdout + result.stderr)
    if result.returncode != 0:
        raise SystemExit(f"the workflow failed (log: {work / 'snakemake.log'}):\n{result.stderr[-3000:]}")
    return wall


def job_table(work: Path) -> pd.DataFrame:
    """One row per rule: jobs, summed wall and CPU seconds, the largest peak RSS (MB)."""
    rows = []
    for tsv in sorted((work / "results" / "benchmarks").glob("*/*.tsv")):
        table = pd.read_csv(tsv, sep="\t")
        if len(table):
            last = table.iloc[-1]
            rows.append(
                {
                    "rule": tsv.parent.name,
                    "wall_s": float(last["s"]),
                    "cpu_s": float(last["cpu_time"]),
                    "max_rss_mb": float(last["max_rss"]),
                }
            )
    if not rows:
        return pd.DataFrame(columns=["rule", "jobs", "wall_s", "cpu_s", "max_rss_mb"])
    frame = pd.DataFrame(rows)
    return (
        frame.groupby("rule")
        .agg(
            jobs=("wall_s", "size"),
            wall_s=("wall_s", "sum"),
            cpu_s=("cpu_s", "sum"),
            max_rss_mb=("max_rss_mb", "max"),
        )
        .reset_index()
        .sort_values("wall_s", ascending=False)
    )


def step_profiles(folder: Path) -> dict[str, pstats.Stats]:
    """Profiles merged per step module (file names <step>[-<subject>]-<pid>.prof)."""
    merged: dict[str, pstats.Stats] = {}
    for path in sorted(folder.glob("*.prof")):
        step = path.stem.split("-")[0]
        if step in merged:
            merged[step].add(str(path))
        else:
            merged[step] = pstats.Stats(str(path))
    return merged


def top_functions(stats: pstats.Stats, count: int) -> list[tuple[str, float, float, int]]:
    """(function, own seconds, cumulative seconds, calls) of the ``count`` largest own times."""
    rows = []
    for (filename, line, name), (_, calls, own, cumulative, _) in stats.stats.items():  # type: ignore[attr-defined]
        short = filename
        for marker in ("/site-packages/", "/uravatar/"):
            if marker in filename:
                short = ("uravatar/" if marker == "/uravatar/" else "") + filename.split(marker, 1)[1]
        rows.append((f"{short}:{line}({name})", own, cumulative, calls))
    return sorted(rows, key=lambda r: -r[1])[:count]


def report(work: Path, top: int, run_wall: float | None) -> str:
    jobs = job_table(work)
    lines = [
        f"# Main-job profile: {work}",
        "",
        f"machine: {platform.machine()}, {os.cpu_count()} CPUs, python {platform.python_version()}",
        "",
    ]
    if run_wall is not None:
        lines.append(
            f"workflow wall (Snakemake start to end): {run_wall:.1f} s; sum of job walls: {jobs['wall_s'].sum():.1f} s"
        )
        lines.append("")
    lines += [
        "## Jobs per rule (Snakemake benchmark files)",
        "",
        "| rule | jobs | wall s | CPU s | CPU / wall | peak RSS MB | share of job wall |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    total = max(float(jobs["wall_s"].sum()), 1e-9)
    for r in jobs.itertuples():
        lines.append(
            f"| {r.rule} | {r.jobs} | {r.wall_s:.1f} | {r.cpu_s:.1f} | {r.cpu_s / max(r.wall_s, 1e-9):.2f} | {r.max_rss_mb:.0f} | {100 * r.wall_s / total:.1f} % |"
        )
    profiles = step_profiles(work / "profiles")
    lines += ["", f"## Top {top} functions by own time, per step (cProfile, all of the step's processes)", ""]
    order = sorted(profiles, key=lambda step: -profiles[step].total_tt)  # type: ignore[attr-defined]
    for step in order:
        stats = profiles[step]
        lines += [
            f"### {step}: {stats.total_tt:.1f} s profiled",
            "",
            "| function | own s | cumulative s | calls |",
            "|---|---:|---:|---:|",
        ]  # type: ignore[attr-defined]
        for name, own, cumulative, calls in top_functions(stats, top):
            lines.append(f"| `{name}` | {own:.2f} | {cumulative:.2f} | {calls} |")
        lines.append("")
    if not profiles:
        lines.append(f"(no profiles under {work / 'profiles'})")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--workdir",
        type=Path,
        default=None,
        help="run (or, with --aggregate-only, read) here; default: a new scratch folder, kept",
    )
    parser.add_argument("--cores", type=int, default=2)
    parser.add_argument(
        "--target",
        action="append",
        default=[],
        help="Snakemake targets (default: the workflow's default target)",
    )
    parser.add_argument(
        "--config", action="append", default=[], help="KEY=VALUE overrides passed to snakemake --config"
    )
    parser.add_argument("--top", type=int, default=8)
    parser.add_argument("--aggregate-only", action="store_true")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="uravatar_profile_"))
    work.mkdir(parents=True, exist_ok=True)
    run_wall = None if args.aggregate_only else run_workflow(work, args.cores, args.target, args.config)
    text = report(work, args.top, run_wall)
    out = args.out or work / "profile.md"
    out.write_text(text)
    print(text)
    print(f"(written to {out})")


if __name__ == "__main__":
    main()
