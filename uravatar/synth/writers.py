"""Writes synthetic captures in the capture-bundle layout, and their hidden ground truth.

Capture bundle (what a real capture would carry; pipeline steps read only this):
    phone:  capture/video.mp4, capture/capture.json, capture/landmarks.npz, capture/masks.npz
    studio: capture/images/cam{id}/{frame:06d}.exr (linear), capture/masks/cam{id}/{frame:06d}.png,
            capture/calibration.json (COLMAP-style K, R, t: x_cam = R x_world + t),
            capture/lights.json, capture/landmarks.npz, capture/capture.json
Provided landmarks and masks are perturbed copies of the truth, flagged `"exact": false`.
Ground truth (tests and evaluation only): ground_truth/ with cameras, meshes, poses, material
maps, lights, exact landmarks and masks.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from uravatar.headmodel import topology as tpl
from uravatar.headmodel.rig import Pose
from uravatar.io.arrays import save_npz
from uravatar.io.atomic import atomic_path, atomic_write_json, atomic_write_text
from uravatar.io.capture_format import CAPTURE_FORMAT, CAPTURE_VERSION
from uravatar.io.color import linear_to_srgb_uint8
from uravatar.io.images import contact_sheet, write_exr, write_png
from uravatar.io.mp4 import open_mp4_writer
from uravatar.synth.phone_scan import HeldoutFrame, PhoneFrame, PhoneScanSettings, sensor_noise
from uravatar.synth.studio import StudioCapture
from uravatar.synth.subject import Subject
from uravatar.synth.textures import MaterialMaps

LANDMARK_LAYOUT = "uravatar-70"
CONTACT_SHEET_FRAMES = 8
# Confidence a detector would report for visible and occluded points.
PROVIDED_CONFIDENCE = (0.9, 0.15)


def write_material_maps(folder: Path, maps: MaterialMaps) -> None:
    for name in ("albedo", "roughness", "specular", "scatter", "eye_albedo", "eye_roughness", "eye_specular"):
        write_exr(folder / f"{name}.exr", getattr(maps, name), half=False)


def perturb_landmarks(
    points: np.ndarray, visible: np.ndarray, sigma_px: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    noisy = points + sigma_px * rng.standard_normal(points.shape)
    confidence = np.where(visible, PROVIDED_CONFIDENCE[0], PROVIDED_CONFIDENCE[1]) * rng.uniform(
        0.9, 1.0, visible.shape
    )
    return noisy.astype(np.float32), confidence.astype(np.float32)


def provided_entries(**shapes: str) -> dict:
    """capture.json's entries for the bundle's provided landmarks.npz and masks.npz (perturbed,
    so not exact); ``landmarks_shape`` / ``masks_shape`` describe arrays with more than one view."""
    landmarks = {
        "file": "landmarks.npz",
        "provided": True,
        "exact": False,
        "layout": LANDMARK_LAYOUT,
        "count": tpl.NUM_LANDMARKS,
    }
    masks = {"file": "masks.npz", "provided": True, "exact": False}
    if "landmarks_shape" in shapes:
        landmarks["shape"] = shapes["landmarks_shape"]
    if "masks_shape" in shapes:
        masks["shape"] = shapes["masks_shape"]
    return {"landmarks": landmarks, "masks": masks}


def perturb_mask(alpha: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A segmentation network's mask: thresholded, boundary shifted by a pixel, ragged."""
    mask = (alpha > 0.5).astype(np.uint8) * 255
    kernel = np.ones((3, 3), np.uint8)
    choice = rng.integers(3)
    if choice == 1:
        mask = cv2.dilate(mask, kernel)
    elif choice == 2:
        mask = cv2.erode(mask, kernel)
    ragged = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 1.0) + rng.normal(0.0, 30.0, mask.shape)
    return (ragged > 127).astype(np.uint8) * 255


def _poses_table(poses: Iterable[Pose], extra: dict[str, list] | None = None) -> pd.DataFrame:
    table = pd.DataFrame([p.as_row() for p in poses])
    for key, values in (extra or {}).items():
        table.insert(0, key, values)
    return table


