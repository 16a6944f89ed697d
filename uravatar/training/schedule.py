"""How a training run proceeds, as pure functions of (settings, seed, step): the settings, the
samples of every step's batch and its learning rate (``uravatar.training.loop`` runs them)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from uravatar.io.atomic import to_jsonable
from uravatar.training.curves import DEFAULT_EMA_ALPHA


@dataclass(frozen=True)
class TrainSettings:
    """How to train; every field but those in ``checkpoints.RESUMABLE_FIELDS`` must match to resume.

    Fields:
        steps: required. Optimiser steps in all; a rerun with more steps continues a checkpoint.
        batch_size: required. GLOBAL batch (samples per step over all processes); must be
            divisible by the number of processes.
        lr: required. Adam learning rate after warm-up.
        checkpoint_every: required. Steps between checkpoints (and loss.csv / loss.png /
            figure refreshes); a crash loses at most this many steps.
        betas: (0.9, 0.999). Adam's moment decay rates (PyTorch's defaults).
        seed: 0. Seeds the model initialisation and the batch sampling.
        grad_clip: None. Clip the global gradient norm to this value; None = no clipping.
        lr_warmup_steps: 0. Linear warm-up: step s uses lr · min(1, s / lr_warmup_steps).
        lr_decay_steps: 0 (off). Cosine decay from lr to lr · lr_final_fraction over this many
            steps, then constant; a horizon of its own, so a longer run continues at the final lr.
        lr_final_fraction: 0.1.
        threads: None. torch threads per process; None = CPU count // processes (at least 1),
            so co-located ranks do not oversubscribe the cores.
        find_unused_parameters: False. Passed to DDP; needed only when some trainable
            parameters get no gradient in a step (DDP otherwise fails on the next step).
        ema_alpha: 0.05. EMA weight of the smoothed loss (loss.png, smoothed_final_loss).
    """

    steps: int
    batch_size: int
    lr: float
    checkpoint_every: int
    betas: tuple[float, float] = (0.9, 0.999)
    seed: int = 0
    grad_clip: float | None = None
    lr_warmup_steps: int = 0
    lr_decay_steps: int = 0
    lr_final_fraction: float = 0.1
    threads: int | None = None
    find_unused_parameters: bool = False
    ema_alpha: float = DEFAULT_EMA_ALPHA

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "checkpoint_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"TrainSettings.{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0.0:
            raise ValueError(f"TrainSettings.lr must be > 0, got {self.lr}")
        if self.lr_warmup_steps < 0:
            raise ValueError(f"TrainSettings.lr_warmup_steps must be >= 0, got {self.lr_warmup_steps}")
        if self.grad_clip is not None and not self.grad_clip > 0.0:
            raise ValueError(f"TrainSettings.grad_clip must be > 0 or None, got {self.grad_clip}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"TrainSettings.threads must be >= 1 or None, got {self.threads}")
        if len(self.betas) != 2:
            raise ValueError(f"TrainSettings.betas must be two numbers, got {self.betas}")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types (betas as a list), as stored in the checkpoint."""
        return to_jsonable(asdict(self))


def batch_indices(seed: int, step: int, batch_size: int, num_samples: int) -> np.ndarray:
    """Global batch of step ``step`` (1-based): int64 [batch_size] from ``default_rng([seed, step])``.

    Without replacement when the pool holds enough samples, with replacement otherwise.
    """
    rng = np.random.default_rng([seed, step])
    return rng.choice(num_samples, size=batch_size, replace=batch_size > num_samples).astype(np.int64)


def rank_indices(
    seed: int, step: int, batch_size: int, num_samples: int, rank: int, world_size: int
) -> np.ndarray:
    """This rank's share of the global batch: ``batch_indices(...)[rank::world_size]``."""
    return batch_indices(seed, step, batch_size, num_samples)[rank::world_size]


def learning_rate(settings: TrainSettings, step: int) -> float:
    """Learning rate of step ``step`` (1-based): linear warm-up, then constant or cosine-decayed."""
    lr = settings.lr
    if settings.lr_decay_steps > 0:
        progress = min(1.0, (step - 1) / settings.lr_decay_steps)
        lr *= settings.lr_final_fraction + (1.0 - settings.lr_final_fraction) * 0.5 * (
            1.0 + math.cos(math.pi * progress)
        )
    if settings.lr_warmup_steps > 0:
        lr *= min(1.0, step / settings.lr_warmup_steps)
    return lr
