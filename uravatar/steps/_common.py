"""Shared command-line plumbing of step modules: logging, threads, determinism, presets."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path

import torch

from uravatar.config import ScalePreset
from uravatar.io.errors import StageInputError
from uravatar.thread_cap import capped_threads

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
# Set to a folder, every step run writes a cProfile of its main there (benchmarks/profile_main_job.py).
PROFILE_ENV = "URAVATAR_PROFILE_DIR"


def base_parser(description: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument(
        "--threads", type=int, default=1, help="CPU threads for torch (fixed so outputs are reproducible)"
    )
    return parser


def add_template_arguments(parser: argparse.ArgumentParser) -> None:
    """--template-columns, --template-rows, --eye-segments: the head template's sizes (the
    workflow's TEMPLATE_ARGS, from the scale preset)."""
    parser.add_argument("--template-columns", type=int, required=True)
    parser.add_argument("--template-rows", type=int, required=True)
    parser.add_argument("--eye-segments", type=int, required=True)


def add_preset_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--preset-json",
        required=True,
        help="the resolved scale preset as JSON (see uravatar.config.ScalePreset)",
    )


def start(args: argparse.Namespace, name: str) -> logging.Logger:
    """Logging to stderr (Snakemake redirects it to the rule's log), fixed thread count and
    deterministic kernels, so a seed gives byte-identical outputs."""
    logging.basicConfig(level=logging.INFO, format=LOG_FORMAT, stream=sys.stderr)
    torch.set_num_threads(capped_threads(args.threads))
    torch.use_deterministic_algorithms(True)
    return logging.getLogger(name)


def start_single_threaded(args: argparse.Namespace, name: str) -> logging.Logger:
    """``start``, then one torch intra-op thread whatever ``--threads`` asks (the argument is
    accepted so every step has the same interface): the appearance steps run many small tensor
    operations, where on shared cores two threads measured up to 15x slower than one (OpenMP
    barriers waiting on a busy core)."""
    log = start(args, name)
    torch.set_num_threads(1)
    if args.threads > 1:
        log.info(
            "torch runs on 1 thread (--threads %d accepted; more threads only slow this step down)",
            args.threads,
        )
    return log


def preset_from(args: argparse.Namespace) -> ScalePreset:
    return ScalePreset.from_json(args.preset_json)


def run_cli(main: Callable[[], None]) -> None:
    """Runs a step's main; bad input ends the process with its one-line message and exit
    status 2 instead of a traceback (the step has written nothing by then)."""
    try:
        _profiled(main)
    except StageInputError as error:
        print(f"error: {error}", file=sys.stderr)
        raise SystemExit(2) from None


def _profile_name() -> str:
    """<step>[-<subject>]-<pid>: the step module's name (``python -m uravatar.steps.<step>``) and
    its --subject, so a run's profiles can be grouped per stage and job."""
    step = Path(sys.argv[0]).stem
    subject = next((sys.argv[i + 1] for i, a in enumerate(sys.argv[:-1]) if a == "--subject"), None)
    return "-".join(part for part in (step, subject, str(os.getpid())) if part)


def _profiled(main: Callable[[], None]) -> None:
    folder = os.environ.get(PROFILE_ENV)
    if not folder:
        main()
        return
    import cProfile

    profile = cProfile.Profile()
    try:
        profile.runcall(main)
    finally:
        Path(folder).mkdir(parents=True, exist_ok=True)
        profile.dump_stats(str(Path(folder) / f"{_profile_name()}.prof"))
