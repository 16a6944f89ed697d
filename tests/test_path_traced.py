"""The path-traced ground truth (uravatar/synth/path_traced.py) against conventions we can
check independently: the environment seen through the camera, the rasterized renderer's
coverage and texture orientation, and a thick slab's diffuse reflectance."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from conftest import synthesize_environment
from uravatar.geometry.camera import PinholeCamera
from uravatar.headmodel.rig import Pose
from uravatar.io.images import read_exr
from uravatar.io.manifest import read_manifest
from uravatar.render.environments import procedural_environment
from uravatar.render.latlong import latlong_directions, sample_latlong
from uravatar.steps import synth_phone
from uravatar.synth.light_transport import environment_lights
from uravatar.synth.phone_scan import heldout_cameras
from uravatar.synth.render_gt import GroundTruthRenderer, RenderSettings, pixel_ray_directions
from uravatar.synth.subject import build_subject
from uravatar.synth.textures import MaterialMaps

pytest.importorskip("mitsuba")

from uravatar.synth.path_traced import (  # noqa: E402
    SLAB_REFLECTANCE,
    SLAB_SINGLE_SCATTERING_ALBEDO,
    PathTracedRenderer,
    PathTracedSettings,
    _cube,
    measure_slab_reflectance,
    single_scattering_albedo,
)

FAST = PathTracedSettings(samples_per_pixel=64, max_depth=16, medium_voxel_mm=8.0)


def _smooth_environment(height: int = 32) -> np.ndarray:
    """A map whose every direction has a different colour, so a flipped or shifted lookup shows."""
    d = latlong_directions(height, 2 * height)
    return np.stack([1.0 + 0.8 * d[..., 0], 1.0 + 0.8 * d[..., 1], 1.0 + 0.8 * d[..., 2]], -1).astype(
        np.float32
    )


def _camera(width: int, height: int, cx_shift: float = 0.0, target=(0.0, 0.0, 0.0), eye=(0.3, 0.1, 1.0)):
    f = 0.9 * width
    return PinholeCamera.look_at(
        eye, target, [0.0, 1.0, 0.0], f, f, (width - 1) / 2 + cx_shift, (height - 1) / 2, width, height
    )


def test_environment_through_the_camera_matches_our_latlong_lookup():
    """Rendering an empty scene with the environment visible gives each pixel the radiance our
    own lat-long lookup gives its ray: envmap and sensor conventions, principal point included."""
    import mitsuba as mi

    from uravatar.synth.path_traced import _mitsuba, _scene_with_sensor, mitsuba_environment

    _mitsuba()
    env = _smooth_environment()
    camera = _camera(40, 30, cx_shift=6.0)
    camera.K[1, 2] += 4.0
    scene_dict = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 1},
        "environment": {"type": "envmap", "bitmap": mi.Bitmap(mitsuba_environment(env, 64))},
    }
    scene = _scene_with_sensor(mi, scene_dict, camera, FAST)
    image = np.array(mi.render(scene, seed=0, spp=16), dtype=np.float32)[..., :3]
    expected = sample_latlong(
        env, pixel_ray_directions(camera.to(torch.float64)).reshape(-1, 3).numpy()
    ).reshape(image.shape)
    error = np.abs(image - expected).mean() / expected.mean()
    assert error < 0.02, f"environment through the camera differs from our lookup by {error:.3f}"


@pytest.fixture(scope="module")
def head_pair(micro_preset):
    subject = build_subject(3, micro_preset)
    env = procedural_environment("indoor_window", 64, seed=1)
    mesh, _ = subject.scene(Pose.neutral())
    camera = heldout_cameras(micro_preset)[0]
    shifted = PinholeCamera(camera.K.clone(), camera.R, camera.t, camera.width, camera.height)
    shifted.K[0, 2] += 5.0  # an off-centre principal point catches a sign error
    raster = GroundTruthRenderer(subject.maps, RenderSettings(supersample=2, shadow_map_size=128))
    reference = raster.render(raster.light(mesh, environment_lights(env, 8)), shifted)
    traced = PathTracedRenderer(subject.maps, FAST)
    frame = traced.light(mesh, env)
    return reference, traced.render(frame, shifted), traced.render(frame, shifted)


def test_head_coverage_matches_the_rasterized_renderer(head_pair):
    reference, traced, _ = head_pair
    a, b = reference.alpha > 0.5, traced.alpha > 0.5
    iou = (a & b).sum() / (a | b).sum()
    assert iou > 0.97, f"coverage IoU {iou:.3f} against the rasterized renderer"
    assert np.allclose(traced.eye_alpha.sum(), reference.eye_alpha.sum(), rtol=0.15)


def test_texture_reads_the_same_way_up_as_the_rasterized_renderer(head_pair):
    """Hair at the top, shirt at the bottom: a flipped texture lookup decorrelates the two."""
    reference, traced, _ = head_pair
    both = (reference.alpha > 0.99) & (traced.alpha > 0.99)
    corr = np.corrcoef(reference.rgb[both].mean(1), traced.rgb[both].mean(1))[0, 1]
    assert corr > 0.7, f"luminance correlation {corr:.3f} with the rasterized render"


def test_same_seed_gives_the_same_image(head_pair):
    _, first, second = head_pair
    assert np.array_equal(first.rgb, second.rgb)


def test_albedo_inversion_spans_zero_to_one_and_is_monotone():
    a = np.linspace(0.0, 0.74, 50)
    alpha = single_scattering_albedo(a)
    assert abs(alpha[0]) < 1e-9 and alpha[-1] > 0.99
    assert np.all(np.diff(alpha) > 0)


def test_slab_table_matches_a_fresh_measurement():
    """The inversion table is this renderer's own measurement: re-measure three points."""
    albedos = [0.8, 0.95, 0.99]
    settings = PathTracedSettings(samples_per_pixel=64, max_depth=512)
    measured = measure_slab_reflectance(albedos, settings)
    expected = np.interp(albedos, SLAB_SINGLE_SCATTERING_ALBEDO, SLAB_REFLECTANCE)
    assert np.allclose(measured, expected, rtol=0.05), f"slab reflectance {measured} vs table {expected}"


