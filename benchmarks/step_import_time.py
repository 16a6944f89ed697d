"""Start-up cost of every step module: the wall time of `python -c "import uravatar.steps.X"`,
this checkout against another (a worktree of an earlier commit), side by side in one run.

Every Snakemake job is a fresh `python -m uravatar.steps.X` process, so what a step imports
before it does any work is paid once per job: 51 jobs in the main job, 13 per real subject,
about 60 in the end-to-end test's workflow.

    git worktree add /tmp/before <commit>
    .venv/bin/python benchmarks/step_import_time.py --baseline /tmp/before [--runs 5] [--steps a,b]

Runs alternate between the two checkouts (same interpreter, same environment, one thread each);
the table gives the median of each and their ratio.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def step_modules(root: Path) -> list[str]:
    return sorted(p.stem for p in (root / "uravatar" / "steps").glob("*.py") if not p.stem.startswith("_"))


def import_seconds(root: Path, module: str) -> float:
    env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS="1")
    started = time.perf_counter()
    subprocess.run([sys.executable, "-c", f"import uravatar.steps.{module}"], env=env, check=True, cwd=root)
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--baseline", type=Path, required=True, help="another checkout of the repository")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--steps", default="", help="comma-separated step modules (default: every step)")
    args = parser.parse_args()
    steps = args.steps.split(",") if args.steps else step_modules(REPO)
    print("| step | baseline s | this checkout s | ratio |\n|---|---:|---:|---:|")
    totals = [0.0, 0.0]
    for module in steps:
        times: tuple[list[float], list[float]] = ([], [])
        for _ in range(args.runs):
            times[0].append(import_seconds(args.baseline, module))
            times[1].append(import_seconds(REPO, module))
        before, after = statistics.median(times[0]), statistics.median(times[1])
        totals[0] += before
        totals[1] += after
        print(f"| {module} | {before:.2f} | {after:.2f} | {before / after:.2f}× |", flush=True)
    print(f"| all {len(steps)} | {totals[0]:.1f} | {totals[1]:.1f} | {totals[0] / totals[1]:.2f}× |")


if __name__ == "__main__":
    main()
