"""A toy training task for tests/test_training_loop.py, importable and runnable as a script.

A tiny MLP regresses a fixed random "teacher" function of 4 inputs. As a script it trains once,
the way a real training step would, so the tests can run it under torchrun or kill it:

    python tests/training_toy.py --out DIR --steps 40 --batch 8 --checkpoint-every 10
    python -m torch.distributed.run --standalone --nproc_per_node 2 tests/training_toy.py --out DIR ...
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from uravatar.training import TrainSettings, TrainTask, cleanup_distributed, distributed_context, train

INPUTS = 4
HIDDEN = 16
DATA_SEED = 1234
FIGURE_LOG = "figures.txt"


class ToyTask(TrainTask):
    """Regress y = tanh(x A) b over ``num_samples`` fixed inputs x ~ N(0, 1).

    ``noise`` > 0 jitters the inputs with torch.randn on every step, so an exact resume also
    needs the torch RNG state back; ``step_sleep`` slows each batch so a test can kill the run
    mid-way.
    """

    def __init__(self, num_samples: int = 64, noise: float = 0.0, step_sleep: float = 0.0) -> None:
        rng = np.random.default_rng(DATA_SEED)
        self.num_samples = num_samples
        self.x = torch.as_tensor(rng.normal(size=(num_samples, INPUTS)), dtype=torch.float32)
        a = torch.as_tensor(rng.normal(size=(INPUTS, HIDDEN)), dtype=torch.float32)
        b = torch.as_tensor(rng.normal(size=(HIDDEN, 1)), dtype=torch.float32) / HIDDEN**0.5
        self.y = torch.tanh(self.x @ a) @ b
        self.noise = noise
        self.step_sleep = step_sleep

    def build_model(self) -> nn.Module:
        return nn.Sequential(nn.Linear(INPUTS, HIDDEN), nn.Tanh(), nn.Linear(HIDDEN, 1))

    def batch(self, indices: np.ndarray, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        if self.step_sleep:
            time.sleep(self.step_sleep)
        index = torch.as_tensor(indices)
        return self.x[index].to(device), self.y[index].to(device)

    def loss(
        self, model: nn.Module, batch: tuple[torch.Tensor, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, float]]:
        x, y = batch
        if self.noise:
            x = x + self.noise * torch.randn_like(x)
        residual = model(x) - y
        mse = residual.pow(2).mean()
        mae = residual.detach().abs().mean()
        return mse, {"mse": float(mse.detach()), "mae": float(mae)}

    def figures(self, model: nn.Module, out_dir: Path, step: int) -> None:
        # drawing from the RNG here must not change the training trajectory
        torch.randn(7)
        with open(out_dir / FIGURE_LOG, "a", encoding="utf-8") as handle:
            handle.write(f"{step}\n")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--lr", type=float, default=0.02)
    parser.add_argument("--checkpoint-every", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--noise", type=float, default=0.0)
    parser.add_argument("--step-sleep", type=float, default=0.0)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    context = distributed_context(use_cuda=False)
    try:
        task = ToyTask(args.samples, args.noise, args.step_sleep)
        settings = TrainSettings(
            steps=args.steps,
            batch_size=args.batch,
            lr=args.lr,
            checkpoint_every=args.checkpoint_every,
            seed=args.seed,
            threads=1,
        )
        result = train(task, settings, args.out, context=context)
        if context.is_main:
            print(
                json.dumps(
                    {
                        "resumed_from": result.resumed_from,
                        "final_loss": result.final_loss,
                        "world_size": context.world_size,
                    }
                )
            )
    finally:
        cleanup_distributed()


if __name__ == "__main__":
    main()
