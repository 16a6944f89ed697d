"""Atomic file and directory writes.

Every artefact is written to a temporary sibling and renamed into place, so a
crashed or interrupted step never leaves a half-written file under its final
name (Snakemake and later steps would otherwise trust it).
"""

from __future__ import annotations

import dataclasses
import json
import os
import secrets
import shutil
from collections.abc import Iterator, Mapping
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

import numpy as np

TMP_MARKER = ".tmp-"
RANDOM_HEX_BYTES = 4
TRASH_MARKER = ".old-"
DEFAULT_JSON_INDENT = 2


def _unique_tag() -> str:
    """``{pid}-{random hex}``: unique across processes and across calls."""
    return f"{os.getpid()}-{secrets.token_hex(RANDOM_HEX_BYTES)}"


def _temp_name(final: Path) -> str:
    """Hidden sibling name that keeps ``final``'s suffix (format-by-extension writers)."""
    return f".{final.stem}{TMP_MARKER}{_unique_tag()}{final.suffix}"


def _fsync_file(path: Path) -> None:
    with open(path, "rb") as handle:
        os.fsync(handle.fileno())


def _fsync_dir(path: Path) -> None:
    """Persist a rename; best effort because not every platform/filesystem allows it."""
    with suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextmanager
def atomic_path(final: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``final``; move it into place on success.

    The temp name is ``.{stem}.tmp-{pid}-{random}{suffix}`` (e.g.
    ``.video.tmp-123-ab12cd34.mp4``) so writers that pick the format from the
    extension still work. On normal exit the file is fsynced and
    ``os.replace``-d onto ``final``; if the body raises, the temp file is
    deleted and the exception propagates. Parent directories are created.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.parent / _temp_name(final)
    try:
        yield tmp
        if not tmp.is_file():
            raise FileNotFoundError(f"atomic_path body did not create {tmp} for {final}")
        _fsync_file(tmp)
        os.replace(tmp, final)
    except BaseException:
        with suppress(FileNotFoundError):
            tmp.unlink()
        raise
    _fsync_dir(final.parent)


def atomic_write_bytes(final: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``final`` atomically; returns ``final`` as a Path."""
    final = Path(final)
    with atomic_path(final) as tmp:
        tmp.write_bytes(data)
    return final


def atomic_write_text(final: str | Path, text: str) -> Path:
    """Write UTF-8 ``text`` to ``final`` atomically (no newline translation)."""
    return atomic_write_bytes(final, text.encode("utf-8"))


def to_jsonable(obj: Any) -> Any:
    """Convert ``obj`` to plain JSON types.

    Handles numpy scalars/arrays (-> Python numbers/lists), Paths (-> str),
    dataclass instances (-> dict), mappings (keys -> str), tuples/lists and
    sets (-> sorted lists, so output does not depend on hash order).
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_jsonable(dataclasses.asdict(obj))
    if isinstance(obj, Mapping):
        return {str(to_jsonable(k)): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, (set, frozenset)):
        return sorted((to_jsonable(v) for v in obj), key=repr)
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return obj


def atomic_write_json(final: str | Path, obj: Any, indent: int = DEFAULT_JSON_INDENT) -> Path:
    """Write ``obj`` as JSON (sorted keys, trailing newline) atomically.

    numpy values, Paths and dataclasses are converted first (see
    :func:`to_jsonable`) so identical content gives identical bytes.
    """
    text = json.dumps(to_jsonable(obj), indent=indent, sort_keys=True) + "\n"
    return atomic_write_text(final, text)


@contextmanager
def atomic_directory(final: str | Path) -> Iterator[Path]:
    """Yield a temporary directory next to ``final``; swap it into place on success.

    On success any existing ``final`` is first renamed aside (so ``final`` is
    never seen half-deleted), the temp dir is renamed onto ``final`` and the
    old tree is removed. On failure the temp dir is removed and the exception
    propagates; an existing ``final`` is left untouched.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    # A run killed with SIGKILL leaves its temp (or trash) dir behind; the workflow never runs
    # one stage twice at once, so any such sibling is garbage from a dead run.
    for stale in (
        *final.parent.glob(f".{final.name}{TMP_MARKER}*"),
        *final.parent.glob(f".{final.name}{TRASH_MARKER}*"),
    ):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = final.parent / f".{final.name}{TMP_MARKER}{_unique_tag()}"
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    trash: Path | None = None
    if final.is_dir() and not final.is_symlink():
        trash = final.parent / f".{final.name}{TRASH_MARKER}{_unique_tag()}"
        os.replace(final, trash)
    elif final.exists() or final.is_symlink():
        final.unlink()
    try:
        os.replace(tmp, final)
    except BaseException:
        # put the previous version back rather than leave nothing under ``final``
        if trash is not None:
            os.replace(trash, final)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _fsync_dir(final.parent)
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)
