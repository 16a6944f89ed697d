"""The universal relightable prior (URAvatar Sec. 3.2): sizes, gradients, VAE, eye model, losses, LBS."""

from __future__ import annotations

import inspect
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from uravatar.geometry.camera import PinholeCamera
from uravatar.geometry.head_template import head_template
from uravatar.geometry.uv_anchors import anchor_positions, build_uv_anchors
from uravatar.headmodel.rig import Pose, pose_rig
from uravatar.headmodel.rig import neck_rotation as rig_neck_rotation
from uravatar.model import PriorTemplate, UniversalPrior, from_preset_name, render_prior
from uravatar.model.assembly import quaternion_multiply, tangent_frames
from uravatar.model.config import PRESETS, ModelConfig
from uravatar.model.decoders import GeometryMaps
from uravatar.model.expression_encoder import ExpressionEncoder, reparameterize
from uravatar.model.eye_model import EyeVisibilityDecoder
from uravatar.model.guide_mesh import build_guide_mesh, vertex_normals
from uravatar.model.losses import (
    SSIM_C1,
    LossWeights,
    eye_opacity_loss,
    eye_scale_loss,
    eye_visibility_loss,
    geometry_loss,
    kl_divergence,
    l1_loss,
    negative_color_loss,
    prior_loss,
    scale_bound_loss,
    ssim_loss,
    ssim_map,
)
from uravatar.model.prior import head_view_direction
from uravatar.model.skinning import axis_angle_to_matrix, gaze_rotation, neck_skinning, rigid_neck
from uravatar.render.gaussians import quaternion_to_rotation
from uravatar.render.lighting import DistantLights

