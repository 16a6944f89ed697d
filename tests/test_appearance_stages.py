"""Stages 05_albedo, 06_uv (with the uv_atlas resource) and 07_light_init, run through their step
modules on a small prepared input, against the synthetic world's hidden ground truth.

The input stands in for the earlier stages: 00_ingest (the decoded capture video as linear EXR,
frames.csv), 01_landmarks (the capture's provided masks) and 04_mesh_track (a tracking.npz
made from the ground-truth meshes and cameras: the synthetic world frame is the neutral head
frame, so head → camera is the camera's world → camera pose). 12 neutral-orbit and 4
expression frames of the demo scan (results/synthetic/phone/demo) when it exists, else of a
micro scan generated here. One more frame is marked untracked: its vertices are NaN and its mask
is missing, so any stage that used it would fail. Only this test reads ground_truth/; the steps
are watched while they run (every Python-level open and directory listing, every OpenEXR file)
to prove they never do.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import OpenEXR
import pandas as pd
import pytest
import yaml

from conftest import MICRO_PRESET, REPO, snakemake_env, synthesize_phone_scan
from uravatar.appearance.artifacts import read_lights
from uravatar.appearance.illumination import angle_degrees, dominant_direction, sh_correlation
from uravatar.appearance.light_init import lights_sh
from uravatar.appearance.metrics import channel_gain, delta_e_2000
from uravatar.appearance.uv_atlas import atlas_texels, load_uv_atlas, resample_to_atlas
from uravatar.config import ScalePreset
from uravatar.geometry.head_template import head_template
from uravatar.io.arrays import load_npz, save_npz
from uravatar.io.color import srgb_uint8_to_linear
from uravatar.io.errors import StageInputError
from uravatar.io.images import read_exr, read_png, write_exr, write_png
from uravatar.io.manifest import read_manifest
from uravatar.render.lighting import project_envmap_to_sh
from uravatar.steps import albedo as albedo_step
from uravatar.steps import light_init as light_init_step
from uravatar.steps import uv_atlas as uv_atlas_step
from uravatar.steps import uv_unwrap as uv_unwrap_step

DEMO = REPO / "results" / "synthetic" / "phone" / "demo"
SUBJECT = "appearance"
NEUTRAL_PICKS, EXPRESSION_PICKS = 12, 4
INVALID = 2  # output index of the frame marked untracked
FRAMES = NEUTRAL_PICKS + 1 + EXPRESSION_PICKS
UV_SIZE = 256
LIGHTS = yaml.safe_load((REPO / "config" / "config.yaml").read_text())["light_init"]["count"]
# Wiring checks (frames, cameras, atlas and light put together right), not the library's
# acceptance (tests/test_albedo_uv.py: correlation >= 0.9 on a full-quality render). Measured:
# demo scan dE 1.88, correlation 0.929, 6.8 deg; the generated fallback scan (cheaper
# rendering) dE 2.26, correlation 0.894, 4.7 deg.
TARGETS = dict(coverage_face=0.95, delta_e=6.0, light_correlation=0.85, light_direction_deg=20.0)

# The generated scan when the demo is absent: micro rendering with the tiny preset's frame size,
# template and a longer orbit (the light estimate needs views; micro's 90x160 and 10 frames
# give SH correlation 0.85 instead of 0.93).
FALLBACK_PRESET = MICRO_PRESET | dict(
    phone_width=180,
    phone_height=320,
    neutral_frames=24,
    expression_frames=8,
    template_columns=96,
    template_rows=72,
    eye_segments=16,
    environment_width=128,
    environment_lights=16,
)

_OPENED: list[str] | None = None  # paths the steps touch, while recording


def _audit(event: str, args: tuple) -> None:
    if (
        _OPENED is not None
        and event in ("open", "os.listdir", "os.scandir")
        and args
        and isinstance(args[0], (str, bytes, os.PathLike))
    ):
        _OPENED.append(os.fsdecode(args[0]))


sys.addaudithook(_audit)


@dataclass
class World:
    """A synthetic phone scan: its folder (capture/ and the hidden ground_truth/), the
    environment file it was rendered with, and its template sizes."""

    root: Path
    environment: Path
    template: tuple[int, int, int]


def _template_args(world: World) -> list[str]:
    c, r, e = world.template
    return ["--template-columns", str(c), "--template-rows", str(r), "--eye-segments", str(e)]


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> World:
    manifest = DEMO / "manifest.json"
    if (
        manifest.is_file()
        and (DEMO / "capture" / "video.mp4").is_file()
        and (DEMO / "ground_truth" / "meshes.npz").is_file()
    ):
        params = read_manifest(manifest)["params"]
        env = REPO / "results" / "synthetic" / "environments" / f"{params['environment']}.exr"
        if env.is_file():
            p = params["preset"]
            return World(DEMO, env, (p["template_columns"], p["template_rows"], p["eye_segments"]))
    root = tmp_path_factory.mktemp("appearance_world")
    preset = ScalePreset.from_dict("appearance", FALLBACK_PRESET)
    env = synthesize_phone_scan(root, SUBJECT, 7, preset, threads=1)
    return World(root / "phone", env, (preset.template_columns, preset.template_rows, preset.eye_segments))


def _picks(segments: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Source frame indices (NEUTRAL_PICKS spread over the neutral orbit, and one more, the
    untracked frame; EXPRESSION_PICKS inside the expression segment) and their static flags."""
    seg = {s["name"]: s for s in segments}
    neutral = (
        np.linspace(seg["neutral_orbit"]["start"], seg["neutral_orbit"]["end"], NEUTRAL_PICKS)
        .round()
        .astype(int)
    )
    expr = seg["expression"]
    expression = np.linspace(expr["start"], expr["end"], EXPRESSION_PICKS + 2)[1:-1].round().astype(int)
    # the untracked frame sits among the neutral ones (output index INVALID)
    picks = np.concatenate([neutral[:INVALID], [neutral[INVALID] + 1], neutral[INVALID:], expression])
    static = np.concatenate([np.ones(NEUTRAL_PICKS + 1, bool), np.zeros(EXPRESSION_PICKS, bool)])
    return picks, static