def _constant_maps(albedo: float) -> MaterialMaps:
    t, e = 8, 4
    return MaterialMaps(
        albedo=np.full((t, t, 3), albedo),
        roughness=np.full((t, t), 0.6),
        specular=np.full((t, t), 0.028),
        scatter=np.ones((t, t)),
        eye_albedo=np.full((e, e, 3), 0.5),
        eye_roughness=np.full((e, e), 0.1),
        eye_specular=np.full((e, e), 0.028),
    )


@pytest.mark.parametrize("albedo", [0.2, 0.5])
def test_thick_skin_reflects_its_albedo_under_uniform_light(albedo):
    """Under a uniform white sky a Lambertian surface of albedo A has radiance A; skin whose
    medium is inverted from A (plus its partial diffuse + GGX layer) must land near it."""
    mesh = _cube(0.2)
    renderer = PathTracedRenderer(
        _constant_maps(albedo), PathTracedSettings(samples_per_pixel=64, max_depth=256)
    )
    frame = renderer.light(mesh, np.ones((16, 32, 3), np.float32))
    camera = _camera(16, 16, eye=(0.0, 0.0, 0.5), target=(0.0, 0.0, 0.0))
    centre = float(renderer.render(frame, camera).rgb[4:12, 4:12].mean())
    assert abs(centre - albedo) < 0.15 * albedo, f"skin of albedo {albedo} renders at {centre:.3f}"


def test_synth_phone_renders_its_scan_and_heldout_captures_path_traced(tmp_path, micro_preset):
    """The workflow's option (synthetic.light_transport: path_traced) reaches the renderer:
    the manifest records it, the images are finite and exposed like the rasterized ones."""
    small = dataclasses.replace(
        micro_preset, phone_width=48, phone_height=80, neutral_frames=4, expression_frames=2, heldout_views=1
    )
    envs = {
        n: synthesize_environment(tmp_path / "envs", n, micro_preset.environment_width)
        for n in ("sky_sun", "indoor_window")
    }
    out = {}
    for transport in ("rasterized", "path_traced"):
        out[transport] = tmp_path / transport
        synth_phone.main(
            [
                "--subject", "p1", "--seed", "5", "--capture", "still_camera",
                "--environment", f"sky_sun={envs['sky_sun']}",
                "--heldout", f"indoor_window={envs['indoor_window']}",
                "--preset-json", small.to_json(),
                "--light-transport", transport, "--path-traced-spp", "4",
                "--out", str(out[transport]), "--threads", "2",
            ]
        )  # fmt: skip
    manifest = read_manifest(out["path_traced"] / "manifest.json")
    assert manifest["params"]["settings"]["light_transport"]["kind"] == "path_traced"
    image = {
        k: read_exr(v / "heldout" / "indoor_window" / "images" / "cam00" / "000000.exr")
        for k, v in out.items()
    }
    assert np.isfinite(image["path_traced"]).all()
    assert not np.allclose(image["path_traced"], image["rasterized"], atol=1e-3)
    ratio = image["path_traced"].mean() / image["rasterized"].mean()
    assert 0.5 < ratio < 2.0, f"path-traced held-out image at {ratio:.2f}x the rasterized one's mean"
