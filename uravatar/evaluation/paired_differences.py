"""Paired differences between two methods with bootstrap confidence intervals.

Table 1 style means hide how sure a comparison is: twelve images of one subject can put a method
ahead by chance. Both methods are measured on the same images, so the figure that answers "is A
better than B" is the mean of the per-image differences A − B, with a percentile bootstrap
interval over images (resampling images with replacement; seeded, so a rerun writes the same
table). An interval that excludes zero is a difference the images support; one that straddles
zero is not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

# Which way is better for each metric the evaluations write.
LOWER_IS_BETTER = {"MAE": True, "MSE": True, "L1": True, "SSIM": False, "PSNR": False}


@dataclass(frozen=True)
class BootstrapSettings:
    """Fields: resamples 2000; level 0.95 (two-sided percentile interval); seed 0."""

    resamples: int = 2000
    level: float = 0.95
    seed: int = 0


@dataclass(frozen=True)
class PairedDifference:
    """Mean of the per-image differences ``first`` − ``second`` of one metric and its interval."""

    first: str
    second: str
    metric: str
    mean: float
    low: float
    high: float
    pairs: int

    @property
    def excludes_zero(self) -> bool:
        return self.low > 0.0 or self.high < 0.0

    @property
    def verdict(self) -> str:
        """Which method the interval favours: "first", "second" or "neither"."""
        if not self.excludes_zero:
            return "neither"
        first_lower = self.high < 0.0
        return "first" if first_lower == LOWER_IS_BETTER[self.metric] else "second"


def bootstrap_mean_interval(
    values: np.ndarray, settings: BootstrapSettings = BootstrapSettings()
) -> tuple[float, float, float]:
    """(mean, low, high) of ``values`` [N]: the percentile bootstrap interval of the mean."""
    values = np.asarray(values, np.float64)
    if values.size == 0:
        raise ValueError("no paired images to compare")
    rng = np.random.default_rng(settings.seed)
    means = values[rng.integers(0, values.size, size=(settings.resamples, values.size))].mean(axis=1)
    tail = (1.0 - settings.level) / 2.0 * 100.0
    low, high = np.percentile(means, [tail, 100.0 - tail])
    return float(values.mean()), float(low), float(high)


def paired_differences(
    per_image: pd.DataFrame,
    first: str,
    second: str,
    metrics: tuple[str, ...],
    keys: tuple[str, ...],
    settings: BootstrapSettings = BootstrapSettings(),
) -> list[PairedDifference]:
    """``first`` − ``second`` per metric over the images both have (rows of ``per_image``, one per
    image and method, matched on the ``keys`` columns)."""
    a = per_image[per_image["method"] == first].set_index(list(keys))
    b = per_image[per_image["method"] == second].set_index(list(keys))
    common = a.index.intersection(b.index)
    out = []
    for metric in metrics:
        diff = a.loc[common, metric].to_numpy(np.float64) - b.loc[common, metric].to_numpy(np.float64)
        mean, low, high = bootstrap_mean_interval(diff, settings)
        out.append(PairedDifference(first, second, metric, mean, low, high, int(len(common))))
    return out


def compare_methods(
    per_image: pd.DataFrame,
    pairs: list[tuple[str, str]],
    metrics: tuple[str, ...],
    keys: tuple[str, ...],
    settings: BootstrapSettings = BootstrapSettings(),
) -> list[PairedDifference]:
    """``paired_differences`` of every (first, second) pair whose methods both have rows."""
    present = set(per_image["method"])
    return [
        d
        for first, second in pairs
        if first in present and second in present
        for d in paired_differences(per_image, first, second, metrics, keys, settings)
    ]


def differences_frame(differences: list[PairedDifference]) -> pd.DataFrame:
    return pd.DataFrame(
        [
            {
                "first": d.first,
                "second": d.second,
                "metric": d.metric,
                "mean_difference": d.mean,
                "ci_low": d.low,
                "ci_high": d.high,
                "pairs": d.pairs,
                "favours": {"first": d.first, "second": d.second, "neither": "neither"}[d.verdict],
            }
            for d in differences
        ]
    )


def differences_figures(differences: list[PairedDifference], keys: dict[str, str]) -> dict[str, dict]:
    """Manifest figures ``<first>_minus_<second>_<metric>`` (method names through ``keys``):
    mean, 95 % interval and the method it favours."""
    return {
        f"{keys[d.first]}_minus_{keys[d.second]}_{d.metric.lower()}": {
            "mean": d.mean,
            "ci95": [d.low, d.high],
            "favours": d.verdict,
        }
        for d in differences
    }


def differences_markdown(
    differences: list[PairedDifference], settings: BootstrapSettings = BootstrapSettings()
) -> str:
    """One row per comparison: each metric's mean difference and interval, and which method it favours."""
    level = f"{settings.level * 100:.0f} %"
    lines = [
        f'Paired per-image differences (first − second), mean [{level} bootstrap interval over images, {settings.resamples} resamples]; "favours" names the better method where the interval excludes zero.',
        "",
        "| first − second | metric | difference | interval | pairs | favours |",
        "|---|---|---:|---|---:|---|",
    ]
    for d in differences:
        favoured = {"first": d.first, "second": d.second, "neither": "neither (interval spans 0)"}[d.verdict]
        lines.append(
            f"| {d.first} − {d.second} | {d.metric} | {d.mean:+.4f} | [{d.low:+.4f}, {d.high:+.4f}] | {d.pairs} | {favoured} |"
        )
    return "\n".join(lines) + "\n"


__all__ = [
    "BootstrapSettings",
    "LOWER_IS_BETTER",
    "PairedDifference",
    "bootstrap_mean_interval",
    "compare_methods",
    "differences_figures",
    "differences_frame",
    "differences_markdown",
    "paired_differences",
]
