"""Per-step provenance manifests (``manifest.json``).

Each pipeline step records digests of what it read and wrote, its parameters,
headline figures, package versions and the git revision, so any output can be
traced back and stale results detected.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import platform
import subprocess
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from uravatar.io.atomic import atomic_write_json, to_jsonable

MANIFEST_NAME = "manifest.json"
MANIFEST_SCHEMA_VERSION = 1
TRACKED_PACKAGES = (
    "uravatar",
    "torch",
    "numpy",
    "opencv-contrib-python-headless",
    "OpenEXR",
    "colour-science",
    "trimesh",
    "snakemake",
    "pycolmap",
    "mediapipe",
    "xatlas",
)
HASH_ALGORITHM = "sha256"
GIT_TIMEOUT_S = 10.0
UNKNOWN_COMMIT = "unknown"
PACKAGE_DIR = Path(__file__).resolve().parents[1]  # .../uravatar


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes, read in chunks (constant memory)."""
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, HASH_ALGORITHM).hexdigest()


def path_digest(path: str | Path) -> str:
    """Content digest of a file or a directory tree.

    File: its SHA-256. Directory: SHA-256 over the sorted (relative POSIX path,
    file SHA-256) pairs of all files below it, skipping ``manifest.json`` files
    so a step's own manifest (with its timestamps) does not change the digest.
    """
    path = Path(path)
    if path.is_file():
        return file_sha256(path)
    if not path.is_dir():
        raise FileNotFoundError(f"cannot digest missing path {path}")
    digest = hashlib.new(HASH_ALGORITHM)
    files = sorted(
        (child.relative_to(path).as_posix(), child)
        for child in path.rglob("*")
        if child.is_file() and child.name != MANIFEST_NAME
    )
    for relative, child in files:
        # NUL / newline separators cannot occur inside a relative path or hex digest
        digest.update(f"{relative}\0{file_sha256(child)}\n".encode("utf-8"))
    return digest.hexdigest()


def _git(args: list[str], repo_dir: Path) -> subprocess.CompletedProcess[str] | None:
    try:
        return subprocess.run(
            ["git", "-C", str(repo_dir), *args],
            capture_output=True,
            text=True,
            timeout=GIT_TIMEOUT_S,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None


def git_revision(repo_dir: Path | None = None) -> dict[str, Any]:
    """``{"commit": sha | "unknown", "dirty": bool | None}`` of the source checkout.

    Defaults to the directory holding the ``uravatar`` package. Never raises:
    no git, no repository or no commits yet give "unknown" / None.
    """
    repo_dir = PACKAGE_DIR if repo_dir is None else Path(repo_dir)
    head = _git(["rev-parse", "HEAD"], repo_dir)
    commit = head.stdout.strip() if head is not None and head.returncode == 0 else ""
    status = _git(["status", "--porcelain"], repo_dir)
    dirty = bool(status.stdout.strip()) if status is not None and status.returncode == 0 else None
    return {"commit": commit or UNKNOWN_COMMIT, "dirty": dirty}


def package_versions(packages: tuple[str, ...] = TRACKED_PACKAGES) -> dict[str, str]:
    """Installed versions of ``packages``; packages not installed are omitted."""
    versions = {}
    for name in packages:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return versions


@dataclass
class StageRun:
    """Collects what a step did and writes its manifest.

    Usage::

        run = StageRun(stage="synth_phone", subject="demo")   # records start time
        run.add_input("config", path); run.params = {...}; run.figures["frames"] = 90
        run.write(output_dir / MANIFEST_NAME)  # atomic; includes wall_time_s
    """

    stage: str
    subject: str
    params: dict = field(default_factory=dict)
    figures: dict = field(default_factory=dict)
    inputs: dict[str, str] = field(default_factory=dict)  # name -> digest
    outputs: dict[str, str] = field(default_factory=dict)  # name -> digest
    started: float = field(default_factory=time.time)

    def add_input(self, name: str, path: str | Path) -> str:
        """Record the digest of an input file/directory; returns the digest."""
        self.inputs[name] = path_digest(path)
        return self.inputs[name]

    def add_output(self, name: str, path: str | Path) -> str:
        """Record the digest of an output file/directory; returns the digest."""
        self.outputs[name] = path_digest(path)
        return self.outputs[name]

    def to_dict(self) -> dict[str, Any]:
        """The manifest content as plain JSON types (wall time measured now)."""
        return to_jsonable(
            {
                "schema_version": MANIFEST_SCHEMA_VERSION,
                "stage": self.stage,
                "subject": self.subject,
                "inputs": self.inputs,
                "outputs": self.outputs,
                "params": self.params,
                "figures": self.figures,
                "versions": package_versions(),
                "git": git_revision(),
                "python": platform.python_version(),
                "platform": platform.platform(),
                "started_utc": datetime.fromtimestamp(self.started, tz=timezone.utc).isoformat(),
                # wall clock can step backwards (NTP); never report a negative duration
                "wall_time_s": max(0.0, time.time() - self.started),
            }
        )

    def write(self, path: str | Path) -> Path:
        """Write the manifest JSON atomically to ``path``."""
        return atomic_write_json(path, self.to_dict())


def read_manifest(path: str | Path) -> dict[str, Any]:
    """Load a manifest; ``path`` may be the file or the directory holding ``manifest.json``."""
    path = Path(path)
    if path.is_dir():
        path = path / MANIFEST_NAME
    with open(path, encoding="utf-8") as handle:
        return json.load(handle)
