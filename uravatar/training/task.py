"""What a trainer gives the training loop (``uravatar.training.loop.train``) and what it gets back."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn


class TrainTask(ABC):
    """What :func:`uravatar.training.loop.train` needs from a trainer.

    ``num_samples`` (int) is the size of the sample pool; a step draws sample indices from
    ``range(num_samples)``. ``batch`` and ``loss`` must be deterministic given their inputs and
    the torch RNG (which the loop seeds and checkpoints) for a resumed run to match an
    uninterrupted one.
    """

    num_samples: int

    @abstractmethod
    def build_model(self) -> nn.Module:
        """A freshly initialised model (the loop seeds torch first, so every rank agrees)."""

    @abstractmethod
    def batch(self, indices: np.ndarray, device: torch.device) -> Any:
        """Load the samples ``indices`` (int64 [b], this rank's share) onto ``device``."""

    @abstractmethod
    def loss(self, model: nn.Module, batch: Any) -> tuple[torch.Tensor, dict[str, float]]:
        """(scalar loss averaged over the batch's samples, {term name: float}).

        Under DDP ``model`` is the DistributedDataParallel wrapper: run the forward pass by
        calling ``model(...)``, since gradients are only averaged over ranks for a forward that
        goes through the wrapper. Reach the module itself with :func:`unwrap_model`. Term names
        must be the same on every rank and must not be step, loss, lr or seconds.
        """

    def begin_step(self, step: int) -> None:
        """Optional: called with the step number before its ``batch``; randomness a task draws
        per sample from (seed, step, sample index) instead of the process's stream is then the
        same however many processes share the batch."""

    def figures(self, model: nn.Module, out_dir: Path, step: int) -> None:
        """Optional: write figures of the (unwrapped) model; called on the main rank at every
        checkpoint, under ``torch.no_grad()`` and with the training RNG stream set aside."""

    def parameter_groups(self, model: nn.Module) -> list[dict[str, Any]]:
        """Optional: Adam parameter groups of the model's trainable parameters, each a dict with
        ``params`` and an optional ``lr_scale`` (the group's learning rate is the schedule's times
        it). Default: one group of every parameter that requires grad."""
        return [{"params": [p for p in model.parameters() if p.requires_grad]}]


@dataclass
class TrainResult:
    """What a run returns (on every rank).

    Fields:
        steps: steps done in all (including those before a resume).
        final_loss: the last step's loss (mean over ranks).
        smoothed_final_loss: the last value of the loss EMA (settings.ema_alpha).
        history: one row per step: step, loss, the loss terms, lr, seconds (cumulative wall
            time over every segment of the run).
        resumed_from: the checkpoint step this run continued from; None for a fresh start.
        model: the trained module, unwrapped from DDP, on the CPU.
    """

    steps: int
    final_loss: float
    smoothed_final_loss: float
    history: list[dict[str, float]] = field(repr=False)
    resumed_from: int | None
    model: nn.Module = field(repr=False)

    def figures(self) -> dict:
        """The run's headline figures for a stage manifest."""
        return {
            "steps": self.steps,
            "final_loss": self.final_loss,
            "smoothed_final_loss": self.smoothed_final_loss,
            "resumed_from": self.resumed_from,
        }