@pytest.fixture(scope="module")
def prepared(world, tmp_path_factory) -> Path:
    """results/subjects/<SUBJECT>/{00_ingest,01_landmarks,04_mesh_track} of the picked frames."""
    root = tmp_path_factory.mktemp("appearance_subject") / SUBJECT
    capture = json.loads((world.root / "capture" / "capture.json").read_text())
    picks, static = _picks(capture["segments"])
    video = cv2.VideoCapture(str(world.root / "capture" / capture["video"]))
    decoded = []
    while True:
        ok, bgr = video.read()
        if not ok:
            break
        decoded.append(bgr[..., ::-1])
    video.release()
    masks = load_npz(world.root / "capture" / "masks.npz")["masks"]
    cams = json.loads((world.root / "ground_truth" / "cameras.json").read_text())["frames"]
    meshes = load_npz(world.root / "ground_truth" / "meshes.npz")
    for k, i in enumerate(picks):
        write_exr(
            root / "00_ingest" / "linear" / f"{k:05d}.exr",
            srgb_uint8_to_linear(np.ascontiguousarray(decoded[i])),
        )
        if k != INVALID:
            write_png(root / "01_landmarks" / "masks" / f"{k:05d}.png", masks[i])
    pd.DataFrame(
        {
            "index": picks,
            "timestamp_s": picks / capture["fps"],
            "sharpness": 1.0,
            "selected": True,
            "reason": "test",
            "output": np.arange(len(picks)),
            "segment": np.where(static, "neutral_orbit", "expression"),
        }
    ).to_csv(root / "00_ingest" / "frames.csv", index=False)
    template = head_template(*world.template)
    vertices = meshes["vertices"][picks].astype(np.float32)
    vertices[INVALID] = np.nan
    valid = np.ones(len(picks), bool)
    valid[INVALID] = False
    save_npz(
        root / "04_mesh_track" / "tracking.npz",
        vertices=vertices,
        head_R=np.array([cams[i]["R"] for i in picks]),
        head_t=np.array([cams[i]["t"] for i in picks]),
        K=np.array([cams[i]["K"] for i in picks]),
        valid=valid,
        static=static,
        codes=np.zeros((len(picks), 16), np.float32),
        neutral=template.vertices.astype(np.float32),
        faces=meshes["faces"],
        uv=meshes["uv"],
        face_material=meshes["face_material"],
        num_head_vertices=meshes["num_head_vertices"],
        weld=template.rig.weld.astype(np.int32),
        landmark_ids=meshes["landmark_ids"],
    )
    return root


