"""Face-region relighting metrics and the Table 1 writer (URAvatar Sec. 4, Table 1).

Protocol (docs/evaluate.md): every method's renders first get one per-channel gain, the
least-squares gain on the face region over all evaluated images (linear radiance: the avatar's
light units are the phone capture's, a held-out capture has its own exposure, so only a global
colour scale is undefined — the scale-invariant protocol of inverse-rendering evaluations). The
metrics then compare sRGB-encoded values in [0, 1] (what the paper's images hold): MAE and MSE
over face-region pixels and channels, SSIM (Gaussian window 11, σ 1.5, ``uravatar.model.losses``)
of the two images with everything outside the face region set to 0, averaged over the region.
LPIPS needs network weights that cannot be downloaded here: its column reads "unavailable".
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from uravatar.io.color import linear_to_srgb
from uravatar.model.losses import ssim_map

# Table 1's rows: the pipeline-driven methods, the oracle-geometry ones (docs/evaluate.md), their
# manifest keys, and the pairs whose per-image differences are reported.
OURS, ZERO_SHOT, BASELINE = "Ours", "Ours (zero-shot prior, no finetune)", "FLARE-style baseline"
OURS_ORACLE, BASELINE_ORACLE = "Ours, oracle geometry", "FLARE-style baseline, oracle geometry"
FIGURE_KEYS = {
    OURS: "ours",
    ZERO_SHOT: "zero_shot",
    BASELINE: "baseline",
    OURS_ORACLE: "ours_oracle",
    BASELINE_ORACLE: "baseline_oracle",
}
PAIRS = (
    (OURS, BASELINE),
    (ZERO_SHOT, BASELINE),
    (OURS, ZERO_SHOT),
    (OURS_ORACLE, BASELINE_ORACLE),
    (OURS, OURS_ORACLE),
)

LPIPS_UNAVAILABLE = "unavailable"
METRICS = ("MAE", "MSE", "SSIM", "LPIPS")


def least_squares_gain(
    predictions: list[np.ndarray], targets: list[np.ndarray], masks: list[np.ndarray]
) -> np.ndarray:
    """[3] per-channel g minimising Σ (g p − t)² over the masked pixels of all images."""
    num, den = np.zeros(3), np.zeros(3)
    for p, t, m in zip(predictions, targets, masks):
        m = np.asarray(m, bool)
        p, t = np.asarray(p, np.float64)[m], np.asarray(t, np.float64)[m]
        num += (p * t).sum(0)
        den += (p * p).sum(0)
    return num / np.maximum(den, 1e-20)


def face_metrics(prediction: np.ndarray, target: np.ndarray, mask: np.ndarray) -> dict[str, float | str]:
    """MAE, MSE, SSIM on ``mask`` [H, W] of images [H, W, 3] already in the compared space
    ([0, 1] values), and LPIPS "unavailable"."""
    m = np.asarray(mask, bool)
    if not m.any():
        raise ValueError("the face region is empty")
    p, t = np.asarray(prediction, np.float64), np.asarray(target, np.float64)
    diff = p[m] - t[m]
    zero = ~m[..., None]
    pz, tz = torch.as_tensor(np.where(zero, 0.0, p))[None], torch.as_tensor(np.where(zero, 0.0, t))[None]
    ssim = ssim_map(pz, tz)[0].numpy()[m].mean()
    return {
        "MAE": float(np.abs(diff).mean()),
        "MSE": float((diff**2).mean()),
        "SSIM": float(ssim),
        "LPIPS": LPIPS_UNAVAILABLE,
    }


def to_compared(image_linear: np.ndarray, gain: np.ndarray | None = None) -> np.ndarray:
    """Linear radiance [H, W, 3] (× gain) → the compared space: sRGB-encoded, clipped to [0, 1]."""
    x = np.asarray(image_linear, np.float64) * (1.0 if gain is None else np.asarray(gain)[None, None])
    return np.asarray(linear_to_srgb(np.clip(x, 0.0, 1.0)), np.float64)


@dataclass
class MethodRenders:
    """One method's renders of every evaluated image (linear), in the order of ``keys``."""

    name: str
    renders: list[np.ndarray]


