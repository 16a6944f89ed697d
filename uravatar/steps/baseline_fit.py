"""Step baseline_fit (folder 11_baseline_flare): the FLARE-style relightable mesh baseline of
Table 1, fitted to the phone scan (``uravatar.evaluation.flare_baseline``; docs/evaluate.md).

    python -m uravatar.steps.baseline_fit --subject S \
        --ingest results/subjects/S/00_ingest --landmarks results/subjects/S/01_landmarks \
        --head-pose results/subjects/S/03_head_pose --mesh-track results/subjects/S/04_mesh_track \
        --uv results/subjects/S/06_uv --light-init results/subjects/S/07_light_init \
        --template-columns 96 --template-rows 72 --eye-segments 16 \
        --iterations 600 --frames 16 --out results/subjects/S/11_baseline_flare

The same neutral-orbit frames, face-region masks and body-frame cameras as the light fit
(``uravatar.personalize.phone_data.load_phone_subject``); geometry is the tracked mesh, the fit
moves an albedo texture, a global roughness and F0, and 07_light_init's lights. Reads no ground
truth. Writes <out>/flare.pt (state dict), <out>/model.json (settings, BRDF), <out>/albedo.exr and
albedo.png (the texture, template UV layout), <out>/lights.npz (directions, intensities,
initial_intensities, frame), <out>/loss.csv, <out>/loss.png, <out>/renders.png (captured |
fitted on sampled training frames) and <out>/manifest.json; the folder appears atomically.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import torch  # noqa: E402

from uravatar.evaluation.flare_baseline import (  # noqa: E402
    FlareFit,
    FlareSettings,
    PixelSet,
    fit_flare,
    head_faces,
    mesh_pixels,
    settings_dict,
)
from uravatar.evaluation.reenactment import tracked_split  # noqa: E402
from uravatar.geometry.head_template import HeadTemplate, head_template  # noqa: E402
from uravatar.geometry.prior_layout import prior_uv  # noqa: E402
from uravatar.io.arrays import load_npz, save_npz  # noqa: E402
from uravatar.io.atomic import atomic_directory  # noqa: E402
from uravatar.io.color import linear_to_srgb_uint8  # noqa: E402
from uravatar.io.images import contact_sheet, write_exr, write_png  # noqa: E402
from uravatar.io.manifest import MANIFEST_NAME, StageRun  # noqa: E402
from uravatar.personalize.phone_data import PhoneStages, load_phone_subject, sample_cameras  # noqa: E402
from uravatar.steps._common import (  # noqa: E402
    add_template_arguments,
    base_parser,
    run_cli,
    start_single_threaded,
)
from uravatar.training.prior_data import SubjectData  # noqa: E402

STAGE = "baseline_fit"
OUTPUTS = (
    "flare.pt",
    "model.json",
    "albedo.exr",
    "albedo.png",
    "lights.npz",
    "loss.csv",
    "loss.png",
    "renders.png",
)
MAP_SIZE = 64  # the loader's prior-map resampling; the baseline does not use those maps


def _loss_plot(path: Path, history: list[dict], subject: str) -> None:
    """Batch L1 (log scale) with the fitted roughness and F0 on a second axis."""
    steps = [h["step"] for h in history]
    fig, ax = plt.subplots(figsize=(5, 3), dpi=120)
    ax.semilogy(steps, [h["l1"] for h in history], lw=1, label="face-region L1 (batch)")
    brdf = ax.twinx()
    brdf.plot(steps, [h["roughness"] for h in history], "C1--", lw=1, label="roughness")
    brdf.plot(steps, [h["f0"] for h in history], "C2:", lw=1, label="F0")
    brdf.set_ylim(0.0, 1.0)
    ax.set(xlabel="step", title=f"{subject}: FLARE-style baseline fit")
    fig.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _parser() -> argparse.ArgumentParser:
    parser = base_parser(__doc__)
    parser.add_argument("--subject", required=True)
    for name in ("ingest", "landmarks", "head-pose", "mesh-track", "uv", "light-init"):
        parser.add_argument(f"--{name}", type=Path, required=True)
    add_template_arguments(parser)
    parser.add_argument("--iterations", required=True, type=int)
    parser.add_argument("--texture-size", type=int, default=FlareSettings().texture_size)
    parser.add_argument(
        "--hold-out-reenactment",
        action="store_true",
        help="leave the self-reenactment frames out (uravatar.evaluation.reenactment; eval_real renders them)",
    )
    parser.add_argument(
        "--frames",
        required=True,
        type=int,
        help="neutral-orbit frames fitted (spread over the orbit)",
    )
    parser.add_argument("--out", type=Path, required=True)
    return parser


def _pixel_sets(subject: SubjectData, template: HeadTemplate, face_masks: np.ndarray) -> list[PixelSet]:
    """Each frame's face-region pixels of the tracked mesh, with their captured colours."""
    faces, uv = head_faces(template), prior_uv(template)
    return [
        mesh_pixels(
            subject.tracked[i].numpy(),
            faces,
            uv,
            camera,
            face_masks[i],
            template.rig.weld,
            subject.images[i].numpy(),
        )
        for i, camera in enumerate(sample_cameras(subject))
    ]


