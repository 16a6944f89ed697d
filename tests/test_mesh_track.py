"""Stage 04_mesh_track: PiCA-style tracking of the synthetic phone scan against its hidden
ground truth, the rigid-only baseline side by side, the parts on exact references, bad input.

The scan (module fixture) is tiny's geometry with cheaper shading and fewer frames; ingest,
landmarks and head_pose (without COLMAP, so PnP poses everywhere) run as in the workflow.
Only this test reads ground_truth/.

Measures (the synthetic world places facial features at fixed heights, so which grid vertex
sits under, say, a mouth corner differs between subjects; the template cannot share the
subject's vertex numbering, and a vertex-id correspondence error would count that sliding):
  * face-region vertex error: distance of each tracked face vertex to the ground-truth surface
    in the camera frame, after one scale for the whole scan (a monocular scan fixes the
    world's size only through the template, so one global scale is unobservable);
  * 3D landmark error (same scale), the semantic correspondence;
  * 2D landmark reprojection against the ground-truth (noise-free) landmarks.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import torch
import trimesh
import yaml
from scipy.spatial import cKDTree

from conftest import REPO, synthesize_phone_scan
from uravatar.appearance.face_region import template_face_region
from uravatar.config import ScalePreset
from uravatar.geometry.head_template import head_template
from uravatar.io.arrays import load_npz, save_npz
from uravatar.io.errors import StageInputError
from uravatar.io.manifest import read_manifest
from uravatar.steps import head_pose as head_pose_step
from uravatar.steps import ingest, landmarks, mesh_track
from uravatar.tracking import losses as L
from uravatar.tracking.position_maps import PositionMapGeometry, PositionMapSettings

SEED = 11
SUBJECT = "mt1"
PRESET_CHANGES = dict(
    neutral_frames=24,
    expression_frames=16,
    supersample=1,
    shadow_map_size=64,
    environment_lights=4,
    eye_texture_size=64,
    environment_width=64,
)
TARGETS = dict(surface_fraction=0.02, landmark_px=2.0)
FIGURES: dict[str, dict] = {}


@pytest.fixture(scope="module")
def preset() -> ScalePreset:
    base = ScalePreset.from_config(yaml.safe_load((REPO / "config" / "config.yaml").read_text()))
    return dataclasses.replace(base, **PRESET_CHANGES)


@pytest.fixture(scope="module")
def template(preset):
    return head_template(preset.template_columns, preset.template_rows, preset.eye_segments)


def _template_args(preset: ScalePreset) -> list[str]:
    return [
        "--template-columns",
        str(preset.template_columns),
        "--template-rows",
        str(preset.template_rows),
        "--eye-segments",
        str(preset.eye_segments),
    ]


@pytest.fixture(scope="module")
def scan(tmp_path_factory, preset) -> Path:
    root = tmp_path_factory.mktemp("mesh_track_world")
    synthesize_phone_scan(root, SUBJECT, SEED, preset)
    subject = root / "subjects" / SUBJECT
    ingest.main(
        [
            "--subject",
            SUBJECT,
            "--source-kind",
            "synthetic",
            "--source",
            str(root / "phone" / "capture"),
            "--max-frames",
            str(preset.ingest_max_frames),
            "--min-frames",
            "8",
            "--working-pixels",
            "57600",
            "--out",
            str(subject / "00_ingest"),
            "--threads",
            "2",
        ]
    )
    landmarks.main(
        [
            "--subject",
            SUBJECT,
            "--ingest",
            str(subject / "00_ingest"),
            "--min-frames",
            "8",
            "--out",
            str(subject / "01_landmarks"),
            "--threads",
            "2",
        ]
    )
    head_pose_step.main(
        [
            "--subject",
            SUBJECT,
            "--ingest",
            str(subject / "00_ingest"),
            "--landmarks",
            str(subject / "01_landmarks"),
            *_template_args(preset),
            "--min-frames",
            "8",
            "--out",
            str(subject / "03_head_pose"),
            "--threads",
            "2",
        ]
    )
    return root


def _track(
    scan: Path, preset: ScalePreset, out: Path, *extra: str, landmarks_dir: Path | None = None
) -> Path:
    subject = scan / "subjects" / SUBJECT
    mesh_track.main(
        [
            "--subject",
            SUBJECT,
            "--ingest",
            str(subject / "00_ingest"),
            "--landmarks",
            str(landmarks_dir or subject / "01_landmarks"),
            "--head-pose",
            str(subject / "03_head_pose"),
            *_template_args(preset),
            "--iterations-scale",
            "1.0",
            "--min-frames",
            "8",
            "--out",
            str(out),
            "--threads",
            "2",
            *extra,
        ]
    )
    return out


@pytest.fixture(scope="module")
def tracked(scan, preset) -> Path:
    return _track(scan, preset, scan / "subjects" / SUBJECT / "04_mesh_track")


@pytest.fixture(scope="module")
def rigid_only(scan, preset) -> Path:
    return _track(scan, preset, scan / "rigid" / "04_mesh_track", "--stages", "rigid")


def _errors(out: Path, scan: Path, template) -> dict[str, np.ndarray]:
    track = load_npz(out / "tracking.npz")
    truth = scan / "phone" / "ground_truth"
    meshes, gt_landmarks = load_npz(truth / "meshes.npz"), load_npz(truth / "landmarks.npz")
    cameras = json.loads((truth / "cameras.json").read_text())["frames"]
    table = pd.read_csv(scan / "subjects" / SUBJECT / "00_ingest" / "frames.csv")
    source = table[table["output"] >= 0].sort_values("output")["index"].to_numpy()
    face = template_face_region(template)
    ours = np.einsum("kij,kvj->kvi", track["head_R"], track["vertices"]) + track["head_t"][:, None]
    theirs = np.stack(
        [meshes["vertices"][s] @ np.asarray(cameras[s]["R"]).T + np.asarray(cameras[s]["t"]) for s in source]
    )
    scale = float((ours[:, face] * theirs[:, face]).sum() / (ours[:, face] ** 2).sum())
    skin = meshes["faces"][meshes["face_material"] == 0]
    bary = np.array([[1, 1, 1], [4, 1, 1], [1, 4, 1], [1, 1, 4], [1, 1, 0], [0, 1, 1], [1, 0, 1]], float)
    bary /= bary.sum(1, keepdims=True)
    surface, landmark_3d, landmark_2d = [], [], []
    for k, s in enumerate(source):
        points = np.concatenate([theirs[k], np.einsum("bj,fjc->fbc", bary, theirs[k][skin]).reshape(-1, 3)])
        surface.append(cKDTree(points).query(scale * ours[k, face])[0])
        landmark_3d.append(
            np.linalg.norm(scale * ours[k, template.landmark_ids] - theirs[k, meshes["landmark_ids"]], axis=1)
        )
        p = ours[k, template.landmark_ids] @ track["K"][k].T
        visible = gt_landmarks["visible"][s][:68]
        landmark_2d.append(
            np.linalg.norm(p[:, :2] / p[:, 2:] - gt_landmarks["points"][s][:68], axis=1)[visible]
        )
    size = template.size
    expression = ~track["static"]
    return {
        "scale": scale,
        "surface": np.stack(surface) / size,
        "landmark_3d": np.stack(landmark_3d) / size,
        "landmark_2d": np.concatenate(landmark_2d),
        "expression": expression,
    }


def _summary(errors: dict) -> dict[str, float]:
    e = errors["expression"]
    return {
        "surface_median_pct": 100 * float(np.median(errors["surface"])),
        "surface_expression_pct": 100 * float(np.median(errors["surface"][e])),
        "surface_p90_pct": 100 * float(np.percentile(errors["surface"], 90)),
        "landmark_3d_median_pct": 100 * float(np.median(errors["landmark_3d"])),
        "landmark_3d_expression_pct": 100 * float(np.median(errors["landmark_3d"][e])),
        "mouth_3d_expression_pct": 100 * float(np.median(errors["landmark_3d"][e][:, 48:68])),
        "landmark_2d_median_px": float(np.median(errors["landmark_2d"])),
        "global_scale": errors["scale"],
    }


# ----------------------------------------------------------------------------- the stage


def test_outputs_follow_the_contract(tracked, template):
    track = load_npz(tracked / "tracking.npz")
    k = track["vertices"].shape[0]
    assert track["vertices"].shape == (k, len(template.vertices), 3) and track["vertices"].dtype == np.float32
    assert (
        track["head_R"].shape == (k, 3, 3)
        and track["head_t"].shape == (k, 3)
        and track["K"].shape == (k, 3, 3)
    )
    assert np.allclose(np.einsum("kij,kil->kjl", track["head_R"], track["head_R"]), np.eye(3), atol=1e-5)
    assert track["codes"].shape[0] == k and np.all(track["codes"][track["static"]] == 0)
    assert np.array_equal(track["faces"], template.faces) and track["neutral"].shape == (
        len(template.vertices),
        3,
    )
    mesh = trimesh.load(tracked / "neutral.glb", force="mesh")
    assert len(mesh.vertices) > 1000 and len(mesh.faces) == int((template.face_material == 0).sum())
    report = json.loads((tracked / "report.json").read_text())
    assert report["frames"]["tracked"] == k and report["silhouette_iou"]["median"] > 0.9
    loss = pd.read_csv(tracked / "loss.csv")
    assert set(loss["stage"]) == {"rigid", "identity", "expression"}
    for name in ("overlay.png", "loss.png", "texture.png"):
        assert (tracked / name).stat().st_size > 1000, name
    manifest = read_manifest(tracked / "manifest.json")
    assert manifest["stage"] == "mesh_track" and "tracking.npz" in manifest["outputs"]


def test_tracking_meets_the_targets_and_beats_the_rigid_fit(tracked, rigid_only, scan, template):
    full, rigid = _summary(_errors(tracked, scan, template)), _summary(_errors(rigid_only, scan, template))
    FIGURES["full"], FIGURES["rigid"] = full, rigid
    print("\nmesh_track against ground truth (tracked | rigid only):")
    for name in full:
        print(f"  {name:28s} {full[name]:8.3f} | {rigid[name]:8.3f}")
    assert full["surface_median_pct"] <= 100 * TARGETS["surface_fraction"]
    assert full["landmark_2d_median_px"] <= TARGETS["landmark_px"]
    assert full["landmark_2d_median_px"] <= 0.7 * rigid["landmark_2d_median_px"]
    assert full["landmark_3d_median_pct"] <= 0.8 * rigid["landmark_3d_median_pct"]
    assert full["mouth_3d_expression_pct"] <= 0.8 * rigid["mouth_3d_expression_pct"]
    # The average template already lies within ~0.5 % of the surface; tracking must not lose
    # that while it fixes the correspondence (the landmarks) and the expressions.
    assert full["surface_median_pct"] <= rigid["surface_median_pct"] + 0.05
    assert full["surface_p90_pct"] < rigid["surface_p90_pct"]


def test_loss_falls_in_every_stage(tracked):
    loss = pd.read_csv(tracked / "loss.csv")
    for stage, rows in loss.groupby("stage"):
        head, tail = rows["total"].iloc[:5].mean(), rows["total"].iloc[-5:].mean()
        assert tail < head, f"{stage}: {head:.3f} -> {tail:.3f}"


def test_too_few_frames_fail_without_output(scan, preset, tmp_path):
    subject = scan / "subjects" / SUBJECT
    poses_dir = tmp_path / "03_head_pose"
    poses_dir.mkdir()
    poses = load_npz(subject / "03_head_pose" / "poses.npz")
    poses["valid"][3:] = False
    save_npz(poses_dir / "poses.npz", **poses)
    out = tmp_path / "04_mesh_track"
    with pytest.raises(StageInputError, match=r"\[mesh_track\] subject 'mt1'.*only 3 of .* frames"):
        mesh_track.main(
            [
                "--subject",
                SUBJECT,
                "--ingest",
                str(subject / "00_ingest"),
                "--landmarks",
                str(subject / "01_landmarks"),
                "--head-pose",
                str(poses_dir),
                *_template_args(preset),
                "--iterations-scale",
                "1.0",
                "--min-frames",
                "8",
                "--out",
                str(out),
            ]
        )
    assert not out.exists() and not list(tmp_path.glob(".*04_mesh_track*"))


def test_missing_head_pose_names_the_stage_to_rerun(scan, preset, tmp_path):
    subject = scan / "subjects" / SUBJECT
    with pytest.raises(StageInputError, match=r"03_head_pose"):
        mesh_track.main(
            [
                "--subject",
                SUBJECT,
                "--ingest",
                str(subject / "00_ingest"),
                "--landmarks",
                str(subject / "01_landmarks"),
                "--head-pose",
                str(tmp_path / "nothing"),
                *_template_args(preset),
                "--iterations-scale",
                "1.0",
                "--min-frames",
                "8",
                "--out",
                str(tmp_path / "out"),
            ]
        )
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- the parts


def test_zero_code_is_exactly_the_identity_shape_and_seams_stay_closed(template):
    n = template.num_head_vertices
    geometry = PositionMapGeometry(
        template.uv[:n],
        template.rig.topology.weld,
        PositionMapSettings(map_size=16, identity_size=8, channels=8, code_size=4),
    )
    with torch.no_grad():
        geometry.identity_map.normal_()
        for p in geometry.decoder.parameters():
            p.normal_(0, 0.3)
    codes = torch.cat([torch.zeros(1, 4), torch.randn(2, 4)])
    offsets = geometry(codes)
    assert torch.allclose(offsets[0], geometry.identity_offsets(), atol=1e-7)
    assert not torch.allclose(offsets[1], offsets[0])
    weld = template.rig.topology.weld
    assert torch.equal(offsets[:, weld], offsets)  # duplicates share their group's value


def test_laplacian_ignores_rigid_translation_and_penalises_bumps(template):
    n = template.num_head_vertices
    lap = L.uniform_laplacian(template.faces[template.face_material == 0], template.rig.topology.weld, n)
    shift = torch.ones(1, n, 3)
    assert float(L.laplacian_loss(lap, shift)) < 1e-10
    bump = torch.zeros(1, n, 3)
    bump[0, n // 2] = 1.0
    assert float(L.laplacian_loss(lap, bump)) > 1e-4


def test_frames_where_the_face_left_the_picture_are_skipped_not_fatal(scan, preset, tmp_path):
    """A real clip whose face leaves the frame: NaN landmarks and an empty person mask on some
    frames. Before, their NaN (weight 0 x NaN) and the empty mask's unbounded distance (inf x 0)
    made the first step's loss NaN and the tracker crashed in backward (a segfault)."""
    import shutil

    subject = scan / "subjects" / SUBJECT
    marks_dir = tmp_path / "01_landmarks"
    shutil.copytree(subject / "01_landmarks", marks_dir)
    marks = load_npz(marks_dir / "landmarks.npz")
    gone = [2, 5]
    marks["points"][gone] = np.nan
    marks["valid"][gone] = False
    save_npz(marks_dir / "landmarks.npz", **marks)
    for k in gone:
        mask = marks_dir / "masks" / f"{k:05d}.png"
        cv2.imwrite(str(mask), np.zeros_like(cv2.imread(str(mask), cv2.IMREAD_GRAYSCALE)))
    out = _track(
        scan, preset, tmp_path / "04_mesh_track", "--iterations-scale", "0.1", landmarks_dir=marks_dir
    )
    track = load_npz(out / "tracking.npz")
    assert np.isfinite(track["vertices"]).all()
    report = json.loads((out / "report.json").read_text())
    assert report["frames"]["tracked"] == track["vertices"].shape[0] - len(gone)


