"""The export stage (docs/export.md): the avatar bundle, the baked 3DGS PLY, the guide mesh, the
videos, and the step. Self-contained: a randomly initialised tiny prior stands in for a trained
one; the real demo export is checked too when results/ holds it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from plyfile import PlyData

from uravatar.avatar.avatar import Avatar
from uravatar.avatar.bake import bake_gaussians, baked_ply_error, write_baked_ply
from uravatar.avatar.bundle import BUNDLE_FILE, BundleError, load_bundle, write_bundle
from uravatar.avatar.guide_export import guide_mesh, write_guide_mesh
from uravatar.avatar.sequences import (
    SequenceSettings,
    driving_states,
    read_driver_delta_g,
    render_states,
    turntable,
)
from uravatar.avatar.views import orbit_camera
from uravatar.geometry.head_template import head_template
from uravatar.geometry.prior_layout import PRIOR_LAYOUT
from uravatar.io.arrays import save_npz
from uravatar.io.errors import StageInputError
from uravatar.io.images import write_exr
from uravatar.io.mp4 import count_mp4_frames, write_mp4
from uravatar.model.checkpoint import model_description
from uravatar.model.config import from_preset_name
from uravatar.model.prior import UniversalPrior
from uravatar.model.template import PriorTemplate
from uravatar.personalize.personal_texture import (
    PARAMETER,
    PersonalizedPrior,
    split_personal_state,
    write_personal_texture,
)
from uravatar.render.lighting import DistantLights
from uravatar.steps import export as export_step

REPO = Path(__file__).resolve().parents[1]
TEMPLATE_GRID = (32, 24, 8)  # a coarse template head: the Gaussians come from the 64² UV map anyway
SIZE = 48
STANDARD_3DGS_DEGREE0 = [
    "x",
    "y",
    "z",
    "nx",
    "ny",
    "nz",
    "f_dc_0",
    "f_dc_1",
    "f_dc_2",
    "opacity",
    "scale_0",
    "scale_1",
    "scale_2",
    "rot_0",
    "rot_1",
    "rot_2",
    "rot_3",
]
DEMO_EXPORT = REPO / "results" / "subjects" / "demo" / "10_export"

# A fresh interpreter: load the bundle, render the neutral frontal view, save the image.
RENDER_SCRIPT = """
import sys, numpy as np, torch
torch.set_num_threads(1)
from uravatar.avatar.bundle import load_bundle
from uravatar.avatar.views import orbit_camera
avatar = load_bundle(sys.argv[1])
frame = avatar.render(avatar.neutral_code(), avatar.forward_gaze(), torch.zeros(3), orbit_camera(0.0, int(sys.argv[3])))
np.save(sys.argv[2], frame.image.numpy())
"""


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """The test machine's cores are shared; one thread also fixes the reduction order, which the
    bit-identity checks need (the subprocesses use one too)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def sources(tmp_path_factory) -> dict:
    """A tiny random prior saved as a model folder, synthetic identity maps (T_mean random, G_mean
    the template's position map) and three lights, laid out as 06_uv/prior and 08_light_fit."""
    root = tmp_path_factory.mktemp("export_sources")
    torch.manual_seed(0)
    config = from_preset_name("tiny")
    template = head_template(*TEMPLATE_GRID)
    prior_template = PriorTemplate(template, config)
    model = UniversalPrior(config, prior_template)
    model_dir = root / "model"
    model_dir.mkdir()
    torch.save(model.state_dict(), model_dir / "model.pt")
    (model_dir / "model.json").write_text(json.dumps(model_description("tiny", *TEMPLATE_GRID)))
    size = config.gaussian_map_size
    t_mean = np.random.default_rng(0).uniform(0.3, 0.7, (size, size, 3)).astype(np.float32)
    g_mean = prior_template.position_map().permute(1, 2, 0).numpy()
    lights = DistantLights(
        torch.nn.functional.normalize(
            torch.tensor([[0.3, 0.4, 1.0], [-0.6, 0.2, 0.5], [0.0, 1.0, 0.0]]), dim=-1
        ),
        torch.tensor([[2.0, 2.0, 2.0], [0.5, 0.6, 0.7], [0.3, 0.3, 0.3]]),
    )
    write_exr(root / "uv" / "prior" / "t_mean.exr", t_mean, half=False)
    write_exr(root / "uv" / "prior" / "g_mean.exr", g_mean, half=False)
    save_npz(
        root / "light_fit" / "lights.npz",
        directions=lights.directions.numpy(),
        intensities=lights.intensities.numpy(),
    )
    delta = (0.003 * np.random.default_rng(1).standard_normal((2, size, size, 3))).astype(np.float32)
    save_npz(
        root / "driver" / "delta_g.npz", delta_g=delta, frame=np.arange(2), layout=np.array(PRIOR_LAYOUT.name)
    )
    avatar = Avatar(model, template, t_mean, g_mean, lights)
    bundle = write_bundle(root / "bundle", "tiny_subject", model_dir, t_mean, g_mean, lights)
    return dict(root=root, model_dir=model_dir, avatar=avatar, bundle=bundle, template=template)


