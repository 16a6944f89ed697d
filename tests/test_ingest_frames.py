"""00_ingest's frames.csv has one reader (uravatar.capture.ingest_frames) with one set of checks."""

from __future__ import annotations

import numpy as np
import pytest

from uravatar.capture.ingest_frames import FRAMES_CSV, read_ingested_frames
from uravatar.io.errors import StageInputError

HEADER = "index,timestamp_s,sharpness,selected,reason,output,segment\n"


def _write(folder, rows: str):
    folder.mkdir(exist_ok=True)
    (folder / FRAMES_CSV).write_text(HEADER + rows)
    return folder


def test_written_frames_come_in_output_order_with_their_source_index_time_and_segment(tmp_path):
    rows = "0,0.0,1,False,duplicate,-1,neutral_orbit\n5,0.5,1,True,sharpest_in_bin,1,expression\n2,0.2,1,True,sharpest_in_bin,0,neutral_orbit\n7,,1,True,sharpest_in_bin,2,\n"
    frames = read_ingested_frames(_write(tmp_path / "a", rows), "s", "head_pose")
    assert frames.count == 3
    assert frames.source_index.tolist() == [2, 5, 7]
    assert frames.segment.tolist() == ["neutral_orbit", "expression", ""]
    assert np.isnan(frames.timestamp_s[2]) and frames.times_or_indices().tolist() == [
        0.0,
        1.0,
        2.0,
    ]  # a missing time: indices
    assert read_ingested_frames(tmp_path / "none", "s", "head_pose") is None


@pytest.mark.parametrize(
    "rows, problem",
    [
        ("0,0.0,1,True,sharpest_in_bin,-1,\n", "selected and output columns disagree"),
        ("0,0.0,1,True,sharpest_in_bin,1,\n", "numbers its written frames"),
    ],
)
def test_an_inconsistent_table_names_the_stage_and_the_rerun(tmp_path, rows, problem):
    with pytest.raises(StageInputError, match=problem) as caught:
        read_ingested_frames(_write(tmp_path / "b", rows), "subject_x", "mesh_track")
    assert (
        "[mesh_track]" in str(caught.value)
        and "subject_x" in str(caught.value)
        and "00_ingest" in str(caught.value)
    )
