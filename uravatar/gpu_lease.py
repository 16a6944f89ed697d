"""One GPU per job on a multi-GPU machine: ``python -m uravatar.gpu_lease -- COMMAND ...``.

Snakemake's ``gpu`` resource caps how many GPU jobs run at once but does not say which device a
job should use, so two jobs would both default to GPU 0. Each job here takes an exclusive lock
(``fcntl.flock``) on the first free of the machine's GPU indices (lock files under
``$URAVATAR_GPU_LOCKS`` or /tmp/uravatar-gpu-locks), runs COMMAND with ``CUDA_VISIBLE_DEVICES``
set to it, and releases the lock when COMMAND ends (the kernel releases it if the job is killed).
With no GPU (``--count 0`` or none visible) COMMAND runs unchanged. A job that already has
CUDA_VISIBLE_DEVICES set by its scheduler (SLURM does) keeps it.
"""

from __future__ import annotations

import argparse
import fcntl
import os
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

DEFAULT_LOCKS = Path("/tmp/uravatar-gpu-locks")


def visible_gpus() -> int:
    try:
        result = subprocess.run(["nvidia-smi", "--list-gpus"], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return 0
    return sum(1 for line in result.stdout.splitlines() if line.startswith("GPU "))


@contextmanager
def lease(count: int, folder: Path = DEFAULT_LOCKS, poll_s: float = 0.5) -> Iterator[int]:
    """Hold the first free GPU index in [0, count) until the block ends (waits while all are held)."""
    folder.mkdir(parents=True, exist_ok=True)
    while True:
        for index in range(count):
            handle = open(folder / f"gpu{index}.lock", "w")
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                handle.close()
                continue
            try:
                yield index
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)
                handle.close()
            return
        time.sleep(poll_s)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--count", type=int, default=None, help="GPUs on this machine (default: nvidia-smi's count)"
    )
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND ...")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("give the command after --")
    count = visible_gpus() if args.count is None else args.count
    if count <= 0 or os.environ.get("CUDA_VISIBLE_DEVICES"):
        return subprocess.call(command)
    with lease(count, Path(os.environ.get("URAVATAR_GPU_LOCKS", DEFAULT_LOCKS))) as index:
        print(f"uravatar.gpu_lease: GPU {index} of {count}", file=sys.stderr)
        return subprocess.call(command, env=dict(os.environ, CUDA_VISIBLE_DEVICES=str(index)))


if __name__ == "__main__":
    sys.exit(main())
