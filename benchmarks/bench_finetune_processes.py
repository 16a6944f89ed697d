"""Seconds per finetune step: one process on one thread against data-parallel workers (torchrun,
gloo on CPU, one thread each) on the same subject, the same global batch and the same steps, and
how far the two trained models are apart.

    .venv/bin/python benchmarks/bench_finetune_processes.py --workdir /tmp/wf --subject glasses_talking [--steps 40] [--processes 2]

Reads a workflow folder whose subject has reached 08_light_fit (results/subjects/SUBJECT/00_ingest
… 08_light_fit and results/prior/train) and the finetune settings of config/config.yaml; runs the
finetune step into a scratch folder once per launcher and prints the timings, their ratio and the
largest difference between the two models' tensors side by side.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
import yaml

from uravatar.cli import PHONE_STAGES

REPO = Path(__file__).resolve().parents[1]
STAGES = ("ingest", "landmarks", "head_pose", "mesh_track", "uv", "light_init", "light_fit")
FOLDERS = {stage: next(f for f in PHONE_STAGES if f[3:] == stage) for stage in STAGES}  # uv -> 06_uv


def _step_args(workdir: Path, subject: str, steps: int, scratch: Path) -> list[str]:
    cfg = yaml.safe_load((REPO / "config" / "config.yaml").read_text())["finetune"]
    root = workdir / "results" / "subjects" / subject
    missing = [f for f in FOLDERS.values() if not (root / f).is_dir()]
    if missing or not (workdir / "results" / "prior" / "train").is_dir():
        sys.exit(
            f"{root}: missing {missing or ['results/prior/train']}: run the workflow to 08_light_fit first"
        )
    args = ["--subject", subject, "--prior", str(workdir / "results" / "prior" / "train")]
    for stage in STAGES:
        args += [f"--{stage.replace('_', '-')}", str(root / FOLDERS[stage])]
    args += ["--steps", str(steps), "--batch-size", str(cfg["batch_size"]), "--lr", str(cfg["lr"])]
    args += ["--checkpoint-every", str(steps), "--frames", str(cfg["frames"]), "--hold-out-reenactment"]
    args += ["--image-scale", str(cfg["image_scale"]), "--ssim-weight", str(cfg["ssim_weight"])]
    args += [
        "--texture-lr-scale",
        str(cfg["texture_lr_scale"]),
        "--geometry-weight",
        str(cfg["geometry_weight"]),
        "--face-weight",
        str(cfg["face_weight"]),
        "--texture-smoothness",
        str(cfg["texture_smoothness"]),
        "--light-response-tie",
        str(cfg["light_response_tie"]),
    ]
    args += ["--guide-geometry", cfg["guide_geometry"], "--part-lr-scale"]
    args += [f"{part}={scale}" for part, scale in cfg["part_lr_scales"].items()]
    return args + ["--work", str(scratch / "cache"), "--out", str(scratch / "out"), "--threads", "1"]


def _run(prefix: list[str], args: list[str], workdir: Path) -> tuple[float, float]:
    """(wall seconds of the step, seconds of its training loop from loss.csv)."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    start = time.perf_counter()
    done = subprocess.run([*prefix, *args], cwd=workdir, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        sys.exit(done.stderr[-3000:])
    out = Path(args[args.index("--out") + 1])
    last = (out / "loss.csv").read_text().strip().splitlines()[-1]
    return wall, float(last.split(",")[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", type=Path, required=True)
    parser.add_argument("--subject", required=True)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--processes", type=int, default=2)
    args = parser.parse_args()
    single = [sys.executable, "-m", "uravatar.steps.finetune"]
    parallel = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        str(args.processes),
    ]
    parallel += ["-m", "uravatar.steps.finetune"]
    with tempfile.TemporaryDirectory() as scratch:
        rows = {}
        for name, prefix in (("1 process", single), (f"{args.processes} processes", parallel)):
            folder = Path(scratch) / name.split()[0]
            rows[name] = (
                *_run(prefix, _step_args(args.workdir, args.subject, args.steps, folder), args.workdir),
                folder,
            )
        models = [torch.load(folder / "out" / "model.pt") for *_, folder in rows.values()]
    gap = max(float((models[0][k] - models[1][k]).abs().max()) for k in models[0])
    print(f"finetune of {args.subject}, {args.steps} steps, {os.cpu_count()} CPUs")
    print("| launcher | step wall s | training loop s | s / step |\n|---|---:|---:|---:|")
    for name, (wall, loop, _) in rows.items():
        print(f"| {name} | {wall:.1f} | {loop:.1f} | {loop / args.steps:.3f} |")
    (w1, l1, _), (w2, l2, _) = rows.values()
    print(f"ratio (1 process / {args.processes}): step {w1 / w2:.2f}x, training loop {l1 / l2:.2f}x")
    print(f"largest |difference| between the two models' tensors: {gap:.2e}")


if __name__ == "__main__":
    main()
