"""Loss curves of a training run: the CSV and PNG a person checks, and the tests' criteria.

A mini-batch loss is noisy, so "the loss falls" is judged on a smoothed curve: either the
exponential moving average (:func:`smoothed`, what ``loss.png`` draws) or the means of
consecutive blocks of steps (:func:`block_means`, what :func:`is_monotone_decreasing` checks).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from uravatar.io.atomic import atomic_path, atomic_write_text

DEFAULT_EMA_ALPHA = 0.05  # weight of the newest value; ~20-step memory
LEADING_COLUMNS = ("step", "loss")
TRAILING_COLUMNS = ("lr", "seconds")
FIGURE_SIZE = (8.0, 6.0)
FIGURE_DPI = 100
RAW_ALPHA = 0.35  # the raw curve is drawn faint so the smoothed one reads on top


def smoothed(values: Sequence[float] | np.ndarray, alpha: float = DEFAULT_EMA_ALPHA) -> np.ndarray:
    """Exponential moving average: s_0 = v_0, s_t = (1 − alpha) s_{t−1} + alpha v_t.

    ``alpha`` in (0, 1] is the weight of the newest value (pandas' ``ewm(alpha=...,
    adjust=False)``); 1 returns the values unchanged. Returns float64 [T].
    """
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"EMA alpha must be in (0, 1], got {alpha}")
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    out = np.empty_like(v)
    acc = v[0] if v.size else 0.0
    for t, value in enumerate(v):
        acc = (1.0 - alpha) * acc + alpha * value
        out[t] = acc
    return out


def block_means(values: Sequence[float] | np.ndarray, window: int) -> np.ndarray:
    """Means of consecutive, non-overlapping blocks of ``window`` values [T // window].

    A last, incomplete block is dropped so every mean averages the same number of steps.
    """
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    blocks = v.size // window
    return v[: blocks * window].reshape(blocks, window).mean(axis=1)


def is_monotone_decreasing(values: Sequence[float] | np.ndarray, window: int) -> bool:
    """True when the block means (see :func:`block_means`) strictly decrease.

    Needs at least two complete blocks (``ValueError`` otherwise: one block proves nothing).
    """
    means = block_means(values, window)
    if means.size < 2:
        raise ValueError(f"{len(values)} values give {means.size} block(s) of {window}; need at least 2")
    return bool(np.all(np.diff(means) < 0.0))


def loss_columns(rows: Iterable[Mapping[str, float]]) -> list[str]:
    """CSV column order: step, loss, the loss terms (sorted), lr, seconds."""
    fixed = set(LEADING_COLUMNS) | set(TRAILING_COLUMNS)
    terms = sorted({key for row in rows for key in row if key not in fixed})
    return [*LEADING_COLUMNS, *terms, *TRAILING_COLUMNS]


def write_loss_csv(path: str | Path, rows: Sequence[Mapping[str, float]]) -> Path:
    """Write one row per step atomically; floats as ``repr`` so they read back bit-exact."""
    columns = loss_columns(rows)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow(["" if row.get(c) is None else repr(row[c]) for c in columns])
    return atomic_write_text(path, buffer.getvalue())


def read_loss_csv(path: str | Path) -> list[dict[str, float]]:
    """Rows of a ``loss.csv``: step as int, the rest as float (empty cells omitted)."""
    rows = []
    with open(path, encoding="utf-8", newline="") as handle:
        for record in csv.DictReader(handle):
            row: dict[str, float] = {}
            for key, text in record.items():
                if text == "":
                    continue
                row[key] = int(text) if key == "step" else float(text)
            rows.append(row)
    return rows


def _log_scale_if_positive(ax, values: np.ndarray) -> None:
    # a log axis hides zero and negative values; keep linear rather than draw a partial curve
    finite = values[np.isfinite(values)]
    if finite.size and np.all(finite > 0.0):
        ax.set_yscale("log")


def plot_loss(
    path: str | Path, rows: Sequence[Mapping[str, float]], alpha: float = DEFAULT_EMA_ALPHA
) -> Path:
    """``loss.png``: the raw loss and its EMA (top), each term's EMA (bottom); log y.

    Written atomically with matplotlib's Agg backend, so it works without a display.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    steps = np.asarray([row["step"] for row in rows], dtype=np.float64)
    loss = np.asarray([row["loss"] for row in rows], dtype=np.float64)
    terms = [c for c in loss_columns(rows) if c not in LEADING_COLUMNS + TRAILING_COLUMNS]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=FIGURE_SIZE, dpi=FIGURE_DPI, sharex=True)
    try:
        if loss.size:
            top.plot(steps, loss, color="tab:blue", linewidth=0.8, alpha=RAW_ALPHA, label="loss")
            top.plot(
                steps, smoothed(loss, alpha), color="tab:blue", linewidth=2.0, label=f"EMA (alpha={alpha:g})"
            )
            _log_scale_if_positive(top, loss)
            top.set_title(f"training loss, {len(rows)} steps, last EMA {smoothed(loss, alpha)[-1]:.4g}")
        top.set_ylabel("loss")
        top.legend(loc="upper right")
        top.grid(True, which="both", alpha=0.3)
        all_terms = []
        for name in terms:
            pairs = [
                (row["step"], row[name])
                for row in rows
                if name in row and row[name] is not None and math.isfinite(row[name])
            ]
            if not pairs:
                continue
            x, y = np.asarray(pairs, dtype=np.float64).T
            bottom.plot(x, smoothed(y, alpha), linewidth=1.2, label=name)
            all_terms.append(y)
        if all_terms:
            _log_scale_if_positive(bottom, np.concatenate(all_terms))
            bottom.legend(loc="upper right", fontsize="small", ncol=2)
        bottom.set_ylabel("terms (EMA)")
        bottom.set_xlabel("step")
        bottom.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        with atomic_path(path) as tmp:
            fig.savefig(tmp)
    finally:
        plt.close(fig)
    return path
