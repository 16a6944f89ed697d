"""Table 1 evaluation (uravatar.evaluation): metrics, alignment, the FLARE-style baseline."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from scipy.spatial.transform import Rotation

from uravatar.evaluation.flare_baseline import FlareModel, FlareSettings, PixelSet, cook_torrance, fit_flare
from uravatar.evaluation.heldout import (
    Rigid,
    body_camera,
    mean_rigid,
    neck_axis_angle,
    unpose_neck,
    world_to_head,
)
from uravatar.evaluation.relighting import (
    LPIPS_UNAVAILABLE,
    face_metrics,
    least_squares_gain,
    markdown_table,
    summary_table,
)
from uravatar.geometry.camera import PinholeCamera
from uravatar.headmodel import topology as tpl
from uravatar.headmodel.rig import gaze_directions, neck_rotation
from uravatar.render.lighting import DistantLights

ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- metrics


def test_face_metrics_hand_computed():
    target = np.full((16, 16, 3), 0.5)
    pred = target.copy()
    mask = np.zeros((16, 16), bool)
    mask[4:8, 4:8] = True
    pred[4:6, 4:8] += 0.1  # half the region off by 0.1
    pred[12:, 12:] = 9.0  # outside the region: ignored
    m = face_metrics(pred, target, mask)
    assert m["MAE"] == pytest.approx(0.05)
    assert m["MSE"] == pytest.approx(0.005)
    assert m["LPIPS"] == LPIPS_UNAVAILABLE
    same = face_metrics(target, target, mask)
    assert same["SSIM"] == pytest.approx(1.0) and same["MAE"] == 0.0
    # constant images a, b over the whole frame: SSIM = (2ab + C1) / (a² + b² + C1)
    c1 = 0.01**2
    full = np.ones((16, 16), bool)
    const = face_metrics(np.full((16, 16, 3), 0.3), np.full((16, 16, 3), 0.6), full)
    assert const["SSIM"] == pytest.approx((2 * 0.18 + c1) / (0.09 + 0.36 + c1), rel=1e-9)


def test_least_squares_gain_and_table():
    rng = np.random.default_rng(0)
    targets = [rng.uniform(0.1, 0.9, (8, 8, 3)) for _ in range(3)]
    masks = [rng.uniform(size=(8, 8)) > 0.3 for _ in range(3)]
    gain = np.array([2.0, 0.5, 1.25])
    preds = [t / gain for t in targets]
    np.testing.assert_allclose(least_squares_gain(preds, targets, masks), gain, rtol=1e-12)
    per_image = pd.DataFrame(
        {
            "method": ["B", "B", "A", "A"],
            "MAE": [0.2, 0.4, 0.1, 0.1],
            "MSE": [0.1, 0.1, 0.01, 0.03],
            "SSIM": [0.5, 0.7, 0.9, 0.8],
        }
    )
    table = summary_table(per_image, ["B", "A"])
    assert list(table["Method"]) == ["B", "A"]
    np.testing.assert_allclose(table["MAE"], [0.3, 0.1])
    assert (table["LPIPS"] == LPIPS_UNAVAILABLE).all()
    md = markdown_table(table, "caption")
    assert "| A | **0.1000** | **0.0200** | **0.8500** | unavailable |" in md


# ----------------------------------------------------------------------------- alignment


def test_alignment_recovers_a_known_rigid_transform():
    rng = np.random.default_rng(1)
    truth = Rigid(
        Rotation.from_rotvec([0.1, -0.2, 0.05]).as_matrix(), np.array([0.01, -0.02, 0.03])
    )  # world → head
    n = 7
    world_R = Rotation.random(n, random_state=2).as_matrix()
    world_t = rng.normal(size=(n, 3))
    # head → camera = world → camera ∘ head → world, with a little tracking noise
    noise = Rotation.from_rotvec(rng.normal(scale=1e-3, size=(n, 3))).as_matrix()
    head_R = world_R @ truth.R.T @ noise
    head_t = world_t - np.einsum("nij,j->ni", world_R @ truth.R.T, truth.t)
    est, spread = world_to_head(head_R, head_t, world_R, world_t)
    assert np.degrees(np.linalg.norm(Rotation.from_matrix(est.R @ truth.R.T).as_rotvec())) < 0.2
    np.testing.assert_allclose(est.t, truth.t, atol=2e-3)
    assert spread.max() < 0.5
    exact = world_to_head(world_R @ truth.R.T, head_t, world_R, world_t)[0]
    np.testing.assert_allclose(exact.R, truth.R, atol=1e-12)
    np.testing.assert_allclose(exact.t, truth.t, atol=1e-12)
    # a world camera re-expressed in the body frame sees the same pixels
    point = rng.normal(size=(5, 3))
    K = np.array([[100.0, 0, 32], [0, 100.0, 32], [0, 0, 1]])
    Rw, tw = Rotation.from_rotvec([0.0, 3.0, 0.0]).as_matrix(), np.array([0.0, 0.0, 2.0])
    world_cam = PinholeCamera(
        K=torch.as_tensor(K), R=torch.as_tensor(Rw), t=torch.as_tensor(tw), width=64, height=64
    )
    body_cam = body_camera(Rw, tw, K, 64, 64, exact)
    a = world_cam.project(torch.as_tensor(point))[0]
    b = body_cam.project(torch.as_tensor(exact.apply(point)))[0]
    np.testing.assert_allclose(a.numpy(), b.numpy(), atol=1e-9)
    mean = mean_rigid(np.stack([truth.R, truth.R]), np.stack([truth.t - 1, truth.t + 1]))
    np.testing.assert_allclose(mean.t, truth.t)


def test_neck_convention_matches_the_synthetic_rig():
    ypr = np.array([0.2, 0.1, -0.05])
    N = neck_rotation(ypr)
    np.testing.assert_allclose(Rotation.from_rotvec(neck_axis_angle(ypr)).as_matrix(), N, atol=1e-12)
    pivot = np.asarray(tpl.NECK_PIVOT)
    head = np.random.default_rng(3).normal(size=(4, 3))
    posed = (head - pivot) @ N.T + pivot  # uravatar.headmodel.rig.pose_rig
    np.testing.assert_allclose(unpose_neck(posed, ypr), head, atol=1e-12)
    A = Rotation.from_rotvec([0.0, 0.3, 0.0]).as_matrix()
    np.testing.assert_allclose(
        Rotation.from_rotvec(neck_axis_angle(ypr, A)).as_matrix(), A @ N @ A.T, atol=1e-12
    )


def test_heldout_gaze_is_the_rigs_iris_direction():
    """The oracle's gaze: the synthetic rig's R_y(yaw) R_x(−pitch) applied to +z (pose_rig's iris
    direction), positive yaw toward the subject's left (+x), positive pitch up (+y)."""
    angles = np.array([[0.3, 0.1], [-0.2, -0.15]])
    expected = [[np.sin(a) * np.cos(p), np.sin(p), np.cos(a) * np.cos(p)] for a, p in angles]
    np.testing.assert_allclose(gaze_directions(angles), expected, atol=1e-12)