def _write(
    tmp: Path,
    result: FlareFit,
    settings: FlareSettings,
    init: dict[str, np.ndarray],
    subject: SubjectData,
    frames: np.ndarray,
    sets: list[PixelSet],
) -> dict:
    """Every output but the manifest; returns model.json's description."""
    model = result.model
    lights = model.lights()
    texture = model.albedo_texture()[0].permute(1, 2, 0).detach().numpy()
    torch.save(model.state_dict(), tmp / "flare.pt")
    description = {
        "settings": settings_dict(settings),
        "roughness": float(model.roughness.detach()),
        "f0": float(model.f0.detach()),
        "lights": int(lights.count),
        "frames": [int(f) for f in frames],
        "l1_initial": result.l1_initial,
        "l1_final": result.l1_final,
    }
    (tmp / "model.json").write_text(json.dumps(description, indent=2))
    write_exr(tmp / "albedo.exr", texture.astype(np.float32), half=False)
    write_png(tmp / "albedo.png", linear_to_srgb_uint8(texture))
    save_npz(
        tmp / "lights.npz",
        directions=lights.directions.numpy(),
        intensities=lights.intensities.numpy(),
        initial_intensities=np.asarray(init["intensities"]),
        frame=frames,
    )
    pd.DataFrame(result.history).to_csv(tmp / "loss.csv", index=False, float_format="%.6g")
    _loss_plot(tmp / "loss.png", result.history, subject.name)
    picks = np.unique(np.linspace(0, subject.count - 1, min(4, subject.count)).round().astype(int))
    tiles, labels = [], []
    for n in picks:
        tiles += [
            linear_to_srgb_uint8(subject.images[n].numpy()),
            linear_to_srgb_uint8(model.render(sets[n])),
        ]
        labels += [f"frame {frames[n]}", "baseline fit"]
    write_png(tmp / "renders.png", contact_sheet(tiles, 2, labels))
    return description


def main(argv: list[str] | None = None) -> None:
    args = _parser().parse_args(argv)
    log = start_single_threaded(args, STAGE)

    template = head_template(args.template_columns, args.template_rows, args.eye_segments)
    subject, face_masks, frames = load_phone_subject(
        args.subject,
        PhoneStages.from_args(args),
        template,
        MAP_SIZE,
        MAP_SIZE,
        args.frames,
        STAGE,
        exclude=tracked_split(args.mesh_track) if args.hold_out_reenactment else None,
    )
    init = load_npz(args.light_init / "lights_init.npz")
    settings = FlareSettings(iterations=args.iterations, texture_size=args.texture_size)
    run = StageRun(
        stage=STAGE,
        subject=args.subject,
        params={
            "settings": settings_dict(settings),
            "frames": args.frames,
            "hold_out_reenactment": args.hold_out_reenactment,
        },
    )
    for name, path in (
        ("lights_init", args.light_init / "lights_init.npz"),
        ("tracking", args.mesh_track / "tracking.npz"),
        ("poses", args.head_pose / "poses.npz"),
    ):
        run.add_input(name, path)

    sets = _pixel_sets(subject, template, face_masks)
    result = fit_flare(
        PixelSet.concat(sets),
        torch.as_tensor(init["directions"]),
        torch.as_tensor(init["intensities"]),
        settings,
    )
    with atomic_directory(args.out) as tmp:
        description = _write(tmp, result, settings, init, subject, frames, sets)
        run.figures.update(
            frames=int(subject.count),
            pixels=int(sum(len(s.index) for s in sets)),
            l1_initial=result.l1_initial,
            l1_final=result.l1_final,
            roughness=description["roughness"],
            f0=description["f0"],
        )
        for name in OUTPUTS:
            run.add_output(name, tmp / name)
        run.write(tmp / MANIFEST_NAME)
    log.info(
        "wrote %s: FLARE-style baseline on %d frames, face-region L1 %.5f -> %.5f",
        args.out,
        subject.count,
        result.l1_initial,
        result.l1_final,
    )


if __name__ == "__main__":
    run_cli(main)
