"""Self-reenactment's split and its warnings (uravatar.evaluation.reenactment)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from uravatar.evaluation.reenactment import (
    reenactment_split,
    reenactment_warnings,
    split_kind,
    summary,
    tracked_split,
    tracked_split_kind,
)
from uravatar.io.arrays import save_npz

OURS, ZERO, BASE = "Ours", "Zero", "Base"


def _table(psnr: dict[str, float]) -> pd.DataFrame:
    rows = [
        {"method": m, "split": split, "PSNR": p, "SSIM": 0.8, "L1": 0.03}
        for m, p in psnr.items()
        for split in ("tail", "spread")
    ]
    return summary(pd.DataFrame(rows), list(psnr))


def test_the_split_holds_out_a_tail_and_a_spread_sample_and_keeps_enough_to_train():
    held = reenactment_split(60)
    assert held[-9:].all() and held[4] and not held[0] and (~held).sum() >= 16
    assert not reenactment_split(18).any()  # too short: nothing held out


def test_warnings_name_the_subject_the_figure_and_the_cause():
    assert reenactment_warnings(_table({BASE: 24.0, ZERO: 21.0, OURS: 25.0}), OURS, BASE, ZERO, "clip") == []
    trailing = reenactment_warnings(_table({BASE: 24.69, ZERO: 20.85, OURS: 23.37}), OURS, BASE, ZERO, "clip")
    assert len(trailing) == 1 and "clip: the avatar trails the FLARE-style baseline by 1.32 dB" in trailing[0]
    bad = reenactment_warnings(_table({BASE: 24.0, ZERO: 19.5, OURS: 18.0}), OURS, BASE, ZERO, "clip")
    assert any("18.00 dB face PSNR (under 20.0 dB)" in w and "mesh_track" in w for w in bad)
    assert any("finetuning lowered the held-out PSNR (19.50 -> 18.00 dB)" in w for w in bad)
    assert np.isfinite(_table({OURS: 20.0})["PSNR_tail"]).all()


def test_frames_the_tracker_lost_are_neither_held_out_nor_trained_on(tmp_path):
    """A clip whose face leaves the picture for its last six frames: the tail is taken from the
    tracked frames, so every held-out frame has a tracked mesh to be rendered from."""
    valid = np.ones(41, bool)
    valid[35:] = False
    save_npz(tmp_path / "tracking.npz", valid=valid)
    kind = tracked_split_kind(tmp_path)
    assert set(kind[35:]) == {"untracked"} and "untracked" not in set(kind[:35])
    assert list(kind[:35]) == list(split_kind(35))
    assert np.array_equal(tracked_split(tmp_path), np.isin(kind, ("tail", "spread")))  # spelt out
    assert (kind == "tail").sum() == 6 and kind[34] == "tail"