# ----------------------------------------------------------------------------- baseline renderer


def _sphere_pixels(count: int, view_dir=(0.0, 0.0, 1.0)) -> PixelSet:
    rng = np.random.default_rng(4)
    n = rng.normal(size=(count, 3))
    n[:, 2] = np.abs(n[:, 2])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n = n[n[:, 2] > 0.3][: count // 2]  # facing the viewer, as screen_geometry's normals are
    uv = rng.uniform(0.05, 0.95, size=(count, 2))
    view = np.broadcast_to(np.asarray(view_dir, np.float64), (count, 3))
    f32 = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)  # noqa: E731
    return PixelSet(f32(uv[: len(n)]), f32(n), f32(view[: len(n)]), torch.arange(len(n)), 1, len(n))


def test_lambertian_sphere_under_one_distant_light_matches_closed_form():
    pixels = _sphere_pixels(500)
    light = torch.tensor([[0.3, 0.4, math.sqrt(1 - 0.25)]])
    intensity = torch.tensor([[2.0, 1.0, 0.5]])
    model = FlareModel(light, intensity, FlareSettings(texture_size=8, albedo_init=0.6, f0_init=1e-6))
    with torch.no_grad():
        model.f0_logit.fill_(-60.0)  # F0 → 0: no specular
        out = model.shade(pixels)
    cos = (pixels.normal @ light[0]).clamp_min(0)[:, None]
    np.testing.assert_allclose(out.numpy(), (0.6 / math.pi * cos * intensity).numpy(), rtol=1e-5, atol=1e-7)


