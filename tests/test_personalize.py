"""Pieces of the personalization stages that need no trained prior: frame selection, resampled
intrinsics, the perceptual substitute, and the bad-input path of the phone subject's reader.
The stages themselves run in tests/test_workflow_e2e.py (light fit against the scan's
environment)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from uravatar.geometry.camera import PinholeCamera
from uravatar.geometry.head_template import head_template
from uravatar.io.arrays import save_npz
from uravatar.io.errors import StageInputError
from uravatar.model import PriorTemplate, UniversalPrior
from uravatar.model.config import from_preset_name
from uravatar.personalize.finetune import (
    FinetuneTask,
    PersonalRates,
    VGG16Features,
    face_region_l1,
    gradient_l1,
    parse_part_rates,
    perceptual_substitute,
    splat_at_scale,
    texture_smoothness,
)
from uravatar.personalize.personal_texture import PersonalizedPrior
from uravatar.personalize.phone_data import PhoneStages, load_phone_subject, scaled_intrinsics, select_frames
from uravatar.render.splatting import splat


def test_frames_come_from_the_neutral_orbit_spread_evenly():
    static = np.zeros(60, bool)
    static[:40] = True
    frames = select_frames(np.arange(60), static, 5)
    assert frames.tolist() == [0, 10, 20, 29, 39]
    assert select_frames(np.arange(60), static, 5, neutral_only=False).tolist() == [0, 15, 30, 44, 59]
    assert select_frames(np.arange(10), np.zeros(60, bool), 3).tolist() == [0, 4, 9]


def test_scaled_intrinsics_follow_the_pixel_centre_convention():
    K = np.array([[200.0, 0, 89.5], [0, 200.0, 159.5], [0, 0, 1]])
    half = scaled_intrinsics(K, 0.5)
    point = np.array([0.03, -0.02, 0.5])
    full_px = (K @ point)[:2] / point[2]
    half_px = (half @ point)[:2] / point[2]
    np.testing.assert_allclose(half_px, (full_px + 0.5) * 0.5 - 0.5)


def test_perceptual_substitute_is_zero_for_equal_images_and_grows_with_blur():
    rng = np.random.default_rng(0)
    image = torch.as_tensor(rng.random((1, 32, 32, 3)), dtype=torch.float32)
    blurred = torch.nn.functional.avg_pool2d(image.permute(0, 3, 1, 2), 3, 1, 1).permute(0, 2, 3, 1)
    assert float(perceptual_substitute(image, image)) == pytest.approx(0.0, abs=1e-6)
    assert float(perceptual_substitute(blurred, image)) > 0.05
    assert float(gradient_l1(blurred, image)) > 0


def test_the_face_term_looks_only_inside_the_face_region():
    target = torch.zeros(2, 6, 8, 3)
    image = target.clone()
    face = torch.zeros(2, 6, 8, dtype=torch.bool)
    face[:, 2:4, 3:6] = True
    image[:, 0, 0] = 0.7  # outside the face: the whole-matte L1 sees it, the face term does not
    assert float(face_region_l1(image, target, face)) == 0.0
    image[0, 2, 3] = 0.6  # one face pixel of twelve, all three channels
    assert float(face_region_l1(image, target, face)) == pytest.approx(0.6 / 12)
    assert float(face_region_l1(image, target, None)) == 0.0
    assert float(face_region_l1(image, target, torch.zeros_like(face))) == 0.0


def test_the_texture_tie_sees_only_the_finetunes_change_to_t_mean():
    """The subject's own texture detail costs nothing; a checkerboard added on top does, and a
    uniform shift of the whole map does not."""
    config = from_preset_name("tiny")
    template = PriorTemplate(head_template(32, 24, 8), config)
    size = config.gaussian_map_size
    detailed = torch.rand(3, size, size, generator=torch.Generator().manual_seed(0))
    model = PersonalizedPrior(config, template, detailed)
    assert float(texture_smoothness(model)) == 0.0
    with torch.no_grad():
        model.personal_t_mean.add_(0.1)
    assert float(texture_smoothness(model)) == pytest.approx(0.0, abs=1e-6)
    checker = (torch.arange(size)[:, None] + torch.arange(size)[None]) % 2 * 0.05
    with torch.no_grad():
        model.personal_t_mean.add_(checker)
    assert float(texture_smoothness(model)) == pytest.approx(2 * 0.05, rel=1e-4)
    assert float(texture_smoothness(UniversalPrior(config, template))) == 0.0


def test_a_half_resolution_render_is_the_full_resolution_one_area_averaged():
    """Two layers of overlapping, half-transparent Gaussians (red in front, green behind): with
    3DGS's dilation in pixels the half-resolution frame mixes the layers differently, and the
    finetune, which trains on such frames, would fit colours that are off at full resolution."""
    generator = torch.Generator().manual_seed(0)
    count = 400
    xy = torch.rand(count, 2, generator=generator) * 0.1 - 0.05
    depth = torch.where(torch.arange(count) < count // 2, 0.0, 0.004)  # the green layer 4 mm behind
    means = torch.cat([xy, depth[:, None]], dim=1)
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]]).expand(count, 4)
    scales = torch.tensor([[0.0024, 0.0016, 0.0002]]).expand(count, 3)
    opacities = torch.full((count,), 0.4)
    colours = torch.where(
        (torch.arange(count) < count // 2)[:, None], torch.tensor([1.0, 0, 0]), torch.tensor([0, 1.0, 0])
    )
    full = PinholeCamera.look_at([0, 0, -0.5], [0, 0, 0], [0, -1, 0], 500.0, 500.0, 31.5, 31.5, 64, 64)
    reference = splat(means, quats, scales, opacities, colours, [full]).features[0]
    averaged = torch.nn.functional.avg_pool2d(reference.permute(2, 0, 1)[None], 2)[0].permute(1, 2, 0)
    half = full.scaled(0.5)
    plain = splat(means, quats, scales, opacities, colours, [half]).features[0]
    matched = splat(means, quats, scales, opacities, colours, [half], settings=splat_at_scale(0.5)).features[
        0
    ]
    plain_bias = (plain - averaged).mean((0, 1))  # the layers' colours, frame-wide
    matched_bias = (matched - averaged).mean((0, 1))
    assert float(plain_bias[0]) > 0.02 and float(plain_bias[1]) > 0.01
    assert float(matched_bias.abs().max()) < 0.002
    assert float((matched - averaged).abs().mean()) < float((plain - averaged).abs().mean()) / 3
    assert splat_at_scale(1.0).eps2d == pytest.approx(0.3)


def test_vgg_trunk_uses_torchvision_parameter_names():
    names = [k for k in VGG16Features().state_dict()]
    assert names[:2] == ["features.0.weight", "features.0.bias"] and names[-2:] == [
        "features.21.weight",
        "features.21.bias",
    ]  # conv4_3, the last before relu4_3


def test_named_parts_of_the_prior_train_at_their_own_rate():
    with torch.device("meta"):
        model = UniversalPrior(from_preset_name("tiny"))
    rates = PersonalRates(
        texture=0.0, parts=parse_part_rates(["expression_encoder=30", "geometry_decoder=30"])
    )
    groups = FinetuneTask.parameter_groups(SimpleNamespace(rates=rates), model)
    fast = {id(p) for g in groups if g.get("lr_scale") == 30.0 for p in g["params"]}
    plain = {id(p) for g in groups if "lr_scale" not in g for p in g["params"]}
    expected = {
        id(p)
        for name in ("expression_encoder", "geometry_decoder")
        for p in getattr(model, name).parameters()
    }
    assert fast == expected
    assert plain == {id(p) for p in model.parameters()} - expected
    assert len(groups) == 2


@pytest.mark.parametrize(
    "items", [["expression_encoder"], ["expression_encoder=fast"], ["encoder=3"], ["eye_model=0"]]
)
def test_part_rates_that_name_no_part_or_no_positive_scale_are_refused(items):
    with pytest.raises(ValueError):
        PersonalRates(parts=parse_part_rates(items))


def test_missing_prior_layout_maps_name_the_stage_to_rerun(tmp_path):
    for stage, name in (("04_mesh_track", "tracking.npz"), ("03_head_pose", "poses.npz")):
        (tmp_path / stage).mkdir()
        save_npz(tmp_path / stage / name, static=np.ones(4, bool))
    (tmp_path / "06_uv").mkdir()
    with pytest.raises(StageInputError) as caught:
        load_phone_subject(
            "demo",
            PhoneStages(
                *(
                    tmp_path / name
                    for name in (
                        "00_ingest",
                        "01_landmarks",
                        "03_head_pose",
                        "04_mesh_track",
                        "06_uv",
                        "07_light_init",
                    )
                )
            ),
            None,
            64,
            64,
            4,
            "light_fit",
        )
    assert (
        caught.value.stage == "light_fit"
        and "delta_g.npz" in caught.value.problem
        and "06_uv" in caught.value.fix
    )


def test_gpu_jobs_started_together_get_different_devices(tmp_path):
    """Three jobs on a 2-GPU machine: two hold GPUs 0 and 1 at once, the third waits for one."""
    import subprocess
    import sys
    import time

    script = "import os, time; print(os.environ['CUDA_VISIBLE_DEVICES'], flush=True); time.sleep(1.5)"
    env = {**__import__("os").environ, "URAVATAR_GPU_LOCKS": str(tmp_path / "locks")}
    env.pop("CUDA_VISIBLE_DEVICES", None)
    start = time.time()
    jobs = [
        subprocess.Popen(
            [sys.executable, "-m", "uravatar.gpu_lease", "--count", "2", "--", sys.executable, "-c", script],
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        for _ in range(3)
    ]
    devices = [job.communicate()[0].strip() for job in jobs]
    assert sorted(devices) in (["0", "0", "1"], ["0", "1", "1"])
    assert time.time() - start >= 2.9, "the third job did not wait for a free GPU"


def test_the_finetune_checkpoint_is_tied_to_every_input_folder():
    """Every folder the finetune step reads goes into its checkpoint's signature, so a rerun after
    an upstream stage changed trains afresh instead of resuming the old run (uravatar.steps.finetune)."""
    from uravatar.steps import finetune as step

    parser = step._parser()
    folders = [a for a in parser._actions if a.type is Path and a.dest not in ("work", "out", "vgg_weights")]
    argv = []
    for action in parser._actions:
        if action.required:
            value = f"/data/{action.dest}" if action.type is Path else (action.choices or ["1"])[0]
            argv += [action.option_strings[0], "subject" if action.dest == "subject" else value]
    args = parser.parse_args(argv)
    hashed = {str(p) for p in step._scan_folders(args).values()}
    assert len(folders) >= 8 and {f"/data/{a.dest}" for a in folders} <= hashed
