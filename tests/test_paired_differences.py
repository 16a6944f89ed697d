"""Paired per-image differences and their bootstrap intervals (uravatar.evaluation.paired_differences)."""

import numpy as np
import pandas as pd
import pytest

from uravatar.evaluation.paired_differences import (
    BootstrapSettings,
    bootstrap_mean_interval,
    compare_methods,
    differences_frame,
    differences_markdown,
    paired_differences,
)


def _per_image(first: np.ndarray, second: np.ndarray, metric: str = "MAE") -> pd.DataFrame:
    rows = [{"frame": k, "method": "A", metric: v} for k, v in enumerate(first)]
    rows += [
        {"frame": k, "method": "B", metric: v} for k, v in reversed(list(enumerate(second)))
    ]  # another order: pairing is by key
    return pd.DataFrame(rows)


def test_the_interval_brackets_the_mean_and_narrows_with_more_images():
    rng = np.random.default_rng(3)
    few, many = rng.normal(0.1, 1.0, 10), rng.normal(0.1, 1.0, 1000)
    mean, low, high = bootstrap_mean_interval(few)
    assert low < mean < high and mean == pytest.approx(few.mean())
    _, low_many, high_many = bootstrap_mean_interval(many)
    assert high_many - low_many < (high - low) / 4
    # the standard error of the mean is 1/sqrt(1000): a 95 % interval about 4 of them wide
    assert 0.09 < high_many - low_many < 0.16


def test_a_consistent_improvement_excludes_zero_and_names_the_better_method():
    rng = np.random.default_rng(0)
    b = rng.uniform(0.04, 0.08, 30)
    a = b - 0.01 + rng.normal(0, 0.002, 30)  # A has the lower error on every image
    (d,) = paired_differences(_per_image(a, b), "A", "B", ("MAE",), ("frame",))
    assert d.pairs == 30 and d.mean == pytest.approx(-0.01, abs=0.002)
    assert d.high < 0 and d.excludes_zero and d.verdict == "first"
    (s,) = paired_differences(_per_image(a, b, "SSIM"), "A", "B", ("SSIM",), ("frame",))
    assert s.verdict == "second"  # higher SSIM is better: B leads


def test_noise_around_zero_favours_neither_and_the_table_says_so():
    rng = np.random.default_rng(1)
    b = rng.uniform(20, 30, 20)
    a = b + rng.normal(0, 1.0, 20) - 0.05
    differences = compare_methods(
        _per_image(a, b, "PSNR"), [("A", "B"), ("A", "missing")], ("PSNR",), ("frame",)
    )
    assert len(differences) == 1 and differences[0].verdict == "neither"
    assert "neither (interval spans 0)" in differences_markdown(differences)
    assert differences_frame(differences)["favours"].tolist() == ["neither"]


def test_the_interval_is_reproducible_and_needs_images():
    values = np.random.default_rng(2).normal(size=12)
    assert bootstrap_mean_interval(values, BootstrapSettings(seed=5)) == bootstrap_mean_interval(
        values, BootstrapSettings(seed=5)
    )
    with pytest.raises(ValueError, match="no paired images"):
        bootstrap_mean_interval(np.array([]))
