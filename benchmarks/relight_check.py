"""Side-by-side: surface Gaussians of a synthetic head (GT mesh, GT albedo, clamped-cosine
transfer) splatted by our rasterizer, against the mesh ground-truth renderer, under one
distant light. Writes a PNG (Gaussians | ground truth | |difference| × 4) and prints the
masked MAE beside a flat-grey baseline.

    .venv/bin/python benchmarks/relight_check.py [--out docs/figures/relight_check.png]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
import yaml

from uravatar.config import ScalePreset
from uravatar.geometry.camera import PinholeCamera
from uravatar.io.color import linear_to_srgb_uint8
from uravatar.io.images import contact_sheet, write_png
from uravatar.synth.gaussian_check import relight_check
from uravatar.synth.subject import build_subject

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "figures" / "relight_check.png")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--uv-size", type=int, default=256)
    args = parser.parse_args()
    preset = ScalePreset.from_config(yaml.safe_load((REPO / "config" / "config.yaml").read_text()))
    subject = build_subject(args.seed, preset)
    camera = PinholeCamera.look_at(
        [0.12, 0.03, 0.45],
        [0.0, -0.01, 0.0],
        [0.0, 1.0, 0.0],
        420.0,
        420.0,
        95.5,
        127.5,
        192,
        256,
        dtype=torch.float64,
    )
    start = time.perf_counter()
    check = relight_check(subject, camera, np.array([0.4, 0.5, 1.0]), 3.0, args.uv_size, args.uv_size // 4)
    seconds = time.perf_counter() - start
    diff = np.repeat(np.abs(check.gaussian - check.truth).mean(-1, keepdims=True) * 4.0, 3, axis=-1)
    sheet = contact_sheet(
        [linear_to_srgb_uint8(check.gaussian), linear_to_srgb_uint8(check.truth), linear_to_srgb_uint8(diff)],
        3,
        ["gaussians", "ground truth", "|diff| x4"],
    )
    write_png(args.out, sheet)
    mean = float(check.truth[check.mask].mean())
    print(f"{check.gaussians} Gaussians, {check.mask.mean():.1%} of pixels compared, {seconds:.1f} s")
    print(
        f"masked MAE {check.mae:.4f} ({check.mae / mean:.1%} of the mean {mean:.4f}); flat-grey baseline {check.baseline_mae:.4f}; ratio {check.mae / check.baseline_mae:.2f}"
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
