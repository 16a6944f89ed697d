"""Benchmark: the torch Gaussian rasterizer vs the dense brute force.

Scene (the issue's): N small Gaussians on a head-sized ellipsoid shell
(semi-axes 9 x 11 x 10 cm), seen from 0.5 m with a focal length that makes the
head fill most of the frame. ``--scene blobs`` (default) draws every scale
uniformly in 2-4 mm with random rotations; ``--scene discs`` uses flat,
surface-aligned discs (tangent scales 2-4 mm, 0.2 mm thick, as
:mod:`uravatar.render.surface_gaussians` produces). Opacities are uniform in
[0.5, 1], features are RGB, background is white; float32.

For each configuration (128^2 with 4k Gaussians, 256^2 with 16k) it times
:func:`uravatar.render.splatting.splat` forward (under ``torch.no_grad``, as for
inference) and forward+backward (backward of the sum of all outputs), each the
median of ``--runs`` after a warm-up, against
:func:`uravatar.render.splatting_reference.splat_bruteforce` in the same run.
The brute force evaluates every Gaussian at every pixel, so its cost does not
depend on image content: it is timed on ``--bruteforce-rows`` central rows and
extrapolated linearly to the full image (0 = render the full image). The
outputs of both are compared on those rows, and renders per second are
reported for the 256^2 forward pass.

Usage::

    python benchmarks/bench_splatting.py [--runs 7] [--bruteforce-rows 8] [--scene blobs|discs] [--threads N]
        [--cpu-time]
"""

from __future__ import annotations

import argparse
import math
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from uravatar.geometry.camera import PinholeCamera
from uravatar.render.splatting import SplatOutput, splat
from uravatar.render.splatting_reference import splat_bruteforce
from uravatar.render.surface_gaussians import rotation_to_quaternion

CONFIGS = ((128, 4000), (256, 16000))
HEAD_SEMI_AXES = (0.09, 0.11, 0.10)  # metres
SCALE_RANGE = (0.002, 0.004)  # metres
DISC_THICKNESS = 0.0002  # metres
OPACITY_RANGE = (0.5, 1.0)
CAMERA_DISTANCE = 0.5  # metres
FOCAL_PER_PIXEL = 1.9  # focal length in units of the image size: the head spans ~85% of the frame
WARMUP_RUNS = 1
DEFAULT_RUNS = 7
DEFAULT_BRUTEFORCE_ROWS = 8
SEED = 0


@dataclass(frozen=True)
class Timing:
    """Seconds per call (median of the timed runs) of one method at one configuration."""

    forward: float
    forward_backward: float


def head_scene(
    n: int, size: int, kind: str, dtype: torch.dtype = torch.float32
) -> tuple[dict[str, Tensor], PinholeCamera]:
    """``n`` Gaussians on an ellipsoid shell and a ``size x size`` camera 0.5 m in front of it."""
    g = torch.Generator().manual_seed(SEED)
    axes = torch.tensor(HEAD_SEMI_AXES, dtype=torch.float64)
    direction = torch.randn(n, 3, generator=g, dtype=torch.float64)
    means = direction / direction.norm(dim=-1, keepdim=True) * axes
    lo, hi = SCALE_RANGE
    scales = lo + (hi - lo) * torch.rand(n, 3, generator=g, dtype=torch.float64)
    if kind == "discs":
        normal = means / axes**2
        normal = normal / normal.norm(dim=-1, keepdim=True)
        tangent = torch.linalg.cross(normal, torch.randn(n, 3, generator=g, dtype=torch.float64))
        tangent = tangent / tangent.norm(dim=-1, keepdim=True)
        frame = torch.stack([tangent, torch.linalg.cross(normal, tangent), normal], dim=-1)
        quats = rotation_to_quaternion(frame)
        scales[:, 2] = DISC_THICKNESS
    else:
        quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    o_lo, o_hi = OPACITY_RANGE
    scene = dict(
        means=means,
        quats=quats,
        scales=scales,
        opacities=o_lo + (o_hi - o_lo) * torch.rand(n, generator=g, dtype=torch.float64),
        features=torch.rand(n, 3, generator=g, dtype=torch.float64),
    )
    focal = FOCAL_PER_PIXEL * size
    centre = (size - 1) / 2.0
    camera = PinholeCamera.look_at(
        (0.0, 0.0, CAMERA_DISTANCE),
        (0.0, 0.0, 0.0),
        (0.0, 1.0, 0.0),
        focal,
        focal,
        centre,
        centre,
        size,
        size,
        dtype=dtype,
    )
    return {k: v.to(dtype) for k, v in scene.items()}, camera


# Wall clock by default; --cpu-time switches to process CPU time (single thread only), which
# stays meaningful when other jobs share the cores.
_clock: Callable[[], float] = time.perf_counter


def _median_seconds(fn: Callable[[], object], runs: int) -> float:
    for _ in range(WARMUP_RUNS):
        fn()
    times = []
    for _ in range(runs):
        start = _clock()
        fn()
        times.append(_clock() - start)
    return statistics.median(times)