def _albedo_args(subject_dir: Path, world: World, out: Path, *extra: str) -> list[str]:
    return [
        "--subject",
        SUBJECT,
        "--ingest",
        str(subject_dir / "00_ingest"),
        "--landmarks",
        str(subject_dir / "01_landmarks"),
        "--mesh-track",
        str(subject_dir / "04_mesh_track"),
        *_template_args(world),
        "--min-frames",
        "8",
        "--out",
        str(out),
        "--threads",
        "2",
        *extra,
    ]


def _uv_args(
    subject_dir: Path, world: World, albedo: Path, atlas: Path, out: Path, size: int = UV_SIZE
) -> list[str]:
    return [
        "--subject",
        SUBJECT,
        "--landmarks",
        str(subject_dir / "01_landmarks"),
        "--mesh-track",
        str(subject_dir / "04_mesh_track"),
        "--albedo",
        str(albedo),
        "--atlas",
        str(atlas),
        *_template_args(world),
        "--uv-size",
        str(size),
        "--out",
        str(out),
    ]


def _atlas_path(root: Path, world: World, size: int = UV_SIZE) -> Path:
    c, r, e = world.template
    return root / "resources" / f"uv_atlas_{c}x{r}x{e}_{size}.npz"


@pytest.fixture(scope="module")
def stages(world, prepared):
    """Runs the four steps as the workflow does, recording every file they open."""
    global _OPENED
    out = prepared.parent
    atlas = _atlas_path(out, world)
    seconds = {}
    _OPENED = []
    real_file = OpenEXR.File

    def exr_spy(*args, **kwargs):
        _OPENED.extend(os.fsdecode(a) for a in args if isinstance(a, (str, os.PathLike)))
        return real_file(*args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(OpenEXR, "File", exr_spy)
        try:
            for name, run in (
                ("albedo", lambda: albedo_step.main(_albedo_args(prepared, world, prepared / "05_albedo"))),
                (
                    "uv_atlas",
                    lambda: uv_atlas_step.main(
                        [
                            *_template_args(world),
                            "--size",
                            str(UV_SIZE),
                            "--out",
                            str(atlas),
                            "--manifest",
                            str(atlas.with_suffix(".manifest.json")),
                        ]
                    ),
                ),
                (
                    "uv_unwrap",
                    lambda: uv_unwrap_step.main(
                        _uv_args(prepared, world, prepared / "05_albedo", atlas, prepared / "06_uv")
                    ),
                ),
                (
                    "light_init",
                    lambda: light_init_step.main(
                        [
                            "--subject",
                            SUBJECT,
                            "--albedo",
                            str(prepared / "05_albedo"),
                            "--count",
                            str(LIGHTS),
                            "--reference-environment",
                            str(world.environment),
                            "--out",
                            str(prepared / "07_light_init"),
                        ]
                    ),
                ),
                (
                    "light_init_plain",
                    lambda: light_init_step.main(
                        [
                            "--subject",
                            SUBJECT,
                            "--albedo",
                            str(prepared / "05_albedo"),
                            "--count",
                            str(LIGHTS),
                            "--out",
                            str(out / "plain_light_init"),
                        ]
                    ),
                ),
            ):
                started = time.perf_counter()
                run()
                seconds[name] = time.perf_counter() - started
        finally:
            opened, _OPENED = _OPENED, None
    print("\n[appearance stages] " + ", ".join(f"{k} {v:.1f} s" for k, v in seconds.items()))
    return {"subject": prepared, "atlas": atlas, "plain": out / "plain_light_init", "opened": opened}


def _valid_ids() -> np.ndarray:
    return np.array([k for k in range(FRAMES) if k != INVALID])


# ----------------------------------------------------------------------------- contracts


def test_albedo_stage_uses_valid_frames_and_one_neutral_light(stages):
    folder = stages["subject"] / "05_albedo"
    ids = _valid_ids()
    assert sorted(p.name for p in (folder / "albedo").iterdir()) == [f"{k:05d}.exr" for k in ids]
    assert sorted(p.name for p in (folder / "shading").iterdir()) == [f"{k:05d}.exr" for k in ids]
    for name in ("lighting.npz", "vertex_albedo.npz", "albedo_sheet.png", "manifest.json"):
        assert (folder / name).is_file(), name
    rgba = read_exr(folder / "albedo" / f"{ids[0]:05d}.exr")
    assert rgba.shape[2] == 4 and 0.0 <= rgba[..., 3].min() and rgba[..., 3].max() <= 1.0
    light = load_npz(folder / "lighting.npz")
    np.testing.assert_array_equal(light["frame"], ids)
    assert light["sh"].shape == (len(ids), 9, 3) and light["shared_sh"].shape == (9, 3)
    static = load_npz(stages["subject"] / "04_mesh_track" / "tracking.npz")["static"][ids]
    for k in np.flatnonzero(static):  # tie weight inf: the neutral orbit shares one light exactly
        np.testing.assert_allclose(light["sh"][k], light["shared_sh"], rtol=1e-10, atol=1e-12)
    manifest = read_manifest(folder)
    assert manifest["stage"] == "albedo" and manifest["subject"] == SUBJECT
    assert manifest["figures"]["frames"] == len(ids) and manifest["figures"]["neutral_frames"] == int(
        static.sum()
    )
    assert set(manifest["outputs"]) == set(albedo_step.OUTPUTS)
    assert set(manifest["inputs"]) == {"tracking", "frames_table", "linear_frames", "masks"}


def test_uv_stage_maps_follow_the_contract_and_the_ground_truth(stages, world):
    folder = stages["subject"] / "06_uv"
    ids = _valid_ids()
    for name in uv_unwrap_step.OUTPUTS + ("manifest.json",):
        assert (folder / name).is_file(), name
    t_mean = read_exr(folder / "t_mean.exr")
    g_mean = read_exr(folder / "g_mean.exr")
    assert (
        t_mean.shape == (UV_SIZE, UV_SIZE, 3)
        and g_mean.shape == (UV_SIZE, UV_SIZE, 3)
        and np.isfinite(t_mean).all()
    )
    delta = load_npz(folder / "delta_g.npz")
    assert delta["delta_g"].shape == (len(ids), UV_SIZE, UV_SIZE, 3) and delta["delta_g"].dtype == np.float16
    np.testing.assert_array_equal(delta["frame"], ids)
    # G_mean is the neutral orbit's shape: the still neutral frames have no ΔG, expressions move.
    static = load_npz(stages["subject"] / "04_mesh_track" / "tracking.npz")["static"][ids]
    motion = np.abs(delta["delta_g"].astype(np.float32)).reshape(len(ids), -1).max(1)
    assert motion[static].max() < 1e-4 and motion[~static].min() > 1e-3
    atlas = load_uv_atlas(folder / "atlas.npz")
    assert atlas.key == load_uv_atlas(stages["atlas"]).key and atlas.size == UV_SIZE
    figures = read_manifest(folder)["figures"]
    assert (
        figures["atlas_key"] == atlas.key and figures["frames"] == len(ids) and figures["uv_size"] == UV_SIZE
    )
    # T_mean against the ground-truth albedo on the face (one per-channel gain: the light/albedo
    # colour split is a convention), a check that frames, cameras and atlas were wired together.
    meshes = load_npz(world.root / "ground_truth" / "meshes.npz")
    texels = atlas_texels(atlas)
    truth = resample_to_atlas(
        read_exr(world.root / "ground_truth" / "albedo.exr")[..., :3], meshes["uv"], meshes["faces"], texels
    )
    face = read_png(folder / "face_region.png") > 127
    select = face & (read_png(folder / "coverage.png") > 127)
    gain = channel_gain(t_mean[select], truth[select])
    delta_e = float(np.median(delta_e_2000(t_mean[select] * gain, truth[select])))
    print(
        f"\n[06_uv] face coverage {figures['coverage_face']:.1%}, T_mean median dE2000 vs ground truth {delta_e:.2f} (gain {np.round(gain, 3).tolist()})"
    )
    assert (
        figures["coverage_face"] >= TARGETS["coverage_face"]
        and abs(select.sum() / face.sum() - figures["coverage_face"]) < 1e-9
    )
    assert delta_e <= TARGETS["delta_e"]


def test_light_init_matches_the_environment_and_ignores_the_reference(stages, world):
    folder, plain = stages["subject"] / "07_light_init", stages["plain"]
    for name in light_init_step.OUTPUTS + ("manifest.json",):
        assert (folder / name).is_file() and (plain / name).is_file(), name
    lights = read_lights(folder)
    assert lights.count == LIGHTS and (lights.intensities >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(lights.directions.numpy(), axis=1), 1.0, atol=1e-12)
    assert read_exr(folder / "lights.exr").shape == (64, 128, 3)
    # The reference environment only adds tiles to the comparison preview.
    for name in ("lights_init.npz", "lights.exr"):
        assert (folder / name).read_bytes() == (plain / name).read_bytes(), name
    assert read_png(folder / "comparison.png").shape[0] > read_png(plain / "comparison.png").shape[0]
    manifest = read_manifest(folder)
    assert manifest["figures"]["lights"] == LIGHTS and manifest["figures"]["reference_shown"] is True
    # Against the environment's SH (bands 0–2) in the head frame (= the synthetic world frame).
    truth = project_envmap_to_sh(
        read_exr(world.root / "ground_truth" / "environment.exr")[..., :3].astype(np.float64), 2
    )
    ours = lights_sh(lights, 2)
    correlation = sh_correlation(ours, truth)
    direction = angle_degrees(dominant_direction(ours), dominant_direction(truth))
    print(
        f"\n[07_light_init] SH(0-2) correlation with the ground-truth environment {correlation:.3f}, dominant direction error {direction:.1f} deg"
    )
    assert correlation >= TARGETS["light_correlation"] and direction <= TARGETS["light_direction_deg"]


# ----------------------------------------------------------------------------- no ground truth


def test_steps_never_open_ground_truth(stages):
    opened = stages["opened"]
    assert any(p.endswith("tracking.npz") for p in opened) and any(
        p.endswith(".exr") and "00_ingest" in p for p in opened
    ), "the recorder saw nothing"
    assert not [p for p in opened if "ground_truth" in Path(p).parts]
    for stage in ("05_albedo", "06_uv", "07_light_init"):
        paths = read_manifest(stages["subject"] / stage)["params"]["input_paths"].values()
        assert paths and not [p for p in paths if "ground_truth" in Path(p).parts], stage


def test_light_init_refuses_a_reference_from_ground_truth(stages, world, tmp_path):
    out = tmp_path / "07_light_init"
    with pytest.raises(
        StageInputError, match=r"\[light_init\] subject 'appearance'.*ground_truth.*never read"
    ):
        light_init_step.main(
            [
                "--subject",
                SUBJECT,
                "--albedo",
                str(stages["subject"] / "05_albedo"),
                "--reference-environment",
                str(world.root / "ground_truth" / "environment.exr"),
                "--count",
                str(LIGHTS),
                "--out",
                str(out),
            ]
        )
    assert not out.exists()


# ----------------------------------------------------------------------------- bad input


def _copy_inputs(prepared: Path, tmp_path: Path) -> Path:
    subject = tmp_path / SUBJECT
    for stage in ("00_ingest", "01_landmarks", "04_mesh_track"):
        shutil.copytree(prepared / stage, subject / stage)
    return subject


def _assert_failed_cleanly(
    error: pytest.ExceptionInfo, stage: str, problem: str, fix: str, out: Path
) -> None:
    assert error.value.stage == stage and error.value.subject == SUBJECT
    assert problem in error.value.problem and fix in error.value.fix, str(error.value)
    assert not out.exists() and not list(out.parent.glob(f".{out.name}*")), "a failed step left output behind"


def test_albedo_without_tracking_names_mesh_track(stages, world, tmp_path):
    subject = _copy_inputs(stages["subject"], tmp_path)
    (subject / "04_mesh_track" / "tracking.npz").unlink()
    with pytest.raises(StageInputError) as error:
        albedo_step.main(_albedo_args(subject, world, subject / "05_albedo"))
    _assert_failed_cleanly(
        error, "albedo", "tracking.npz does not exist", "04_mesh_track", subject / "05_albedo"
    )


def test_albedo_with_a_corrupt_frame_names_ingest(stages, world, tmp_path):
    subject = _copy_inputs(stages["subject"], tmp_path)
    frame = subject / "00_ingest" / "linear" / "00004.exr"
    frame.write_bytes(frame.read_bytes()[:200])
    with pytest.raises(StageInputError) as error:
        albedo_step.main(_albedo_args(subject, world, subject / "05_albedo"))
    _assert_failed_cleanly(error, "albedo", "00004.exr is unreadable", "00_ingest", subject / "05_albedo")


def test_albedo_with_too_few_valid_frames_fails(stages, world, tmp_path):
    subject = _copy_inputs(stages["subject"], tmp_path)
    path = subject / "04_mesh_track" / "tracking.npz"
    tracking = load_npz(path)
    tracking["valid"][:] = False
    tracking["valid"][[0, 5, 9]] = True
    save_npz(path, **tracking)
    with pytest.raises(StageInputError) as error:
        albedo_step.main(_albedo_args(subject, world, subject / "05_albedo", "--min-frames", "8"))
    _assert_failed_cleanly(
        error,
        "albedo",
        f"only 3 of {FRAMES} frames are tracked (need 8)",
        "min_frames",
        subject / "05_albedo",
    )


def test_uv_unwrap_with_an_atlas_of_another_size_names_uv_atlas(stages, world, tmp_path):
    out = tmp_path / "06_uv"
    with pytest.raises(StageInputError) as error:
        uv_unwrap_step.main(
            _uv_args(
                stages["subject"],
                world,
                stages["subject"] / "05_albedo",
                stages["atlas"],
                out,
                size=2 * UV_SIZE,
            )
        )
    _assert_failed_cleanly(error, "uv_unwrap", "was built for another template or UV size", "uv_atlas", out)


def test_light_init_cli_with_corrupt_lighting_exits_2(stages, tmp_path):
    albedo = tmp_path / "05_albedo"
    albedo.mkdir()
    (albedo / "lighting.npz").write_bytes(b"not an archive")
    out = tmp_path / "07_light_init"
    cmd = [
        sys.executable,
        "-m",
        "uravatar.steps.light_init",
        "--subject",
        SUBJECT,
        "--albedo",
        str(albedo),
        "--count",
        str(LIGHTS),
        "--out",
        str(out),
    ]
    result = subprocess.run(cmd, capture_output=True, text=True, env=snakemake_env(), cwd=REPO, timeout=120)
    assert result.returncode == 2, result.stderr[-2000:]
    assert (
        "error: [light_init] subject 'appearance'" in result.stderr
        and "lighting.npz is unreadable" in result.stderr
        and "05_albedo" in result.stderr
    )
    assert "Traceback" not in result.stderr and not out.exists()
