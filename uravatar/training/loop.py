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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn
from tqdm import tqdm

from uravatar.io.atomic import atomic_path, to_jsonable
from uravatar.thread_cap import capped_threads
from uravatar.training.checkpoints import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_NAME,
    CheckpointError,
    cpu_state_dict,
    restore_rng,
    resumable_checkpoint,
    rng_state,
    stream_seed,
)
from uravatar.training.curves import (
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
from uravatar.training.schedule import TrainSettings, learning_rate, rank_indices
from uravatar.training.task import TrainResult, TrainTask

logger = logging.getLogger("training")

MODEL_NAME = "model.pt"
LOSS_CSV_NAME = "loss.csv"
LOSS_PNG_NAME = "loss.png"
PROGRESS_MININTERVAL_S = 5.0


def unwrap_model(model: nn.Module) -> nn.Module:
    """The module inside a DistributedDataParallel wrapper (or ``model`` itself)."""
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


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
        rng = all_gather_objects(rng_state(self.context), self.context)
        if self.context.is_main:
            payload = {
                "format": CHECKPOINT_FORMAT,
                "model": cpu_state_dict(self.module),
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


def _optimizer(
    task: Any, module: nn.Module, settings: TrainSettings
) -> tuple[torch.optim.Optimizer, list[dict[str, Any]], list[nn.Parameter]]:
    """Adam over the task's parameter groups (each with its ``lr_scale``), the groups and their
    parameters."""
    groups = [
        dict(group, lr_scale=float(group.get("lr_scale", 1.0)))
        for group in _parameter_groups(task, module)
        if group["params"]
    ]
    parameters = [p for group in groups for p in group["params"]]
    if not parameters:
        raise ValueError("the task's model has no parameters that require grad")
    return torch.optim.Adam(groups, lr=settings.lr, betas=tuple(settings.betas)), groups, parameters


def _resume(
    state: dict[str, Any] | None,
    module: nn.Module,
    optimizer: torch.optim.Optimizer,
    groups: list[dict[str, Any]],
    settings: TrainSettings,
    context: DistributedContext,
    checkpoint_path: Path,
) -> tuple[int, list[dict[str, float]], float]:
    """(the step to continue after, the history so far, the seconds trained so far), with the
    model, the optimiser and the RNG restored from ``state`` (or seeded for a fresh run)."""
    if state is None:
        torch.manual_seed(stream_seed(settings.seed, context.rank, 0))
        return 0, [], 0.0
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
    start = int(state["step"])
    restore_rng(state["rng"], settings, start, context)
    return start, list(state["history"]), float(state["seconds"])


def _step(
    run: _Run, model: nn.Module, parameters: list[nn.Parameter], step: int, checkpoint_path: Path
) -> tuple[float, float]:
    """One optimiser step; (its loss averaged over ranks, its learning rate)."""
    settings, context, optimizer = run.settings, run.context, run.optimizer
    lr = learning_rate(settings, step)
    for group in optimizer.param_groups:
        group["lr"] = lr * group["lr_scale"]
    indices = rank_indices(
        settings.seed, step, settings.batch_size, run.num_samples, context.rank, context.world_size
    )
    run.task.begin_step(step)
    batch = run.task.batch(indices, context.device)
    optimizer.zero_grad(set_to_none=True)
    loss, terms = run.task.loss(model, batch)
    loss.backward()
    if settings.grad_clip is not None:
        nn.utils.clip_grad_norm_(parameters, settings.grad_clip)
    value, terms = _logged_values(loss, terms, context)
    if not math.isfinite(value):
        raise FloatingPointError(
            f"training loss is {value} at step {step}; the last checkpoint ({checkpoint_path}) is from before it"
        )
    optimizer.step()
    run.history.append({"step": step, "loss": value, **terms, "lr": lr, "seconds": run.seconds()})
    return value, lr


def _log_start(
    settings: TrainSettings, context: DistributedContext, resumed_from: int | None, num_samples: int
) -> None:
    how = "from scratch" if resumed_from is None else f"resuming from step {resumed_from}"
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


def _run_steps(
    run: _Run, model: nn.Module, parameters: list[nn.Parameter], start: int, checkpoint_path: Path
) -> None:
    """Steps ``start + 1`` to the last with a progress bar, checkpointing on the way and at the end."""
    settings = run.settings
    progress = tqdm(
        total=settings.steps,
        initial=start,
        desc="train",
        mininterval=PROGRESS_MININTERVAL_S,
        disable=not run.context.is_main,
        dynamic_ncols=True,
    )
    try:
        for step in range(start + 1, settings.steps + 1):
            value, _ = _step(run, model, parameters, step, checkpoint_path)
            progress.update(1)
            progress.set_postfix(loss=f"{value:.4g}", refresh=False)
            if step % settings.checkpoint_every == 0 and step < settings.steps:
                run.save_checkpoint(step)
    finally:
        progress.close()
    run.save_checkpoint(settings.steps)


def _train(
    task: Any,
    settings: TrainSettings,
    out_dir: Path,
    context: DistributedContext,
    num_samples: int,
    signature: Any,
) -> TrainResult:
    checkpoint_path = out_dir / CHECKPOINT_NAME
    state = resumable_checkpoint(checkpoint_path, settings, num_samples, signature)
    # every rank builds identical initial weights (DDP broadcasts rank 0's as well)
    torch.manual_seed(settings.seed)
    module = task.build_model().to(context.device)
    module.train()
    optimizer, groups, parameters = _optimizer(task, module, settings)
    resumed_from = None if state is None else int(state["step"])
    start, history, seconds_before = _resume(
        state, module, optimizer, groups, settings, context, checkpoint_path
    )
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
        _log_start(settings, context, resumed_from, num_samples)
    _run_steps(run, model, parameters, start, checkpoint_path)
    if context.is_main:
        with atomic_path(out_dir / MODEL_NAME) as tmp:
            torch.save(cpu_state_dict(module), tmp)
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