def evaluate_methods(
    methods: list[MethodRenders], targets: list[np.ndarray], masks: list[np.ndarray], keys: list[dict]
) -> tuple[pd.DataFrame, dict[str, list[float]]]:
    """Per-image metrics of every method (one row per image and method, ``keys`` columns first)
    and each method's gain."""
    rows, gains = [], {}
    for method in methods:
        gain = least_squares_gain(method.renders, targets, masks)
        gains[method.name] = [float(g) for g in gain]
        for render, target, mask, key in zip(method.renders, targets, masks, keys):
            rows.append(
                {
                    **key,
                    "method": method.name,
                    **face_metrics(to_compared(render, gain), to_compared(target), mask),
                    "face_pixels": int(np.asarray(mask, bool).sum()),
                }
            )
    return pd.DataFrame(rows), gains


def summary_table(per_image: pd.DataFrame, order: list[str]) -> pd.DataFrame:
    """Table 1: the mean of each metric over the images, one row per method in ``order``."""
    means = per_image.groupby("method")[["MAE", "MSE", "SSIM"]].mean()
    table = (
        means.loc[[m for m in order if m in means.index]].reset_index().rename(columns={"method": "Method"})
    )
    table["LPIPS"] = LPIPS_UNAVAILABLE
    table["images"] = [int((per_image["method"] == m).sum()) for m in table["Method"]]
    return table


def markdown_table(table: pd.DataFrame, caption: str) -> str:
    """The table in the paper's Table 1 shape (best of each numeric column in bold)."""
    best = {"MAE": table["MAE"].min(), "MSE": table["MSE"].min(), "SSIM": table["SSIM"].max()}
    lines = [caption, "", "| Method | MAE ↓ | MSE ↓ | SSIM ↑ | LPIPS ↓ |", "|---|---|---|---|---|"]
    for _, row in table.iterrows():
        cells = []
        for name, fmt in (("MAE", "{:.4f}"), ("MSE", "{:.4f}"), ("SSIM", "{:.4f}")):
            text = fmt.format(row[name])
            cells.append(f"**{text}**" if len(table) > 1 and row[name] == best[name] else text)
        lines.append(f"| {row['Method']} | " + " | ".join(cells) + f" | {row['LPIPS']} |")
    return "\n".join(lines) + "\n"


def relighting_warnings(differences: list, subject: str) -> list[str]:
    """Where the paired MAE intervals (``paired_differences``) say ours lost: to the FLARE-style
    baseline, or to the zero-shot prior through finetuning; each with the likely cause."""
    out = []
    for d in differences:
        if d.metric != "MAE" or d.verdict != "second":
            continue
        interval = f"MAE {d.mean:+.4f}, 95 % interval [{d.low:+.4f}, {d.high:+.4f}] over {d.pairs} images"
        if (d.first, d.second) == (OURS, BASELINE):
            out.append(
                f"{subject}: ours relights the held-out captures worse than the FLARE-style baseline ({interval}): "
                "the universal prior at this preset separates the scan's light from the albedo less well than a "
                "fitted texture does (look at comparison.png for a colour cast); a larger preset or a prior trained "
                "on a larger corpus"
            )
        elif (d.first, d.second) == (OURS, ZERO_SHOT):
            out.append(
                f"{subject}: finetuning made held-out relighting worse than the zero-shot prior ({interval}): the "
                "appearance decoders absorb the scan's light; fewer finetune steps or frozen appearance decoders "
                "(finetune.freeze)"
            )
    return out


def write_tables(per_image: pd.DataFrame, order: list[str], out: Path, caption: str) -> pd.DataFrame:
    """metrics.csv (per image and method), table.csv and table.md under ``out``."""
    out = Path(out)
    per_image.to_csv(out / "metrics.csv", index=False, float_format="%.6g")
    table = summary_table(per_image, order)
    table.to_csv(out / "table.csv", index=False, float_format="%.6g")
    (out / "table.md").write_text(markdown_table(table, caption))
    return table


__all__ = [
    "BASELINE",
    "BASELINE_ORACLE",
    "FIGURE_KEYS",
    "LPIPS_UNAVAILABLE",
    "OURS",
    "OURS_ORACLE",
    "PAIRS",
    "ZERO_SHOT",
    "METRICS",
    "MethodRenders",
    "evaluate_methods",
    "face_metrics",
    "least_squares_gain",
    "markdown_table",
    "relighting_warnings",
    "summary_table",
    "to_compared",
    "write_tables",
]
