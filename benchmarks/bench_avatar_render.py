"""Frames per second of the exported avatar on CPU: the full render (decode + shade + splat, what
driving the avatar costs) beside splatting the baked PLY alone (what a 3DGS viewer of the
export pays), side by side, at 256² on 2 threads. The acceptance target is ≥ 5 frames/s for the
full render.

    .venv/bin/python benchmarks/bench_avatar_render.py [--bundle results/subjects/demo/10_export/bundle]
        [--size 256] [--threads 2] [--frames 20]

Without an exported bundle it builds the zero-shot demo avatar from results/prior/train and the
demo's 06_uv / 08_light_fit (a bundle in a temporary folder). Each frame of the full render
changes the view (a ±30° yaw sweep), so the view-dependent decoders run every time, as when
driving; the fitted lights are prefiltered once before timing (they do not change per frame).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from uravatar.avatar.avatar import Avatar  # noqa: E402
from uravatar.avatar.bake import bake_gaussians, render_ply, write_baked_ply  # noqa: E402
from uravatar.avatar.bundle import load_bundle, write_bundle  # noqa: E402
from uravatar.avatar.views import orbit_camera, sweep  # noqa: E402
from uravatar.io.ply import read_gaussian_ply  # noqa: E402

DEMO = REPO / "results" / "subjects" / "demo"
TARGET_FPS = 5.0


def _bundle(path: Path | None, scratch: Path) -> Path:
    if path is not None and (path / "bundle.json").is_file():
        return path
    sources = Avatar.from_stages(
        REPO / "results" / "prior" / "train", DEMO / "06_uv", DEMO / "08_light_fit", "demo", "bench"
    )
    return write_bundle(
        scratch / "bundle",
        "demo",
        REPO / "results" / "prior" / "train",
        sources.t_mean,
        sources.g_mean,
        sources.lights,
    )


def _fps(work, count: int) -> tuple[float, list[float]]:
    work(0)  # warm-up: first-call allocations and lazy imports
    times = []
    for k in range(count):
        start = time.perf_counter()
        work(k)
        times.append(time.perf_counter() - start)
    return 1.0 / statistics.median(times), times


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--bundle", type=Path, default=DEMO / "10_export" / "bundle")
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--frames", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as scratch:
        bundle = _bundle(args.bundle, Path(scratch))
        avatar = load_bundle(bundle)
        z, gaze, neck = avatar.neutral_code(), avatar.forward_gaze(), torch.zeros(3)
        avatar.fitted_environment()
        cameras = [orbit_camera(float(yaw), args.size) for yaw in sweep(-30.0, 30.0, args.frames)]
        write_baked_ply(Path(scratch) / "avatar.ply", bake_gaussians(avatar, z, gaze, neck, cameras[0]))
        ply = read_gaussian_ply(Path(scratch) / "avatar.ply")
        full, _ = _fps(lambda k: avatar.render(z, gaze, neck, cameras[k]), args.frames)
        decode, _ = _fps(lambda k: avatar.decode(z, gaze, neck, cameras[k]), args.frames)
        splat_only, _ = _fps(lambda k: render_ply(ply, cameras[k]), args.frames)
    print(
        f"bundle: {bundle}  ({ply.count} Gaussians, {args.size}² pixels, {args.threads} threads, median of {args.frames} frames)"
    )
    print(f"{'full render (decode+shade+splat)':<36}{full:8.2f} frames/s  {1000 / full:7.1f} ms")
    print(f"{'  of which decode':<36}{decode:8.2f} frames/s  {1000 / decode:7.1f} ms")
    print(f"{'splat only (baked PLY)':<36}{splat_only:8.2f} frames/s  {1000 / splat_only:7.1f} ms")
    print(f"{'ratio splat-only / full':<36}{splat_only / full:8.2f}x")
    print(
        f"target ≥ {TARGET_FPS:.0f} frames/s for the full render: {'met' if full >= TARGET_FPS else 'NOT met'}"
    )


if __name__ == "__main__":
    main()