def test_signed_distance_is_bounded_for_a_mask_without_outline():
    for mask in (np.zeros((30, 40), bool), np.ones((30, 40), bool)):
        sdf = L.signed_distance(mask)
        assert np.isfinite(sdf).all() and np.abs(sdf).max() <= np.hypot(30, 40)
    d = L.inside_loss(
        torch.full((1, 1, 8, 8), 3e38), torch.zeros(1, 4, 2), torch.zeros(1, 4, dtype=torch.bool)
    )
    assert torch.isfinite(d) and float(d) == 0.0


def test_signed_distance_is_negative_inside_and_grows_outside():
    mask = np.zeros((40, 40), bool)
    mask[10:30, 10:30] = True
    sdf = L.signed_distance(mask)
    assert sdf[20, 20] < -8 and sdf[0, 20] > 8 and abs(sdf[10, 20]) <= 1.0


def test_projection_and_sampling_follow_the_opencv_pixel_convention():
    K = torch.tensor([[[100.0, 0, 19.5], [0, 100.0, 9.5], [0, 0, 1]]])
    assert torch.allclose(L.project(torch.tensor([[[0.0, 0.0, 2.0]]]), K), torch.tensor([[[19.5, 9.5]]]))
    image = torch.arange(20 * 40, dtype=torch.float32).view(1, 1, 20, 40)
    value = L.sample_image(image, torch.tensor([[[7.0, 3.0]]]))
    assert float(value) == pytest.approx(3 * 40 + 7)
