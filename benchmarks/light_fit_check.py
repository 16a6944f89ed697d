"""The light fit of the main job's phone subjects against light_init, side by side: face-region L1
(from the stage's manifest) and the SH correlation (bands 0-2) of the lights with the environment
the synthetic scan was rendered in (its ground truth, read here and never by the pipeline).

    .venv/bin/python benchmarks/light_fit_check.py [--subject demo]

URAvatar Sec. 3.3.1 / issue 7's aim: the fit lowers the L1 below light_init's and its SH
correlates with the ground truth at >= 0.9.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from uravatar.appearance.light_init import lights_sh
from uravatar.io.images import read_exr
from uravatar.render.lighting import DistantLights, project_envmap_to_sh

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--subject", default="demo")
    args = parser.parse_args()
    stage = REPO / "results" / "subjects" / args.subject / "08_light_fit"
    figures = json.loads((stage / "manifest.json").read_text())["figures"]
    lights = np.load(stage / "lights.npz")
    truth = np.asarray(
        project_envmap_to_sh(
            read_exr(
                REPO / "results" / "synthetic" / "phone" / args.subject / "ground_truth" / "environment.exr"
            )[..., :3].astype(np.float64),
            2,
        )
    )
    print(f"{args.subject}: {figures['frames']} neutral-orbit frames, {figures['lights']} lights")
    print("| lights | face-region L1 | SH corr. with the environment (bands 0-2) |")
    print("|---|---:|---:|")
    for name, key, l1 in (
        ("light_init", "initial_intensities", figures["l1_initial"]),
        ("light_fit", "intensities", figures["l1_final"]),
    ):
        sh = lights_sh(DistantLights(lights["directions"], lights[key]), 2)
        print(f"| {name} | {l1:.5f} | {np.corrcoef(sh.ravel(), truth.ravel())[0, 1]:.3f} |")
    print(f"| ratio fit / init | {figures['l1_final'] / figures['l1_initial']:.3f} | |")


if __name__ == "__main__":
    main()
