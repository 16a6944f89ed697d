"""Deterministic, atomic ``.npz`` archives."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from uravatar.io.atomic import atomic_path


def save_npz(path: str | Path, **arrays: np.ndarray) -> Path:
    """Write ``arrays`` (name -> array of any shape) to a compressed ``.npz`` atomically.

    Entries are written in sorted-name order. numpy gives every zip entry the
    fixed DOS epoch timestamp (1980-01-01), so identical input gives identical
    bytes (checked in tests). Object arrays are refused (no pickles).
    """
    final = Path(path)
    converted = {name: np.asanyarray(arrays[name]) for name in sorted(arrays)}
    for name, array in converted.items():
        if array.dtype.hasobject:
            raise TypeError(f"array {name!r} has dtype object; save_npz stores plain arrays only")
    with atomic_path(final) as tmp:
        # a file handle, not a path: np.savez would append ".npz" to other suffixes
        with open(tmp, "wb") as handle:
            np.savez_compressed(handle, allow_pickle=False, **converted)
    return final


def load_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Read every array of an ``.npz`` into memory: name -> array."""
    with np.load(Path(path), allow_pickle=False) as archive:
        return {name: archive[name] for name in archive.files}
