"""The Gaussian rendering core against the mesh ground-truth renderer on a synthetic head."""

from __future__ import annotations

import numpy as np
import torch

from uravatar.geometry.camera import PinholeCamera
from uravatar.io.color import linear_to_srgb_uint8
from uravatar.io.images import contact_sheet, write_png
from uravatar.synth.gaussian_check import relight_check
from uravatar.synth.subject import build_subject


def test_surface_gaussians_relit_resemble_ground_truth(micro_preset, tmp_path):
    subject = build_subject(7, micro_preset)
    camera = PinholeCamera.look_at(
        [0.12, 0.03, 0.45],
        [0.0, -0.01, 0.0],
        [0.0, 1.0, 0.0],
        210.0,
        210.0,
        47.5,
        63.5,
        96,
        128,
        dtype=torch.float64,
    )
    check = relight_check(subject, camera, np.array([0.4, 0.5, 1.0]), 3.0, uv_size=128, eye_uv_size=32)
    write_png(
        tmp_path / "relight_check.png",
        contact_sheet([linear_to_srgb_uint8(check.gaussian), linear_to_srgb_uint8(check.truth)], 2),
    )
    mean = float(check.truth[check.mask].mean())
    print(f"masked MAE {check.mae:.4f} (mean {mean:.4f}); flat-grey baseline {check.baseline_mae:.4f}")
    assert check.mask.mean() > 0.3
    # Shadows and subsurface diffusion are in the GT only, so a few percent remain.
    assert check.mae < 0.15 * mean
    assert check.mae < 0.35 * check.baseline_mae
