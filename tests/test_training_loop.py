"""The generic training loop (uravatar/training): the loss falls, outputs exist, a killed run
resumes to bit-identical weights, and 2 DDP processes take the same steps as one."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from training_toy import FIGURE_LOG, ToyTask
from uravatar.training import (
    CHECKPOINT_NAME,
    LOSS_CSV_NAME,
    LOSS_PNG_NAME,
    MODEL_NAME,
    CheckpointError,
    DistributedContext,
    TrainSettings,
    batch_indices,
    block_means,
    is_monotone_decreasing,
    learning_rate,
    rank_indices,
    read_loss_csv,
    smoothed,
    train,
)

TOY_SCRIPT = Path(__file__).resolve().parent / "training_toy.py"
CPU = DistributedContext()  # rank 0 of 1 on the CPU, whatever the machine has
SUBPROCESS_TIMEOUT_S = 300


def _env() -> dict[str, str]:
    """This environment without torchrun's variables, one thread per process (2 busy cores)."""
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")
    }
    env["OMP_NUM_THREADS"] = "1"
    return env


def _settings(**changes) -> TrainSettings:
    base = dict(steps=40, batch_size=8, lr=0.02, checkpoint_every=10, seed=0, threads=1)
    return TrainSettings(**{**base, **changes})


def _toy_args(out: Path, steps: int, **options) -> list[str]:
    args = ["--out", str(out), "--steps", str(steps)]
    for key, value in options.items():
        args += [f"--{key.replace('_', '-')}", str(value)]
    return args


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=True)


# --------------------------------------------------------------------------- pure pieces


def test_sampling_is_a_pure_function_of_seed_and_step():
    first = batch_indices(3, 7, 8, 20)
    assert np.array_equal(first, batch_indices(3, 7, 8, 20))
    assert not np.array_equal(first, batch_indices(3, 8, 8, 20))
    assert len(set(first.tolist())) == 8 and first.min() >= 0 and first.max() < 20  # no replacement
    assert len(batch_indices(0, 1, 12, 5)) == 12  # more than the pool: with replacement
    shares = [rank_indices(3, 7, 8, 20, r, 2) for r in range(2)]
    assert [len(s) for s in shares] == [4, 4]
    assert np.array_equal(np.sort(np.concatenate(shares)), np.sort(first))


def test_warmup_and_curve_helpers():
    settings = _settings(lr=1.0, lr_warmup_steps=4)
    assert [learning_rate(settings, s) for s in (1, 2, 4, 9)] == [0.25, 0.5, 1.0, 1.0]
    assert np.allclose(smoothed([1.0, 3.0], 0.5), [1.0, 2.0])
    assert np.allclose(block_means(np.arange(7.0), 3), [1.0, 4.0])
    assert is_monotone_decreasing([5, 4, 4, 3, 2, 2.5], 2)
    assert not is_monotone_decreasing([5, 4, 4, 5, 2, 2.5], 2)
    with pytest.raises(ValueError, match="need at least 2"):
        is_monotone_decreasing([1.0, 2.0, 3.0], 2)


def test_batch_must_split_evenly_over_processes(tmp_path):
    three = DistributedContext(rank=0, world_size=3)
    with pytest.raises(ValueError, match="not divisible by the 3 processes"):
        train(ToyTask(), _settings(batch_size=8), tmp_path, context=three)


# --------------------------------------------------------------------------- one process


def test_loss_falls_and_outputs_are_written(tmp_path):
    # a small step and a large batch keep the mini-batch noise below the trend
    result = train(
        ToyTask(), _settings(steps=60, batch_size=32, lr=0.003, checkpoint_every=20), tmp_path, context=CPU
    )
    for name in (CHECKPOINT_NAME, MODEL_NAME, LOSS_CSV_NAME, LOSS_PNG_NAME):
        assert (tmp_path / name).is_file(), name
    rows = read_loss_csv(tmp_path / LOSS_CSV_NAME)
    assert [r["step"] for r in rows] == list(range(1, 61))
    assert list(rows[0]) == ["step", "loss", "mae", "mse", "lr", "seconds"]
    losses = [r["loss"] for r in rows]
    assert losses == [r["loss"] for r in result.history]  # the CSV reads back bit-exact
    assert is_monotone_decreasing(losses, 10), block_means(losses, 10)
    assert result.smoothed_final_loss < 0.5 * smoothed(losses)[9]
    assert result.steps == 60 and result.resumed_from is None and result.final_loss == losses[-1]
    assert (tmp_path / FIGURE_LOG).read_text().split() == ["20", "40", "60"]
    saved = _weights(tmp_path / MODEL_NAME)
    assert all(torch.equal(saved[k], v) for k, v in result.model.state_dict().items())


