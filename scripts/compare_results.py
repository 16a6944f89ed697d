"""Compare two workflow results trees file by file: does a restructuring change any result?

    python scripts/compare_results.py BEFORE/results AFTER/results [--ignore subjects/demo/12_eval/table.md ...]

Run the main job at the commit before a change and at the commit after it (two fresh clones,
``./bin/run-workflow``), then point this script at both ``results/`` folders. Every file present
in either tree is compared by its SHA-256, except what a rerun legitimately changes: stage
manifests (``manifest.json`` and ``*.manifest.json``: timestamps, the git revision, durations),
Snakemake's benchmark files, checkpoints in ``cache/`` and provenance records. Two kinds of file
are compared by content when their bytes differ: a CSV with a wall-clock ``seconds`` column
(training loss curves) without that column, and a torch ``.pt`` by its tensors (the zip
container's bytes are not stable across saves). ``--ignore`` adds
path patterns (fnmatch, relative to the results folder) for outputs the change itself meant to
alter. Prints the identical, differing and one-sided files and exits 1 when any differ.
"""

from __future__ import annotations

import argparse
import fnmatch
import hashlib
import sys
from pathlib import Path

ALWAYS_IGNORED = ("*manifest.json", "benchmarks/*", "cache/*", "provenance/*")


def digest(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


TIMING_COLUMNS = ("seconds",)


def same_content(a: Path, b: Path) -> bool:
    """Whether two files whose bytes differ hold the same result (see the module docstring)."""
    if a.suffix == ".csv":
        import pandas as pd

        left, right = pd.read_csv(a), pd.read_csv(b)
        timing = [c for c in TIMING_COLUMNS if c in left.columns]
        return bool(timing) and left.drop(columns=timing).equals(right.drop(columns=timing, errors="ignore"))
    if a.suffix == ".pt":
        import torch

        left, right = (torch.load(p, map_location="cpu", weights_only=True) for p in (a, b))
        if not (isinstance(left, dict) and isinstance(right, dict)) or left.keys() != right.keys():
            return False
        return all(
            torch.is_tensor(left[k]) and torch.is_tensor(right[k]) and torch.equal(left[k], right[k])
            for k in left
        )
    return False


def files(root: Path, ignored: tuple[str, ...]) -> dict[str, Path]:
    out = {}
    for path in root.rglob("*"):
        if path.is_file():
            rel = path.relative_to(root).as_posix()
            if not any(fnmatch.fnmatch(rel, pattern) for pattern in ignored):
                out[rel] = path
    return out


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path)
    parser.add_argument(
        "--ignore", action="append", default=[], help="fnmatch pattern of a path the change meant to alter"
    )
    args = parser.parse_args()
    ignored = ALWAYS_IGNORED + tuple(args.ignore)
    a, b = files(args.before, ignored), files(args.after, ignored)
    common = sorted(set(a) & set(b))
    differing = [
        rel for rel in common if digest(a[rel]) != digest(b[rel]) and not same_content(a[rel], b[rel])
    ]
    only_before, only_after = sorted(set(a) - set(b)), sorted(set(b) - set(a))
    print(
        f"{len(common) - len(differing)} identical, {len(differing)} differing, {len(only_before)} only in {args.before}, {len(only_after)} only in {args.after} (ignored: {', '.join(ignored)})"
    )
    for title, rows in (
        ("differing", differing),
        (f"only in {args.before}", only_before),
        (f"only in {args.after}", only_after),
    ):
        for rel in rows:
            print(f"  {title}: {rel}")
    return 1 if differing or only_before or only_after else 0


if __name__ == "__main__":
    sys.exit(main())
