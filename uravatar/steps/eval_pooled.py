"""Step eval_pooled: the Table 1 evaluation pooled over the synthetic subjects of one split.

    python -m uravatar.steps.eval_pooled --split test \
        --eval demo=results/subjects/demo/12_eval --eval other=results/subjects/other/12_eval \
        --out results/evaluation/test

One subject's 30-odd held-out images are a wide interval; the subjects of a split (the subject
sheet's ``split`` column: ``validation`` subjects are the ones settings are chosen on, ``test``
the ones nothing is chosen on) pool their per-image metrics (each eval's metrics.csv) into one
table with the same rows, the paired differences over every (subject, environment, view, frame)
image with their 95 % bootstrap intervals (``uravatar.evaluation.paired_differences``), and the
per-subject means beside them. Writes <out>/metrics.csv, <out>/table.csv, <out>/table.md,
<out>/differences.csv, <out>/subjects.csv and <out>/manifest.json; the folder appears
atomically.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from uravatar.evaluation import relighting as methods
from uravatar.evaluation.paired_differences import (
    compare_methods,
    differences_figures,
    differences_frame,
    differences_markdown,
)
from uravatar.evaluation.relighting import markdown_table, relighting_warnings, summary_table
from uravatar.io.atomic import atomic_directory, atomic_write_text
from uravatar.io.errors import StageInputError
from uravatar.io.manifest import MANIFEST_NAME, StageRun
from uravatar.steps._common import base_parser, run_cli, start

STAGE = "eval_pooled"
OUTPUTS = ("metrics.csv", "table.csv", "table.md", "differences.csv", "subjects.csv")
KEYS = ("subject", "environment", "view", "frame")


def _named(text: str) -> tuple[str, Path]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise ValueError(f"expected SUBJECT=PATH, got {text!r}")
    return name, Path(path)


def read_metrics(evaluations: list[tuple[str, Path]], split: str) -> pd.DataFrame:
    """Every subject's per-image metrics with a ``subject`` column."""
    frames = []
    for subject, folder in evaluations:
        path = folder / "metrics.csv"
        try:
            table = pd.read_csv(path)
        except (OSError, ValueError) as exc:
            raise StageInputError(
                STAGE, subject, f"{path} is missing or unreadable ({exc})", "rerun the evaluate step"
            ) from exc
        if "method" not in table or not {methods.OURS, methods.BASELINE} <= set(table["method"]):
            raise StageInputError(
                STAGE,
                subject,
                f"{path} has no {methods.OURS!r} and {methods.BASELINE!r} rows (an evaluation older than the full-pipeline protocol?)",
                "rerun the evaluate step",
            )
        frames.append(table.assign(subject=subject))
    if not frames:
        raise StageInputError(
            STAGE, split, "no evaluation to pool", "add synthetic subjects with held-out environments"
        )
    return pd.concat(frames, ignore_index=True)


def per_subject_means(per_image: pd.DataFrame) -> pd.DataFrame:
    """One row per subject and method: the mean metrics over its images."""
    grouped = per_image.groupby(["subject", "method"])
    return grouped[["MAE", "MSE", "SSIM"]].mean().join(grouped.size().rename("images")).reset_index()


def main(argv: list[str] | None = None) -> None:
    parser = base_parser(__doc__)
    parser.add_argument("--split", required=True, help="the split's name (validation or test)")
    parser.add_argument(
        "--eval",
        required=True,
        type=_named,
        action="append",
        help="SUBJECT=FOLDER of an evaluate output",
    )
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    log = start(args, STAGE)

    per_image = read_metrics(args.eval, args.split)
    pipeline = [
        m for m in (methods.BASELINE, methods.ZERO_SHOT, methods.OURS) if m in set(per_image["method"])
    ]
    oracle = [m for m in (methods.BASELINE_ORACLE, methods.OURS_ORACLE) if m in set(per_image["method"])]
    table = summary_table(per_image, pipeline + oracle)
    means = table.set_index("Method")
    mae_ratio = float(means.loc[methods.OURS, "MAE"] / means.loc[methods.BASELINE, "MAE"])
    differences = compare_methods(per_image, list(methods.PAIRS), ("MAE", "MSE", "SSIM"), KEYS)
    subjects = per_subject_means(per_image)
    subject_names = [name for name, _ in args.eval]
    caption = (
        f"Environment relighting pooled over the {args.split} split: {len(subject_names)} synthetic "
        f"subject{'' if len(subject_names) == 1 else 's'} "
        f"({', '.join(subject_names)}), {int((per_image['method'] == methods.OURS).sum())} held-out images; full "
        "pipeline (docs/evaluate.md)."
    )
    by_subject = subjects.pivot(index="subject", columns="method", values="MAE")
    ratio_lines = "\n".join(
        f"- {s}: MAE ours {row[methods.OURS]:.4f}, baseline {row[methods.BASELINE]:.4f}, ratio {row[methods.OURS] / row[methods.BASELINE]:.3f}"
        for s, row in by_subject.iterrows()
    )
    run = StageRun(stage=STAGE, subject=args.split, params={"split": args.split, "subjects": subject_names})
    for name, folder in args.eval:
        run.add_input(f"metrics_{name}", folder / "metrics.csv")
    with atomic_directory(args.out) as tmp:
        per_image.to_csv(tmp / "metrics.csv", index=False, float_format="%.6g")
        table.to_csv(tmp / "table.csv", index=False, float_format="%.6g")
        subjects.to_csv(tmp / "subjects.csv", index=False, float_format="%.6g")
        differences_frame(differences).to_csv(tmp / "differences.csv", index=False, float_format="%.6g")
        oracle_table = (
            "\n" + markdown_table(table[table["Method"].isin(oracle)], "Oracle geometry (not the pipeline).")
            if oracle
            else ""
        )
        atomic_write_text(
            tmp / "table.md",
            markdown_table(table[table["Method"].isin(pipeline)], caption)
            + f"\nMAE ratio ours / baseline: {mae_ratio:.3f}.\n\nPer subject:\n\n{ratio_lines}\n"
            + oracle_table
            + "\n"
            + differences_markdown(differences),
        )
        warnings = relighting_warnings(differences, f"the {args.split} split")
        for warning in warnings:
            log.warning(warning)
        run.figures.update(
            warnings=warnings,
            subjects=len(subject_names),
            images=int((per_image["method"] == methods.OURS).sum()),
            mae_ratio_ours_to_baseline=mae_ratio,
            ours_mae=float(means.loc[methods.OURS, "MAE"]),
            baseline_mae=float(means.loc[methods.BASELINE, "MAE"]),
        )
        run.figures.update(differences_figures(differences, methods.FIGURE_KEYS))
        for name in OUTPUTS:
            run.add_output(name, tmp / name)
        run.write(tmp / MANIFEST_NAME)
    log.info("wrote %s:\n%s", args.out, table.to_string(index=False))


if __name__ == "__main__":
    run_cli(main)