def test_killed_run_resumes_to_identical_weights(tmp_path):
    steps, every = 40, 10
    toy = dict(noise=0.05)  # per-step torch noise: the RNG state must come back too
    a = train(ToyTask(**toy), _settings(steps=steps, checkpoint_every=every), tmp_path / "a", context=CPU)

    b_dir = tmp_path / "b"
    process = subprocess.Popen(
        [
            sys.executable,
            str(TOY_SCRIPT),
            *_toy_args(b_dir, steps, checkpoint_every=every, step_sleep=0.05, **toy),
        ],
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + SUBPROCESS_TIMEOUT_S
    try:
        while not (b_dir / CHECKPOINT_NAME).exists():
            assert process.poll() is None, process.communicate()
            assert time.monotonic() < deadline, "no checkpoint appeared"
            time.sleep(0.01)
        os.kill(process.pid, signal.SIGKILL)
    finally:
        process.wait(timeout=SUBPROCESS_TIMEOUT_S)
    assert process.returncode == -signal.SIGKILL
    assert not (b_dir / MODEL_NAME).exists(), "the run finished before it was killed"

    b = train(ToyTask(**toy), _settings(steps=steps, checkpoint_every=every), b_dir, context=CPU)
    assert b.resumed_from is not None and every <= b.resumed_from < steps
    wa, wb = _weights(tmp_path / "a" / MODEL_NAME), _weights(b_dir / MODEL_NAME)
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    assert [r["loss"] for r in a.history] == [r["loss"] for r in b.history]

    # a longer run continues the finished one; other settings start afresh
    longer = train(ToyTask(**toy), _settings(steps=steps + 5, checkpoint_every=every), b_dir, context=CPU)
    assert longer.resumed_from == steps and len(longer.history) == steps + 5
    fresh = train(ToyTask(**toy), _settings(steps=5, lr=0.01), b_dir, context=CPU)
    assert fresh.resumed_from is None
    with pytest.raises(CheckpointError, match="past the 3 steps"):
        train(ToyTask(**toy), _settings(steps=3, lr=0.01), b_dir, context=CPU)


def test_corrupt_checkpoint_raises_a_clear_error(tmp_path):
    (tmp_path / CHECKPOINT_NAME).write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError) as error:
        train(ToyTask(), _settings(steps=2), tmp_path, context=CPU)
    message = str(error.value)
    assert str(tmp_path / CHECKPOINT_NAME) in message and "Delete" in message


# --------------------------------------------------------------------------- data parallel


def test_two_ddp_processes_match_one(tmp_path):
    if not torch.distributed.is_available() or not torch.distributed.is_gloo_available():
        pytest.skip("torch.distributed with gloo is not available in this torch build")
    steps = 20
    single = train(ToyTask(), _settings(steps=steps, batch_size=8), tmp_path / "one", context=CPU)
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        str(TOY_SCRIPT),
        *_toy_args(tmp_path / "two", steps, batch=8, checkpoint_every=10),
    ]
    done = subprocess.run(command, env=_env(), capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT_S)
    assert done.returncode == 0, done.stderr[-4000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["world_size"] == 2

    one = np.array([r["loss"] for r in single.history])
    two = np.array([r["loss"] for r in read_loss_csv(tmp_path / "two" / LOSS_CSV_NAME)])
    assert two.shape == one.shape
    np.testing.assert_allclose(two, one, rtol=1e-5, atol=0.0)
    wa, wb = single.model.state_dict(), _weights(tmp_path / "two" / MODEL_NAME)
    for key in wa:
        torch.testing.assert_close(wb[key], wa[key], atol=1e-6, rtol=0.0)
    assert torch.load(tmp_path / "two" / CHECKPOINT_NAME, weights_only=True)["world_size"] == 2


class _TwoRateToy(ToyTask):
    """The toy with its output layer at ten times the schedule's learning rate."""

    def parameter_groups(self, model):
        head = list(model[2].parameters())
        return [{"params": list(model[0].parameters())}, {"params": head, "lr_scale": 10.0}]


def test_parameter_groups_train_at_their_own_rate_and_keep_it_on_resume(tmp_path):
    """Adam's first step moves each weight by about its group's lr, so the scaled group moves ten
    times as far; a resumed run keeps the scale and matches an uninterrupted one."""
    task = _TwoRateToy()
    torch.manual_seed(0)
    start = task.build_model().state_dict()
    one = train(task, _settings(steps=1, lr=1e-3), tmp_path / "one", context=CPU).model.state_dict()
    moved = {name: float((one[name] - start[name]).abs().max()) for name in ("0.weight", "2.weight")}
    assert moved["0.weight"] == pytest.approx(1e-3, rel=0.05)
    assert moved["2.weight"] == pytest.approx(1e-2, rel=0.05)

    whole = train(
        _TwoRateToy(), _settings(steps=20, checkpoint_every=5), tmp_path / "whole", context=CPU
    ).model
    train(_TwoRateToy(), _settings(steps=10, checkpoint_every=5), tmp_path / "parts", context=CPU)
    resumed = train(_TwoRateToy(), _settings(steps=20, checkpoint_every=5), tmp_path / "parts", context=CPU)
    assert resumed.resumed_from == 10
    for name, value in whole.state_dict().items():
        assert torch.equal(value, resumed.model.state_dict()[name]), name


def test_a_checkpoint_of_other_data_is_not_resumed(tmp_path):
    """The signature names the data (the steps put their inputs' digests in it): a run on changed
    data starts from scratch, and a rerun on the same data continues."""
    settings = _settings(steps=10, checkpoint_every=5)
    first = train(ToyTask(), settings, tmp_path, context=CPU, signature={"data": "digest-a"})
    assert first.resumed_from is None
    changed = train(ToyTask(), settings, tmp_path, context=CPU, signature={"data": "digest-b"})
    assert changed.resumed_from is None and len(changed.history) == 10
    again = train(ToyTask(), settings, tmp_path, context=CPU, signature={"data": "digest-b"})
    assert again.resumed_from == 10
