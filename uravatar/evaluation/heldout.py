"""Held-out relighting captures and their ground truth, aligned with a subject's body frame
(the paper's Table 1 protocol, docs/evaluate.md).

The avatar and the baseline live in the subject's body frame: the tracked neutral head frame of
the phone scan (docs/personalize.md). The synthetic world's held-out captures are in its world
frame. Evaluation (which, unlike pipeline steps, may read ground truth) aligns the two from the
phone frames of the neutral orbit: for each, head → world = (world → camera, ground truth)⁻¹ ∘
(head → camera, 04_mesh_track); the rigid transforms are combined by a chordal rotation mean and
the mean translation. Held-out cameras, environment maps and ground-truth meshes are then mapped
into the body frame with it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from scipy.spatial.transform import Rotation

from uravatar.appearance.geometry_maps import position_maps
from uravatar.appearance.uv_atlas import atlas_texels
from uravatar.capture.ingest_frames import FRAMES_CSV, read_ingested_frames
from uravatar.geometry.camera import PinholeCamera
from uravatar.geometry.head_template import HeadTemplate
from uravatar.headmodel import topology as tpl
from uravatar.headmodel.rig import gaze_directions, neck_rotation
from uravatar.io.arrays import load_npz
from uravatar.io.errors import StageInputError
from uravatar.io.images import read_exr
from uravatar.studio.uv_layout import template_uv_atlas

NECK_COLUMNS = ("neck_yaw", "neck_pitch", "neck_roll")
GAZE_COLUMNS = ("gaze_left_yaw", "gaze_left_pitch", "gaze_right_yaw", "gaze_right_pitch")


@dataclass(frozen=True)
class Rigid:
    """x' = R x + t."""

    R: np.ndarray
    t: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points, np.float64) @ self.R.T + self.t

    def inverse(self) -> Rigid:
        return Rigid(self.R.T, -self.R.T @ self.t)

    def compose(self, other: Rigid) -> Rigid:
        """self ∘ other (apply ``other`` first)."""
        return Rigid(self.R @ other.R, self.R @ other.t + self.t)


def mean_rigid(rotations: np.ndarray, translations: np.ndarray) -> Rigid:
    """The mean of rigid transforms [N, 3, 3], [N, 3]: chordal rotation mean, mean translation."""
    R = Rotation.from_matrix(np.asarray(rotations, np.float64)).mean().as_matrix()
    return Rigid(R, np.asarray(translations, np.float64).mean(0))


def world_to_head(
    head_R: np.ndarray, head_t: np.ndarray, world_R: np.ndarray, world_t: np.ndarray
) -> tuple[Rigid, np.ndarray]:
    """World → head from frames [N] whose head is still in the world: (T_cam←head)⁻¹ ∘ T_cam←world
    per frame, averaged. Returns it and the per-frame rotation spread (degrees, [N])."""
    Rs = np.swapaxes(head_R, 1, 2) @ world_R
    ts = np.einsum("nji,nj->ni", head_R, world_t - head_t)
    mean = mean_rigid(Rs, ts)
    spread = np.degrees(np.linalg.norm(Rotation.from_matrix(Rs @ mean.R.T).as_rotvec(), axis=1))
    return mean, spread