def _neutral(avatar: Avatar) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return avatar.neutral_code(), avatar.forward_gaze(), torch.zeros(3)


def _render_in_subprocess(bundle: Path, out: Path) -> np.ndarray:
    subprocess.run(
        [sys.executable, "-c", RENDER_SCRIPT, str(bundle), str(out), str(SIZE)],
        check=True,
        cwd=REPO,
        env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)},
        timeout=120,
    )
    return np.load(out)


def test_bundle_loads_in_fresh_processes_and_renders_bit_identically(sources, tmp_path):
    avatar = sources["avatar"]
    expected = avatar.render(*_neutral(avatar), orbit_camera(0.0, SIZE)).image.numpy()
    assert expected.max() > 0.0  # the frame shows something
    loaded = load_bundle(sources["bundle"])
    in_process = loaded.render(*_neutral(loaded), orbit_camera(0.0, SIZE)).image.numpy()
    first = _render_in_subprocess(sources["bundle"], tmp_path / "a.npy")
    second = _render_in_subprocess(sources["bundle"], tmp_path / "b.npy")
    assert np.array_equal(in_process, expected)
    assert np.array_equal(first, expected)
    assert np.array_equal(second, first)


def test_bundle_records_hashes_and_refuses_unknown_format_version_and_altered_files(sources, tmp_path):
    description = json.loads((sources["bundle"] / BUNDLE_FILE).read_text())
    assert (description["format"], description["version"], description["subject"]) == (
        "uravatar-avatar",
        1,
        "tiny_subject",
    )
    assert description["model"]["model_preset"] == "tiny"
    assert set(description["provenance"]["sha256"]) == {
        "model.pt",
        "model.json",
        "t_mean.exr",
        "g_mean.exr",
        "lights.npz",
    }

    def edited(name: str, change) -> Path:
        folder = tmp_path / name
        folder.mkdir()
        for path in sources["bundle"].iterdir():
            (folder / path.name).write_bytes(path.read_bytes())
        change(folder)
        return folder

    def set_field(key, value):
        return lambda folder: (folder / BUNDLE_FILE).write_text(json.dumps({**description, key: value}))

    with pytest.raises(BundleError, match="version 2; this uravatar reads version 1"):
        load_bundle(edited("v2", set_field("version", 2)))
    with pytest.raises(BundleError, match="format 'uravatar-prior'"):
        load_bundle(edited("other", set_field("format", "uravatar-prior")))
    with pytest.raises(BundleError, match="does not match the sha256"):
        load_bundle(
            edited(
                "altered",
                lambda folder: save_npz(
                    folder / "lights.npz",
                    directions=np.eye(3, dtype=np.float32),
                    intensities=np.ones((3, 3), np.float32),
                ),
            )
        )
    with pytest.raises(BundleError, match="not an avatar bundle"):
        load_bundle(tmp_path / "nothing")


def test_baked_ply_is_standard_3dgs_and_renders_back_as_the_avatar(sources, tmp_path):
    avatar = sources["avatar"]
    state = _neutral(avatar)
    camera = orbit_camera(25.0, SIZE, pitch_deg=10.0)
    baked = bake_gaussians(avatar, *state, camera)
    for name, space in (("linear.ply", "linear"), ("srgb.ply", "srgb")):
        write_baked_ply(tmp_path / name, baked, colour_space=space)
        vertex = PlyData.read(str(tmp_path / name))["vertex"]
        assert [p.name for p in vertex.properties] == STANDARD_3DGS_DEGREE0
        assert all(p.val_dtype in ("f4", "float32", "float") for p in vertex.properties)
        assert vertex.count == avatar.render(*state, camera).gaussians.count
    assert baked_ply_error(avatar, tmp_path / "linear.ply", *state, camera) < 1e-5


