"""Seconds per prior training step: one process on 2 threads and on 1 thread against 2-process
data-parallel (torchrun, gloo on CPU, 1 thread each) on the same global batch, and the
evaluation table of the main job's prior.

    .venv/bin/python benchmarks/bench_prior_train.py [--steps 30] [--batch-size 4] [--gaussian-map-size 128]

Reads the studio corpus the main job made (results/studio/*/{s01_track,s02_uv}, the synthetic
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
        if not (studio / "s02_uv" / "samples.npz").is_file():
            sys.exit(f"{studio}/s02_uv is missing: run the main job (./bin/run-workflow) first")
        args += ["--subject", row.subject_id, str(capture), str(studio / "s01_track"), str(studio / "s02_uv")]
    return args


def _run(
    prefix: list[str], steps: int, batch: int, threads: int, map_size: int | None, scratch: Path
) -> tuple[float, float]:
    resize = [] if map_size is None else ["--gaussian-map-size", str(map_size)]
    args = [
        *prefix,
        "--model-preset",
        "tiny",
        *resize,
        *_subject_args(),
        "--template-columns",
        "96",
        "--template-rows",
        "72",
        "--eye-segments",
        "16",
        "--steps",
        str(steps),
        "--batch-size",
        str(batch),
        "--lr",
        "5e-4",
        "--checkpoint-every",
        str(steps),
        "--ssim-weight",
        "0.2",
        "--lr-final-fraction",
        "1.0",
        "--work",
        str(scratch / "work"),
        "--out",
        str(scratch / "out"),
        "--threads",
        str(threads),
    ]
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
    parser.add_argument(
        "--gaussian-map-size",
        type=int,
        default=None,
        help="prior_train.gaussian_map_size (default: the preset's)",
    )
    args = parser.parse_args()
    single = [sys.executable, "-m", "uravatar.steps.prior_train"]
    ddp = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        "-m",
        "uravatar.steps.prior_train",
    ]
    runs = {
        "1 process, 2 threads": (single, 2),
        "1 process, 1 thread": (single, 1),
        "2 processes (DDP, gloo), 1 thread each": (ddp, 1),
    }
    timings = {}
    with tempfile.TemporaryDirectory() as scratch:
        for k, (name, (prefix, threads)) in enumerate(runs.items()):
            timings[name] = _run(
                prefix, args.steps, args.batch_size, threads, args.gaussian_map_size, Path(scratch) / str(k)
            )
    maps = "the preset's" if args.gaussian_map_size is None else f"{args.gaussian_map_size}²"
    print(
        f"prior_train, tiny preset, {maps} Gaussian maps, global batch {args.batch_size}, {args.steps} steps, {os.cpu_count()} CPUs"
    )
    print("| run | s / step | wall incl. start-up (s) | speed-up over 1 process, 2 threads |")
    print("|---|---:|---:|---:|")
    reference = timings["1 process, 2 threads"][0]
    for name, (per_step, total) in timings.items():
        print(f"| {name} | {per_step:.3f} | {total:.1f} | {reference / per_step:.2f}x |")
    summary = REPO / "results" / "prior" / "evaluation" / "summary.md"
    if summary.is_file():
        print("\nmain job's prior evaluation (held-out subjects):\n" + summary.read_text())


if __name__ == "__main__":
    main()