def phone_alignment(
    mesh_track: Path, ingest: Path, truth: Path, subject: str, stage: str
) -> tuple[Rigid, dict]:
    """World → body (the tracked neutral head frame) of a synthetic phone scan, from its
    neutral-orbit frames (04_mesh_track's head → camera and the true world → camera of
    ground_truth/cameras.json, matched through 00_ingest/frames.csv). Returns it and figures."""
    try:
        track = load_npz(Path(mesh_track) / "tracking.npz")
        cameras = json.loads((Path(truth) / "cameras.json").read_text())["frames"]
    except (OSError, ValueError, KeyError) as exc:
        raise StageInputError(
            stage,
            subject,
            f"alignment inputs are missing or unreadable ({exc})",
            "rerun ingest / mesh_track, or regenerate the synthetic subject",
        ) from exc
    ingested = read_ingested_frames(ingest, subject, stage)
    if ingested is None:
        raise StageInputError(stage, subject, f"{Path(ingest) / FRAMES_CSV} does not exist", "rerun ingest")
    video_index = ingested.source_index
    by_frame = {int(c["frame"]): c for c in cameras}
    static = np.asarray(track["static"], bool)
    usable = static & np.asarray(track.get("valid", np.ones_like(static)), bool)
    picks = np.flatnonzero(usable if usable.any() else np.ones_like(static))
    picks = picks[[int(video_index[k]) in by_frame for k in picks]]
    if len(picks) == 0:
        raise StageInputError(
            stage,
            subject,
            "no tracked frame matches a ground-truth camera",
            "check that 00_ingest/frames.csv belongs to this capture",
        )
    world_R = np.stack([np.asarray(by_frame[int(video_index[k])]["R"], np.float64) for k in picks])
    world_t = np.stack([np.asarray(by_frame[int(video_index[k])]["t"], np.float64) for k in picks])
    rigid, spread = world_to_head(track["head_R"][picks], track["head_t"][picks], world_R, world_t)
    figures = {
        "alignment_frames": int(len(picks)),
        "alignment_rotation_deg": float(
            np.degrees(np.linalg.norm(Rotation.from_matrix(rigid.R).as_rotvec()))
        ),
        "alignment_translation_mm": float(np.linalg.norm(rigid.t) * 1e3),
        "alignment_spread_deg_max": float(spread.max()),
    }
    return rigid, figures


@dataclass
class HeldoutImage:
    """One held-out image in the body frame (ground truth included)."""

    environment: str
    view: int
    frame: int
    image: np.ndarray  # [H, W, 3] linear capture
    alpha: np.ndarray  # [H, W] float GT matte
    camera: PinholeCamera  # body → camera (float64)
    vertices: np.ndarray  # [V, 3] GT mesh, body frame (posed: neck applied)
    vertices_head: np.ndarray  # [V, 3] GT mesh, head frame (neck undone)
    neck: np.ndarray  # [3] axis-angle, body frame, about tpl.NECK_PIVOT
    gaze: np.ndarray  # [2, 3] unit directions, head frame expressed in the body frame
    exposure: float


@dataclass
class HeldoutEnvironment:
    name: str
    env: np.ndarray  # [H, W, 3] lat-long, world frame
    env_rotation: np.ndarray  # [3, 3] world → body (Avatar.environment_lighting's rotation)
    exposure: float
    images: list[HeldoutImage]


def neck_axis_angle(yaw_pitch_roll: np.ndarray, world_to_body: np.ndarray | None = None) -> np.ndarray:
    """The synthetic neck (yaw, pitch, roll; uravatar.headmodel.rig.neck_rotation, a head → world
    rotation about NECK_PIVOT) as our axis-angle [3] (uravatar.capture.pose_angles.neck_rotations),
    expressed in the body frame when ``world_to_body`` [3, 3] is given (conjugation)."""
    N = neck_rotation(np.asarray(yaw_pitch_roll, np.float64))
    if world_to_body is not None:
        A = np.asarray(world_to_body, np.float64)
        N = A @ N @ A.T
    return Rotation.from_matrix(N).as_rotvec()


def unpose_neck(vertices: np.ndarray, yaw_pitch_roll: np.ndarray) -> np.ndarray:
    """World-frame posed vertices [V, 3] with the neck rotation undone (about NECK_PIVOT)."""
    N = neck_rotation(np.asarray(yaw_pitch_roll, np.float64))
    pivot = np.asarray(tpl.NECK_PIVOT, np.float64)
    return (np.asarray(vertices, np.float64) - pivot) @ N + pivot  # Nᵀ (x − p) + p, row form