def test_guide_mesh_glb_has_the_template_topology(sources, tmp_path):
    avatar = sources["avatar"]
    mesh = guide_mesh(avatar, *_neutral(avatar))
    write_guide_mesh(tmp_path / "guide.glb", mesh)
    loaded = trimesh.load(tmp_path / "guide.glb", force="mesh", process=False)
    template = sources["template"]
    assert len(loaded.faces) == len(template.faces)
    assert len(loaded.vertices) == len(template.vertices)
    assert np.abs(loaded.vertices - template.vertices).max() < 0.05  # a random D_g offsets by at most ~1 cm
    colours = np.asarray(loaded.visual.vertex_colors)
    assert colours.shape == (len(template.vertices), 4) and colours[:, :3].std() > 0


def test_turntable_and_driving_videos_decode_to_their_frame_counts(sources, tmp_path):
    avatar = sources["avatar"]
    settings = SequenceSettings(turntable_frames=5, transfer_steps=2, gaze_frames=3, neck_frames=2)
    write_mp4(tmp_path / "turntable.mp4", turntable(avatar, 32, settings), settings.fps)
    assert count_mp4_frames(tmp_path / "turntable.mp4") == 5
    codes = avatar.expression_code(read_driver_delta_g(sources["root"] / "driver", "tiny_subject", "export"))
    states = driving_states(avatar, codes, settings)
    # neutral → 2 driver codes → neutral: 3 transitions of 2 frames and the last code, then the sweeps
    assert len(states) == 3 * 2 + 1 + 3 + 2
    assert np.allclose(states[0].z, avatar.neutral_code()) and np.allclose(states[2].z, codes[0])
    assert np.allclose(
        states[7].gaze[0].numpy(), [-np.sin(np.radians(25)), 0.0, np.cos(np.radians(25))], atol=1e-6
    )
    write_mp4(tmp_path / "driving.mp4", render_states(avatar, states, orbit_camera(0.0, 32)), settings.fps)
    assert count_mp4_frames(tmp_path / "driving.mp4") == len(states)


def test_bad_driver_maps_are_a_stage_input_error(tmp_path):
    with pytest.raises(StageInputError, match="missing or unreadable"):
        read_driver_delta_g(tmp_path, "s", "export")
    save_npz(
        tmp_path / "delta_g.npz", delta_g=np.zeros((2, 8, 8), np.float32), layout=np.array(PRIOR_LAYOUT.name)
    )
    with pytest.raises(StageInputError, match=r"not \[K, S, S, 3\]"):
        read_driver_delta_g(tmp_path, "s", "export")
    # maps baked before the prior's layout was recorded (the plain template grid) are refused
    save_npz(tmp_path / "delta_g.npz", delta_g=np.zeros((2, 8, 8, 3), np.float32))
    with pytest.raises(StageInputError, match="UV layout 'template-grid'"):
        read_driver_delta_g(tmp_path, "s", "export")


def test_step_writes_every_output_from_the_bundle(sources, tmp_path):
    root = sources["root"]
    common = [
        "--subject",
        "tiny_subject",
        "--model",
        str(sources["model_dir"]),
        "--uv",
        str(root / "uv"),
        "--light-fit",
        str(root / "light_fit"),
        "--size",
        "32",
        "--turntable-frames",
        "3",
        "--sweep-frames",
        "2",
        "--viewer-frames",
        "6",
    ]
    with pytest.raises(StageInputError, match="unknown preset environments"):
        export_step.main([*common, "--preset-environments", "moon", "--out", str(tmp_path / "bad")])
    assert not (tmp_path / "bad").exists()
    out = tmp_path / "export"
    export_step.main(
        [*common, "--driver-uv", str(root / "driver"), "--preset-environments", "sky_sun", "--out", str(out)]
    )
    manifest = json.loads((out / "manifest.json").read_text())
    assert set(manifest["outputs"]) == set(export_step.OUTPUTS)
    figures = manifest["figures"]
    assert (
        figures["ply_max_abs_error"] < 1e-5
        and figures["environments"] == ["fitted", "sky_sun"]
        and figures["driver_codes"] == 2
    )
    assert (figures["turntable_frames"], figures["driving_frames"]) == (3, 3 * 3 + 1 + 2 + 2)
    assert count_mp4_frames(out / "driving.mp4") == figures["driving_frames"]
    assert (
        load_bundle(out / "bundle")
        .render(*_neutral(sources["avatar"]), orbit_camera(0.0, SIZE))
        .image.numpy()
        .tobytes()
        == sources["avatar"]
        .render(*_neutral(sources["avatar"]), orbit_camera(0.0, SIZE))
        .image.numpy()
        .tobytes()
    )