def _loss(out: SplatOutput) -> Tensor:
    return out.features.sum() + out.alpha.sum() + out.depth.sum()


def time_method(
    render: Callable[..., SplatOutput], scene: dict[str, Tensor], camera: PinholeCamera, runs: int
) -> Timing:
    """Median forward and forward+backward seconds of ``render(**scene, cameras=[camera], background=white)``."""
    background = torch.ones(3, dtype=scene["means"].dtype)
    params = {k: v.clone().requires_grad_(True) for k, v in scene.items()}

    def forward() -> None:
        with torch.no_grad():
            render(**scene, cameras=[camera], background=background)

    def forward_backward() -> None:
        _loss(render(**params, cameras=[camera], background=background)).backward()

    return Timing(_median_seconds(forward, runs), _median_seconds(forward_backward, runs))


def _row_window(size: int, rows: int) -> tuple[int, int]:
    if rows <= 0 or rows >= size:
        return 0, size
    start = (size - rows) // 2
    return start, start + rows


def time_bruteforce(
    scene: dict[str, Tensor], camera: PinholeCamera, rows: int
) -> tuple[Timing, SplatOutput, tuple[int, int]]:
    """Brute force on the central ``rows`` (one forward, one forward+backward), extrapolated to the full image."""
    r0, r1 = _row_window(camera.height, rows)
    scale = camera.height / (r1 - r0)

    def render(**kwargs: Tensor) -> SplatOutput:
        return splat_bruteforce(**kwargs, row_range=(r0, r1))

    background = torch.ones(3, dtype=scene["means"].dtype)
    start = _clock()
    with torch.no_grad():
        out = render(**scene, cameras=[camera], background=background)
    forward = _clock() - start
    params = {k: v.clone().requires_grad_(True) for k, v in scene.items()}
    start = _clock()
    _loss(render(**params, cameras=[camera], background=background)).backward()
    forward_backward = _clock() - start
    return Timing(forward * scale, forward_backward * scale), out, (r0, r1)


def _max_diff(a: SplatOutput, b: SplatOutput, rows: tuple[int, int]) -> float:
    r0, r1 = rows
    return max(
        float((getattr(a, k)[:, r0:r1].double() - getattr(b, k).double()).abs().max())
        for k in ("features", "alpha")
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--runs", type=int, default=DEFAULT_RUNS, help="timed runs of the fast path per measurement"
    )
    parser.add_argument(
        "--bruteforce-rows",
        type=int,
        default=DEFAULT_BRUTEFORCE_ROWS,
        help="central rows the brute force renders (extrapolated); 0 = full image",
    )
    parser.add_argument("--scene", choices=("blobs", "discs"), default="blobs")
    parser.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0 = torch's default)")
    parser.add_argument(
        "--cpu-time",
        action="store_true",
        help="time with process CPU time instead of wall clock (implies --threads 1)",
    )
    args = parser.parse_args()
    if args.cpu_time:
        global _clock  # noqa: PLW0603 - one switch for all timings of the run
        _clock = time.process_time
        args.threads = 1
    if args.threads > 0:
        torch.set_num_threads(args.threads)

    clock = "process CPU time" if args.cpu_time else "wall clock"
    print(
        f"machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"threads {torch.get_num_threads()}, dtype float32, scene {args.scene}, {clock}"
    )
    print()
    print(
        "| image | Gaussians | coverage | ours fwd (s) | ours fwd+bwd (s) | brute fwd (s) | brute fwd+bwd (s) "
        "| ratio fwd | ratio fwd+bwd | max abs diff |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    renders_per_second = math.nan
    for size, n in CONFIGS:
        scene, camera = head_scene(n, size, args.scene)
        ours = time_method(splat, scene, camera, args.runs)
        brute, brute_out, rows = time_bruteforce(scene, camera, args.bruteforce_rows)
        with torch.no_grad():
            fast_out = splat(**scene, cameras=[camera], background=torch.ones(3))
        coverage = float((fast_out.alpha > 0.5).double().mean())
        note = "" if rows == (0, size) else f" (rows {rows[0]}-{rows[1] - 1}, extrapolated)"
        print(
            f"| {size}x{size} | {n} | {coverage:.0%} | {ours.forward:.4f} | {ours.forward_backward:.4f} "
            f"| {brute.forward:.2f}{note} | {brute.forward_backward:.2f} | {brute.forward / ours.forward:.0f}x "
            f"| {brute.forward_backward / ours.forward_backward:.0f}x | {_max_diff(fast_out, brute_out, rows):.1e} |"
        )
        if size == CONFIGS[-1][0]:
            renders_per_second = 1.0 / ours.forward
    print()
    print(
        f"renders per second, {CONFIGS[-1][0]}x{CONFIGS[-1][0]} forward with {CONFIGS[-1][1]} Gaussians: "
        f"{renders_per_second:.1f}"
    )


if __name__ == "__main__":
    main()
