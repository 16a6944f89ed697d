"""Dry-run time of the full corpus DAG (a 342-subject studio sheet) against a bare Snakefile with
the same job count, measured side by side.

    .venv/bin/python benchmarks/bench_dry_run.py [--subjects 342] [--heldout 3] [--repeats 3]

Ours: the real workflow (config validation, both sheets, every input function) in a scratch
working directory whose studio sheet lists N synthetic subjects (`scripts/make_studio_sheet.py`),
so `snakemake -n` plans synth_studio → studio_track → studio_uv for each, prior_train,
prior_evaluate and the phone demo chain. Bare: a generated Snakefile of one-line shell rules with
the same number of jobs (a per-subject chain of three rules, one gather rule over all subjects,
fillers to match the count exactly). Prints both medians and their ratio; the issue's aim is
within 1.5x.
"""

from __future__ import annotations

import argparse
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))

from make_studio_sheet import studio_sheet  # noqa: E402


def _dry_run(snakefile: Path, workdir: Path) -> tuple[float, int]:
    start = time.perf_counter()
    result = subprocess.run(
        [sys.executable, "-m", "snakemake", "-s", str(snakefile), "-d", str(workdir), "-n", "--cores", "2"],
        capture_output=True,
        text=True,
    )
    seconds = time.perf_counter() - start
    if result.returncode != 0:
        sys.exit(f"dry run of {snakefile} failed:\n{result.stderr[-3000:]}")
    total = re.search(r"^total\s+(\d+)", result.stdout, re.MULTILINE)
    return seconds, int(total.group(1)) if total else 0


def bare_snakefile(subjects: int, jobs: int) -> str:
    """One-line shell rules: a three-rule chain per subject, one gather, fillers, ``all``."""
    chain = 3 * subjects
    fillers = jobs - chain - 2  # the gather rule and `all`
    if fillers < 0:
        raise ValueError(f"{jobs} jobs cannot hold a three-rule chain over {subjects} subjects")
    return f"""SUBJECTS = [f"s{{i:04d}}" for i in range({subjects})]
FILLERS = list(range({fillers}))

rule all:
    input: "gather.txt", expand("filler/{{k}}.txt", k=FILLERS)

rule first:
    output: "chain/{{s}}/first.txt"
    shell: "touch {{output}}"

rule second:
    input: "chain/{{s}}/first.txt"
    output: "chain/{{s}}/second.txt"
    shell: "touch {{output}}"

rule third:
    input: "chain/{{s}}/second.txt"
    output: "chain/{{s}}/third.txt"
    shell: "touch {{output}}"

rule gather:
    input: expand("chain/{{s}}/third.txt", s=SUBJECTS)
    output: "gather.txt"
    shell: "touch {{output}}"

rule filler:
    output: "filler/{{k}}.txt"
    shell: "touch {{output}}"
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--subjects", type=int, default=342)
    parser.add_argument("--heldout", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        ours_dir, bare_dir = Path(scratch) / "ours", Path(scratch) / "bare"
        shutil.copytree(REPO / "config", ours_dir / "config")
        (ours_dir / "config" / "studio.tsv").write_text(studio_sheet(args.subjects, args.heldout))
        ours = [_dry_run(REPO / "Snakefile", ours_dir)]
        jobs = ours[0][1]
        bare_dir.mkdir()
        (bare_dir / "Snakefile").write_text(bare_snakefile(args.subjects, jobs))
        bare = [_dry_run(bare_dir / "Snakefile", bare_dir)]
        # Alternate the two, so load from other processes falls on both alike.
        for _ in range(args.repeats - 1):
            ours.append(_dry_run(REPO / "Snakefile", ours_dir))
            bare.append(_dry_run(bare_dir / "Snakefile", bare_dir))
    if bare[0][1] != jobs:
        sys.exit(f"job counts differ: ours {jobs}, bare {bare[0][1]}")
    ours_s, bare_s = statistics.median(t for t, _ in ours), statistics.median(t for t, _ in bare)
    print(
        f"snakemake -n, {args.subjects} studio subjects ({args.heldout} held out), {jobs} jobs, median of {args.repeats}"
    )
    print("| Snakefile | dry run (s) | runs (s) |")
    print("|---|---:|---|")
    print(f"| uravatar workflow | {ours_s:.1f} | {', '.join(f'{t:.1f}' for t, _ in ours)} |")
    print(f"| bare, same job count | {bare_s:.1f} | {', '.join(f'{t:.1f}' for t, _ in bare)} |")
    print(f"| ratio ours / bare | {ours_s / bare_s:.2f}x | aim ≤ 1.5x |")


if __name__ == "__main__":
    main()
