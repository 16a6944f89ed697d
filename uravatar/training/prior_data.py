"""The studio corpus as training samples of the universal prior.

One sample is one camera of one frame of one subject, under that frame's light pattern. Per
subject: T_mean, G_mean and ΔG from s02_uv (the prior's UV layout), the tracked head from
s01_track (L_geo), the sample table (s02_uv/samples.npz) and the capture's images and masks.

The prior works in the *body* frame of a subject: the guide mesh turns the head about the neck
pivot by the neck rotation and leaves the shoulders (``uravatar.model.guide_mesh``). The tracker
writes the head frame (head fixed, shoulders turned back). With p the pivot and R_n the neck
rotation, x_body = R_n (x_head − p) + p, so body → world is R_h R_nᵀ, t_h + R_h p − R_h R_nᵀ p.
Studio lights are points 1–2 m away; over a head they are distant lights with irradiance I / d².
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch import Tensor

from uravatar.geometry.camera import PinholeCamera
from uravatar.geometry.prior_layout import require_prior_layout
from uravatar.headmodel import topology as tpl
from uravatar.io.arrays import load_npz
from uravatar.io.errors import StageInputError
from uravatar.io.images import read_exr, read_png
from uravatar.render.lighting import DistantLights
from uravatar.studio.capture import IMAGE_PATTERN, MASK_PATTERN
from uravatar.studio.samples import SAMPLE_KEYS


@dataclass
class SubjectData:
    """One subject in memory. Maps [3, S, S] (T_mean, G_mean) and [F, 3, S, S] (ΔG) float32;
    tracked [F, V_h, 3] body-frame head vertices; images [N, H, W, 3], masks [N, H, W];
    per sample: frame [N], view [N], camera body → camera R [N, 3, 3], t [N, 3], K [N, 3, 3];
    light directions [N, L, 3] and irradiances [N, L, 3] (0 for unlit lights) in the body
    frame; gaze [F, 2, 3]; neck [F, 3]."""

    name: str
    t_mean: Tensor
    g_mean: Tensor
    delta_g: Tensor
    tracked: Tensor
    images: Tensor
    masks: Tensor
    frame: np.ndarray
    view: np.ndarray
    camera_R: Tensor
    camera_t: Tensor
    camera_K: Tensor
    light_directions: Tensor
    light_irradiance: Tensor
    gaze: Tensor
    neck: Tensor
    full_on: np.ndarray

    @property
    def count(self) -> int:
        return int(self.frame.size)


def body_to_world(head_R: np.ndarray, head_t: np.ndarray, neck: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per frame [F, 3, 3], [F, 3] body → world from head → world and the neck rotation."""
    pivot = np.asarray(tpl.NECK_PIVOT, np.float64)
    Rn = Rotation.from_rotvec(neck).as_matrix()
    R = head_R @ np.transpose(Rn, (0, 2, 1))
    t = head_t + head_R @ pivot - R @ pivot
    return R, t


def head_to_body(vertices: np.ndarray, neck: np.ndarray) -> np.ndarray:
    """Head-frame vertices [F, V, 3] → body frame."""
    pivot = np.asarray(tpl.NECK_PIVOT, np.float64)
    Rn = Rotation.from_rotvec(neck).as_matrix()
    return np.einsum("fij,fvj->fvi", Rn, vertices - pivot) + pivot


def resize_map_array(image: np.ndarray, size: int) -> np.ndarray:
    if image.shape[0] == size:
        return image
    return cv2.resize(
        image, (size, size), interpolation=cv2.INTER_AREA if image.shape[0] > size else cv2.INTER_LINEAR
    )