def test_cook_torrance_at_the_mirror_direction():
    # normal = view = light: n·h = v·h = 1 → D = 1/(π α²), F = F0, G = 1, BRDF·n·l = D F / 4
    n = torch.tensor([[0.0, 0.0, 1.0]])
    r, f0 = torch.tensor(0.5), torch.tensor(0.04)
    n_l, spec = cook_torrance(n, n, n, r, f0)
    alpha = 0.25
    assert float(n_l) == pytest.approx(1.0)
    assert float(spec) == pytest.approx(1.0 / (math.pi * alpha**2) * 0.04 / 4.0, rel=1e-5)
    # below the horizon nothing
    _, below = cook_torrance(n, n, torch.tensor([[0.0, 0.0, -1.0]]), r, f0)
    assert float(below) == 0.0


def test_baseline_fit_lowers_its_loss_on_a_synthetic_case():
    torch.manual_seed(0)
    pixels = _sphere_pixels(3000, view_dir=(0.0, 0.0, 1.0))
    directions = torch.as_tensor(np.random.default_rng(5).normal(size=(32, 3)), dtype=torch.float32)
    directions = directions / directions.norm(dim=1, keepdim=True)
    truth = FlareModel(
        directions, torch.rand(32, 3) * 0.5, FlareSettings(texture_size=16, roughness_init=0.3, f0_init=0.05)
    )
    with torch.no_grad():
        truth.levels[-1].copy_(0.3 * torch.rand_like(truth.levels[-1]))
        pixels.target = truth.shade(pixels)
    start = torch.full((32, 3), 0.25)
    fit = fit_flare(
        pixels,
        directions,
        start,
        FlareSettings(texture_size=16, iterations=150, batch_pixels=1024, roughness_init=0.5),
    )
    assert fit.l1_final < 0.5 * fit.l1_initial
    assert fit.history[-1]["l1"] < fit.history[0]["l1"]
    relit = fit.model.shade(pixels, DistantLights(directions, torch.zeros(32, 3)))
    assert float(relit.abs().max()) == 0.0  # relighting replaces the lights entirely


# ----------------------------------------------------------------------------- demo artefacts (optional)

DEMO = ROOT / "results" / "subjects" / "demo"
DEMO_TRUTH = ROOT / "results" / "synthetic" / "phone" / "demo" / "ground_truth"


@pytest.mark.skipif(
    not ((DEMO / "04_mesh_track" / "tracking.npz").is_file() and (DEMO_TRUTH / "cameras.json").is_file()),
    reason="demo artefacts absent",
)
def test_demo_alignment_is_consistent():
    from uravatar.evaluation.heldout import phone_alignment

    rigid, figures = phone_alignment(
        DEMO / "04_mesh_track", DEMO / "00_ingest", DEMO_TRUTH, "demo", "evaluate"
    )
    assert figures["alignment_frames"] >= 10
    assert figures["alignment_rotation_deg"] < 5.0 and figures["alignment_translation_mm"] < 30.0
    assert figures["alignment_spread_deg_max"] < 5.0