def body_camera(
    world_R: np.ndarray, world_t: np.ndarray, K: np.ndarray, width: int, height: int, world_to_body: Rigid
) -> PinholeCamera:
    """A world → camera camera re-expressed as body → camera."""
    cam = Rigid(np.asarray(world_R, np.float64), np.asarray(world_t, np.float64)).compose(
        world_to_body.inverse()
    )
    f64 = lambda a: torch.as_tensor(np.asarray(a, np.float64))  # noqa: E731
    return PinholeCamera(
        K=f64(K), R=f64(cam.R), t=f64(cam.t).reshape(3), width=int(width), height=int(height)
    )


def read_heldout(
    capture_dir: Path, truth_dir: Path, world_to_body: Rigid, subject: str, stage: str
) -> HeldoutEnvironment:
    """One held-out environment (capture + ground truth) in the body frame."""
    capture_dir, truth_dir = Path(capture_dir), Path(truth_dir)
    try:
        calibration = json.loads((capture_dir / "calibration.json").read_text())
        masks = load_npz(truth_dir / "masks.npz")
        meshes = load_npz(truth_dir / "meshes.npz")["vertices"]
        poses = pd.read_csv(truth_dir / "poses.csv")
        env = read_exr(truth_dir / "environment.exr")[..., :3]
    except (OSError, ValueError, KeyError) as exc:
        raise StageInputError(
            stage,
            subject,
            f"held-out capture {capture_dir} or its ground truth {truth_dir} is incomplete ({exc})",
            "regenerate the synthetic subject",
        ) from exc
    cameras = {int(c["id"]): c for c in calibration["cameras"]}
    exposure = float(calibration.get("exposure", 1.0))
    A = world_to_body
    images = []
    for alpha, view, frame in zip(masks["alpha"], masks["view"], masks["frame"]):
        view, frame = int(view), int(frame)
        c = cameras[view]
        try:
            image = read_exr(capture_dir / "images" / f"cam{view:02d}" / f"{frame:06d}.exr")[..., :3]
        except Exception as exc:  # noqa: BLE001 - any reader error: the capture is incomplete
            raise StageInputError(
                stage,
                subject,
                f"held-out image cam{view:02d}/{frame:06d} of {capture_dir} is unreadable",
                "regenerate the synthetic subject",
            ) from exc
        row = poses.loc[poses["frame"] == frame]
        ypr = row[list(NECK_COLUMNS)].to_numpy(np.float64)[0]
        eyes = row[list(GAZE_COLUMNS)].to_numpy(np.float64)[0].reshape(2, 2)
        world = np.asarray(meshes[frame], np.float64)
        images.append(
            HeldoutImage(
                environment=capture_dir.name,
                view=view,
                frame=frame,
                image=image,
                alpha=alpha.astype(np.float32) / 255.0,
                camera=body_camera(c["R"], c["t"], c["K"], c["width"], c["height"], A),
                vertices=A.apply(world),
                vertices_head=A.apply(unpose_neck(world, ypr)),
                neck=neck_axis_angle(ypr, A.R),
                gaze=gaze_directions(eyes) @ A.R.T,
                exposure=exposure,
            )
        )
    return HeldoutEnvironment(capture_dir.name, env, A.R, exposure, images)


def prior_delta_g(
    vertices_head: np.ndarray, neutral_head: np.ndarray, template: HeadTemplate, size: int
) -> np.ndarray:
    """ΔG [S, S, 3] in the prior's UV layout (uv_unwrap's prior/ maps: the template grid's UVs):
    position map of ``vertices_head`` minus that of ``neutral_head`` (both head frame)."""
    texels = atlas_texels(template_uv_atlas(template, size))  # texel faces index template.faces
    return position_maps(vertices_head, template.faces, texels) - position_maps(
        neutral_head, template.faces, texels
    )


__all__ = [
    "HeldoutEnvironment",
    "HeldoutImage",
    "Rigid",
    "body_camera",
    "mean_rigid",
    "neck_axis_angle",
    "phone_alignment",
    "prior_delta_g",
    "read_heldout",
    "unpose_neck",
    "world_to_head",
]
