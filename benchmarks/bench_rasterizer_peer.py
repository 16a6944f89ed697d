"""Benchmark: our Gaussian rasterizer against a pure-torch peer, Mxbonn/gsplat-pytorch, in one run.

The peer is public code we do not vendor: fetch it into a scratch folder outside this repository
(``git clone https://github.com/Mxbonn/gsplat-pytorch /tmp/gsplat-pytorch``; it needs
``jaxtyping``) and pass that folder. Without it the benchmark says so and exits 0.

Scene: ``bench_splatting.head_scene`` (N Gaussians of a few pixels on a head-sized ellipsoid
shell, random rotations and colours, opacities in [0.5, 1], float32) on a black background:
the peer leaves tiles that no Gaussian touches at zero whatever its background, at
128²/4k, 256²/16k and 512²/65k. For each, both render the same camera: ours with
:func:`uravatar.render.splatting.splat`, the peer with its ``project_gaussians`` then
``rasterize_gaussians`` (tiles of 16 px). Timed: the forward pass under ``torch.no_grad`` and
forward + backward of the image's sum, each the median of ``--runs`` after a warm-up, then the
mean absolute difference of the two images, so a speed-up is never bought with another image.

Usage::

    python benchmarks/bench_rasterizer_peer.py --peer /tmp/gsplat-pytorch [--runs 3] [--threads 2]
        [--configs 128:4000,256:16000,512:65000]
"""

from __future__ import annotations

import argparse
import importlib
import os
import platform
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_splatting import _median_seconds, head_scene  # noqa: E402

from uravatar.render.splatting import splat  # noqa: E402

DEFAULT_CONFIGS = "128:4000,256:16000,512:65000"
PEER_TILE = 16


def load_peer(path: Path):
    """(project_gaussians, rasterize_gaussians) of the peer checkout at ``path``, or a reason it is unusable."""
    if not (path / "gsplat" / "rasterize.py").is_file():
        return None, f"{path} holds no gsplat/rasterize.py (clone Mxbonn/gsplat-pytorch there)"
    try:
        importlib.import_module("jaxtyping")
    except ImportError:
        return None, "the peer needs jaxtyping (pip install jaxtyping)"
    sys.path.insert(0, str(path))
    project = importlib.import_module("gsplat.project_gaussians").project_gaussians
    rasterize = importlib.import_module("gsplat.rasterize").rasterize_gaussians
    return (project, rasterize), ""


def peer_render(peer, scene: dict, camera) -> torch.Tensor:
    project, rasterize = peer
    viewmat = torch.eye(4, dtype=scene["means"].dtype)
    viewmat[:3, :3], viewmat[:3, 3] = camera.R, camera.t
    K = camera.K
    xys, depths, radii, conics, _, _ = project(
        scene["means"],
        scene["scales"],
        1.0,
        torch.nn.functional.normalize(scene["quats"], dim=-1),
        viewmat,
        float(K[0, 0]),
        float(K[1, 1]),
        float(K[0, 2]),
        float(K[1, 2]),
        camera.height,
        camera.width,
    )
    background = torch.zeros(3, dtype=scene["means"].dtype)
    return rasterize(
        xys,
        depths,
        radii,
        conics,
        scene["features"],
        scene["opacities"],
        camera.height,
        camera.width,
        PEER_TILE,
        background,
    )


def ours_render(scene: dict, camera) -> torch.Tensor:
    background = torch.zeros(3, dtype=scene["means"].dtype)
    return splat(**scene, cameras=[camera], background=background).features[0]


def timings(render, scene: dict, runs: int) -> tuple[float, float]:
    params = {k: v.clone().requires_grad_(True) for k, v in scene.items()}

    def forward() -> None:
        with torch.no_grad():
            render(scene)

    def forward_backward() -> None:
        render(params).sum().backward()

    return _median_seconds(forward, runs), _median_seconds(forward_backward, runs)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--peer",
        type=Path,
        default=os.environ.get("GSPLAT_PYTORCH_PATH"),
        help="a checkout of Mxbonn/gsplat-pytorch",
    )
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--configs", default=DEFAULT_CONFIGS, help="size:count pairs")
    args = parser.parse_args()
    if args.peer is None:
        print("skip: no peer given (--peer PATH or GSPLAT_PYTORCH_PATH: a checkout of Mxbonn/gsplat-pytorch)")
        return
    peer, reason = load_peer(Path(args.peer))
    if peer is None:
        print(f"skip: {reason}")
        return
    torch.set_num_threads(args.threads)
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, {args.threads} threads; median of {args.runs} runs"
    )
    print(
        f"{'config':>12s} {'ours fwd s':>10s} {'peer fwd s':>10s} {'ratio':>6s} {'ours f+b s':>10s} {'peer f+b s':>10s} {'ratio':>6s} {'image MAD':>10s} {'ours fwd/s':>10s}"
    )
    for item in args.configs.split(","):
        size, count = (int(v) for v in item.split(":"))
        scene, camera = head_scene(count, size, "blobs")
        with torch.no_grad():
            mad = float((ours_render(scene, camera) - peer_render(peer, scene, camera)).abs().mean())
        ours = timings(lambda s: ours_render(s, camera), scene, args.runs)
        theirs = timings(lambda s: peer_render(peer, s, camera), scene, args.runs)
        print(
            f"{size:>5d}²/{count // 1000:>3d}k {ours[0]:10.4f} {theirs[0]:10.4f} {theirs[0] / ours[0]:5.1f}x "
            f"{ours[1]:10.4f} {theirs[1]:10.4f} {theirs[1] / ours[1]:5.1f}x {mad:10.2e} {1.0 / ours[0]:10.1f}"
        )


if __name__ == "__main__":
    main()
