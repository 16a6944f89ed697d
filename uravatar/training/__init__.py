"""Generic, resumable, data-parallel training (used by the universal prior's trainer).

Modules, one job each:
    loop          TrainSettings, TrainTask, train(): Adam on a pool of samples, checkpoints and
                  exact resume, DDP when launched with torchrun
    distributed   DistributedContext from torchrun's environment, process group set-up/cleanup
    curves        loss.csv / loss.png, EMA smoothing and the "loss falls" criterion

A training script runs the same way alone (``python -m ...``) and data-parallel
(``torchrun --standalone --nproc_per_node N -m ...``)::

    context = distributed_context()
    try:
        result = train(task, TrainSettings(steps=..., batch_size=..., lr=..., checkpoint_every=...), out_dir)
    finally:
        cleanup_distributed()
"""

from uravatar.training.checkpoints import CHECKPOINT_NAME, CheckpointError
from uravatar.training.curves import (
    block_means,
    is_monotone_decreasing,
    plot_loss,
    read_loss_csv,
    smoothed,
    write_loss_csv,
)
from uravatar.training.distributed import DistributedContext, cleanup_distributed, distributed_context
from uravatar.training.loop import LOSS_CSV_NAME, LOSS_PNG_NAME, MODEL_NAME, train, unwrap_model
from uravatar.training.schedule import TrainSettings, batch_indices, learning_rate, rank_indices
from uravatar.training.task import TrainResult, TrainTask

__all__ = [
    "CHECKPOINT_NAME",
    "LOSS_CSV_NAME",
    "LOSS_PNG_NAME",
    "MODEL_NAME",
    "CheckpointError",
    "DistributedContext",
    "TrainResult",
    "TrainSettings",
    "TrainTask",
    "batch_indices",
    "block_means",
    "cleanup_distributed",
    "distributed_context",
    "is_monotone_decreasing",
    "learning_rate",
    "plot_loss",
    "rank_indices",
    "read_loss_csv",
    "smoothed",
    "train",
    "unwrap_model",
    "write_loss_csv",
]
