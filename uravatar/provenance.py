"""The provenance file of one workflow run (``uravatar run``): what software made the results.

``results/provenance/<UTC time>.json``: package versions (``uravatar.io.manifest``), the git
revision of the checkout, Python, torch with its CUDA build and the visible GPUs, COLMAP's
version through pycolmap, Snakemake, and the sha256 of every checkpoint already under
results/ (the trained prior, finetuned avatars), so a rerun can tell which weights it used.
"""

from __future__ import annotations

import platform
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from uravatar.io.atomic import atomic_write_json
from uravatar.io.manifest import file_sha256, git_revision, package_versions

CHECKPOINT_PATTERNS = (
    "results/prior/train/model.pt",
    "results/subjects/*/09_finetune/*.pt",
    "results/cache/prior_train/checkpoint.pt",
)


def _torch() -> dict[str, Any]:
    try:
        import torch
    except ImportError:
        return {}
    cuda = torch.cuda.is_available()
    return {
        "version": torch.__version__,
        "cuda_build": torch.version.cuda,
        "cuda_available": cuda,
        "gpus": [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())] if cuda else [],
    }


def _colmap() -> dict[str, Any]:
    try:
        import pycolmap
    except ImportError:
        return {}
    return {
        "pycolmap": getattr(pycolmap, "__version__", "unknown"),
        "colmap": str(getattr(pycolmap, "COLMAP_version", "unknown")),
    }


def provenance(checkout: Path, workdir: Path) -> dict[str, Any]:
    checkpoints = {}
    for pattern in CHECKPOINT_PATTERNS:
        for path in sorted(workdir.glob(pattern)):
            checkpoints[str(path.relative_to(workdir))] = file_sha256(path)
    return {
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "argv": sys.argv,
        "workdir": str(workdir),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "git": git_revision(checkout),
        "packages": package_versions(),
        "torch": _torch(),
        "colmap": _colmap(),
        "checkpoints": checkpoints,
    }


def write_provenance(folder: Path, checkout: Path, workdir: Path) -> Path:
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    path = Path(folder) / f"{stamp}.json"
    atomic_write_json(path, provenance(checkout, workdir))
    return path
