"""Prefiltering an environment for the specular lobe (``render.prefiltered_environment.prefilter_environment``,
what eval, export and the finetune pay per environment): the current level kernel beside the
previous formulation (two matmuls and an elementwise product per chunk, 4096-axis chunks), same
inputs, side by side, with the largest difference of their outputs.

    .venv/bin/python benchmarks/bench_prefilter.py [--threads 2] [--repeats 2]

Inputs: the procedural indoor_window and sky_sun maps at 256 × 128 (eval's map source: 2048 block
lights) and 512 random distant lights (the light fit's count), each over the default 11-rung ladder
at 128 × 256 axes.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from uravatar.render import prefiltered_environment  # noqa: E402
from uravatar.render.environments import procedural_environment  # noqa: E402
from uravatar.render.latlong import latlong_directions  # noqa: E402
from uravatar.render.lighting import DistantLights, sg_sharpness_from_roughness  # noqa: E402
from uravatar.render.prefiltered_environment import (  # noqa: E402
    _LOG_FLOOR,
    PrefilterConfig,
    latlong_block_lights,
)

PREVIOUS_CHUNK = 4096  # the previous PrefilterConfig.chunk_pixels


def previous_level(
    lights: DistantLights, axes: torch.Tensor, roughness: float, chunk: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The level kernel as it was before (kept here as the baseline)."""
    sharpness = float(sg_sharpness_from_roughness(roughness))
    log_values, log_slopes = [], []
    for start in range(0, axes.shape[0], chunk):
        cosine_gap = axes[start : start + chunk] @ lights.directions.T - 1.0
        exponent = sharpness * cosine_gap
        shift = exponent.max(dim=1, keepdim=True).values
        lobes = torch.exp(exponent - shift)
        total = lobes @ lights.intensities
        weighted_gap = (lobes * cosine_gap) @ lights.intensities
        lit = total > 0
        safe_total = torch.where(lit, total, torch.ones_like(total))
        log_values.append(torch.where(lit, torch.log(safe_total) + shift, torch.full_like(total, _LOG_FLOOR)))
        log_slopes.append(
            torch.where(lit, -2.0 * sharpness * weighted_gap / safe_total, torch.zeros_like(total))
        )
    return torch.cat(log_values).clamp_min(_LOG_FLOOR), torch.cat(log_slopes)


def ladder(
    lights: DistantLights, level, chunk: int, config: PrefilterConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    axes = torch.from_numpy(latlong_directions(config.height, 2 * config.height).reshape(-1, 3))
    levels = [level(lights, axes, float(sigma), chunk) for sigma in config.roughness_ladder()]
    return torch.stack([v for v, _ in levels]), torch.stack([s for _, s in levels])


def best_time(fn, repeats: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = PrefilterConfig()
    rng = np.random.default_rng(0)
    random_dirs = rng.normal(size=(512, 3))
    sources = {
        name: latlong_block_lights(procedural_environment(name, 256).astype(np.float64), config.source_width)
        for name in ("indoor_window", "sky_sun")
    }
    sources["512 random lights"] = DistantLights(
        torch.from_numpy(random_dirs / np.linalg.norm(random_dirs, axis=1, keepdims=True)),
        torch.from_numpy(rng.uniform(0, 1, (512, 3))),
    )
    print(
        f"prefilter, {config.levels} rungs at {config.height}×{2 * config.height}, {args.threads} threads (best of {args.repeats})"
    )
    print(
        f"{'source':>20} {'lights':>6} {'previous s':>10} {'current s':>9} {'speed-up':>8} {'max |Δ log F|':>13} {'max |Δ slope|':>13}"
    )
    for name, lights in sources.items():
        t_old, (v_old, s_old) = best_time(
            lambda: ladder(lights, previous_level, PREVIOUS_CHUNK, config), args.repeats
        )
        t_new, (v_new, s_new) = best_time(
            lambda: ladder(lights, prefiltered_environment._prefilter_level, config.chunk_pixels, config),
            args.repeats,
        )
        print(
            f"{name:>20} {lights.directions.shape[0]:>6} {t_old:>10.2f} {t_new:>9.2f} {t_old / t_new:>7.1f}x"
            f" {float((v_new - v_old).abs().max()):>13.1e} {float((s_new - s_old).abs().max()):>13.1e}"
        )


if __name__ == "__main__":
    main()
