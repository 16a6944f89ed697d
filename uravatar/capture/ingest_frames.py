"""00_ingest's ``frames.csv``, read in one place.

The table has one row per source frame (``uravatar.capture.ingest_writer.CSV_COLUMNS``); the rows with
``output`` ≥ 0 are the frames 00_ingest wrote, as ``frames/{output:05d}.png``. Every later stage
that needs the source frame index, the timestamps or the segment labels of those frames reads
them through :func:`read_ingested_frames`, so the table is parsed and checked the same way
everywhere (``selected`` and ``output`` must agree, outputs are 0..K-1).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from uravatar.io.errors import StageInputError

FRAMES_CSV = "frames.csv"
REQUIRED_COLUMNS = ("index", "timestamp_s", "output", "segment")


@dataclass(frozen=True)
class IngestedFrames:
    """The written frames in output order.

    Fields:
        source_index: [K] int64, the frame's index in the source video or bundle.
        timestamp_s: [K] float64 seconds (NaN where the source gives none).
        segment: [K] str, the capture's segment label ("" where it has none).
    """

    source_index: np.ndarray
    timestamp_s: np.ndarray
    segment: np.ndarray

    @property
    def count(self) -> int:
        return len(self.source_index)

    def times_or_indices(self) -> np.ndarray:
        """The timestamps where every one is known and they increase, else 0, 1, 2, ..."""
        t = self.timestamp_s
        if len(t) and np.isfinite(t).all() and np.all(np.diff(t) > 0):
            return t.astype(np.float64)
        return np.arange(self.count, dtype=np.float64)


def read_ingested_frames(ingest_dir: str | Path, subject: str, stage: str) -> IngestedFrames | None:
    """The frames 00_ingest wrote, from ``<ingest_dir>/frames.csv``; None when the folder has no
    table. An unreadable or inconsistent table is a ``StageInputError`` of ``stage``."""
    path = Path(ingest_dir) / FRAMES_CSV
    if not path.is_file():
        return None
    fix = f"rerun the ingest stage (delete results/subjects/{subject}/00_ingest)"
    try:
        table = pd.read_csv(path, keep_default_na=False, na_values=[""], dtype={"segment": str})
    except (OSError, ValueError, pd.errors.ParserError) as exc:
        raise StageInputError(stage, subject, f"{path} is unreadable ({exc})", fix) from exc
    missing = [c for c in REQUIRED_COLUMNS if c not in table.columns]
    if missing:
        raise StageInputError(stage, subject, f"{path} lacks the columns {missing}", fix)
    written = table["output"].fillna(-1).astype(np.int64) >= 0
    if "selected" in table.columns and not np.array_equal(
        table["selected"].astype(bool).to_numpy(), written.to_numpy()
    ):
        raise StageInputError(stage, subject, f"{path}: the selected and output columns disagree", fix)
    chosen = table[written].sort_values("output")
    outputs = chosen["output"].astype(np.int64).to_numpy()
    if not np.array_equal(outputs, np.arange(len(outputs))):
        raise StageInputError(
            stage,
            subject,
            f"{path} numbers its written frames {outputs[:5].tolist()}..., not 0..{len(outputs) - 1}",
            fix,
        )
    return IngestedFrames(
        source_index=chosen["index"].astype(np.int64).to_numpy(),
        timestamp_s=pd.to_numeric(chosen["timestamp_s"], errors="coerce").to_numpy(np.float64),
        segment=chosen["segment"].fillna("").astype(str).to_numpy(dtype=object),
    )
