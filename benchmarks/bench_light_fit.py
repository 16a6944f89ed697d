"""08_light_fit's step, side by side in one run: the frozen splat (the compositing recorded once
per frame, a step's render a sparse product: uravatar.render.frozen_splat) against the
rasterizer called at every step (the code before session 11), on one subject of a workflow
folder that has run through 07_light_init.

    .venv/bin/python benchmarks/bench_light_fit.py --work /tmp/wf --subject glasses_talking [--steps 20]

Prints the per-frame set-up, the seconds per step (4 frames, render and backward) of each way
and their ratio, and the largest difference between the two renders and between the two
intensity gradients.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from uravatar.model.checkpoint import load_prior
from uravatar.personalize.light_fit import FrameShading, _masked_l1, decode_frames
from uravatar.personalize.phone_data import PHONE_STAGE_ARGUMENTS, PhoneStages, load_phone_subject
from uravatar.render.splatting import splat


def rasterized(frame: FrameShading, directions: torch.Tensor, intensities: torch.Tensor) -> torch.Tensor:
    """The frame rendered as before session 11: the same colours, the rasterizer every time."""
    g = frame.gaussians
    original = frame.splat
    captured = {}

    class _Capture:
        def render(self, colour: torch.Tensor) -> torch.Tensor:
            captured["colour"] = colour
            return colour.new_zeros(1)

    object.__setattr__(frame, "splat", _Capture())
    try:
        frame.render(directions, intensities)
    finally:
        object.__setattr__(frame, "splat", original)
    out = splat(g.means[0], g.quats[0], g.scales[0], g.opacities[0], captured["colour"], [frame.camera])
    return out.features[0]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--subject", default="glasses_talking")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    results = args.work / "results"
    folders = {
        "ingest": "00_ingest",
        "landmarks": "01_landmarks",
        "head_pose": "03_head_pose",
        "mesh_track": "04_mesh_track",
        "uv": "06_uv",
        "light_init": "07_light_init",
    }
    stage_args = SimpleNamespace(
        **{name: results / "subjects" / args.subject / folders[name] for name in PHONE_STAGE_ARGUMENTS}
    )
    model, template, _ = load_prior(results / "prior" / "train", args.subject, "bench")
    subject, masks, _ = load_phone_subject(
        args.subject,
        PhoneStages.from_args(stage_args),
        template,
        model.config.gaussian_map_size,
        model.config.expression_input_size,
        args.frames,
        "bench",
    )
    masks = torch.as_tensor(masks)
    for p in model.parameters():
        p.requires_grad_(False)
    gaussians, cameras = decode_frames(model, subject)
    directions = subject.light_directions[0]
    started = time.perf_counter()
    frames = [FrameShading.build(g, c, directions) for g, c in zip(gaussians, cameras)]
    setup = (time.perf_counter() - started) / len(frames)
    intensities = subject.light_irradiance[0].clone()
    rng = np.random.default_rng(0)
    batches = [
        rng.choice(subject.count, size=min(4, subject.count), replace=False) for _ in range(args.steps)
    ]

    def step_seconds(render) -> float:
        started = time.perf_counter()
        for batch in batches:
            values = intensities.clone().requires_grad_(True)
            loss = torch.stack(
                [_masked_l1(render(frames[n], values), subject.images[n], masks[n]) for n in batch]
            )
            loss.mean().backward()
        return (time.perf_counter() - started) / len(batches)

    def frozen(frame: FrameShading, values: torch.Tensor) -> torch.Tensor:
        return frame.render(directions, values)

    def every_step(frame: FrameShading, values: torch.Tensor) -> torch.Tensor:
        return rasterized(frame, directions, values)

    ours, before = step_seconds(frozen), step_seconds(every_step)
    image_diff = max(
        float((frozen(f, intensities) - every_step(f, intensities)).abs().max()) for f in frames[:3]
    )
    grads = []
    for render in (frozen, every_step):
        values = intensities.clone().requires_grad_(True)
        _masked_l1(render(frames[0], values), subject.images[0], masks[0]).backward()
        grads.append(values.grad)
    pairs = int(np.mean([f.splat.blend.values().numel() for f in frames]))
    print(
        f"{args.subject}: {len(frames)} frames {cameras[0].width}x{cameras[0].height}, "
        f"{gaussians[0].means.shape[1]} Gaussians, {pairs} pairs a frame, {args.threads} thread(s)"
    )
    print(f"set-up per frame (W and the compositing): {setup:.3f} s")
    print(
        f"step, frozen splat: {ours:.3f} s   step, rasterizer every step: {before:.3f} s   ratio {before / ours:.2f}x"
    )
    print(
        f"largest render difference {image_diff:.2e}, largest gradient difference "
        f"{float((grads[0] - grads[1]).abs().max()):.2e} (gradient scale {float(grads[1].abs().max()):.2e})"
    )


if __name__ == "__main__":
    main()
