"""Benchmark: fast z-buffer rasterizer vs brute-force ray casting.

Renders a displaced UV sphere (~20k triangles) filling most of a 512x512 frame in
float32, times :func:`uravatar.geometry.rasterizer.rasterize` (median of several
runs after warm-up) against
:func:`uravatar.geometry.rasterizer_reference.rasterize_bruteforce` (one run),
checks that they agree and prints one table. A float64 brute-force render of a
few central rows serves as ground truth for the float32 accuracy of both paths.

The brute-force cost does not depend on image content (every ray is tested
against every triangle), so ``--bruteforce-rows N`` times only N central rows
and extrapolates linearly to the full image.

Usage::

    python benchmarks/bench_rasterizer.py [--bruteforce-rows N] [--runs 5]
"""

from __future__ import annotations

import argparse
import math
import platform
import statistics
import time
from dataclasses import dataclass

import torch
from torch import Tensor

from uravatar.geometry.camera import PinholeCamera, intrinsics_from_fov
from uravatar.geometry.rasterizer import Fragments, rasterize
from uravatar.geometry.rasterizer_reference import rasterize_bruteforce

IMAGE_SIZE = 512
RINGS = 100  # latitude bands
SEGMENTS = 100  # longitude segments; faces = 2 * SEGMENTS * (RINGS - 1)
DISPLACEMENT = 0.06
DISPLACEMENT_FREQ = (7.0, 5.0)
FOV_Y_DEG = 40.0
CAMERA_DISTANCE = 2.9
WARMUP_RUNS = 1
DEFAULT_RUNS = 5
DEFAULT_ACCURACY_ROWS = 16


@dataclass(frozen=True)
class Agreement:
    """Fast vs brute-force comparison on the rendered rows.

    Fields:
        id_fraction: fraction of pixels with the same triangle id.
        coverage: fraction of pixels covered by the mesh (fast path).
        max_bary_error: max abs barycentric difference where ids agree.
        max_depth_error: max abs depth difference where ids agree.
    """

    id_fraction: float
    coverage: float
    max_bary_error: float
    max_depth_error: float


