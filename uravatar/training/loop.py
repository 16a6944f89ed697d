"""A generic, resumable, data-parallel training loop (Adam on a pool of samples).

What a task supplies is small (:class:`TrainTask`): the model, how to load the samples of a
batch, and the loss. The loop owns everything that must be right once for every trainer:

* Sampling is a pure function of (seed, step) (:func:`batch_indices`), so the trajectory does
  not depend on where a run was interrupted or how many processes share the batch.
* With torchrun (WORLD_SIZE > 1) the model is wrapped in DistributedDataParallel; each rank
  averages its loss over its own share of the global batch and DDP averages the gradients, so
  W processes × B/W samples take the same step as 1 process × B (up to float rounding).
* ``out_dir/checkpoint.pt`` (model, Adam state, history, settings, every rank's torch RNG state)
  is written atomically every ``checkpoint_every`` steps; a rerun with the same settings
  continues from it and ends with bit-identical weights on the CPU.
* ``out_dir/model.pt`` (a plain state dict) is written last, so its presence means "done".
"""

from __future__ import annotations

import logging
import math
import os
import time
from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from uravatar.io.atomic import atomic_path, to_jsonable
from uravatar.thread_cap import capped_threads
from uravatar.training.curves import (
    DEFAULT_EMA_ALPHA,
    LEADING_COLUMNS,
    TRAILING_COLUMNS,
    plot_loss,
    smoothed,
    write_loss_csv,
)
from uravatar.training.distributed import (
    DistributedContext,
    all_gather_objects,
    all_reduce_mean,
    barrier,
    distributed_context,
)

logger = logging.getLogger("training")

CHECKPOINT_NAME = "checkpoint.pt"
MODEL_NAME = "model.pt"
LOSS_CSV_NAME = "loss.csv"
LOSS_PNG_NAME = "loss.png"
CHECKPOINT_FORMAT = 1
CHECKPOINT_KEYS = (
    "format",
    "model",
    "optimizer",
    "step",
    "history",
    "settings",
    "rng",
    "seconds",
    "num_samples",
    "signature",
    "world_size",
)
# Settings a resumed run may change: they do not alter the trajectory (steps only extends it).
RESUMABLE_FIELDS = ("steps", "checkpoint_every", "threads", "find_unused_parameters", "ema_alpha")
PROGRESS_MININTERVAL_S = 5.0


@dataclass(frozen=True)
class TrainSettings:
    """How to train; every field but those in ``RESUMABLE_FIELDS`` must match to resume.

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


class TrainTask(ABC):
    """What :func:`train` needs from a trainer.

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


class CheckpointError(RuntimeError):
    """A checkpoint that exists but cannot be used; the message names the file to delete."""


# --------------------------------------------------------------------------- pure helpers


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


def unwrap_model(model: nn.Module) -> nn.Module:
    """The module inside a DistributedDataParallel wrapper (or ``model`` itself)."""
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


def _stream_seed(seed: int, rank: int, step: int) -> int:
    # after initialisation every rank draws its own noise (dropout, reparameterisation)
    return int(np.random.SeedSequence([seed, rank, step]).generate_state(1, dtype=np.uint64)[0] >> 1)