@pytest.mark.skipif(
    not (DEMO_EXPORT / "manifest.json").is_file(),
    reason="no demo export in results/ (run the workflow to export)",
)
def test_demo_export_loads_and_its_ply_is_the_avatar(tmp_path):
    files = {
        "bundle",
        "avatar.ply",
        "avatar_srgb.ply",
        "guide_mesh.glb",
        "environment.exr",
        "relit.png",
        "environments.png",
        "turntable.mp4",
        "driving.mp4",
        "driving.png",
        "manifest.json",
    }
    assert files <= {p.name for p in DEMO_EXPORT.iterdir()}
    manifest = json.loads((DEMO_EXPORT / "manifest.json").read_text())
    assert manifest["figures"]["ply_max_abs_error"] < 1e-5
    avatar = load_bundle(DEMO_EXPORT / "bundle")
    vertex = PlyData.read(str(DEMO_EXPORT / "avatar.ply"))["vertex"]
    assert [p.name for p in vertex.properties] == STANDARD_3DGS_DEGREE0 and vertex.count == manifest[
        "figures"
    ]["gaussians"]
    assert count_mp4_frames(DEMO_EXPORT / "turntable.mp4") == manifest["figures"]["turntable_frames"]
    assert count_mp4_frames(DEMO_EXPORT / "driving.mp4") == manifest["figures"]["driving_frames"]
    assert len(trimesh.load(DEMO_EXPORT / "guide_mesh.glb", force="mesh", process=False).faces) == len(
        avatar.template.faces
    )


def test_a_finetuned_texture_beside_the_model_replaces_06_uv_t_mean(sources, tmp_path):
    """finetune with a trained T_mean writes a UniversalPrior state dict plus t_mean.exr; the
    avatar of that folder uses the finetuned map, the prior's folder keeps 06_uv's."""
    root, avatar = sources["root"], sources["avatar"]
    template = PriorTemplate(sources["template"], avatar.model.config)
    personal = PersonalizedPrior(
        avatar.model.config, template, torch.as_tensor(avatar.t_mean.transpose(2, 0, 1).copy())
    )
    assert set(personal.load_state_dict(avatar.model.state_dict(), strict=False).missing_keys) == {PARAMETER}
    with torch.no_grad():
        personal.personal_t_mean.mul_(0.5)  # a visibly different albedo, as training would leave it
    state, t_mean = split_personal_state(personal.state_dict())
    folder = tmp_path / "09_finetune"
    folder.mkdir()
    torch.save(state, folder / "model.pt")
    (folder / "model.json").write_bytes((sources["model_dir"] / "model.json").read_bytes())
    write_personal_texture(folder, t_mean)

    finetuned = Avatar.from_stages(folder, root / "uv", root / "light_fit", "tiny_subject", "export")
    prior = Avatar.from_stages(
        sources["model_dir"], root / "uv", root / "light_fit", "tiny_subject", "export"
    )
    assert np.allclose(finetuned.t_mean, 0.5 * avatar.t_mean, atol=1e-6)
    assert np.array_equal(prior.t_mean, avatar.t_mean)
    # half the albedo renders a darker head
    dark = prior.render(*_neutral(prior), orbit_camera(0.0, SIZE)).image
    assert float(finetuned.render(*_neutral(finetuned), orbit_camera(0.0, SIZE)).image.mean()) < 0.9 * float(
        dark.mean()
    )