def load_subject(
    name: str,
    capture: Path,
    track: Path,
    uv: Path,
    map_size: int,
    delta_size: int,
    num_head_vertices: int,
    stage: str = "prior_train",
) -> SubjectData:
    """Reads one subject's s01_track, s02_uv and capture images (all samples)."""
    fix = f"rerun the studio chain of {name} (delete results/studio/{name})"
    try:
        table = load_npz(uv / "samples.npz")
        tracking = load_npz(track / "tracking.npz")
        delta = load_npz(uv / "delta_g.npz")
        t_mean = read_exr(uv / "t_mean.exr")[..., :3]
        g_mean = read_exr(uv / "g_mean.exr")[..., :3]
    except (OSError, ValueError, KeyError) as exc:
        raise StageInputError(
            stage, name, f"a studio artifact is missing or unreadable ({exc})", fix
        ) from exc
    missing = [k for k in SAMPLE_KEYS if k not in table]
    if missing:
        raise StageInputError(stage, name, f"{uv / 'samples.npz'} lacks {missing}", fix)
    require_prior_layout(delta, uv / "delta_g.npz", stage, name, fix)
    frame, view = table["frame"].astype(np.int64), table["view"].astype(np.int64)
    F = int(table["head_R"].shape[0])
    R_bw, t_bw = body_to_world(table["head_R"], table["head_t"], table["neck"])
    Rc, tc = table["camera_R"][view], table["camera_t"][view]
    cam_R = Rc @ R_bw[frame]
    cam_t = (Rc @ t_bw[frame][..., None])[..., 0] + tc
    # Lights in the body frame: directions from its origin, irradiance I / d².
    positions = np.einsum("fji,flj->fli", R_bw, table["light_positions"][None] - t_bw[:, None])  # [F, L, 3]
    distance = np.linalg.norm(positions, axis=-1, keepdims=True)
    irradiance = table["pattern_intensity"][table["frame_pattern"]] / distance**2  # [F, L, 3]
    first_view = np.array([np.flatnonzero(tracking["frame_of"] == f)[0] for f in range(F)])
    tracked = head_to_body(
        tracking["vertices"][first_view][:, :num_head_vertices].astype(np.float64), table["neck"]
    )
    height, width = (int(v) for v in table["image_size"])
    images = np.zeros((frame.size, height, width, 3), np.float32)
    masks = np.zeros((frame.size, height, width), np.float32)
    ids = [str(c) for c in table["camera_ids"]]
    for n, (f, v) in enumerate(zip(frame, view)):
        image_path, mask_path = (
            capture / IMAGE_PATTERN.format(camera=ids[v], frame=f),
            capture / MASK_PATTERN.format(camera=ids[v], frame=f),
        )
        try:
            images[n] = read_exr(image_path)[..., :3]
            m = read_png(mask_path)
        except Exception as exc:  # noqa: BLE001 - any decoder error is a bad capture
            raise StageInputError(
                stage, name, f"{image_path} or its mask is missing or unreadable ({type(exc).__name__})", fix
            ) from exc
        masks[n] = (m if m.ndim == 2 else m[..., 0]) > 127
    maps = np.stack([resize_map_array(d.astype(np.float32), delta_size) for d in delta["delta_g"]]).transpose(
        0, 3, 1, 2
    )
    f32 = dict(dtype=torch.float32)
    return SubjectData(
        name=name,
        t_mean=torch.as_tensor(resize_map_array(t_mean, map_size).transpose(2, 0, 1).copy(), **f32),
        g_mean=torch.as_tensor(resize_map_array(g_mean, map_size).transpose(2, 0, 1).copy(), **f32),
        delta_g=torch.as_tensor(maps, **f32),
        tracked=torch.as_tensor(tracked, **f32),
        images=torch.as_tensor(images),
        masks=torch.as_tensor(masks),
        frame=frame,
        view=view,
        camera_R=torch.as_tensor(cam_R, **f32),
        camera_t=torch.as_tensor(cam_t, **f32),
        camera_K=torch.as_tensor(table["camera_K"][view], **f32),
        light_directions=torch.as_tensor((positions / distance)[frame], **f32),
        light_irradiance=torch.as_tensor(irradiance[frame], **f32),
        gaze=torch.as_tensor(table["gaze"], **f32),
        neck=torch.as_tensor(table["neck"], **f32),
        full_on=np.asarray(table["full_on"], bool),
    )


@dataclass
class PriorBatch:
    """B samples: maps [B, 3, S, S], delta_g [B, 3, S', S'], gaze [B, 2, 3], neck [B, 3],
    cameras (B body-frame PinholeCameras), camera_center [B, 3], lights (B DistantLights),
    target [B, H, W, 3], mask [B, H, W], tracked [B, V_h, 3]."""

    t_mean: Tensor
    g_mean: Tensor
    delta_g: Tensor
    gaze: Tensor
    neck: Tensor
    cameras: list[PinholeCamera]
    camera_center: Tensor
    lights: list[DistantLights]
    target: Tensor
    mask: Tensor
    tracked: Tensor


class PriorCorpus:
    """Several subjects addressed by one flat sample index (subject-major)."""

    def __init__(self, subjects: list[SubjectData]) -> None:
        self.subjects = subjects
        self.offsets = np.cumsum([0] + [s.count for s in subjects])

    @property
    def count(self) -> int:
        return int(self.offsets[-1])

    def locate(self, index: int) -> tuple[SubjectData, int]:
        s = int(np.searchsorted(self.offsets, index, side="right") - 1)
        return self.subjects[s], int(index - self.offsets[s])

    def batch(self, indices: np.ndarray, device: torch.device | str = "cpu") -> PriorBatch:
        parts: dict[str, list] = {
            k: []
            for k in (
                "t_mean",
                "g_mean",
                "delta_g",
                "gaze",
                "neck",
                "cameras",
                "camera_center",
                "lights",
                "target",
                "mask",
                "tracked",
            )
        }
        for index in np.asarray(indices).tolist():
            subject, n = self.locate(int(index))
            f = int(subject.frame[n])
            R, t, K = subject.camera_R[n], subject.camera_t[n], subject.camera_K[n]
            height, width = subject.images.shape[1:3]
            parts["cameras"].append(
                PinholeCamera(K.to(device), R.to(device), t.to(device), int(width), int(height))
            )
            parts["camera_center"].append(-(R.T @ t))
            lit = subject.light_irradiance[n].abs().sum(-1) > 0
            parts["lights"].append(
                DistantLights(
                    subject.light_directions[n][lit].to(device), subject.light_irradiance[n][lit].to(device)
                )
            )
            for key, value in (
                ("t_mean", subject.t_mean),
                ("g_mean", subject.g_mean),
                ("delta_g", subject.delta_g[f]),
                ("gaze", subject.gaze[f]),
                ("neck", subject.neck[f]),
                ("target", subject.images[n]),
                ("mask", subject.masks[n]),
                ("tracked", subject.tracked[f]),
            ):
                parts[key].append(value)
        stacked = {k: torch.stack(v).to(device) for k, v in parts.items() if k not in ("cameras", "lights")}
        return PriorBatch(cameras=parts["cameras"], lights=parts["lights"], **stacked)
