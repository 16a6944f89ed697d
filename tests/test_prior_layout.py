"""The prior's face-weighted UV layout (uravatar.geometry.prior_layout): a monotone stretch of the
template grid that gives the face more Gaussians, used by everything that reads the prior's maps."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from uravatar.appearance.face_region import template_face_region
from uravatar.geometry.head_template import head_template
from uravatar.geometry.prior_layout import GRID_LAYOUT, PRIOR_LAYOUT, AxisStretch, prior_uv, recorded_layout
from uravatar.io.arrays import save_npz
from uravatar.io.errors import StageInputError
from uravatar.model import PriorTemplate
from uravatar.model.checkpoint import DESCRIPTION_FILE, MODEL_FILE, load_prior, model_description
from uravatar.model.config import from_preset_name
from uravatar.model.prior import UniversalPrior
from uravatar.personalize.phone_data import PhoneStages, load_phone_subject
from uravatar.studio.uv_layout import template_uv_atlas

TEMPLATE = (96, 72, 16)


def _face_faces(template) -> np.ndarray:
    n = template.num_head_vertices
    head = template.faces[(template.faces < n).all(1)]
    return head, template_face_region(template)[head].all(1)


def _uv_areas(uv: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b = uv[faces[:, 1]] - uv[faces[:, 0]], uv[faces[:, 2]] - uv[faces[:, 0]]
    return 0.5 * np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])


def test_a_stretch_is_monotone_keeps_the_ends_and_has_its_gain_inside():
    stretch = AxisStretch(0.3, 0.7, 3.0, ramp=0.05)
    x = np.linspace(0.0, 1.0, 2001)
    y = stretch(x)
    assert y[0] == 0.0 and y[-1] == pytest.approx(1.0)
    assert np.all(np.diff(y) > 0)
    slope = np.gradient(y, x)
    inside, outside = slope[(x > 0.4) & (x < 0.6)], slope[(x < 0.2) | (x > 0.8)]
    assert inside.mean() / outside.mean() == pytest.approx(3.0, rel=1e-3)


def test_the_face_gets_more_than_twice_the_grid_layouts_share_of_the_map():
    template = head_template(*TEMPLATE)
    faces, face = _face_faces(template)
    grid, stretched = _uv_areas(template.uv, faces), _uv_areas(prior_uv(template), faces)
    grid_share, prior_share = grid[face].sum() / grid.sum(), stretched[face].sum() / stretched.sum()
    assert prior_share > 2.0 * grid_share, (grid_share, prior_share)
    assert stretched.sum() == pytest.approx(grid.sum(), rel=1e-6), "the unit square stays covered"


def test_grid_rows_and_columns_stay_rows_and_columns_and_the_eyes_keep_their_uvs():
    template = head_template(*TEMPLATE)
    n = template.num_head_vertices
    uv, grid = prior_uv(template), template.uv
    for axis in (0, 1):  # vertices sharing a grid u (or v) share the stretched one
        for value in np.unique(grid[:n, axis])[::7]:
            assert np.ptp(uv[:n][grid[:n, axis] == value, axis]) < 1e-12
    np.testing.assert_array_equal(uv[n:], grid[n:])


def test_the_priors_gaussians_and_its_baked_maps_share_the_layout():
    template = head_template(*TEMPLATE)
    n = template.num_head_vertices
    np.testing.assert_allclose(template_uv_atlas(template, 64).uv, prior_uv(template)[:n])
    config = from_preset_name("tiny", 64)
    prior = PriorTemplate(template, config)
    np.testing.assert_allclose(prior.head_uv.numpy(), prior_uv(template)[:n], atol=1e-6)
    # more face Gaussians than the plain grid gives at the same map size
    region = torch.as_tensor(template_face_region(template))
    on_face = region[prior.head_faces[prior.head_triangle]].all(1).sum()
    faces, face = _face_faces(template)
    grid_share = _uv_areas(template.uv, faces)[face].sum()
    assert int(on_face) > 2.0 * grid_share * 64 * 64


def test_maps_without_a_recorded_layout_read_as_the_grid():
    assert recorded_layout({"delta_g": np.zeros(1)}) == GRID_LAYOUT
    assert recorded_layout({"layout": np.array(PRIOR_LAYOUT.name)}) == PRIOR_LAYOUT.name
    assert GRID_LAYOUT != PRIOR_LAYOUT.name


def test_a_prior_trained_on_another_layout_is_refused_with_the_rerun(tmp_path):
    config = from_preset_name("tiny")
    template = head_template(32, 24, 8)
    folder = tmp_path / "prior"
    folder.mkdir()
    torch.save(UniversalPrior(config, PriorTemplate(template, config)).state_dict(), folder / MODEL_FILE)
    description = model_description("tiny", 32, 24, 8)
    assert description["uv_layout"] == PRIOR_LAYOUT.name
    (folder / DESCRIPTION_FILE).write_text(json.dumps(description))
    load_prior(folder, "s", "light_fit")  # the layout it was trained on: read
    del description["uv_layout"]  # a model.json of before: the plain grid
    (folder / DESCRIPTION_FILE).write_text(json.dumps(description))
    with pytest.raises(StageInputError, match="UV layout 'template-grid'") as caught:
        load_prior(folder, "s", "light_fit")
    assert "rerun prior_train" in caught.value.fix


def test_prior_maps_of_another_layout_are_refused_with_the_rerun(tmp_path):
    for stage, name in (("04_mesh_track", "tracking.npz"), ("03_head_pose", "poses.npz")):
        (tmp_path / stage).mkdir()
        save_npz(tmp_path / stage / name, static=np.ones(4, bool))
    (tmp_path / "06_uv" / "prior").mkdir(parents=True)
    save_npz(tmp_path / "06_uv" / "prior" / "delta_g.npz", delta_g=np.zeros((4, 8, 8, 3)), frame=np.arange(4))
    names = ("00_ingest", "01_landmarks", "03_head_pose", "04_mesh_track", "06_uv", "07_light_init")
    stages = PhoneStages(*map(tmp_path.joinpath, names))
    with pytest.raises(StageInputError, match="UV layout 'template-grid'") as caught:
        load_phone_subject("demo", stages, None, 64, 64, 4, "light_fit")
    assert caught.value.stage == "light_fit" and "uv_unwrap" in caught.value.fix


def test_the_inverse_returns_the_grid_uvs():
    uv = np.random.default_rng(0).random((500, 2))
    np.testing.assert_allclose(PRIOR_LAYOUT.inverse(PRIOR_LAYOUT(uv)), uv, atol=1e-6)
