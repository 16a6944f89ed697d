"""The finetune's tie of the decoders' light response to the frozen prior's."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch

from uravatar.geometry.head_template import head_template
from uravatar.model import PriorTemplate, UniversalPrior
from uravatar.model.config import from_preset_name
from uravatar.personalize.light_response_tie import LightResponseTie


def _batch(template: PriorTemplate, size: int) -> SimpleNamespace:
    """Two samples of one subject; t_mean and g_mean [B, 3, S, S] as a PriorBatch carries them."""
    generator = torch.Generator().manual_seed(0)
    gaze = torch.nn.functional.normalize(torch.tensor([[0.1, 0.05, 1.0], [0.08, 0.05, 1.0]]), dim=-1)
    return SimpleNamespace(
        t_mean=(0.3 + 0.4 * torch.rand(1, 3, size, size, generator=generator)).expand(2, -1, -1, -1),
        g_mean=template.position_map()[None].expand(2, -1, -1, -1),
        delta_g=0.003 * torch.randn(2, 3, size, size, generator=generator),
        gaze=gaze[None].expand(2, -1, -1),
        neck=torch.tensor([[0.05, 0.2, -0.03], [0.0, -0.1, 0.02]]),
        camera_center=torch.tensor([[0.05, 0.02, 0.6], [-0.2, 0.0, 0.55]]),
    )


def _tie(state: dict, config, template, batch: SimpleNamespace) -> LightResponseTie:
    return LightResponseTie(state, config, template, batch.t_mean[0], batch.g_mean[0])


def _forward(model: UniversalPrior, batch: SimpleNamespace):
    return model(batch.t_mean, batch.g_mean, batch.delta_g, batch.gaze, batch.neck, batch.camera_center)


@pytest.fixture(scope="module")
def prior():
    torch.manual_seed(0)
    config = from_preset_name("tiny")
    template = head_template(32, 24, 8)
    model = UniversalPrior(config, PriorTemplate(template, config))
    return config, template, model.state_dict()


def test_the_tie_is_zero_for_the_prior_and_blind_to_geometry(prior):
    config, template, state = prior
    model = UniversalPrior(config, PriorTemplate(template, config))
    model.load_state_dict(state)
    batch = _batch(PriorTemplate(template, config), config.gaussian_map_size)
    tie = _tie(state, config, template, batch)
    assert float(tie(_forward(model, batch), batch).detach()) == pytest.approx(0.0, abs=1e-7)
    with torch.no_grad():  # where the Gaussians sit is free
        for p in model.geometry_decoder.parameters():
            p.add_(0.05 * torch.randn_like(p))
    assert float(tie(_forward(model, batch), batch).detach()) == pytest.approx(0.0, abs=1e-7)


def test_a_changed_transfer_decoder_pays_and_only_the_model_gets_the_gradient(prior):
    config, template, state = prior
    model = UniversalPrior(config, PriorTemplate(template, config))
    model.load_state_dict(state)
    with torch.no_grad():
        for p in model.view_independent_decoder.parameters():
            p.add_(0.05 * torch.randn_like(p))
    batch = _batch(PriorTemplate(template, config), config.gaussian_map_size)
    tie = _tie(state, config, template, batch)
    value = tie(_forward(model, batch), batch)
    assert float(value.detach()) > 1e-4
    value.backward()
    moved = [p.grad for p in model.view_independent_decoder.parameters() if p.grad is not None]
    assert moved and any(float(g.abs().max()) > 0 for g in moved)
    assert all(p.grad is None for p in tie.parameters())