def _threads_per_process(settings: TrainSettings, world_size: int) -> int:
    if settings.threads is not None:
        return capped_threads(settings.threads)
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return capped_threads(max(1, cpus // world_size))


def _check_world(settings: TrainSettings, context: DistributedContext) -> None:
    if settings.batch_size % context.world_size != 0:
        raise ValueError(
            f"global batch_size {settings.batch_size} is not divisible by the {context.world_size} processes; "
            f"pick a multiple of {context.world_size} so every rank gets the same number of samples"
        )


# --------------------------------------------------------------------------- checkpoints


def _rng_state(context: DistributedContext) -> dict[str, Any]:
    cuda = torch.cuda.get_rng_state(context.device) if context.device.type == "cuda" else None
    return {"cpu": torch.get_rng_state(), "cuda": cuda}


def _restore_rng(
    states: list[dict[str, Any]], settings: TrainSettings, step: int, context: DistributedContext
) -> None:
    if len(states) != context.world_size:
        # the batches are still the same; only per-rank noise (if the task draws any) differs
        logger.warning(
            "checkpoint holds RNG states of %d process(es), this run has %d: reseeding",
            len(states),
            context.world_size,
        )
        torch.manual_seed(_stream_seed(settings.seed, context.rank, step))
        return
    state = states[context.rank]
    torch.set_rng_state(state["cpu"])
    if state["cuda"] is not None and context.device.type == "cuda":
        torch.cuda.set_rng_state(state["cuda"], context.device)


def _comparable(settings: dict[str, Any]) -> dict[str, Any]:
    return {key: value for key, value in settings.items() if key not in RESUMABLE_FIELDS}


def _read_checkpoint(path: Path) -> dict[str, Any]:
    delete_hint = f"Delete {path} to train from scratch (the run's other outputs are rewritten)."
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CheckpointError(
            f"cannot read training checkpoint {path} ({type(exc).__name__}: {exc}). {delete_hint}"
        ) from exc
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{path} is not a format-{CHECKPOINT_FORMAT} training checkpoint. {delete_hint}"
        )
    missing = [key for key in CHECKPOINT_KEYS if key not in payload]
    if missing:
        raise CheckpointError(f"training checkpoint {path} lacks {missing}. {delete_hint}")
    return payload


def _resumable_checkpoint(
    path: Path, settings: TrainSettings, num_samples: int, signature: Any
) -> dict[str, Any] | None:
    """The checkpoint to continue from, or None (none there, or one of another configuration)."""
    if not path.exists():
        return None
    payload = _read_checkpoint(path)
    mine = {"settings": _comparable(settings.to_dict()), "num_samples": num_samples, "signature": signature}
    theirs = {
        "settings": _comparable(payload["settings"]),
        "num_samples": payload["num_samples"],
        "signature": payload["signature"],
    }
    if mine != theirs:
        differ = sorted(
            [
                f"settings.{k}"
                for k in set(mine["settings"]) | set(theirs["settings"])
                if mine["settings"].get(k) != theirs["settings"].get(k)
            ]
            + [k for k in ("num_samples", "signature") if mine[k] != theirs[k]]
        )
        # a changed configuration asks for a new run; its first checkpoint replaces this one
        logger.warning(
            "checkpoint %s is of another configuration (%s differ): starting from scratch",
            path,
            ", ".join(differ),
        )
        return None
    if payload["step"] > settings.steps:
        raise CheckpointError(
            f"training checkpoint {path} is at step {payload['step']}, past the {settings.steps} steps asked for. "
            f"Ask for at least {payload['step']} steps, or delete {path} to train {settings.steps} steps from scratch."
        )
    return payload


def _cpu_state_dict(module: nn.Module) -> dict[str, torch.Tensor]:
    return {key: value.detach().cpu() for key, value in module.state_dict().items()}


@dataclass
class _Run:
    """The mutable state of one call to :func:`train`."""

    task: Any
    settings: TrainSettings
    out_dir: Path
    context: DistributedContext
    module: nn.Module
    optimizer: torch.optim.Optimizer
    num_samples: int
    signature: Any
    history: list[dict[str, float]]
    seconds_before: float
    started: float

    def seconds(self) -> float:
        return self.seconds_before + (time.perf_counter() - self.started)

    def save_checkpoint(self, step: int) -> None:
        """Checkpoint, loss.csv, loss.png, task figures (main rank); every rank must call it."""
        rng = all_gather_objects(_rng_state(self.context), self.context)
        if self.context.is_main:
            payload = {
                "format": CHECKPOINT_FORMAT,
                "model": _cpu_state_dict(self.module),
                "optimizer": self.optimizer.state_dict(),
                "step": step,
                "history": self.history,
                "settings": self.settings.to_dict(),
                "rng": rng,
                "seconds": self.seconds(),
                "num_samples": self.num_samples,
                "signature": self.signature,
                "world_size": self.context.world_size,
            }
            with atomic_path(self.out_dir / CHECKPOINT_NAME) as tmp:
                torch.save(payload, tmp)
            write_loss_csv(self.out_dir / LOSS_CSV_NAME, self.history)
            plot_loss(self.out_dir / LOSS_PNG_NAME, self.history, self.settings.ema_alpha)
            self._figures(step)
            logger.info("step %d: checkpoint %s", step, self.out_dir / CHECKPOINT_NAME)
        barrier(self.context)

    def _figures(self, step: int) -> None:
        figures = getattr(self.task, "figures", None)
        if figures is None:
            return
        training = self.module.training
        devices = [self.context.device] if self.context.device.type == "cuda" else []
        # figures run on the main rank only: drawing from the training stream there would make
        # the ranks' noise, and a resumed run's, differ from an uninterrupted one
        with torch.random.fork_rng(devices=devices), torch.no_grad():
            figures(self.module, self.out_dir, step)
        self.module.train(training)


def _logged_values(
    loss: torch.Tensor, terms: dict[str, float], context: DistributedContext
) -> tuple[float, dict[str, float]]:
    """The step's loss and terms averaged over ranks (one all-reduce)."""
    names = sorted(terms)
    clash = set(names) & (set(LEADING_COLUMNS) | set(TRAILING_COLUMNS))
    if clash:
        raise ValueError(f"loss term names {sorted(clash)} clash with loss.csv's own columns")
    values = torch.tensor(
        [float(loss.detach()), *(float(terms[n]) for n in names)], dtype=torch.float64, device=context.device
    )
    values = all_reduce_mean(values, context).cpu().tolist()
    return values[0], dict(zip(names, values[1:]))


# --------------------------------------------------------------------------- the loop


def train(
    task: TrainTask,
    settings: TrainSettings,
    out_dir: str | Path,
    *,
    context: DistributedContext | None = None,
    signature: Any = None,
) -> TrainResult:
    """Train ``task``'s model with Adam for ``settings.steps`` steps; resume if a checkpoint allows.

    Args:
        task: the model, data and loss (:class:`TrainTask`, or any object with the same members).
        settings: :class:`TrainSettings`.
        out_dir: folder for checkpoint.pt, loss.csv, loss.png, the task's figures and, last,
            model.pt (a plain state dict of CPU tensors). Written by the main rank only; every
            rank must see the same folder (it reads checkpoint.pt to resume).
        context: this process's place in the run; default :func:`distributed_context` (reads
            torchrun's environment, joins the process group).
        signature: optional JSON-able description of what is trained (model configuration,
            data digests); a checkpoint is resumed only when it was written with an equal one,
            as with the settings and ``task.num_samples``.

    Returns :class:`TrainResult` on every rank. Raises :class:`CheckpointError` when
    ``out_dir/checkpoint.pt`` exists but is unreadable (the message says what to delete),
    ``ValueError`` when the batch does not split evenly over the processes, and
    ``FloatingPointError`` when a step's loss is not finite (before that step's update, so the
    last checkpoint is still good).
    """
    out_dir = Path(out_dir)
    context = distributed_context() if context is None else context
    _check_world(settings, context)
    num_samples = int(task.num_samples)
    if num_samples < 1:
        raise ValueError(f"task.num_samples must be >= 1, got {num_samples}")
    signature = to_jsonable(signature)
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(_threads_per_process(settings, context.world_size))
    try:
        return _train(task, settings, out_dir, context, num_samples, signature)
    finally:
        torch.set_num_threads(previous_threads)


def _parameter_groups(task: Any, module: nn.Module) -> list[dict[str, Any]]:
    if hasattr(task, "parameter_groups"):
        return [dict(group, params=list(group["params"])) for group in task.parameter_groups(module)]
    return TrainTask.parameter_groups(task, module)


def _train(
    task: Any,
    settings: TrainSettings,
    out_dir: Path,
    context: DistributedContext,
    num_samples: int,
    signature: Any,
) -> TrainResult:
    checkpoint_path = out_dir / CHECKPOINT_NAME
    state = _resumable_checkpoint(checkpoint_path, settings, num_samples, signature)
    # every rank builds identical initial weights (DDP broadcasts rank 0's as well)
    torch.manual_seed(settings.seed)
    module = task.build_model().to(context.device)
    module.train()
    groups = [
        dict(group, lr_scale=float(group.get("lr_scale", 1.0)))
        for group in _parameter_groups(task, module)
        if group["params"]
    ]
    parameters = [p for group in groups for p in group["params"]]
    if not parameters:
        raise ValueError("the task's model has no parameters that require grad")
    optimizer = torch.optim.Adam(groups, lr=settings.lr, betas=tuple(settings.betas))
    resumed_from = None if state is None else int(state["step"])
    if state is None:
        start, history, seconds_before = 0, [], 0.0
        torch.manual_seed(_stream_seed(settings.seed, context.rank, 0))
    else:
        try:
            module.load_state_dict(state["model"])
            optimizer.load_state_dict(state["optimizer"])
            for group, wanted in zip(optimizer.param_groups, groups):
                group["lr_scale"] = wanted["lr_scale"]  # this run's scales, whatever the checkpoint held
        except (RuntimeError, ValueError, KeyError) as exc:
            raise CheckpointError(
                f"training checkpoint {checkpoint_path} does not fit this task's model ({exc}). "
                f"Delete {checkpoint_path} to train from scratch."
            ) from exc
        start, history, seconds_before = int(state["step"]), list(state["history"]), float(state["seconds"])
        _restore_rng(state["rng"], settings, start, context)
    del state
    model: nn.Module = module
    if context.is_distributed:
        device_ids = [context.device.index] if context.device.type == "cuda" else None
        model = nn.parallel.DistributedDataParallel(
            module, device_ids=device_ids, find_unused_parameters=settings.find_unused_parameters
        )
    # nobody writes checkpoint.pt before every rank has read it
    barrier(context)
    run = _Run(
        task,
        settings,
        out_dir,
        context,
        module,
        optimizer,
        num_samples,
        signature,
        history,
        seconds_before,
        time.perf_counter(),
    )
    if context.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        how = "from scratch" if resumed_from is None else f"resuming from step {start}"
        logger.info(
            "training %d steps %s: %d process(es) on %s, global batch %d of %d samples, %d torch threads each",
            settings.steps,
            how,
            context.world_size,
            context.device,
            settings.batch_size,
            num_samples,
            torch.get_num_threads(),
        )
    progress = tqdm(
        total=settings.steps,
        initial=start,
        desc="train",
        mininterval=PROGRESS_MININTERVAL_S,
        disable=not context.is_main,
        dynamic_ncols=True,
    )
    try:
        for step in range(start + 1, settings.steps + 1):
            lr = learning_rate(settings, step)
            for group in optimizer.param_groups:
                group["lr"] = lr * group["lr_scale"]
            indices = rank_indices(
                settings.seed, step, settings.batch_size, num_samples, context.rank, context.world_size
            )
            task.begin_step(step)
            batch = task.batch(indices, context.device)
            optimizer.zero_grad(set_to_none=True)
            loss, terms = task.loss(model, batch)
            loss.backward()
            if settings.grad_clip is not None:
                nn.utils.clip_grad_norm_(parameters, settings.grad_clip)
            value, terms = _logged_values(loss, terms, context)
            if not math.isfinite(value):
                raise FloatingPointError(
                    f"training loss is {value} at step {step}; the last checkpoint ({checkpoint_path}) is from before it"
                )
            optimizer.step()
            history.append({"step": step, "loss": value, **terms, "lr": lr, "seconds": run.seconds()})
            progress.update(1)
            progress.set_postfix(loss=f"{value:.4g}", refresh=False)
            if step % settings.checkpoint_every == 0 and step < settings.steps:
                run.save_checkpoint(step)
    finally:
        progress.close()
    run.save_checkpoint(settings.steps)
    if context.is_main:
        with atomic_path(out_dir / MODEL_NAME) as tmp:
            torch.save(_cpu_state_dict(module), tmp)
        logger.info(
            "trained %d steps: final loss %.6g, model %s",
            settings.steps,
            history[-1]["loss"],
            out_dir / MODEL_NAME,
        )
    barrier(context)
    losses = [row["loss"] for row in history]
    return TrainResult(
        steps=settings.steps,
        final_loss=losses[-1],
        smoothed_final_loss=float(smoothed(losses, settings.ema_alpha)[-1]),
        history=history,
        resumed_from=resumed_from,
        model=module.cpu(),
    )
