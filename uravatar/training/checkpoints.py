"""The training loop's checkpoints (``uravatar.training.loop``): what one holds, reading it back,
whether a run may continue from it, and every rank's RNG state."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from uravatar.training.distributed import DistributedContext

if TYPE_CHECKING:
    from uravatar.training.schedule import TrainSettings

logger = logging.getLogger("training")

CHECKPOINT_NAME = "checkpoint.pt"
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


class CheckpointError(RuntimeError):
    """A checkpoint that exists but cannot be used; the message names the file to delete."""


def stream_seed(seed: int, rank: int, step: int) -> int:
    # after initialisation every rank draws its own noise (dropout, reparameterisation)
    return int(np.random.SeedSequence([seed, rank, step]).generate_state(1, dtype=np.uint64)[0] >> 1)


def rng_state(context: DistributedContext) -> dict[str, Any]:
    cuda = torch.cuda.get_rng_state(context.device) if context.device.type == "cuda" else None
    return {"cpu": torch.get_rng_state(), "cuda": cuda}


def restore_rng(
    states: list[dict[str, Any]], settings: TrainSettings, step: int, context: DistributedContext
) -> None:
    if len(states) != context.world_size:
        # the batches are still the same; only per-rank noise (if the task draws any) differs
        logger.warning(
            "checkpoint holds RNG states of %d process(es), this run has %d: reseeding",
            len(states),
            context.world_size,
        )
        torch.manual_seed(stream_seed(settings.seed, context.rank, step))
        return
    state = states[context.rank]
    torch.set_rng_state(state["cpu"])
    if state["cuda"] is not None and context.device.type == "cuda":
        torch.cuda.set_rng_state(state["cuda"], context.device)


def _comparable(settings: dict[str, Any]) -> dict[str, Any]:
    return {key: value for key, value in settings.items() if key not in RESUMABLE_FIELDS}


def read_checkpoint(path: Path) -> dict[str, Any]:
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


def resumable_checkpoint(
    path: Path, settings: TrainSettings, num_samples: int, signature: Any
) -> dict[str, Any] | None:
    """The checkpoint to continue from, or None (none there, or one of another configuration)."""
    if not path.exists():
        return None
    payload = read_checkpoint(path)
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


def cpu_state_dict(module: nn.Module) -> dict[str, torch.Tensor]:
    return {key: value.detach().cpu() for key, value in module.state_dict().items()}
