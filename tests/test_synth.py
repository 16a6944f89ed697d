"""The synthetic capture world: rig, renderer, environments, and the written captures.

Captures are generated once per session at the micro preset through the step modules'
command lines (as the workflow calls them), twice for the determinism check.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from conftest import synthesize_environment
from uravatar.config import ScalePreset
from uravatar.geometry.camera import PinholeCamera
from uravatar.geometry.rasterizer import rasterize
from uravatar.headmodel import topology as tpl
from uravatar.headmodel.rig import EXPRESSIONS, Pose
from uravatar.io.arrays import load_npz
from uravatar.io.images import read_exr, read_png
from uravatar.io.manifest import read_manifest
from uravatar.render.environments import median_cut_lights, procedural_environment
from uravatar.render.latlong import direction_to_latlong, latlong_directions, latlong_solid_angles
from uravatar.steps import synth_phone, synth_studio
from uravatar.synth.render_gt import GroundTruthRenderer, Lights, RenderSettings, SceneMesh
from uravatar.synth.subject import build_subject
from uravatar.synth.textures import MaterialMaps

SEED = 11


def _generate(root: Path, preset: ScalePreset) -> dict[str, Path]:
    envs = {
        n: synthesize_environment(root / "envs", n, preset.environment_width)
        for n in ("sky_sun", "indoor_window")
    }
    phone = root / "phone" / "p1"
    synth_phone.main(
        [
            "--subject",
            "p1",
            "--seed",
            str(SEED),
            "--environment",
            f"sky_sun={envs['sky_sun']}",
            "--heldout",
            f"indoor_window={envs['indoor_window']}",
            "--preset-json",
            preset.to_json(),
            "--capture",
            "orbit",
            "--light-transport",
            "rasterized",
            "--path-traced-spp",
            "64",
            "--out",
            str(phone),
            "--threads",
            "2",
        ]
    )
    studio = root / "studio" / "s1"
    synth_studio.main(
        [
            "--subject",
            "s1",
            "--seed",
            str(SEED + 1),
            "--preset-json",
            preset.to_json(),
            "--out",
            str(studio),
            "--threads",
            "2",
        ]
    )
    return {"root": root, "phone": phone, "studio": studio}


@pytest.fixture(scope="module")
def generated(tmp_path_factory, micro_preset):
    return _generate(tmp_path_factory.mktemp("world_a"), micro_preset)


def _all_files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file()
        and "manifest" not in p.name
        and p.suffix != ".json"
        or (p.is_file() and p.parent.name != "envs" and p.name != "manifest.json" and p.suffix == ".json")
    }


def test_same_seed_gives_byte_identical_outputs(generated, tmp_path, micro_preset):
    second = _generate(tmp_path / "world_b", micro_preset)
    a, b = _all_files(generated["root"]), _all_files(second["root"])
    assert a.keys() == b.keys()
    assert any(k.endswith("video.mp4") for k in a) and any(k.endswith(".exr") for k in a)
    different = [k for k in a if a[k] != b[k]]
    assert not different, f"outputs differ between runs with the same seed: {different[:5]}"


def test_different_seeds_give_different_identities(micro_preset):
    a, b = build_subject(1, micro_preset), build_subject(2, micro_preset)
    assert not np.allclose(a.rig.neutral, b.rig.neutral)
    assert not np.allclose(a.maps.albedo, b.maps.albedo)


def test_video_decodes_at_advertised_count_and_size(generated, micro_preset):
    capture = json.loads((generated["phone"] / "capture" / "capture.json").read_text())
    cap = cv2.VideoCapture(str(generated["phone"] / "capture" / capture["video"]))
    assert cap.isOpened()
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    expected = micro_preset.neutral_frames + micro_preset.expression_frames
    assert capture["frame_count"] == expected == len(frames)
    assert frames[0].shape == (micro_preset.phone_height, micro_preset.phone_width, 3)
    assert capture["height"] > capture["width"], "phone scans are portrait"
    assert [s["name"] for s in capture["segments"]] == ["neutral_orbit", "expression"]
    assert capture["landmarks"]["exact"] is False and capture["masks"]["provided"] is True
    # Frames carry texture (SIFT needs it) and differ as the camera moves.
    grey = cv2.cvtColor(frames[0], cv2.COLOR_BGR2GRAY)
    assert cv2.Laplacian(grey, cv2.CV_64F).var() > 20.0
    assert np.abs(frames[0].astype(int) - frames[len(frames) // 4].astype(int)).mean() > 5.0


def test_orbit_covers_sixty_degrees_each_way(generated):
    cams = json.loads((generated["phone"] / "ground_truth" / "cameras.json").read_text())["frames"]
    capture = json.loads((generated["phone"] / "capture" / "capture.json").read_text())
    orbit = capture["segments"][0]
    yaws = []
    for c in cams[orbit["start"] : orbit["end"] + 1]:
        R, t = np.array(c["R"]), np.array(c["t"])
        centre = -R.T @ t
        yaws.append(np.degrees(np.arctan2(centre[0], centre[2])))
    assert min(yaws) <= -60.0 and max(yaws) >= 60.0


def test_provided_landmarks_and_masks_are_close_but_not_exact(generated):
    truth = load_npz(generated["phone"] / "ground_truth" / "landmarks.npz")
    given = load_npz(generated["phone"] / "capture" / "landmarks.npz")
    assert given["points"].shape == truth["points"].shape == (given["points"].shape[0], tpl.NUM_LANDMARKS, 2)
    err = np.linalg.norm(given["points"] - truth["points"], axis=-1)[truth["visible"]]
    assert 0.05 < np.median(err) < 2.5
    alpha = load_npz(generated["phone"] / "ground_truth" / "masks.npz")["alpha"] > 127
    masks = load_npz(generated["phone"] / "capture" / "masks.npz")["masks"] > 127
    iou = (alpha & masks).sum() / (alpha | masks).sum()
    assert 0.85 < iou < 1.0


def test_ground_truth_landmarks_reproject_from_meshes_and_cameras(generated, micro_preset):
    meshes = load_npz(generated["phone"] / "ground_truth" / "meshes.npz")
    cams = json.loads((generated["phone"] / "ground_truth" / "cameras.json").read_text())["frames"]
    truth = load_npz(generated["phone"] / "ground_truth" / "landmarks.npz")
    f = 3
    cam = PinholeCamera.from_dict(cams[f], dtype=torch.float64)
    skin = meshes["vertices"][f][meshes["landmark_ids"]]
    uv, _ = cam.project(torch.as_tensor(skin, dtype=torch.float64))
    assert np.abs(uv.numpy() - truth["points"][f, : tpl.NUM_SKIN_LANDMARKS]).max() < 1e-3
    alpha = load_npz(generated["phone"] / "ground_truth" / "masks.npz")["alpha"][f]
    pts = np.round(truth["points"][f][truth["visible"][f]]).astype(int)
    assert (alpha[pts[:, 1], pts[:, 0]] > 0).mean() > 0.95, "visible landmarks lie on the subject"


def test_heldout_capture_and_contact_sheets(generated, micro_preset):
    held = generated["phone"] / "heldout" / "indoor_window"
    calib = json.loads((held / "calibration.json").read_text())
    assert len(calib["cameras"]) == micro_preset.heldout_views and calib["exposure"] > 0
    img = read_exr(held / "images" / "cam00" / "000000.exr")
    assert img.shape == (micro_preset.studio_height, micro_preset.studio_width, 3) and np.isfinite(img).all()
    for folder in (generated["phone"], generated["studio"]):
        sheet = read_png(folder / "contact_sheet.png")
        assert sheet.ndim == 3 and sheet.std() > 10
    manifest = read_manifest(generated["phone"] / "manifest.json")
    assert manifest["stage"] == "synth_phone" and manifest["figures"]["frames"] == 16
    assert "environment" in manifest["inputs"] and manifest["wall_time_s"] >= 0


def test_studio_capture_layout_and_light_patterns(generated, micro_preset):
    cap = generated["studio"] / "capture"
    lights = json.loads((cap / "lights.json").read_text())
    patterns = {p["id"]: p["lights"] for p in lights["patterns"]}
    assert len(lights["lights"]) == micro_preset.studio_lights
    for entry in lights["frames"]:
        on = patterns[entry["pattern"]]
        assert len(on) == (micro_preset.studio_lights if entry["frame"] % 3 == 0 else 5)
    calib = json.loads((cap / "calibration.json").read_text())
    for cam in calib["cameras"]:
        R = np.array(cam["R"])
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
    full = read_exr(cap / "images" / "cam00" / "000000.exr")
    group = read_exr(cap / "images" / "cam00" / "000001.exr")
    assert full.mean() > group.mean() > 0, "5 of N lights give a darker frame"
    assert read_png(cap / "masks" / "cam00" / "000000.png").max() == 255


def test_template_faces_point_outward_and_uvs_are_in_range(micro_preset):
    topo = tpl.build_topology(micro_preset.template_columns, micro_preset.template_rows)
    subject = build_subject(3, micro_preset)
    v = subject.rig.neutral
    f = topo.faces
    normals = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    centres = v[f].mean(1)
    outward = centres - np.array([0.0, centres[:, 1].mean(), 0.0]) * np.array([0, 1, 0])
    outward[:, 1] = 0.0
    big = np.linalg.norm(normals, axis=1) > 1e-10
    facing = (np.sum(normals * outward, axis=1) > 0)[big]
    assert facing.mean() > 0.97
    assert (topo.uv >= 0).all() and (topo.uv <= 1).all()


def _frontal_camera(width: int = 96, height: int = 128) -> PinholeCamera:
    return PinholeCamera.look_at(
        [0.0, 0.0, 0.5],
        [0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        300.0,
        300.0,
        (width - 1) / 2,
        (height - 1) / 2,
        width,
        height,
        dtype=torch.float64,
    )


def _eye_pixels(subject, pose: Pose) -> int:
    mesh, _ = subject.scene(pose)
    frag = rasterize(torch.as_tensor(mesh.vertices), torch.as_tensor(mesh.faces), _frontal_camera())
    tri = frag.triangle_id.numpy()
    return int((mesh.face_material[tri[tri >= 0]] == 1).sum())


def test_rig_expressions_gaze_and_neck(micro_preset):
    subject = build_subject(5, micro_preset)
    neutral = Pose.neutral()
    _, lm0 = subject.scene(neutral)
    jaw = Pose(np.eye(len(EXPRESSIONS))[0], np.zeros((2, 2)), np.zeros(3))
    _, lm_jaw = subject.scene(jaw)
    chin = 8  # the bottom of the jaw contour
    assert lm_jaw[chin, 1] < lm0[chin, 1] - 0.01, "jaw_open lowers the chin"
    assert _eye_pixels(subject, neutral) > 20
    blink = Pose(np.array([0, 0, 0, 1.0, 1.0]), np.zeros((2, 2)), np.zeros(3))
    assert _eye_pixels(subject, blink) == 0, "closed lids cover the eyeballs"
    look_left = Pose(np.zeros(len(EXPRESSIONS)), np.array([[0.3, 0.0], [0.3, 0.0]]), np.zeros(3))
    _, lm_gaze = subject.scene(look_left)
    assert (lm_gaze[-2:, 0] > lm0[-2:, 0] + 0.002).all(), "irises follow positive gaze yaw"
    turned = Pose(np.zeros(len(EXPRESSIONS)), np.zeros((2, 2)), np.array([0.4, 0.0, 0.0]))
    v0, _ = subject.scene(neutral)
    v1, _ = subject.scene(turned)
    shoulders = v0.vertices[: subject.rig.num_head_vertices, 1] < -0.22
    assert np.allclose(
        v0.vertices[: subject.rig.num_head_vertices][shoulders],
        v1.vertices[: subject.rig.num_head_vertices][shoulders],
    )
    nose = subject.rig.landmark_ids[27 + 3]
    assert v1.vertices[nose, 0] > v0.vertices[nose, 0] + 0.02, "neck yaw turns the face"


def test_environment_helpers_conserve_energy():
    h, w = 32, 64
    assert abs(latlong_solid_angles(h, w).sum() - 4 * np.pi) < 1e-2
    dirs = latlong_directions(h, w)
    xy = direction_to_latlong(dirs, h, w)
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    assert np.allclose(xy[..., 0], cols, atol=1e-6) and np.allclose(xy[..., 1], rows, atol=1e-6)
    env = procedural_environment("sky_sun", w, seed=3)
    lights = median_cut_lights(env, 16)
    total = (env * latlong_solid_angles(h, w)[..., None]).sum((0, 1))
    assert np.allclose(lights.irradiance.sum(0), total, rtol=1e-9)
    brightest = lights.directions[np.argmax(lights.irradiance.sum(1))]
    assert brightest[1] > 0.3, "the sun is above the horizon"
    with pytest.raises(ValueError):
        median_cut_lights(env, 12)


def _quad_scene(albedo: float) -> tuple[SceneMesh, MaterialMaps]:
    verts = np.array([[-0.1, -0.1, 0.0], [0.1, -0.1, 0.0], [0.1, 0.1, 0.0], [-0.1, 0.1, 0.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float32)
    mesh = SceneMesh(verts, faces, uv, np.zeros(2, np.int64), np.arange(4))
    t = lambda c, v: np.full((4, 4, c) if c > 1 else (4, 4), v, np.float32)  # noqa: E731
    maps = MaterialMaps(t(3, albedo), t(1, 0.5), t(1, 0.0), t(1, 0.0), t(3, albedo), t(1, 0.5), t(1, 0.0))
    return mesh, maps


def test_renderer_matches_lambert_and_casts_shadows():
    mesh, maps = _quad_scene(0.5)
    renderer = GroundTruthRenderer(
        maps, RenderSettings(supersample=1, shadow_map_size=64), dtype=torch.float64
    )
    cam = _frontal_camera(32, 32)
    cos = np.cos(np.radians(30.0))
    lights = Lights(
        "directional", np.array([[0.0, np.sin(np.radians(30.0)), cos]]), np.array([[2.0, 2.0, 2.0]])
    )
    out = renderer.render(renderer.light(mesh, lights), cam)
    centre = out.rgb[16, 16]
    assert np.allclose(centre, 0.5 / np.pi * 2.0 * cos, rtol=1e-6)
    # A small blocker between the light and the quad's centre (out of the camera's view of
    # the centre) casts a shadow there; the quad's corner stays lit.
    tilt = np.array([[0.5, 0.0, 1.0]]) / np.sqrt(1.25)
    blocker = np.array([[0.03, -0.02, 0.1], [0.07, -0.02, 0.1], [0.07, 0.02, 0.1], [0.03, 0.02, 0.1]])
    scene = SceneMesh(
        np.concatenate([mesh.vertices, blocker]),
        np.concatenate([mesh.faces, mesh.faces + 4]),
        np.concatenate([mesh.uv, mesh.uv]),
        np.zeros(4, np.int64),
        np.arange(8),
    )
    tilted = Lights("directional", tilt, np.array([[2.0, 2.0, 2.0]]))
    img = renderer.render(renderer.light(scene, tilted), _frontal_camera(64, 64)).rgb
    expected = 0.5 / np.pi * 2.0 * tilt[0, 2]
    assert img[32, 32].mean() < 0.05 * expected, "the centre lies in the blocker's shadow"
    assert np.allclose(img[60, 4], expected, rtol=1e-6), "a far corner is lit"


def test_bad_environment_fails_clearly_and_leaves_nothing(tmp_path, micro_preset):
    from uravatar.io.errors import StageInputError
    from uravatar.io.images import write_exr

    square = tmp_path / "square.exr"
    write_exr(square, np.ones((16, 16, 3), np.float32))
    out = tmp_path / "phone" / "bad"
    with pytest.raises(StageInputError) as info:
        synth_phone.main(
            [
                "--subject",
                "bad",
                "--seed",
                "1",
                "--environment",
                f"square={square}",
                "--preset-json",
                micro_preset.to_json(),
                "--capture",
                "orbit",
                "--light-transport",
                "rasterized",
                "--path-traced-spp",
                "64",
                "--out",
                str(out),
            ]
        )
    message = str(info.value)
    assert "[synth_phone] subject 'bad'" in message and "lat-long" in message and "Fix:" in message
    assert not out.exists()
    with pytest.raises(StageInputError, match="cannot read environment"):
        synth_phone.main(
            [
                "--subject",
                "bad",
                "--seed",
                "1",
                "--environment",
                f"gone={tmp_path / 'gone.exr'}",
                "--preset-json",
                micro_preset.to_json(),
                "--capture",
                "orbit",
                "--light-transport",
                "rasterized",
                "--path-traced-spp",
                "64",
                "--out",
                str(out),
            ]
        )
    assert not out.exists()
