"""Albedo estimation, UV unwrapping and light initialisation against the synthetic world.

Stand-in for the mesh-tracking output: a synthetic subject's ground-truth neutral mesh (the
synthetic head frame is the world frame, so head → camera is the camera's world → camera pose),
rendered by the ground-truth renderer (shadows, specular, subsurface diffusion; sensor noise
and 8-bit sRGB quantisation like a phone video) from an orbit of ±60° yaw, once under each of
two environments. Every measured number is printed (run with ``-s``).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import trimesh

from uravatar.appearance.albedo import estimate_albedo, pulls_toward_smooth_albedo
from uravatar.appearance.albedo_settings import AlbedoEstimate
from uravatar.appearance.artifacts import (
    read_albedo_stage,
    read_lights,
    write_albedo_stage,
    write_light_init_stage,
    write_uv_stage,
)
from uravatar.appearance.face_region import face_region_texels, face_region_vertices, skin_vertices
from uravatar.appearance.geometry_maps import geometry_maps, position_maps
from uravatar.appearance.illumination import (
    angle_degrees,
    cone_basis,
    dominant_direction,
    fit_sh_cone,
    rotate_sh,
    sh_correlation,
    shading_from_sh,
    truncate_sh,
)
from uravatar.appearance.intrinsic import IntrinsicSamples, IntrinsicSettings, solve_intrinsic
from uravatar.appearance.light_init import lights_sh, rotate_envmap, sh_to_lights
from uravatar.appearance.metrics import channel_gain, delta_e_2000
from uravatar.appearance.screen import ScreenGeometry, frame_geometries, vertex_normals
from uravatar.appearance.transfer import TransferSettings, shadowed_transfer
from uravatar.appearance.uv_atlas import (
    UVAtlasSettings,
    atlas_texels,
    build_uv_atlas,
    cached_uv_atlas,
    load_uv_atlas,
    resample_to_atlas,
)
from uravatar.appearance.uv_bake import UnwrapResult, push_pull_fill, unwrap_frames
from uravatar.config import ScalePreset
from uravatar.geometry.camera import PinholeCamera, intrinsics_from_fov
from uravatar.geometry.head_template import head_template
from uravatar.headmodel.rig import Pose
from uravatar.io.color import linear_to_srgb_uint8, srgb_uint8_to_linear
from uravatar.io.images import read_exr
from uravatar.render.environments import procedural_environment
from uravatar.render.lighting import fibonacci_sphere, project_envmap_to_sh, sh_irradiance
from uravatar.synth.light_transport import environment_lights
from uravatar.synth.phone_scan import HEAD_CENTRE, PhoneScanSettings, sensor_noise
from uravatar.synth.render_gt import GroundTruthRenderer, RenderSettings
from uravatar.synth.subject import auto_exposure, build_subject

DEMO = Path(__file__).resolve().parents[1] / "results" / "synthetic" / "phone" / "demo"
SEED = 7
WIDTH, HEIGHT = 180, 320
VIEWS = 16
YAW_DEG = 60.0
UV_SIZE = 256
ENV_A, ENV_B = "sky_sun", "indoor_window"
# Sizes: the tiny preset's template and renderer, a 256² ground-truth texture.
PRESET = dict(
    ingest_max_frames=VIEWS,
    phone_width=WIDTH,
    phone_height=HEIGHT,
    phone_fps=30,
    neutral_frames=VIEWS,
    expression_frames=0,
    orbit_yaw_deg=YAW_DEG,
    studio_subjects=1,
    studio_views=1,
    studio_frames=1,
    studio_width=64,
    studio_height=64,
    studio_lights=8,
    heldout_views=1,
    heldout_frames=1,
    template_columns=96,
    template_rows=72,
    eye_segments=16,
    texture_size=256,
    eye_texture_size=64,
    environment_width=128,
    environment_lights=16,
    shadow_map_size=256,
    supersample=2,
)
# The synthetic head frame is the world frame (neutral pose): world → head is the identity.
WORLD_TO_HEAD = np.eye(3)


def _orbit(views: int) -> list[PinholeCamera]:
    """Arm's-length phone cameras over ±YAW_DEG yaw with a pitch wobble, looking at the head."""
    K = intrinsics_from_fov(PhoneScanSettings().fov_y_deg, WIDTH, HEIGHT, dtype=torch.float64)
    t = np.linspace(0.0, 1.0, views)
    yaws = np.radians(np.linspace(-YAW_DEG, YAW_DEG, views))
    pitches = np.radians(5.0 + 8.0 * np.sin(4.0 * np.pi * t))
    cams = []
    for yaw, pitch in zip(yaws, pitches):
        d = np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)])
        cams.append(
            PinholeCamera.look_at(
                HEAD_CENTRE + PhoneScanSettings().distance * d,
                HEAD_CENTRE,
                [0.0, 1.0, 0.0],
                float(K[0, 0]),
                float(K[1, 1]),
                float(K[0, 2]),
                float(K[1, 2]),
                WIDTH,
                HEIGHT,
                dtype=torch.float64,
            )
        )
    return cams


