"""Seconds per prior training step: one process against 2-process data-parallel (torchrun, gloo
on CPU) on the same global batch, and the evaluation table of the main job's prior.

    .venv/bin/python benchmarks/bench_prior_train.py [--steps 30] [--batch-size 4]

Reads the studio corpus the main job made (results/studio/*/{01_track,02_uv}, the synthetic
captures) and the training subjects of config/studio.tsv; runs prior_train twice into a
scratch folder and prints both timings and their ratio side by side, then the main job's
results/prior/evaluation/summary.md when it exists.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

REPO = Path(__file__).resolve().parents[1]


def _subject_args() -> list[str]:
    sheet = pd.read_csv(REPO / "config" / "studio.tsv", sep="\t", dtype=str, keep_default_na=False)
    args = []
    for row in sheet[sheet["split"] == "train"].itertuples():
        capture = REPO / "results" / "synthetic" / "studio" / row.subject_id / "capture"
        studio = REPO / "results" / "studio" / row.subject_id
        if not (studio / "02_uv" / "samples.npz").is_file():
            sys.exit(f"{studio}/02_uv is missing: run the main job (./bin/run-workflow) first")
        args += ["--subject", row.subject_id, str(capture), str(studio / "01_track"), str(studio / "02_uv")]
    return args


def _run(prefix: list[str], steps: int, batch: int, threads: int, scratch: Path) -> tuple[float, float]:
    args = [*prefix, "--model-preset", "tiny", *_subject_args(), "--template-columns", "96", "--template-rows", "72", "--eye-segments", "16",
            "--steps", str(steps), "--batch-size", str(batch), "--lr", "5e-4", "--checkpoint-every", str(steps), "--work", str(scratch / "work"), "--out", str(scratch / "out"), "--threads", str(threads)]
    # The step sets torch's threads itself (--threads, or cpu_count / processes under torchrun).
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS=str(threads))
    start = time.perf_counter()
    subprocess.run(args, check=True, env=env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    total = time.perf_counter() - start
    rows = pd.read_csv(scratch / "work" / "loss.csv")
    # Per-step time from the loop's own clock, excluding start-up and data loading.
    seconds = rows["seconds"].to_numpy()
    return float((seconds[-1] - seconds[0]) / max(len(seconds) - 1, 1)), total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--batch-size", type=int, default=4)
    args = parser.parse_args()
    python = sys.executable
    with tempfile.TemporaryDirectory() as scratch:
        one, one_total = _run([python, "-m", "uravatar.steps.prior_train"], args.steps, args.batch_size, 2, Path(scratch) / "one")
        two, two_total = _run([python, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "uravatar.steps.prior_train"], args.steps, args.batch_size, 1, Path(scratch) / "two")
    print(f"prior_train, tiny preset, global batch {args.batch_size}, {args.steps} steps, {os.cpu_count()} CPUs")
    print("| run | s / step | wall incl. start-up (s) |")
    print("|---|---:|---:|")
    print(f"| 1 process, 2 threads | {one:.3f} | {one_total:.1f} |")
    print(f"| 2 processes (DDP, gloo), 1 thread each | {two:.3f} | {two_total:.1f} |")
    print(f"| ratio 1-process / 2-process | {one / two:.2f}x | |")
    summary = REPO / "results" / "prior" / "evaluation" / "summary.md"
    if summary.is_file():
        print("\nmain job's prior evaluation (held-out subjects):\n" + summary.read_text())


if __name__ == "__main__":
    main()