def _write_csv(path: Path, table: pd.DataFrame) -> None:
    atomic_write_text(path, table.to_csv(index=False, float_format="%.6f"))


def _mesh_arrays(subject: Subject) -> dict[str, np.ndarray]:
    rig = subject.rig
    return dict(
        faces=rig.faces.astype(np.int32),
        uv=rig.uv,
        face_material=rig.face_material.astype(np.int8),
        landmark_ids=rig.landmark_ids.astype(np.int32),
        num_head_vertices=np.array(rig.num_head_vertices),
        neutral=rig.neutral.astype(np.float32),
    )


def subject_record(subject: Subject, **extra) -> dict:
    ident = subject.identity
    record = {k: getattr(ident, k) for k in ident.__dataclass_fields__}
    record.update(extra)
    return record


def write_phone_capture(
    capture_dir: Path,
    truth_dir: Path,
    subject_id: str,
    subject: Subject,
    frames: Iterable[PhoneFrame],
    fps: float,
    width: int,
    height: int,
    settings: PhoneScanSettings,
    seed: int,
) -> list[np.ndarray]:
    """Streams frames into the video and writes both folders; returns contact-sheet frames."""
    rng = np.random.default_rng(seed * 7 + 101)
    capture_dir.mkdir(parents=True, exist_ok=True)
    truth_dir.mkdir(parents=True, exist_ok=True)
    cameras, poses, segments, vertices = [], [], [], []
    lm_true, lm_vis, lm_noisy, lm_conf, alphas, masks, previews = [], [], [], [], [], [], []
    with atomic_path(capture_dir / "video.mp4") as tmp:
        writer = open_mp4_writer(tmp, fps, width, height)
        try:
            for fr in frames:
                srgb = linear_to_srgb_uint8(sensor_noise(fr.rgb, settings, rng))
                writer.write(cv2.cvtColor(srgb, cv2.COLOR_RGB2BGR))
                previews.append(srgb)
                cameras.append({"frame": fr.index, **fr.camera.as_dict()})
                poses.append(fr.pose)
                segments.append(fr.segment)
                vertices.append(fr.vertices.astype(np.float32))
                lm_true.append(fr.landmarks)
                lm_vis.append(fr.landmarks_visible)
                noisy, conf = perturb_landmarks(
                    fr.landmarks, fr.landmarks_visible, settings.landmark_noise_px * width / 180.0, rng
                )
                lm_noisy.append(noisy)
                lm_conf.append(conf)
                alphas.append(np.round(fr.alpha * 255).astype(np.uint8))
                masks.append(perturb_mask(fr.alpha, rng))
        finally:
            writer.release()

    n = len(cameras)
    seg_names = [name for name in dict.fromkeys(segments) if name]  # a still-camera clip has no labels
    seg_ranges = [
        {"name": s, "start": segments.index(s), "end": len(segments) - 1 - segments[::-1].index(s)}
        for s in seg_names
    ]
    save_npz(capture_dir / "landmarks.npz", points=np.stack(lm_noisy), confidence=np.stack(lm_conf))
    save_npz(capture_dir / "masks.npz", masks=np.stack(masks))
    atomic_write_json(
        capture_dir / "capture.json",
        {
            "format": CAPTURE_FORMAT,
            "version": CAPTURE_VERSION,
            "subject": subject_id,
            "source": "synthetic",
            "kind": "phone_video",
            "video": "video.mp4",
            "fps": fps,
            "frame_count": n,
            "width": width,
            "height": height,
            "segments": seg_ranges,
            **provided_entries(),
        },
    )
    atomic_write_json(
        truth_dir / "cameras.json", {"convention": "opencv world->camera, x_cam = R x + t", "frames": cameras}
    )
    _write_csv(truth_dir / "poses.csv", _poses_table(poses, {"segment": segments, "frame": list(range(n))}))
    save_npz(truth_dir / "meshes.npz", vertices=np.stack(vertices), **_mesh_arrays(subject))
    save_npz(truth_dir / "landmarks.npz", points=np.stack(lm_true), visible=np.stack(lm_vis))
    save_npz(truth_dir / "masks.npz", alpha=np.stack(alphas))
    write_material_maps(truth_dir, subject.maps)
    picks = np.linspace(0, n - 1, min(CONTACT_SHEET_FRAMES, n)).round().astype(int)
    return [previews[i] for i in picks]


