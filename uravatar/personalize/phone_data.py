"""A phone scan as the universal prior sees it (URAvatar Sec. 3.3): the subject's T_mean, G_mean
and per-frame ΔG in the prior's UV layout (06_uv/prior/), every used frame's linear image, person
mask and face-region mask, its camera, gaze and neck rotation — all in the subject's body frame
(``uravatar.training.prior_data``: x_body = R_n (x_head − p) + p).

Frames come from the neutral orbit by default: the head is still in the world there, so the
scene's light is one fixed set of distant lights in the neutral head frame (07_light_init's frame)
and the neck rotation is zero, which makes that frame the body frame too. Finetuning also uses
the expression frames, assuming the body stays where it was in the orbit (the synthetic world's
subject does: only the neck turns), so the same lights hold in the body frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from uravatar.appearance.face_region import template_face_region
from uravatar.appearance.screen import camera_from_pose
from uravatar.geometry.camera import PinholeCamera
from uravatar.geometry.head_template import HeadTemplate
from uravatar.geometry.prior_layout import require_prior_layout
from uravatar.geometry.rasterizer import rasterize_screen
from uravatar.io.arrays import load_npz
from uravatar.io.errors import StageInputError
from uravatar.io.images import read_exr, read_png
from uravatar.tracking.losses import project
from uravatar.training.prior_data import SubjectData, body_to_world, head_to_body, resize_map_array


def _load(path: Path, stage: str, subject: str, rerun: str) -> dict[str, np.ndarray]:
    try:
        return load_npz(path)
    except (OSError, ValueError) as exc:
        raise StageInputError(
            stage,
            subject,
            f"{path} is missing or unreadable ({exc})",
            f"rerun {rerun} (delete results/subjects/{subject}/{rerun})",
        ) from exc


def read_prior_maps(uv: Path, subject: str, stage: str) -> tuple[np.ndarray, np.ndarray]:
    """T_mean and G_mean [S, S, 3] of 06_uv/prior/ (the prior's UV layout); unreadable maps are a
    ``StageInputError`` of ``stage``."""
    try:
        return read_exr(Path(uv) / "prior" / "t_mean.exr")[..., :3], read_exr(
            Path(uv) / "prior" / "g_mean.exr"
        )[..., :3]
    except Exception as exc:  # noqa: BLE001 - any reader error: the stage must be rerun
        raise StageInputError(
            stage,
            subject,
            f"{Path(uv) / 'prior'} lacks the prior-layout maps ({type(exc).__name__}: {exc})",
            f"rerun uv_unwrap with --prior-uv-size (delete results/subjects/{subject}/06_uv)",
        ) from exc


def select_frames(
    frame_ids: np.ndarray, static: np.ndarray, count: int, neutral_only: bool = True
) -> np.ndarray:
    """Up to ``count`` of ``frame_ids`` spread evenly over the neutral orbit (every frame when
    not ``neutral_only`` or when the capture has no neutral segment)."""
    pool = frame_ids[static[frame_ids]] if neutral_only and static[frame_ids].any() else frame_ids
    picks = np.unique(np.linspace(0, len(pool) - 1, min(count, len(pool))).round().astype(int))
    return pool[picks]


def scaled_intrinsics(K: np.ndarray, scale: float) -> np.ndarray:
    """Intrinsics of an image resampled by ``scale`` (pixel centres at integers: c' = (c + ½) s − ½)."""
    out = np.array(K, np.float64)
    out[:2, :2] *= scale
    out[:2, 2] = (out[:2, 2] + 0.5) * scale - 0.5
    return out


def face_region_mask(
    vertices_cam: np.ndarray, faces: np.ndarray, K: np.ndarray, height: int, width: int
) -> np.ndarray:
    """[H, W] bool pixels covered by ``faces`` of camera-frame vertices [V, 3]."""
    v = torch.as_tensor(vertices_cam, dtype=torch.float32)
    pixels = project(v[None], torch.as_tensor(K[None], dtype=torch.float32))[0]
    return (rasterize_screen(pixels, v[:, 2], torch.as_tensor(faces), height, width).triangle_id >= 0).numpy()


# The step arguments (argparse dests) that name those folders, in PhoneStages' field order.
PHONE_STAGE_ARGUMENTS = ("ingest", "landmarks", "head_pose", "mesh_track", "uv", "light_init")


@dataclass(frozen=True)
class PhoneStages:
    """The stage folders of one phone subject that the avatar's stages (light_fit, finetune,
    baseline_fit, eval_real) read: 00_ingest, 01_landmarks, 03_head_pose, 04_mesh_track, 06_uv,
    07_light_init."""

    ingest: Path
    landmarks: Path
    head_pose: Path
    mesh_track: Path
    uv: Path
    light_init: Path

    @classmethod
    def from_args(cls, args: Any) -> PhoneStages:
        """From a step's parsed ``--ingest --landmarks --head-pose --mesh-track --uv --light-init``."""
        return cls(*(Path(getattr(args, name)) for name in PHONE_STAGE_ARGUMENTS))


def _chosen_frames(
    delta_frames: np.ndarray,
    static: np.ndarray,
    max_frames: int,
    neutral_only: bool,
    exclude: np.ndarray | None,
    frame_ids: np.ndarray | None,
    subject: str,
    stage: str,
) -> np.ndarray:
    """``frame_ids`` when given (each must have a ΔG), else up to ``max_frames`` spread over the
    frames with a ΔG, less ``exclude``."""
    if frame_ids is not None:
        missing = np.setdiff1d(frame_ids, delta_frames)
        if missing.size:
            raise StageInputError(
                stage,
                subject,
                f"06_uv has no ΔG of frames {missing.tolist()}",
                "rerun uv_unwrap on the current 04_mesh_track",
            )
        return np.asarray(frame_ids, np.int64)
    pool = delta_frames if exclude is None else delta_frames[~np.asarray(exclude, bool)[delta_frames]]
    return select_frames(pool, static, max_frames, neutral_only)


def _read_frame(
    stages: PhoneStages, k: int, image_scale: float, subject: str, stage: str
) -> tuple[np.ndarray, np.ndarray]:
    """00_ingest's linear image [H, W, 3] and 01_landmarks' person mask [H, W] of frame ``k``,
    resampled by ``image_scale`` (area filter)."""
    image_path, mask_path = (
        stages.ingest / "linear" / f"{k:05d}.exr",
        stages.landmarks / "masks" / f"{k:05d}.png",
    )
    try:
        image = read_exr(image_path)[..., :3].astype(np.float32)
        mask = read_png(mask_path)
    except Exception as exc:  # noqa: BLE001
        raise StageInputError(
            stage,
            subject,
            f"{image_path} or {mask_path} is missing or unreadable",
            "rerun ingest and landmarks",
        ) from exc
    mask = (mask if mask.ndim == 2 else mask[..., 0]) > 127
    if image_scale != 1.0:
        size = (max(8, round(image.shape[1] * image_scale)), max(8, round(image.shape[0] * image_scale)))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        mask = cv2.resize(mask.astype(np.float32), size, interpolation=cv2.INTER_AREA) > 0.5
    return image, mask


def _per_sample(array: np.ndarray, count: int) -> torch.Tensor:
    """One light set [K, 3] repeated for ``count`` samples, float32."""
    array = np.asarray(array, np.float64)
    return torch.as_tensor(np.broadcast_to(array, (count, *array.shape)).copy(), dtype=torch.float32)


def load_phone_subject(
    subject: str,
    stages: PhoneStages,
    template: HeadTemplate,
    map_size: int,
    delta_size: int,
    max_frames: int,
    stage: str,
    neutral_only: bool = True,
    image_scale: float = 1.0,
    exclude: np.ndarray | None = None,
    frame_ids: np.ndarray | None = None,
) -> tuple[SubjectData, np.ndarray, np.ndarray]:
    """(the subject's frames as prior samples, face-region masks [N, H, W], the 00_ingest ids of
    the frames [N]). The samples carry 07_light_init's lights as their light. ``image_scale`` < 1
    resamples frames and masks (area filter) and scales the intrinsics to match. ``exclude``
    [K] bool: frames never taken (the self-reenactment hold-out, uravatar.evaluation.
    reenactment); ``frame_ids``: exactly these frames instead of a selection."""
    track = _load(stages.mesh_track / "tracking.npz", stage, subject, "04_mesh_track")
    poses = _load(stages.head_pose / "poses.npz", stage, subject, "03_head_pose")
    delta = _load(stages.uv / "prior" / "delta_g.npz", stage, subject, "06_uv")
    rerun = f"rerun uv_unwrap (delete results/subjects/{subject}/06_uv)"
    require_prior_layout(delta, stages.uv / "prior" / "delta_g.npz", stage, subject, rerun)
    init = _load(stages.light_init / "lights_init.npz", stage, subject, "07_light_init")
    t_mean, g_mean = read_prior_maps(stages.uv, subject, stage)
    delta_frames = np.asarray(delta["frame"], np.int64)
    static = np.asarray(track["static"], bool)
    frames = _chosen_frames(
        delta_frames, static, max_frames, neutral_only, exclude, frame_ids, subject, stage
    )
    rows = np.searchsorted(delta_frames, frames)
    neck, gaze = np.asarray(poses["neck"], np.float64)[frames], np.asarray(poses["gaze"], np.float64)[frames]
    cam_R, cam_t = body_to_world(track["head_R"][frames], track["head_t"][frames], neck)  # body → camera
    tracked_head = head_to_body(track["vertices"][frames].astype(np.float64), neck)
    Ks = np.stack([scaled_intrinsics(track["K"][k], image_scale) for k in frames])
    region = template_face_region(template)
    face_faces = template.faces[(template.face_material == 0) & region[template.faces].all(1)]
    images, masks, face_masks = [], [], []
    for i, k in enumerate(frames):
        image, mask = _read_frame(stages, int(k), image_scale, subject, stage)
        vertices_cam = tracked_head[i] @ cam_R[i].T + cam_t[i]
        face_masks.append(face_region_mask(vertices_cam, face_faces, Ks[i], *image.shape[:2]) & mask)
        images.append(image)
        masks.append(mask)
    f32 = dict(dtype=torch.float32)
    count = len(frames)
    deltas = [resize_map_array(d.astype(np.float32), delta_size) for d in delta["delta_g"][rows]]
    data = SubjectData(
        name=subject,
        t_mean=torch.as_tensor(resize_map_array(t_mean, map_size).transpose(2, 0, 1).copy(), **f32),
        g_mean=torch.as_tensor(resize_map_array(g_mean, map_size).transpose(2, 0, 1).copy(), **f32),
        delta_g=torch.as_tensor(np.stack(deltas).transpose(0, 3, 1, 2), **f32),
        tracked=torch.as_tensor(tracked_head[:, : template.num_head_vertices], **f32),
        images=torch.as_tensor(np.stack(images)),
        masks=torch.as_tensor(np.stack(masks), **f32),
        frame=np.arange(count),
        view=np.zeros(count, np.int64),
        camera_R=torch.as_tensor(cam_R, **f32),
        camera_t=torch.as_tensor(cam_t, **f32),
        camera_K=torch.as_tensor(Ks, **f32),
        light_directions=_per_sample(init["directions"], count),
        light_irradiance=_per_sample(init["intensities"], count),
        gaze=torch.as_tensor(gaze, **f32),
        neck=torch.as_tensor(neck, **f32),
        full_on=np.ones(count, bool),
    )
    return data, np.stack(face_masks), frames


def sample_cameras(subject: SubjectData) -> list[PinholeCamera]:
    """Each sample's body → camera pinhole at the samples' image size (float64)."""
    height, width = subject.images.shape[1:3]
    return [
        camera_from_pose(
            subject.camera_R[i].numpy(),
            subject.camera_t[i].numpy(),
            subject.camera_K[i].numpy(),
            width,
            height,
        )
        for i in range(subject.count)
    ]
