"""Step prior_evaluate: the trained prior on held-out studio subjects, against two baselines.

    python -m uravatar.steps.prior_evaluate --prior results/prior \
        --subject studio_006 results/synthetic/studio/studio_006/capture results/studio/studio_006/s01_track results/studio/studio_006/s02_uv \
        [--subject ...] --out results/prior_eval --threads 2

Renders every camera of every frame of the held-out subjects under its own light pattern with
the prior, a Lambertian mesh with the subject's T_mean, and the prior with its identity
conditioning zeroed (``uravatar.training.prior_eval``); compares them with the captures on the
head region. Writes <out>/metrics.csv (per sample and method), <out>/summary.csv and
<out>/summary.md (mean per method, overall and per lighting), <out>/comparison.png (captured
and the three renders of a few partially lit samples), <out>/expression_transfer.png (rows:
identities; columns: the first held-out subject's expressions decoded on each) and
<out>/manifest.json; the folder appears atomically.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from uravatar.io.atomic import atomic_directory, atomic_write_text
from uravatar.io.color import linear_to_srgb_uint8
from uravatar.io.images import write_png
from uravatar.io.manifest import MANIFEST_NAME, StageRun
from uravatar.model.checkpoint import load_prior
from uravatar.steps._common import base_parser, run_cli, start
from uravatar.training import MODEL_NAME
from uravatar.training.prior_data import PriorCorpus, load_subject
from uravatar.training.prior_eval import METHODS, evaluate_prior, expression_transfer_grid

STAGE = "prior_evaluate"


def markdown_table(summary) -> str:
    lines = ["| lighting | method | MAE ↓ | MSE ↓ | PSNR ↑ | SSIM ↑ |", "|---|---|---:|---:|---:|---:|"]
    for row in summary.itertuples():
        lines.append(
            f"| {row.lighting} | {row.method} | {row.mae:.4f} | {row.mse:.5f} | {row.psnr:.2f} | {row.ssim:.4f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = base_parser(__doc__)
    parser.add_argument("--prior", type=Path, required=True, help="the prior_train output folder")
    parser.add_argument(
        "--subject",
        nargs=4,
        action="append",
        required=True,
        metavar=("NAME", "CAPTURE", "TRACK", "UV"),
        help="a held-out subject",
    )
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    log = start(args, STAGE)

    model, template, _ = load_prior(args.prior, "corpus", STAGE)
    config, num_head = model.config, template.num_head_vertices
    subjects = [
        load_subject(
            name,
            Path(c),
            Path(t),
            Path(u),
            config.gaussian_map_size,
            config.expression_input_size,
            num_head,
            STAGE,
        )
        for name, c, t, u in args.subject
    ]
    corpus = PriorCorpus(subjects)
    run = StageRun(
        stage=STAGE, subject="corpus", params={"subjects": [s[0] for s in args.subject], "methods": METHODS}
    )
    run.add_input("model", args.prior / MODEL_NAME)
    for name, _, _, uv in args.subject:
        run.add_input(f"{name}/samples", Path(uv) / "samples.npz")

    result = evaluate_prior(model, corpus)
    grid = expression_transfer_grid(model, corpus)
    with atomic_directory(args.out) as tmp:
        result.per_sample.to_csv(tmp / "metrics.csv", index=False, float_format="%.6g")
        result.summary.to_csv(tmp / "summary.csv", index=False, float_format="%.6g")
        atomic_write_text(tmp / "summary.md", markdown_table(result.summary))
        shown = [
            np.concatenate(list(result.images[k]), axis=1) for k in ("target", *METHODS) if k in result.images
        ]
        if shown:
            write_png(tmp / "comparison.png", linear_to_srgb_uint8(np.concatenate(shown, axis=0)))
        write_png(tmp / "expression_transfer.png", linear_to_srgb_uint8(grid))
        overall = result.summary[result.summary["lighting"] == "all"].set_index("method")
        run.figures.update(
            {f"{m}_{k}": float(overall.loc[m, k]) for m in METHODS for k in ("mae", "mse", "psnr", "ssim")},
            samples=corpus.count,
        )
        for name in ("metrics.csv", "summary.csv", "summary.md", "comparison.png", "expression_transfer.png"):
            if (tmp / name).exists():
                run.add_output(name, tmp / name)
        run.write(tmp / MANIFEST_NAME)
    log.info("wrote %s:\n%s", args.out, markdown_table(result.summary))


if __name__ == "__main__":
    run_cli(main)