@dataclass
class Capture:
    env_name: str
    env: np.ndarray
    frames: np.ndarray  # [K, H, W, 3] linear, exposed, noisy, 8-bit quantised
    masks: np.ndarray  # [K, H, W]


@dataclass
class Tracked:
    """The mesh-tracking contract."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    face_material: np.ndarray
    weld: np.ndarray
    num_head_vertices: int
    head_R: np.ndarray
    head_t: np.ndarray
    K: np.ndarray


@pytest.fixture(scope="module", autouse=True)
def single_torch_thread():
    """One intra-op thread: these tensors are small, and on shared cores OpenMP barriers stall
    (rasterizing a frame took 0.9 s with two threads against 0.06 s with one)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def world():
    preset = ScalePreset.from_dict("albedo_test", PRESET)
    subject = build_subject(SEED, preset)
    mesh, _ = subject.scene(Pose.neutral())
    cams = _orbit(VIEWS)
    tracked = Tracked(
        vertices=np.repeat(mesh.vertices[None], VIEWS, axis=0),
        faces=mesh.faces,
        uv=mesh.uv,
        face_material=mesh.face_material,
        weld=mesh.weld,
        num_head_vertices=subject.rig.num_head_vertices,
        head_R=np.stack([c.R.numpy() for c in cams]),
        head_t=np.stack([c.t.numpy() for c in cams]),
        K=np.stack([c.K.numpy() for c in cams]),
    )
    renderer = GroundTruthRenderer(
        subject.maps, RenderSettings(supersample=preset.supersample, shadow_map_size=preset.shadow_map_size)
    )
    rng = np.random.default_rng(SEED)
    captures = {}
    started = time.perf_counter()
    for name in (ENV_A, ENV_B):
        env = procedural_environment(name, preset.environment_width, seed=SEED)
        lit = renderer.light(mesh, environment_lights(env, preset.environment_lights))
        renders = [renderer.render(lit, cam, None) for cam in cams]
        # Exposure metered on the frontal view, fixed for the scan (a locked phone exposure).
        exposure = auto_exposure(
            renders[VIEWS // 2].rgb, renders[VIEWS // 2].alpha, PhoneScanSettings().exposure_target
        )
        frames = [
            srgb_uint8_to_linear(
                linear_to_srgb_uint8(sensor_noise(r.rgb * exposure, PhoneScanSettings(), rng))
            )
            for r in renders
        ]
        captures[name] = Capture(
            name,
            env,
            np.stack(frames).astype(np.float32),
            np.stack([(r.alpha > 0.5) for r in renders]).astype(np.float32),
        )
    print(
        f"\n[fixture] rendered 2 x {VIEWS} views of {WIDTH}x{HEIGHT} in {time.perf_counter() - started:.1f} s"
    )
    template = head_template(preset.template_columns, preset.template_rows, preset.eye_segments)
    return subject, tracked, captures, template


@pytest.fixture(scope="module")
def atlas_and_region(world):
    _, _, _, template = world
    atlas = build_uv_atlas(
        template.vertices,
        template.faces,
        template.rig.weld,
        template.face_material,
        UVAtlasSettings(size=UV_SIZE),
    )
    texels = atlas_texels(atlas)
    skin = skin_vertices(
        template.faces, template.face_material, len(template.vertices), template.num_head_vertices
    )
    face_v = face_region_vertices(template.vertices, template.landmarks[:27], skin)
    face_t = face_region_texels(texels.face, texels.barycentrics, template.faces, face_v)
    return atlas, texels, face_v, face_t


@dataclass
class Processed:
    geometries: list[ScreenGeometry]
    estimate: AlbedoEstimate
    t_mean: UnwrapResult
    naive: UnwrapResult
    seconds: dict


def _estimate(cap, tr, face_v, geos, pull: bool = True) -> AlbedoEstimate:
    return estimate_albedo(
        cap.frames,
        cap.masks,
        tr.vertices,
        tr.faces,
        tr.face_material,
        tr.num_head_vertices,
        tr.head_R,
        tr.head_t,
        tr.K,
        weld=tr.weld,
        geometries=geos,
        reference_vertices=face_v,
        pull=pull,
    )


def _unwrap(images: np.ndarray, confidence: np.ndarray | None, tr, texels, geos) -> UnwrapResult:
    return unwrap_frames(
        images,
        confidence,
        tr.vertices,
        tr.faces,
        tr.head_R,
        tr.head_t,
        tr.K,
        texels,
        weld=tr.weld,
        geometries=geos,
    )


@pytest.fixture(scope="module")
def processed(world, atlas_and_region) -> dict[str, Processed]:
    _, tr, captures, _ = world
    _, texels, face_v, _ = atlas_and_region
    out = {}
    for name, cap in captures.items():
        t0 = time.perf_counter()
        geos = frame_geometries(
            tr.vertices, tr.faces, tr.head_R, tr.head_t, tr.K, WIDTH, HEIGHT, cap.masks, tr.weld
        )
        t1 = time.perf_counter()
        est = _estimate(cap, tr, face_v, geos)
        t2 = time.perf_counter()
        t_mean = _unwrap(est.screen_albedo, est.confidence, tr, texels, geos)
        naive = _unwrap(cap.frames, None, tr, texels, geos)
        t3 = time.perf_counter()
        secs = {"rasterize": t1 - t0, "albedo": t2 - t1, "unwrap_x2": t3 - t2}
        print(f"\n[{name}] " + ", ".join(f"{k} {v:.1f} s" for k, v in secs.items()))
        out[name] = Processed(geos, est, t_mean, naive, secs)
    return out


def _face_delta_e(texture: np.ndarray, reference: np.ndarray, select: np.ndarray) -> tuple[float, np.ndarray]:
    """Median ΔE2000 on selected texels after one global per-channel gain; and the gain."""
    gain = channel_gain(texture[select], reference[select])
    return float(np.median(delta_e_2000(texture[select] * gain, reference[select]))), gain


# ----------------------------------------------------------------------------- unit checks


def test_shading_basis_matches_render_irradiance():
    rng = np.random.default_rng(0)
    sh = rng.normal(size=(9, 3))
    normals = fibonacci_sphere(50)
    ours = shading_from_sh(sh, normals)
    ref = sh_irradiance(torch.as_tensor(sh), torch.as_tensor(normals)).numpy() / np.pi
    np.testing.assert_allclose(ours, ref, rtol=1e-10, atol=1e-12)


def test_cone_fit_recovers_nonnegative_light_and_rotation_roundtrip():
    directions, cone = cone_basis(2, 128)
    truth = cone.T @ np.maximum(0.0, directions @ np.array([0.3, 0.8, 0.5])) ** 4  # a lobe
    a = np.diag(np.linspace(1.0, 2.0, 9))
    c, w = fit_sh_cone(a, a @ truth, cone, ridge=1e-8)
    assert (w >= 0).all()
    np.testing.assert_allclose(c, truth, rtol=1e-3, atol=1e-3 * np.abs(truth).max())
    angle = 0.7
    rot = np.array(
        [[np.cos(angle), 0.0, np.sin(angle)], [0.0, 1.0, 0.0], [-np.sin(angle), 0.0, np.cos(angle)]]
    )
    sh = np.stack([truth, 0.5 * truth, truth], 1)
    back = rotate_sh(rotate_sh(sh, rot), rot.T)
    np.testing.assert_allclose(back, sh, atol=1e-10)
    # rotating the lighting rotates its dominant direction
    assert angle_degrees(dominant_direction(rotate_sh(sh, rot)), rot @ dominant_direction(sh)) < 1e-6


def _rotation_y(angle: float) -> np.ndarray:
    return np.array(
        [[np.cos(angle), 0.0, np.sin(angle)], [0.0, 1.0, 0.0], [-np.sin(angle), 0.0, np.cos(angle)]]
    )


def test_intrinsic_solver_ties_frames_to_a_rotating_shared_light():
    """A two-tone sphere whose head frame turns under a fixed light: the shared SH comes back in
    the reference frame and every frame's SH is its rotation (pure numpy, no rendering)."""
    sphere = trimesh.creation.icosphere(subdivisions=3)
    verts, faces = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    albedo = np.where(verts[:, :1] > 0.3, [[0.2, 0.15, 0.1]], [[0.6, 0.45, 0.35]])
    truth = np.stack(
        [[1.0, 0.9, 0.8], [-0.6, -0.5, -0.4], [0.4, 0.4, 0.5], [-0.3, -0.2, -0.2]] + [[0.1, 0.1, 0.1]] * 5
    )
    truth[4:] = rotate_sh(truth, _rotation_y(0.3))[4:] * 0.5  # some band-2 structure
    rotations = np.stack([_rotation_y(a) for a in (-0.8, -0.3, 0.2, 0.9)])  # reference → head
    rng = np.random.default_rng(3)
    normals = vertex_normals(verts, faces)
    rows = []
    for k, rot in enumerate(rotations):
        tri = rng.integers(0, len(faces), 3000)
        bary = rng.dirichlet(np.ones(3), 3000)
        n = np.einsum("nk,nkc->nc", bary, normals[faces[tri]])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        rho = np.einsum("nk,nkc->nc", bary, albedo[faces[tri]])
        colour = rho * shading_from_sh(rotate_sh(truth, rot), n)
        rows.append((colour, n, np.full(3000, k), faces[tri], bary))
    samples = IntrinsicSamples(
        colour=np.concatenate([r[0] for r in rows]),
        normal=np.concatenate([r[1] for r in rows]),
        frame=np.concatenate([r[2] for r in rows]),
        corners=np.concatenate([r[3] for r in rows]),
        barycentrics=np.concatenate([r[4] for r in rows]),
        weight=np.ones(12000),
        num_frames=4,
        num_vertices=len(verts),
    )
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    result = solve_intrinsic(samples, edges, IntrinsicSettings(), np.full(4, np.inf), rotations)
    gain = channel_gain(result.shared_sh, truth)
    assert sh_correlation(result.shared_sh * gain, truth) > 0.99
    for k, rot in enumerate(rotations):
        np.testing.assert_allclose(
            result.sh[k], rotate_sh(result.shared_sh, rot), atol=1e-8 * np.abs(truth).max()
        )


def test_shadowed_transfer_sees_occluders():
    """A convex sphere occludes nothing; a second sphere next to it blocks light to its near side."""
    st = TransferSettings(directions=64, map_size=64)
    ball = trimesh.creation.icosphere(subdivisions=2)
    alone = shadowed_transfer(
        np.asarray(ball.vertices), np.asarray(ball.faces), np.asarray(ball.vertex_normals), 2, st
    )
    assert np.abs(alone).max() < 0.02
    pair = trimesh.util.concatenate([ball, ball.copy().apply_translation([2.2, 0.0, 0.0])])
    occ = shadowed_transfer(
        np.asarray(pair.vertices), np.asarray(pair.faces), np.asarray(pair.vertex_normals), 2, st
    )
    first = np.asarray(ball.vertices)
    facing, away = first[:, 0] > 0.9, first[:, 0] < -0.9
    assert occ[: len(first)][facing, 0].min() > 0.05 and np.abs(occ[: len(first)][away, 0]).max() < 0.02


def test_push_pull_fills_holes_smoothly():
    yy, xx = np.mgrid[0:32, 0:32] / 31.0
    tex = np.stack([xx, yy, xx * yy], -1)
    known = np.ones((32, 32), bool)
    known[8:20, 10:24] = False
    filled = push_pull_fill(tex * known[..., None], known)
    np.testing.assert_array_equal(filled[known], (tex * known[..., None])[known])
    assert np.abs(filled[~known] - tex[~known]).max() < 0.25


# ----------------------------------------------------------------------------- UV atlas


def test_atlas_is_deterministic_and_cached(world, tmp_path):
    _, _, _, template = world
    st = UVAtlasSettings(size=UV_SIZE)
    first = build_uv_atlas(template.vertices, template.faces, template.rig.weld, template.face_material, st)
    second = build_uv_atlas(template.vertices, template.faces, template.rig.weld, template.face_material, st)
    for field in ("uv", "faces", "face_ids", "vertex_ids"):
        np.testing.assert_array_equal(getattr(first, field), getattr(second, field))
    assert first.key == second.key
    path = tmp_path / "templates" / "uv_atlas.npz"
    cached = cached_uv_atlas(
        path, template.vertices, template.faces, template.rig.weld, template.face_material, st
    )
    bytes_first = path.read_bytes()
    again = cached_uv_atlas(
        path, template.vertices, template.faces, template.rig.weld, template.face_material, st
    )
    assert path.read_bytes() == bytes_first
    np.testing.assert_array_equal(again.uv, first.uv)
    np.testing.assert_array_equal(load_uv_atlas(path).faces, cached.faces)
    # Charts do not overlap and stay in the unit square; every template face but collapsed ones is charted.
    texels = atlas_texels(first)
    assert first.uv.min() >= 0.0 and first.uv.max() <= 1.0
    assert len(np.unique(first.face_ids)) == len(first.face_ids)
    welded = template.rig.weld[template.faces]
    collapsed = (
        (welded[:, 0] == welded[:, 1]) | (welded[:, 1] == welded[:, 2]) | (welded[:, 2] == welded[:, 0])
    )
    np.testing.assert_array_equal(first.face_ids, np.flatnonzero(~collapsed))
    print(
        f"\n[atlas] {len(first.uv)} atlas vertices, {len(first.face_ids)}/{len(template.faces)} faces, {texels.covered.mean():.1%} of texels in charts"
    )


def test_face_region_is_the_front_of_the_face(world, atlas_and_region):
    _, _, _, template = world
    _, texels, face_v, face_t = atlas_and_region
    az = np.degrees(np.arctan2(template.vertices[:, 0], template.vertices[:, 2]))
    y = template.vertices[:, 1]
    nose_tip = template.landmark_ids[30]
    chin = template.landmark_ids[8]
    assert face_v[nose_tip] and face_v[template.landmark_ids[48]]  # nose tip, mouth corner
    assert not face_v[template.num_head_vertices :].any()  # no eyeball
    assert np.abs(az[face_v]).max() < 75.0  # in front of the ears
    assert y[face_v].min() >= y[chin] - 0.01 and y[face_v].max() < 0.08  # chin to forehead
    left, right = (face_v & (az > 5)).sum(), (face_v & (az < -5)).sum()
    assert abs(left - right) <= 0.1 * max(left, right)
    print(
        f"\n[face region] {face_v.sum()} vertices, {face_t.sum()} texels of {texels.covered.sum()} in charts"
    )


# ----------------------------------------------------------------------------- acceptance


def test_t_mean_matches_ground_truth_albedo(world, atlas_and_region, processed):
    subject, tr, _, _ = world
    _, texels, _, face_t = atlas_and_region
    gt = resample_to_atlas(subject.maps.albedo, tr.uv, tr.faces, texels)
    for name, p in processed.items():
        coverage = (p.t_mean.coverage & face_t).sum() / face_t.sum()
        select = face_t & p.t_mean.coverage
        de, gain = _face_delta_e(p.t_mean.texture, gt, select)
        de_naive, _ = _face_delta_e(p.naive.texture, gt, select)
        print(
            f"\n[{name}] face coverage {coverage:.1%}; median dE2000 vs ground truth: T_mean {de:.2f} (gain {np.round(gain, 3).tolist()}), naive mean of frames {de_naive:.2f}"
        )
        assert coverage >= 0.95
        assert de <= 6.0
        assert de < 0.5 * de_naive


def test_t_mean_is_consistent_across_environments(atlas_and_region, processed):
    _, _, _, face_t = atlas_and_region
    a, b = processed[ENV_A], processed[ENV_B]
    select = face_t & a.t_mean.coverage & b.t_mean.coverage
    de = float(np.median(delta_e_2000(a.t_mean.texture[select], b.t_mean.texture[select])))
    de_naive = float(np.median(delta_e_2000(a.naive.texture[select], b.naive.texture[select])))
    de_aligned, _ = _face_delta_e(a.t_mean.texture, b.t_mean.texture, select)
    de_naive_aligned, _ = _face_delta_e(a.naive.texture, b.naive.texture, select)
    print(
        f"\n[{ENV_A} vs {ENV_B}] median dE2000 between the two T_mean {de:.2f} (after a per-channel gain {de_aligned:.2f}); "
        f"naive means {de_naive:.2f} (after gain {de_naive_aligned:.2f})"
    )
    assert de <= 4.0
    assert de_naive > 2.0 * de and de_naive_aligned > 2.0 * de_aligned


def test_light_init_matches_ground_truth_environment(world, processed, tmp_path):
    _, _, captures, _ = world
    cap = captures[ENV_A]
    est = processed[ENV_A].estimate
    lights = sh_to_lights(est.shared_sh)
    assert lights.count == 512 and (lights.intensities >= 0).all()
    gt_sh = rotate_sh(project_envmap_to_sh(cap.env.astype(np.float64), 2), WORLD_TO_HEAD)
    init_sh = lights_sh(lights, 2)
    corr = sh_correlation(init_sh, gt_sh)
    corr_ac = sh_correlation(init_sh, gt_sh, skip_dc=True)
    corr_est = sh_correlation(truncate_sh(est.shared_sh, 2), gt_sh)
    direction_error = angle_degrees(dominant_direction(init_sh), dominant_direction(gt_sh))
    print(
        f"\n[light init {ENV_A}] SH(0-2) correlation with ground truth {corr:.3f} (bands 1-2 only {corr_ac:.3f}; the albedo stage's SH {corr_est:.3f}); dominant direction error {direction_error:.1f} deg"
    )
    assert corr >= 0.9
    assert direction_error <= 20.0
    figures = write_light_init_stage(
        tmp_path / "light_init", lights, est.shared_sh, rotate_envmap(cap.env, WORLD_TO_HEAD)
    )
    for f in ("lights_init.npz", "lights.exr", "comparison.png"):
        assert (tmp_path / "light_init" / f).is_file()
    assert figures["lights"] == 512
    np.testing.assert_allclose(
        read_lights(tmp_path / "light_init").intensities.numpy(), lights.intensities.numpy()
    )


def test_geometry_maps_follow_the_mesh(world, atlas_and_region):
    subject, tr, _, _ = world
    _, texels, _, _ = atlas_and_region
    smile = Pose(np.array([0.0, 1.0, 0.0, 0.0, 0.0]), np.zeros((2, 2)), np.zeros(3))
    expressive = np.stack([tr.vertices[0], subject.scene(smile)[0].vertices])
    g_mean, delta = geometry_maps(expressive, tr.faces, texels)
    covered = texels.covered
    np.testing.assert_allclose(
        g_mean[covered],
        0.5
        * (position_maps(expressive[0], tr.faces, texels) + position_maps(expressive[1], tr.faces, texels))[
            covered
        ],
        atol=1e-6,
    )
    np.testing.assert_allclose(delta[0] + delta[1], 0.0, atol=1e-6)
    moved = np.linalg.norm(delta[1], axis=-1)
    # The smile moves the mouth corners by millimetres and leaves the forehead still.
    gy = g_mean[..., 1]
    assert moved[covered & (np.abs(gy + 0.058) < 0.01)].max() > 0.002
    assert moved[covered & (gy > 0.06)].max() < 1e-6


def test_stage_artifacts_roundtrip(world, atlas_and_region, processed, tmp_path):
    _, tr, captures, _ = world
    atlas, texels, _, face_t = atlas_and_region
    p = processed[ENV_A]
    figures = write_albedo_stage(tmp_path / "albedo", p.estimate, captures[ENV_A].frames)
    back = read_albedo_stage(tmp_path / "albedo")
    assert back["albedo"].shape == (VIEWS, HEIGHT, WIDTH, 3) and back["sh"].shape == (VIEWS, 9, 3)
    np.testing.assert_allclose(back["albedo"], p.estimate.screen_albedo, rtol=2e-3, atol=2e-3)
    g_mean, delta = geometry_maps(tr.vertices, tr.faces, texels)
    uv_figures = write_uv_stage(tmp_path / "uv", p.t_mean, g_mean, delta, face_t, texels.covered, atlas)
    for f in (
        "t_mean.exr",
        "t_mean.png",
        "coverage.png",
        "weight.exr",
        "face_region.png",
        "g_mean.exr",
        "g_mean.png",
        "delta_g.npz",
        "atlas.npz",
    ):
        assert (tmp_path / "uv" / f).is_file(), f
    assert (tmp_path / "albedo" / "albedo_sheet.png").is_file() and figures["frames"] == VIEWS
    assert uv_figures["coverage_face"] >= 0.95 and uv_figures["delta_g_max_m"] < 1e-6


@pytest.mark.skipif(
    not (DEMO / "capture" / "video.mp4").is_file(),
    reason="synthetic demo phone scan not generated (results/synthetic/phone/demo)",
)
def test_demo_phone_scan_video(world):
    """The synthetic demo scan as the pipeline sees it: decoded mp4 frames, the provided (noisy)
    masks, ground-truth meshes and cameras as stand-ins for tracking (world frame = head frame of
    the neutral orbit, so the light is one shared SH for all frames), 12 orbit + 4 expression frames."""
    _, _, _, template = world
    cams = json.loads((DEMO / "ground_truth" / "cameras.json").read_text())["frames"]
    meshes = np.load(DEMO / "ground_truth" / "meshes.npz")
    picks = np.concatenate([np.linspace(0, 59, 12).round().astype(int), np.arange(62, 90, 7)])
    video = cv2.VideoCapture(str(DEMO / "capture" / "video.mp4"))
    decoded = []
    while True:
        ok, bgr = video.read()
        if not ok:
            break
        decoded.append(bgr[..., ::-1])
    video.release()
    frames = srgb_uint8_to_linear(np.stack(decoded)[picks])
    masks = np.load(DEMO / "capture" / "masks.npz")["masks"][picks]
    head_R, head_t, K = (np.array([cams[i][key] for i in picks], np.float64) for key in ("R", "t", "K"))
    vertices, faces = meshes["vertices"][picks].astype(np.float64), meshes["faces"].astype(np.int64)
    height, width = frames.shape[1:3]
    weld = template.rig.weld  # the template's topology is the tracked topology
    atlas = build_uv_atlas(
        template.vertices, template.faces, weld, template.face_material, UVAtlasSettings(size=UV_SIZE)
    )
    texels = atlas_texels(atlas)
    skin = skin_vertices(
        template.faces, template.face_material, len(template.vertices), template.num_head_vertices
    )
    face_v = face_region_vertices(template.vertices, template.landmarks[:27], skin)
    face_t = face_region_texels(texels.face, texels.barycentrics, template.faces, face_v)
    geos = frame_geometries(vertices, faces, head_R, head_t, K, width, height, masks, weld)
    est = estimate_albedo(
        frames,
        masks,
        vertices,
        faces,
        meshes["face_material"],
        int(meshes["num_head_vertices"]),
        head_R,
        head_t,
        K,
        weld=weld,
        geometries=geos,
        reference_vertices=face_v,
        tie_weights=np.full(len(picks), np.inf),
    )
    t_mean = unwrap_frames(
        est.screen_albedo,
        est.confidence,
        vertices,
        faces,
        head_R,
        head_t,
        K,
        texels,
        weld=weld,
        geometries=geos,
    )
    naive = unwrap_frames(
        frames, None, vertices, faces, head_R, head_t, K, texels, weld=weld, geometries=geos
    )
    gt = resample_to_atlas(read_exr(DEMO / "ground_truth" / "albedo.exr"), meshes["uv"], faces, texels)
    select = face_t & t_mean.coverage
    de, _ = _face_delta_e(t_mean.texture, gt, select)
    de_naive, _ = _face_delta_e(naive.texture, gt, select)
    gt_sh = rotate_sh(
        project_envmap_to_sh(read_exr(DEMO / "ground_truth" / "environment.exr").astype(np.float64), 2),
        WORLD_TO_HEAD,
    )
    init_sh = lights_sh(sh_to_lights(est.shared_sh), 2)
    corr, direction_error = (
        sh_correlation(init_sh, gt_sh),
        angle_degrees(dominant_direction(init_sh), dominant_direction(gt_sh)),
    )
    coverage = select.sum() / face_t.sum()
    print(
        f"\n[demo video] face coverage {coverage:.1%}; median dE2000 T_mean {de:.2f}, naive {de_naive:.2f}; light init SH correlation {corr:.3f}, direction error {direction_error:.1f} deg"
    )
    assert coverage >= 0.95 and de <= 6.0 and de < 0.5 * de_naive
    assert corr >= 0.9 and direction_error <= 20.0


def _detail(texture: np.ndarray) -> np.ndarray:
    """Luminance minus its 2-texel Gaussian blur: the map's fine detail."""
    luminance = np.log(np.maximum(texture @ np.array([0.2126, 0.7152, 0.0722]), 1e-4)).astype(np.float32)
    return luminance - cv2.GaussianBlur(luminance, (0, 0), 2.0)


def test_where_the_head_moves_under_the_light_t_mean_keeps_the_albedos_detail(
    world, atlas_and_region, processed
):
    """Without the pull toward the vertex-resolution smooth albedo (frames whose head is not
    still under the light), the de-lit pixels keep I/S: T_mean's fine detail follows the ground
    truth's more closely than with the pull, which takes brows and lip lines for shadows."""
    subject, tr, captures, _ = world
    _, texels, face_v, face_t = atlas_and_region
    gt = resample_to_atlas(subject.maps.albedo, tr.uv, tr.faces, texels)
    pulled = processed[ENV_B]
    est = _estimate(captures[ENV_B], tr, face_v, pulled.geometries, pull=False)
    free = _unwrap(est.screen_albedo, est.confidence, tr, texels, pulled.geometries)
    select = cv2.erode(face_t.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    select &= pulled.t_mean.coverage & free.coverage
    truth = _detail(gt)[select]
    corr_pulled = float(np.corrcoef(_detail(pulled.t_mean.texture)[select], truth)[0, 1])
    corr_free = float(np.corrcoef(_detail(free.texture)[select], truth)[0, 1])
    print(
        f"\n[{ENV_B}] T_mean detail against the ground truth's: correlation {corr_pulled:.3f} with the pull, {corr_free:.3f} without"
    )
    assert corr_free > 0.3 and corr_free > 2.0 * corr_pulled


def test_the_pull_covers_a_capture_with_a_still_head_segment_and_nothing_else():
    orbit = np.array([True, True, False, False])
    selfie = np.zeros(4, bool)
    assert pulls_toward_smooth_albedo(orbit) is True
    assert pulls_toward_smooth_albedo(selfie) is False