def displaced_uv_sphere(rings: int, segments: int, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """UV sphere ``vertices [V, 3]``, ``faces [F, 3]`` with a smooth radial bump pattern."""
    theta = torch.linspace(0.0, math.pi, rings + 1, dtype=torch.float64)[1:-1]
    phi = torch.arange(segments, dtype=torch.float64) * (2.0 * math.pi / segments)
    th, ph = torch.meshgrid(theta, phi, indexing="ij")
    radius = 1.0 + DISPLACEMENT * torch.sin(DISPLACEMENT_FREQ[0] * th) * torch.cos(DISPLACEMENT_FREQ[1] * ph)
    ring_pts = torch.stack([torch.sin(th) * torch.cos(ph), torch.cos(th), torch.sin(th) * torch.sin(ph)], -1)
    ring_pts = (ring_pts * radius.unsqueeze(-1)).reshape(-1, 3)
    poles = torch.tensor([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    vertices = torch.cat([ring_pts, poles])

    grid = torch.arange((rings - 1) * segments).reshape(rings - 1, segments)
    nxt = grid.roll(-1, dims=1)
    a, b, c, d = grid[:-1], nxt[:-1], grid[1:], nxt[1:]
    quads = torch.cat([torch.stack([a, b, c], -1).reshape(-1, 3), torch.stack([b, d, c], -1).reshape(-1, 3)])
    top, bottom = len(ring_pts), len(ring_pts) + 1
    cap_top = torch.stack([torch.full_like(grid[0], top), nxt[0], grid[0]], -1)
    cap_bottom = torch.stack([torch.full_like(grid[-1], bottom), grid[-1], nxt[-1]], -1)
    return vertices.to(dtype), torch.cat([quads, cap_top, cap_bottom])


def make_camera(dtype: torch.dtype) -> PinholeCamera:
    K = intrinsics_from_fov(FOV_Y_DEG, IMAGE_SIZE, IMAGE_SIZE, dtype=torch.float64)
    eye = torch.tensor([0.4, 0.9, -1.0], dtype=torch.float64)
    eye = eye / eye.norm() * CAMERA_DISTANCE
    return PinholeCamera.look_at(
        eye,
        (0.0, 0.0, 0.0),
        (0.0, 1.0, 0.0),
        float(K[0, 0]),
        float(K[1, 1]),
        float(K[0, 2]),
        float(K[1, 2]),
        IMAGE_SIZE,
        IMAGE_SIZE,
        dtype=dtype,
    )


def time_fast(vertices: Tensor, faces: Tensor, camera: PinholeCamera, runs: int) -> tuple[float, Fragments]:
    """Median seconds of ``runs`` calls after warm-up, and the last result."""
    for _ in range(WARMUP_RUNS):
        frags = rasterize(vertices, faces, camera)
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        frags = rasterize(vertices, faces, camera)
        times.append(time.perf_counter() - start)
    return statistics.median(times), frags


def time_bruteforce(
    vertices: Tensor, faces: Tensor, camera: PinholeCamera, rows: int
) -> tuple[float, float, Fragments, tuple[int, int]]:
    """(measured seconds, full-image estimate, fragments, row range) for one brute-force run."""
    row0 = (camera.height - rows) // 2
    row_range = (row0, row0 + rows)
    start = time.perf_counter()
    frags = rasterize_bruteforce(vertices, faces, camera, row_range=row_range)
    elapsed = time.perf_counter() - start
    return elapsed, elapsed * camera.height / rows, frags, row_range


def compare(fast: Fragments, ref: Fragments) -> Agreement:
    agree = fast.triangle_id == ref.triangle_id
    both = agree & fast.mask
    return Agreement(
        id_fraction=float(agree.double().mean()),
        coverage=float(fast.mask.double().mean()),
        max_bary_error=float((fast.barycentrics - ref.barycentrics)[both].abs().max()),
        max_depth_error=float((fast.depth - ref.depth)[both].abs().max()),
    )


def _rows(frags: Fragments, row0: int, row1: int) -> Fragments:
    return Fragments(
        frags.triangle_id[row0:row1],
        frags.barycentrics[row0:row1].detach().double(),
        frags.depth[row0:row1].detach().double(),
    )


def accuracy_vs_float64(
    vertices: Tensor,
    faces: Tensor,
    fast: Fragments,
    brute: Fragments,
    brute_rows: tuple[int, int],
    rows: int,
) -> dict[str, Agreement]:
    """Compare both float32 results with a float64 brute force on ``rows`` central rows."""
    camera = make_camera(torch.float64)
    row0 = max((camera.height - rows) // 2, brute_rows[0])
    row1 = min(row0 + rows, brute_rows[1])
    if row1 <= row0:
        return {}
    truth = rasterize_bruteforce(vertices.double(), faces, camera, row_range=(row0, row1))
    offset = brute_rows[0]
    return {
        "fast float32": compare(_rows(fast, row0, row1), truth),
        "brute force float32": compare(_rows(brute, row0 - offset, row1 - offset), truth),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--bruteforce-rows",
        type=int,
        default=0,
        help="time only N central rows of the brute force and extrapolate (0 = full image)",
    )
    parser.add_argument("--runs", type=int, default=DEFAULT_RUNS, help="timed runs of the fast path")
    parser.add_argument(
        "--accuracy-rows",
        type=int,
        default=DEFAULT_ACCURACY_ROWS,
        help="central rows rendered by a float64 brute force as ground truth",
    )
    args = parser.parse_args()

    dtype = torch.float32
    vertices, faces = displaced_uv_sphere(RINGS, SEGMENTS, dtype)
    camera = make_camera(dtype)
    rows = args.bruteforce_rows if 0 < args.bruteforce_rows < camera.height else camera.height

    fast_s, fast = time_fast(vertices, faces, camera, args.runs)
    brute_s, brute_full_s, ref, (row0, row1) = time_bruteforce(vertices, faces, camera, rows)
    agreement = compare(_rows(fast, row0, row1), _rows(ref, 0, row1 - row0))

    print(
        f"machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"threads {torch.get_num_threads()}, dtype float32"
    )
    print(
        f"mesh: {len(vertices)} vertices, {len(faces)} faces; image {camera.width}x{camera.height}; "
        f"mesh covers {float(fast.mask.double().mean()):.1%} of the image"
    )
    brute_note = "measured" if rows == camera.height else f"extrapolated from {rows} rows ({brute_s:.2f} s)"
    print()
    print("| method | time per image (s) | note |")
    print("|---|---|---|")
    print(f"| rasterize (fast) | {fast_s:.4f} | median of {args.runs} after {WARMUP_RUNS} warm-up |")
    print(f"| rasterize_bruteforce | {brute_full_s:.2f} | {brute_note} |")
    print(f"| speed ratio | {brute_full_s / fast_s:.0f}x | |")
    print()
    print(
        f"fast vs brute force (float32, rows {row0}-{row1 - 1}): ids agree on {agreement.id_fraction:.4%} "
        f"of pixels; where ids agree max |d bary| {agreement.max_bary_error:.2e}, "
        f"max |d depth| {agreement.max_depth_error:.2e}"
    )
    for name, value in accuracy_vs_float64(
        vertices, faces, fast, ref, (row0, row1), args.accuracy_rows
    ).items():
        print(
            f"{name} vs float64 brute force: ids agree on {value.id_fraction:.4%}; max |d bary| "
            f"{value.max_bary_error:.2e}, max |d depth| {value.max_depth_error:.2e}"
        )


if __name__ == "__main__":
    main()