def write_heldout(
    capture_dir: Path,
    truth_dir: Path,
    env_name: str,
    frames: list[HeldoutFrame],
    exposure: float,
    landmark_noise_px: float,
    seed: int,
) -> np.ndarray:
    """One held-out environment's capture and ground truth; returns a preview of view 0. The
    capture provides perturbed landmarks ([F, V, L] in landmarks.npz) and masks ([F, V, H, W] in
    masks.npz), as the phone scan's bundle does, so the pipeline tracks it as it tracks the
    scan."""
    rng = np.random.default_rng([seed, zlib.crc32(env_name.encode())])  # each capture its own noise
    cams: dict[int, dict] = {}
    poses: dict[int, Pose] = {}
    vertices: dict[int, np.ndarray] = {}
    alphas = []
    for fr in frames:
        write_exr(capture_dir / "images" / f"cam{fr.view:02d}" / f"{fr.frame:06d}.exr", fr.rgb)
        cams[fr.view] = {"id": f"{fr.view:02d}", **fr.camera.as_dict()}
        poses[fr.frame] = fr.pose
        vertices[fr.frame] = fr.vertices.astype(np.float32)
        alphas.append(np.round(fr.alpha * 255).astype(np.uint8))
    atomic_write_json(
        capture_dir / "calibration.json",
        {
            "convention": "opencv world->camera, x_cam = R x + t",
            "cameras": [cams[k] for k in sorted(cams)],
            "exposure": exposure,
        },
    )
    atomic_write_json(
        capture_dir / "capture.json",
        {
            "format": CAPTURE_FORMAT,
            "version": CAPTURE_VERSION,
            "source": "synthetic",
            "kind": "relighting_heldout",
            "environment": env_name,
            "views": len(cams),
            "frames": len(poses),
            **provided_entries(
                landmarks_shape="frames, views, landmarks", masks_shape="frames, views, height, width"
            ),
        },
    )
    frame_ids = sorted(poses)
    views = sorted(cams)
    points = np.zeros((len(frame_ids), len(views), tpl.NUM_LANDMARKS, 2), np.float32)
    confidence = np.zeros((len(frame_ids), len(views), tpl.NUM_LANDMARKS), np.float32)
    masks = np.zeros((len(frame_ids), len(views), *frames[0].alpha.shape), np.uint8)
    for fr in frames:
        f, v = frame_ids.index(fr.frame), views.index(fr.view)
        sigma = landmark_noise_px * fr.camera.width / 180.0
        points[f, v], confidence[f, v] = perturb_landmarks(fr.landmarks, fr.landmarks_visible, sigma, rng)
        masks[f, v] = perturb_mask(fr.alpha, rng)
    save_npz(capture_dir / "landmarks.npz", points=points, confidence=confidence)
    save_npz(capture_dir / "masks.npz", masks=masks)
    _write_csv(truth_dir / "poses.csv", _poses_table([poses[f] for f in frame_ids], {"frame": frame_ids}))
    save_npz(truth_dir / "meshes.npz", vertices=np.stack([vertices[f] for f in frame_ids]))
    save_npz(
        truth_dir / "masks.npz",
        alpha=np.stack(alphas),
        view=np.array([fr.view for fr in frames]),
        frame=np.array([fr.frame for fr in frames]),
    )
    first = next(fr for fr in frames if fr.view == len(cams) // 2)
    return linear_to_srgb_uint8(first.rgb)


def write_studio_capture(
    capture_dir: Path, truth_dir: Path, subject_id: str, subject: Subject, capture: StudioCapture, seed: int
) -> list[np.ndarray]:
    rng = np.random.default_rng(seed * 13 + 7)
    n_views, n_frames = len(capture.cameras), len(capture.poses)
    lm_true = np.zeros((n_frames, n_views, tpl.NUM_LANDMARKS, 2), np.float32)
    lm_vis = np.zeros((n_frames, n_views, tpl.NUM_LANDMARKS), bool)
    lm_noisy, lm_conf = np.zeros_like(lm_true), np.zeros(lm_vis.shape, np.float32)
    alphas = np.zeros((n_frames, n_views, capture.cameras[0].height, capture.cameras[0].width), np.uint8)
    previews = []
    for fr in capture.frames:
        cid = f"{fr.view:02d}"
        write_exr(capture_dir / "images" / f"cam{cid}" / f"{fr.frame:06d}.exr", fr.rgb)
        write_png(capture_dir / "masks" / f"cam{cid}" / f"{fr.frame:06d}.png", perturb_mask(fr.alpha, rng))
        lm_true[fr.frame, fr.view], lm_vis[fr.frame, fr.view] = fr.landmarks, fr.landmarks_visible
        lm_noisy[fr.frame, fr.view], lm_conf[fr.frame, fr.view] = perturb_landmarks(
            fr.landmarks, fr.landmarks_visible, 0.6, rng
        )
        alphas[fr.frame, fr.view] = np.round(fr.alpha * 255).astype(np.uint8)
        if fr.frame < 2:
            previews.append(linear_to_srgb_uint8(fr.rgb))
    cameras = [{"id": f"{v:02d}", **cam.as_dict()} for v, cam in enumerate(capture.cameras)]
    atomic_write_json(
        capture_dir / "calibration.json",
        {"convention": "opencv world->camera, x_cam = R x + t", "cameras": cameras},
    )
    atomic_write_json(
        capture_dir / "lights.json",
        {
            "units": "metres; intensity is radiant intensity in relative units",
            "lights": [
                {"id": i, "position": p.tolist(), "intensity": c.tolist()}
                for i, (p, c) in enumerate(zip(capture.light_positions, capture.light_intensity))
            ],
            "patterns": [{"id": k, "lights": pat} for k, pat in enumerate(capture.patterns)],
            "frames": [{"frame": f, "pattern": p} for f, p in enumerate(capture.frame_patterns)],
        },
    )
    save_npz(capture_dir / "landmarks.npz", points=lm_noisy, confidence=lm_conf)
    atomic_write_json(
        capture_dir / "capture.json",
        {
            "format": CAPTURE_FORMAT,
            "version": CAPTURE_VERSION,
            "subject": subject_id,
            "source": "synthetic",
            "kind": "studio",
            "views": n_views,
            "frames": n_frames,
            "exposure": capture.exposure,
            "images": "images/cam{camera}/{frame:06d}.exr",
            "masks": "masks/cam{camera}/{frame:06d}.png",
            "landmarks": {
                "file": "landmarks.npz",
                "provided": True,
                "exact": False,
                "layout": LANDMARK_LAYOUT,
                "count": tpl.NUM_LANDMARKS,
            },
        },
    )
    _write_csv(truth_dir / "poses.csv", _poses_table(capture.poses, {"frame": list(range(n_frames))}))
    save_npz(truth_dir / "meshes.npz", vertices=capture.vertices, **_mesh_arrays(subject))
    save_npz(truth_dir / "landmarks.npz", points=lm_true, visible=lm_vis)
    save_npz(truth_dir / "masks.npz", alpha=alphas)
    write_material_maps(truth_dir, subject.maps)
    atomic_write_json(truth_dir / "subject.json", subject_record(subject, exposure=capture.exposure))
    return previews


def write_contact_sheet(
    path: Path, images: list[np.ndarray], columns: int, labels: list[str] | None = None
) -> None:
    write_png(path, contact_sheet(images, columns, labels))


def read_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())