F64 = torch.float64
# Measured parameter counts (docs/model.md quotes these): a change of architecture must update both.
PARAMETER_COUNTS = {"tiny": 620_930, "small": 8_868_738, "paper": 26_974_266}
TEMPLATE_GRID = (32, 24, 8)  # columns, rows, eye segments: a tiny template head
IMAGE_SIZE = 48


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """The test machine's cores are shared: one intra-op thread avoids oversubscription."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def tiny() -> tuple[UniversalPrior, PriorTemplate]:
    torch.manual_seed(0)
    config = from_preset_name("tiny")
    template = PriorTemplate(head_template(*TEMPLATE_GRID), config)
    return UniversalPrior(config, template), template


def _camera(distance: float = 0.6) -> PinholeCamera:
    focal = IMAGE_SIZE * 1.3
    centre = (IMAGE_SIZE - 1) / 2
    return PinholeCamera.look_at(
        [0.05, 0.02, distance],
        [0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        focal,
        focal,
        centre,
        centre,
        IMAGE_SIZE,
        IMAGE_SIZE,
    )


def _inputs(template: PriorTemplate, config: ModelConfig, seed: int = 0) -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    size = config.gaussian_map_size
    g_mean = template.position_map()[None]
    t_mean = 0.3 + 0.4 * torch.rand(1, 3, size, size, generator=generator)
    delta_g = 0.003 * torch.randn(1, 3, size, size, generator=generator)
    gaze = torch.nn.functional.normalize(torch.tensor([[[0.1, 0.05, 1.0], [0.08, 0.05, 1.0]]]), dim=-1)
    neck = torch.tensor([[0.05, 0.2, -0.03]])
    return dict(
        t_mean=t_mean,
        g_mean=g_mean,
        delta_g=delta_g,
        gaze=gaze,
        neck=neck,
        camera_center=_camera().center[None],
    )


def _lights() -> DistantLights:
    directions = torch.nn.functional.normalize(torch.tensor([[0.3, 0.4, 1.0], [-0.6, 0.2, 0.5]]), dim=-1)
    return DistantLights(directions, torch.tensor([[2.0, 2.0, 2.0], [0.5, 0.6, 0.7]]))


# --------------------------------------------------------------------------- (a) sizes


def test_paper_model_on_meta_device_has_paper_shapes_and_counts():
    config = from_preset_name("paper")
    assert config.gaussian_map_size == 1024 and config.latent_dim == 256 and config.latent_size == 4
    assert config.upsampling_blocks == 7 and config.decoder_base_size * 2**7 == 1024
    with torch.device("meta"):
        model = UniversalPrior(config)
        size, eye = config.gaussian_map_size, config.eye_map_size
        maps_in = torch.empty(2, 3, size, size)
        identity = model.encode_identity(
            maps_in, maps_in, torch.empty(2, 2, 3, eye, eye), torch.empty(2, 2, 3, eye, eye)
        )
        expression = model.encode_expression(maps_in, sample=True)
        maps = model.decode_maps(
            identity, expression.z, torch.empty(2, 2, 3), torch.empty(2, 3), torch.empty(2, 3)
        )
    assert all(p.device.type == "meta" for p in model.parameters())
    assert expression.mu.shape == expression.logvar.shape == expression.z.shape == (2, 256)
    vi, vd = maps.view_independent, maps.view_dependent
    assert vi.position_offset.shape == (2, 3, 1024, 1024) and vi.rotation.shape == (2, 4, 1024, 1024)
    assert vi.transfer_color.shape == (2, 48, 1024, 1024) and vi.transfer_mono.shape == (2, 65, 1024, 1024)
    assert vi.roughness.shape == vd.visibility.shape == (2, 1, 1024, 1024) and vd.normal_offset.shape == (
        2,
        3,
        1024,
        1024,
    )
    assert identity.face.opacity.shape == (2, 1, 1024, 1024) and identity.face.albedo.shape == (
        2,
        3,
        1024,
        1024,
    )
    assert maps.geometry.offsets.shape == (2, 3, 256, 256) and maps.geometry.eye_centre_offsets.shape == (
        2,
        2,
        3,
    )
    assert maps.eye.visibility.shape == (2, 2, 1, 256, 256) and maps.eye.albedo.shape == (2, 2, 3, 256, 256)
    # Untied bias maps for every level of every face decoder, at that level's size.
    for name, decoder in (
        ("geometry", model.geometry_decoder),
        ("view_independent", model.view_independent_decoder),
        ("view_dependent", model.view_dependent_decoder),
    ):
        shapes = [tuple(b.shape[1:]) for b in identity.face.biases[name]]
        assert shapes == [(c, s, s) for c, s in decoder.level_shapes]
    assert [s for _, s in model.view_independent_decoder.level_shapes] == [8 * 2**k for k in range(8)]
    # The fully connected stem of D_fi: (z + gaze + neck) → 256 × 8 × 8, no bias (untied maps instead).
    assert model.view_independent_decoder.decoder.stem.weight.numel() == (256 + 9) * 256 * 8 * 8
    assert sum(p.numel() for p in model.parameters()) == PARAMETER_COUNTS["paper"]


@pytest.mark.parametrize("name", ["tiny", "small"])
def test_preset_parameter_counts(name):
    with torch.device("meta"):
        model = UniversalPrior(from_preset_name(name))
    assert sum(p.numel() for p in model.parameters()) == PARAMETER_COUNTS[name]


def test_config_validates_level_lists():
    assert set(PRESETS) == {"tiny", "small", "paper"}
    with pytest.raises(ValueError, match="decoder_channels"):
        ModelConfig(decoder_channels=(256, 128))
    with pytest.raises(ValueError, match="powers of two"):
        ModelConfig(gaussian_map_size=1000)
    with pytest.raises(ValueError, match="unknown model preset"):
        from_preset_name("huge")
    assert from_preset_name("tiny", latent_channels=2).latent_dim == 2 * 16


def test_gaussian_map_size_override_adds_or_drops_levels_at_the_map_end():
    tiny = from_preset_name("tiny")
    larger = from_preset_name("tiny", 128)
    # One more upsampling block and E_id level, repeating the widths nearest the maps (the
    # configuration benchmarks/RESULTS.md measured at 128²); everything else is tiny's.
    assert larger.gaussian_map_size == 128 and larger.upsampling_blocks == tiny.upsampling_blocks + 1
    assert larger.decoder_channels == (32, 16, 8, 8) and larger.identity_channels == (8, 8, 16, 16, 32)
    assert (larger.geometry_map_size, larger.expression_input_size, larger.eye_map_size) == (
        tiny.geometry_map_size,
        tiny.expression_input_size,
        tiny.eye_map_size,
    )
    smaller = tiny.with_gaussian_map_size(32)
    assert smaller.decoder_channels == (32, 16) and smaller.identity_channels == (16, 16, 32)
    assert from_preset_name("tiny", 64) == tiny
    with pytest.raises(ValueError, match="power of two"):
        tiny.with_gaussian_map_size(96)
    with torch.device("meta"):
        model = UniversalPrior(larger)
        maps_in = torch.empty(1, 3, 128, 128)
        identity = model.encode_identity(
            maps_in, maps_in, torch.empty(1, 2, 3, 16, 16), torch.empty(1, 2, 3, 16, 16)
        )
        maps = model.decode_maps(
            identity,
            torch.empty(1, larger.latent_dim),
            torch.empty(1, 2, 3),
            torch.empty(1, 3),
            torch.empty(1, 3),
        )
    assert maps.view_independent.position_offset.shape == (1, 3, 128, 128) and identity.face.albedo.shape == (
        1,
        3,
        128,
        128,
    )


def test_model_description_rebuilds_a_resized_prior():
    from uravatar.model.checkpoint import description_config, model_description

    default = model_description("tiny", 32, 24, 8)
    assert "gaussian_map_size" not in default and description_config(default) == from_preset_name("tiny")
    resized = model_description("tiny", 32, 24, 8, 128)
    assert description_config(resized) == from_preset_name("tiny", 128)
    assert resized["config"]["gaussian_map_size"] == 128


# --------------------------------------------------------------------------- (b) forward / backward


def test_tiny_forward_backward_reaches_every_parameter(tiny):
    model, template = tiny
    model.train()
    model.zero_grad()
    inputs = _inputs(template, model.config)
    out = model(**inputs)
    gaussians = out.gaussians
    count = template.num_gaussians
    assert gaussians.means.shape == (1, count, 3) and gaussians.quats.shape == (1, count, 4)
    assert gaussians.transfer_color.shape == (1, count, 16, 3) and gaussians.transfer_mono.shape == (
        1,
        count,
        65,
    )
    assert int(gaussians.is_eye.sum()) == 2 * template.eye_texel.shape[0]
    assert torch.allclose(gaussians.quats.norm(dim=-1), torch.ones(1, count), atol=1e-5)
    assert bool((gaussians.scales > 0).all()) and bool(
        ((gaussians.opacities > 0) & (gaussians.opacities < 1)).all()
    )
    assert out.guide.vertices.shape == (1, template.num_head_vertices + 2 * template.num_eye_vertices, 3)

    rendered = render_prior(gaussians, [_camera()], _lights())
    assert rendered.image.shape == (1, IMAGE_SIZE, IMAGE_SIZE, 3)
    assert float(rendered.alpha.detach().max()) > 0.9 and float(rendered.image.detach().mean()) > 0.0
    target = torch.rand(1, IMAGE_SIZE, IMAGE_SIZE, 3, generator=torch.Generator().manual_seed(1))
    tracked = out.guide.vertices.detach() + 1e-3
    terms = prior_loss(
        rendered.image,
        target,
        out.guide.vertices,
        tracked,
        gaussians.scales,
        gaussians.opacities,
        gaussians.visibility,
        gaussians.is_eye,
        rendered.diffuse,
        out.expression.mu,
        out.expression.logvar,
    )
    assert torch.isfinite(terms.total)
    # Reconstruction alone (no KL, no regularisers) must reach every parameter: z, the guide mesh,
    # the eye decoders, all act on the rendered image or the tracked-geometry term.
    weights = LossWeights()
    (weights.l1 * terms.l1 + weights.ssim * terms.ssim + weights.geometry * terms.geometry).backward()
    missing = [
        name for name, p in model.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)
    ]
    assert not missing, f"parameters without gradient: {missing}"
    groups = {
        name.split(".")[0] if not name.startswith("eye_model") else ".".join(name.split(".")[:2])
        for name, _ in model.named_parameters()
    }
    assert groups == {
        "identity_encoder",
        "expression_encoder",
        "geometry_decoder",
        "view_independent_decoder",
        "view_dependent_decoder",
        "eye_model.encoder",
        "eye_model.independent_decoder",
        "eye_model.albedo_decoder",
        "eye_model.visibility_decoder",
    }


def test_gaussians_follow_the_posed_guide_mesh(tiny):
    model, template = tiny
    model.eval()
    inputs = _inputs(template, model.config)
    with torch.no_grad():
        out = model(**inputs)
    # Face Gaussians lie within a few offset units of the guide surface; eyes exactly on their spheres.
    face = ~out.gaussians.is_eye
    head = out.guide.head_vertices[0]
    nearest = torch.cdist(out.gaussians.means[0, face], head).min(dim=1).values
    assert float(nearest.max()) < 0.03
    eyes = out.gaussians.means[0, out.gaussians.is_eye].view(2, -1, 3)
    for eye in range(2):
        on_sphere = anchor_positions(template.eye_anchors, out.guide.eye_vertices[0, eye], template.eye_faces)
        assert torch.allclose(eyes[eye], on_sphere)
    radii = (eyes - out.guide.eye_centres[0, :, None]).norm(dim=-1)
    assert bool((radii <= template.eye_radius + 1e-6).all()) and bool(
        (radii > 0.6 * template.eye_radius).all()
    )


def test_batch_elements_are_decoded_independently(tiny):
    model, template = tiny
    model.eval()
    first, second = _inputs(template, model.config, seed=0), _inputs(template, model.config, seed=1)
    second["gaze"] = torch.nn.functional.normalize(
        torch.tensor([[[-0.2, 0.0, 1.0], [-0.25, 0.0, 1.0]]]), dim=-1
    )
    second["camera_center"] = torch.tensor([[-0.3, 0.1, 0.5]])
    both = {k: torch.cat([first[k], second[k]]) for k in first}
    with torch.no_grad():
        joint = model(**both).gaussians
        alone = [model(**x).gaussians for x in (first, second)]
    for b, single in enumerate(alone):
        for name in ("means", "scales", "opacities", "albedo", "visibility", "roughness", "transfer_mono"):
            assert torch.allclose(getattr(joint, name)[b], getattr(single, name)[0], atol=1e-5), name
        # q and −q are one rotation: compare the rotations.
        assert torch.allclose(
            quaternion_to_rotation(joint.quats[b]), quaternion_to_rotation(single.quats[0]), atol=1e-5
        )


# --------------------------------------------------------------------------- (c) VAE


def test_kl_matches_torch_distributions_and_known_values():
    mu = torch.tensor([[0.0, 1.0, -2.0], [0.5, 0.0, 0.3]], dtype=F64)
    logvar = torch.tensor([[0.0, 0.0, math.log(4.0)], [-1.0, 0.7, 0.0]], dtype=F64)
    reference = torch.distributions.kl_divergence(
        torch.distributions.Normal(mu, torch.exp(0.5 * logvar)), torch.distributions.Normal(0.0, 1.0)
    )
    assert torch.allclose(kl_divergence(mu, logvar), reference.mean())
    assert float(kl_divergence(torch.zeros(2, 5), torch.zeros(2, 5))) == 0.0
    assert math.isclose(float(kl_divergence(torch.ones(1, 4), torch.zeros(1, 4))), 0.5, rel_tol=1e-6)


def test_reparameterization_draws_from_the_posterior_and_passes_gradients():
    mu = torch.tensor([[0.5, -1.0]], dtype=F64).expand(200_000, 2).clone().requires_grad_()
    logvar = (
        torch.tensor([[math.log(0.25), math.log(4.0)]], dtype=F64).expand(200_000, 2).clone().requires_grad_()
    )
    z = reparameterize(mu, logvar, sample=True, generator=torch.Generator().manual_seed(3))
    assert torch.allclose(z.mean(0), torch.tensor([0.5, -1.0], dtype=F64), atol=0.02)
    assert torch.allclose(z.var(0), torch.tensor([0.25, 4.0], dtype=F64), rtol=0.02)
    z.sum().backward()
    noise = (z - mu) / torch.exp(0.5 * logvar)
    assert torch.allclose(mu.grad, torch.ones_like(mu))
    assert torch.allclose(logvar.grad, 0.5 * torch.exp(0.5 * logvar) * noise.detach())
    assert reparameterize(mu, logvar, sample=False) is mu


def test_expression_encoder_reads_geometry_deltas_only_and_samples_in_training():
    config = from_preset_name("tiny")
    torch.manual_seed(0)
    encoder = ExpressionEncoder(config)
    assert encoder.downs[0][0].in_channels == 3  # ΔG only: no texture input
    delta = 0.005 * torch.randn(2, 3, 64, 64)
    encoder.eval()
    code = encoder(delta)
    assert code.z.shape == (2, config.latent_dim) and torch.equal(code.z, code.mu)
    encoder.train()
    code = encoder(delta)
    assert not torch.equal(code.z, code.mu)
    # Input maps of another size are resampled to expression_input_size.
    assert encoder(torch.zeros(1, 3, 128, 128), sample=False).mu.shape == (1, config.latent_dim)


# --------------------------------------------------------------------------- (d) unified eye visibility


def test_eye_visibility_decoder_takes_no_identity_input(tiny):
    model, template = tiny
    model.eval()
    assert list(inspect.signature(EyeVisibilityDecoder.forward).parameters) == [
        "self",
        "conditions",
        "view_dir",
    ]
    assert set(model.eye_model.encoder.heads) == {"eye_independent", "eye_albedo"}
    inputs = _inputs(template, model.config)
    other = dict(inputs)
    other["t_mean"] = 1.0 - inputs["t_mean"]
    other["g_mean"] = inputs["g_mean"] * 1.05
    with torch.no_grad():
        first, second = model(**inputs), model(**other)
    eye = first.gaussians.is_eye
    assert torch.equal(first.maps.eye.visibility, second.maps.eye.visibility)
    assert torch.equal(first.gaussians.visibility[:, eye], second.gaussians.visibility[:, eye])
    # The identity does reach everything else of the eyes and the face.
    assert not torch.allclose(first.maps.eye.albedo, second.maps.eye.albedo)
    assert not torch.allclose(first.maps.eye.opacity, second.maps.eye.opacity)
    assert not torch.allclose(first.gaussians.visibility[:, ~eye], second.gaussians.visibility[:, ~eye])
    # ... while gaze and view do reach the visibility.
    turned = dict(inputs, camera_center=torch.tensor([[0.4, 0.0, 0.4]]))
    with torch.no_grad():
        third = model(**turned)
    assert not torch.allclose(first.maps.eye.visibility, third.maps.eye.visibility)


# --------------------------------------------------------------------------- (e) losses


def test_image_losses_on_known_inputs():
    a, b = 0.2, 0.5
    image = torch.full((1, 16, 16, 3), a, dtype=F64)
    target = torch.full((1, 16, 16, 3), b, dtype=F64)
    assert math.isclose(float(l1_loss(image, target)), 0.3, rel_tol=1e-12)
    expected = (2 * a * b + SSIM_C1) / (a * a + b * b + SSIM_C1)  # constant images: the contrast term is 1
    assert torch.allclose(ssim_map(image, target), torch.full_like(image, expected))
    assert math.isclose(float(ssim_loss(image, target)), 1.0 - expected, rel_tol=1e-9)
    noise = torch.rand(1, 16, 16, 3, dtype=F64, generator=torch.Generator().manual_seed(0))
    assert math.isclose(float(ssim_loss(noise, noise)), 0.0, abs_tol=1e-12)
    assert float(ssim_loss(noise, noise.flip(1))) > 0.1
    mask = torch.zeros(1, 16, 16, dtype=F64)
    mask[:, :8] = 1.0
    half = target.clone()
    half[:, 8:] = a  # matches the image where the mask is 0
    assert math.isclose(float(l1_loss(image, half, mask)), 0.3, rel_tol=1e-12)


def test_geometry_and_regularizers_on_known_inputs():
    vertices = torch.zeros(2, 5, 3, dtype=F64)
    tracked = vertices.clone()
    tracked[..., 0] = 1e-3  # 1 mm along x
    assert math.isclose(float(geometry_loss(vertices, tracked)), 1.0 / 3.0, rel_tol=1e-9)
    scales = torch.tensor([0.05, 25.0, 5.0, 0.1], dtype=F64)  # millimetres
    assert math.isclose(
        float(scale_bound_loss(scales, 0.1, 20.0)), (20.0 + 25.0 + 0.0 + 0.0) / 4, rel_tol=1e-9
    )
    assert math.isclose(
        float(negative_color_loss(torch.tensor([[-0.5, 0.3, 0.0]], dtype=F64))), 0.25 / 3, rel_tol=1e-9
    )
    assert math.isclose(float(eye_scale_loss(torch.tensor([0.5, 3.0], dtype=F64), 1.0)), 2.0, rel_tol=1e-9)
    assert math.isclose(float(eye_opacity_loss(torch.tensor([1.0, 0.5], dtype=F64))), 0.125, rel_tol=1e-9)
    assert math.isclose(float(eye_visibility_loss(torch.tensor([0.0, 1.0], dtype=F64))), 0.5, rel_tol=1e-9)


def test_prior_loss_weights_and_face_eye_split():
    weights = LossWeights()
    image = torch.full((1, 12, 12, 3), 0.4, dtype=F64)
    target = torch.full((1, 12, 12, 3), 0.6, dtype=F64)
    is_eye = torch.tensor([False, False, True, True])
    # Face scales 0.05 mm (1/s = 20) and 1 mm (0); eye scales 3 mm ((3 − 1)² = 4) and 0.5 mm (0).
    scales = torch.tensor([[[5e-5] * 3, [1e-3] * 3, [3e-3] * 3, [5e-4] * 3]], dtype=F64)
    opacities = torch.tensor([[0.1, 0.2, 0.5, 1.0]], dtype=F64)
    visibility = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=F64)
    diffuse = torch.tensor([[[-1.0, 0.0, 0.0], [0.2, 0.2, 0.2], [0.1, 0.1, 0.1], [0.0, 0.0, 0.0]]], dtype=F64)
    vertices = torch.zeros(1, 3, 3, dtype=F64)
    mu = torch.ones(1, 4, dtype=F64)
    logvar = torch.zeros(1, 4, dtype=F64)
    terms = prior_loss(
        image,
        target,
        vertices,
        vertices + 2e-3,
        scales,
        opacities,
        visibility,
        is_eye,
        diffuse,
        mu,
        logvar,
        weights,
    )
    expected = dict(
        l1=0.2,
        ssim=1.0 - (2 * 0.24 + SSIM_C1) / (0.52 + SSIM_C1),
        geometry=4.0,
        kl=0.5,
        scale=10.0,
        negative_color=1.0 / 12,
        eye_scale=2.0,
        eye_opacity=0.125,
        eye_visibility=0.5,
    )
    for name, value in expected.items():
        assert math.isclose(float(getattr(terms, name)), value, rel_tol=1e-6), name
    total = sum(getattr(weights, name) * value for name, value in expected.items())
    assert math.isclose(float(terms.total), total, rel_tol=1e-6)
    assert (weights.l1, weights.ssim, weights.geometry, weights.kl) == (10.0, 0.2, 0.1, 2e-3)


# --------------------------------------------------------------------------- (f) skinning


def test_neck_lbs_matches_the_template_rig():
    template = head_template(*TEMPLATE_GRID)
    rig = template.rig
    n_head = template.num_head_vertices
    neck = np.array([0.3, -0.2, 0.1])
    gaze = np.array([[0.2, 0.1], [0.15, 0.1]])  # yaw, pitch per eye
    posed, _ = pose_rig(rig, Pose(np.zeros(5), gaze, neck))
    rotvec = torch.as_tensor(Rotation.from_matrix(rig_neck_rotation(neck)).as_rotvec(), dtype=F64)[None]
    canonical = torch.as_tensor(template.vertices[:n_head], dtype=F64)[None]
    weights = torch.as_tensor(rig.head_weight, dtype=F64)
    pivot = torch.as_tensor(np.array([0.0, -0.130, -0.010]), dtype=F64)
    skinned = neck_skinning(canonical, weights, pivot, rotvec)[0]
    assert torch.allclose(skinned, torch.as_tensor(posed[:n_head]), atol=1e-12)
    # Shoulders (w = 0) stay; the head (w = 1) turns rigidly by R(r_n) about the pivot.
    shoulders, head = weights == 0, weights == 1
    assert shoulders.any() and head.any()
    assert torch.equal(skinned[shoulders], canonical[0, shoulders])
    rotation = axis_angle_to_matrix(rotvec)[0]
    assert torch.allclose(skinned[head] - pivot, (canonical[0, head] - pivot) @ rotation.T, atol=1e-12)
    # Eyeballs: gaze rotation then the rigid head bone, as the rig.
    directions = torch.stack([gaze_rotation(torch.as_tensor(_gaze_direction(g), dtype=F64)) for g in gaze])
    unit = torch.as_tensor(rig.eyeball.unit_positions, dtype=F64)
    centres = torch.as_tensor(rig.eye_centres, dtype=F64)
    eyes = centres[:, None] + template.eye_radius * unit @ directions.transpose(-1, -2)
    assert torch.allclose(
        rigid_neck(eyes[None], pivot, rotvec)[0].reshape(-1, 3), torch.as_tensor(posed[n_head:]), atol=1e-12
    )


def _gaze_direction(yaw_pitch: np.ndarray) -> np.ndarray:
    yaw, pitch = yaw_pitch
    return np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)])


def test_guide_mesh_uses_the_template_rig(tiny):
    _, template = tiny
    rig = head_template(*TEMPLATE_GRID).rig
    assert torch.equal(template.skin_weights, torch.as_tensor(rig.head_weight, dtype=torch.float32))
    neck = np.array([-0.25, 0.15, 0.05])
    gaze_angles = np.array([[-0.1, 0.2], [-0.12, 0.2]])
    posed, _ = pose_rig(rig, Pose(np.zeros(5), gaze_angles, neck))
    rotvec = torch.as_tensor(Rotation.from_matrix(rig_neck_rotation(neck)).as_rotvec(), dtype=torch.float32)[
        None
    ]
    gaze = torch.as_tensor(np.stack([_gaze_direction(g) for g in gaze_angles]), dtype=torch.float32)[None]
    zero = GeometryMaps(offsets=torch.zeros(1, 3, 32, 32), eye_centre_offsets=torch.zeros(1, 2, 3))
    guide = build_guide_mesh(zero, template.position_map()[None], gaze, rotvec, template)
    n_head = template.num_head_vertices
    assert torch.allclose(
        guide.eye_vertices.reshape(-1, 3), torch.as_tensor(posed[n_head:], dtype=torch.float32), atol=1e-6
    )
    assert torch.allclose(
        guide.head_vertices,
        neck_skinning(guide.canonical_head_vertices, template.skin_weights, template.neck_pivot, rotvec),
    )
    # G_mean sampled at the vertex UVs reproduces the template head to within a texel's reach.
    error = (guide.canonical_head_vertices[0] - template.head_vertices).norm(dim=-1)
    assert float(error.median()) < 2e-3


# --------------------------------------------------------------------------- small pieces


def test_rotation_helpers():
    rotvec = torch.tensor([[0.3, -0.5, 0.2], [0.0, 0.0, 0.0], [1e-8, 0.0, 0.0]], dtype=F64)
    reference = torch.as_tensor(Rotation.from_rotvec(rotvec.numpy()).as_matrix())
    assert torch.allclose(axis_angle_to_matrix(rotvec), reference, atol=1e-12)
    direction = torch.nn.functional.normalize(torch.tensor([0.3, -0.2, 0.9], dtype=F64), dim=0)
    rotation = gaze_rotation(direction)
    assert torch.allclose(rotation[:, 2], direction) and torch.allclose(
        rotation @ rotation.T, torch.eye(3, dtype=F64)
    )
    q1 = torch.nn.functional.normalize(torch.tensor([0.9, 0.1, -0.3, 0.2], dtype=F64), dim=0)
    q2 = torch.nn.functional.normalize(torch.tensor([0.5, -0.4, 0.1, 0.7], dtype=F64), dim=0)
    product = quaternion_to_rotation(quaternion_multiply(q1, q2))
    assert torch.allclose(product, quaternion_to_rotation(q1) @ quaternion_to_rotation(q2))


def test_tangent_frames_are_orthonormal_and_follow_uv():
    # A planar grid z = 0 with uv = xy: every frame is the identity (tangent +x = +u, normal +z).
    uv = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], dtype=F64)
    vertices = torch.cat([uv * 0.2, torch.zeros(4, 1, dtype=F64)], dim=1)[None]
    faces = torch.tensor([[0, 1, 2], [1, 3, 2]])
    anchors = build_uv_anchors(uv, faces, 8)
    normals = torch.tensor([0.0, 0.0, 1.0], dtype=F64).expand(1, anchors.count, 3)
    frames = tangent_frames(anchors, vertices, faces, uv, normals)
    assert torch.allclose(frames, torch.eye(3, dtype=F64).expand_as(frames))
    # On the template, frames are rotations everywhere, poles (degenerate triangles) included.
    template = PriorTemplate(head_template(*TEMPLATE_GRID), from_preset_name("tiny"))
    vertices = template.head_vertices.double()[None]
    smooth = vertex_normals(vertices, template.head_faces, template.head_weld)
    normals = torch.nn.functional.normalize(
        anchor_positions(template.head_anchors, smooth, template.head_faces), dim=-1
    )
    frames = tangent_frames(template.head_anchors, vertices, template.head_faces, template.head_uv, normals)[
        0
    ]
    assert torch.allclose(
        frames.transpose(-1, -2) @ frames, torch.eye(3, dtype=F64).expand_as(frames), atol=1e-9
    )
    assert torch.allclose(torch.linalg.det(frames), torch.ones(frames.shape[0], dtype=F64), atol=1e-9)


def test_view_direction_is_from_the_head_centre():
    assert torch.allclose(
        head_view_direction(torch.tensor([[0.0, 0.0, 2.0]])), torch.tensor([[0.0, 0.0, 1.0]])
    )
