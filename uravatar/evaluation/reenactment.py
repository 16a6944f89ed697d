"""Self-reenactment of a real capture: the standard real-data measure of monocular head avatars
(e.g. INSTA, FLARE, SplattingAvatar report it), with no ground truth beyond the clip itself.

Frames of the clip are held out (:func:`reenactment_split`: a contiguous tail, which tests
expressions and poses the avatar never saw in order, and a spread sample, which tests
interpolation); light fit, finetune and the FLARE-style baseline are built from the rest
(``load_phone_subject(..., exclude=...)``). Every held-out frame is then rendered from its own
tracked pose, expression (its ΔG through the expression encoder), gaze and neck, under the
scan's fitted lights, and compared with the real frame on the face region (the tracked mesh's
face triangles ∩ the person mask): PSNR, SSIM and L1 on sRGB-encoded values in [0, 1], with no
gain fitted to the held-out frames. The baseline renders the tracked mesh of the same frame
with its fitted texture, BRDF and lights.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch

from uravatar.io.color import linear_to_srgb
from uravatar.model.losses import ssim_map


@dataclass(frozen=True)
class ReenactmentSettings:
    """Fields:
    tail_fraction: 0.15: the last 15 % of the selected frames are held out as one span.
    spread_every: 8: and every 8th frame of the rest (starting at spread_offset 4).
    min_train: 16 frames must remain to build the avatar from; fewer holds out nothing
        and the stage says so.
    """

    tail_fraction: float = 0.15
    spread_every: int = 8
    spread_offset: int = 4
    min_train: int = 16


def reenactment_split(count: int, settings: ReenactmentSettings = ReenactmentSettings()) -> np.ndarray:
    """[count] bool, True for the held-out frames (the tail and the spread sample)."""
    held = np.zeros(count, bool)
    tail = int(math.ceil(settings.tail_fraction * count))
    if count - tail < settings.min_train:
        return held
    held[count - tail :] = True
    spread = np.arange(settings.spread_offset, count - tail, settings.spread_every)
    held[spread] = True
    if (~held).sum() < settings.min_train:
        held[spread] = False
    return held


HELD_OUT_KINDS = ("tail", "spread")


def tracked_split_kind(mesh_track_dir, settings: ReenactmentSettings = ReenactmentSettings()) -> np.ndarray:
    """[K] "train", "tail", "spread" or "untracked" of a subject's frames: the split is made over
    the frames 04_mesh_track tracked, in order, so a frame without a face (it left the picture)
    is never held out nor trained on."""
    from pathlib import Path

    from uravatar.io.arrays import load_npz

    valid = np.asarray(load_npz(Path(mesh_track_dir) / "tracking.npz")["valid"], bool)
    kind = np.full(valid.shape, "untracked", dtype=object)
    kind[valid] = split_kind(int(valid.sum()), settings)
    return kind.astype(str)


def tracked_split(mesh_track_dir, settings: ReenactmentSettings = ReenactmentSettings()) -> np.ndarray:
    """[K] bool, the held-out frames of a subject (``tracked_split_kind``'s tail and spread)."""
    return is_held_out(tracked_split_kind(mesh_track_dir, settings))


def is_held_out(kind: np.ndarray) -> np.ndarray:
    """[K] bool: the split kinds (``split_kind``, ``tracked_split_kind``) that are held out."""
    return np.isin(kind, HELD_OUT_KINDS)


def split_kind(count: int, settings: ReenactmentSettings = ReenactmentSettings()) -> np.ndarray:
    """[count] "train", "tail" or "spread"."""
    held = reenactment_split(count, settings)
    kind = np.where(held, "spread", "train").astype(object)
    tail = int(math.ceil(settings.tail_fraction * count)) if held.any() else 0
    if tail:
        kind[count - tail :] = "tail"
    return kind.astype(str)


def to_srgb(image_linear: np.ndarray) -> np.ndarray:
    return np.asarray(linear_to_srgb(np.clip(np.asarray(image_linear, np.float64), 0.0, 1.0)), np.float64)


def frame_metrics(render_linear: np.ndarray, target_linear: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """PSNR (dB), SSIM and L1 on ``mask`` of sRGB-encoded [0, 1] images."""
    m = np.asarray(mask, bool)
    if not m.any():
        raise ValueError("the face region is empty")
    p, t = to_srgb(render_linear), to_srgb(target_linear)
    diff = p[m] - t[m]
    mse = float((diff**2).mean())
    zero = ~m[..., None]
    ssim = (
        ssim_map(
            torch.as_tensor(np.where(zero, 0.0, p))[None], torch.as_tensor(np.where(zero, 0.0, t))[None]
        )[0]
        .numpy()[m]
        .mean()
    )
    return {
        "PSNR": float(10.0 * np.log10(1.0 / max(mse, 1e-12))),
        "SSIM": float(ssim),
        "L1": float(np.abs(diff).mean()),
    }


def summary(per_frame: pd.DataFrame, order: list[str]) -> pd.DataFrame:
    """Mean PSNR / SSIM / L1 per method (rows in ``order``), over all held-out frames and per
    split kind (tail, spread)."""
    rows = []
    for method in order:
        sub = per_frame[per_frame["method"] == method]
        row = {"Method": method, "frames": int(len(sub))}
        for metric in ("PSNR", "SSIM", "L1"):
            row[metric] = float(sub[metric].mean())
        for kind in ("tail", "spread"):
            part = sub[sub["split"] == kind]
            row[f"PSNR_{kind}"] = float(part["PSNR"].mean()) if len(part) else float("nan")
        rows.append(row)
    return pd.DataFrame(rows)


@dataclass(frozen=True)
class ReenactmentThresholds:
    """When eval_real warns (docs/evaluate.md).

    Fields:
        min_psnr_db: 20.0: below it the avatar does not reproduce its own clip's face (the
            zero-shot prior scored 19.9 dB on the validation clip glasses_talking).
        baseline_margin_db: 0.0: ours trailing the FLARE-style baseline by more than this.
    """

    min_psnr_db: float = 20.0
    baseline_margin_db: float = 0.0


def reenactment_warnings(
    table: pd.DataFrame,
    ours: str,
    baseline: str,
    zero_shot: str | None,
    subject: str,
    thresholds: ReenactmentThresholds = ReenactmentThresholds(),
) -> list[str]:
    """The figures of ``summary``'s table that cross their thresholds, each with the likely cause."""
    psnr = table.set_index("Method")["PSNR"]
    out = []
    if psnr[ours] < thresholds.min_psnr_db:
        out.append(
            f"{subject}: the avatar reproduces its own held-out frames at {psnr[ours]:.2f} dB face PSNR (under {thresholds.min_psnr_db} dB): look at comparison.png; likely mis-tracked geometry (04_mesh_track/overlay.png) or lights that do not explain the clip (08_light_fit/renders.png)"
        )
    if psnr[ours] < psnr[baseline] - thresholds.baseline_margin_db:
        out.append(
            f"{subject}: the avatar trails the FLARE-style baseline by {psnr[baseline] - psnr[ours]:.2f} dB face PSNR ({psnr[ours]:.2f} vs {psnr[baseline]:.2f}): the universal prior draws this face less sharply than a texture fitted to the clip (its Gaussians are wider than the face's detail; more finetune steps did not narrow it on the validation clip), and with finetune.light_response_tie above 0 the finetune keeps the prior's light response rather than baking this clip's light in (0 replays the clip better under its own light and relights worse: docs/personalize.md): a larger model preset, or a prior trained on a larger corpus"
        )
    if zero_shot is not None and zero_shot in psnr and psnr[ours] < psnr[zero_shot]:
        out.append(
            f"{subject}: finetuning lowered the held-out PSNR ({psnr[zero_shot]:.2f} -> {psnr[ours]:.2f} dB): it over-fits the training frames; fewer finetune steps or a lower finetune.texture_lr_scale"
        )
    return out


def markdown(table: pd.DataFrame, caption: str) -> str:
    lines = [
        caption,
        "",
        "| method | frames | PSNR (dB) | SSIM | L1 | PSNR tail | PSNR spread |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for _, r in table.iterrows():
        lines.append(
            f"| {r['Method']} | {r['frames']} | {r['PSNR']:.2f} | {r['SSIM']:.4f} | {r['L1']:.4f} | {r['PSNR_tail']:.2f} | {r['PSNR_spread']:.2f} |"
        )
    return "\n".join(lines) + "\n"


__all__ = [
    "ReenactmentSettings",
    "ReenactmentThresholds",
    "reenactment_warnings",
    "reenactment_split",
    "tracked_split",
    "tracked_split_kind",
    "is_held_out",
    "HELD_OUT_KINDS",
    "split_kind",
    "frame_metrics",
    "summary",
    "markdown",
    "to_srgb",
]
