"""The guide mesh's head from the driving ΔG (finetune.guide_geometry: tracked): the head lands
where G_mean + ΔG puts it, only an avatar finetuned so uses it, and model.json carries the
choice (docs/personalize.md)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from tiny_avatar import frontal_camera, tiny_avatar

from uravatar.geometry.uv_maps import sample_uv_map, weld_average
from uravatar.model.checkpoint import load_prior, model_description, with_guide_geometry
from uravatar.model.prior import GUIDE_DECODED, GUIDE_TRACKED
from uravatar.personalize.finetune import FinetuneTask
from uravatar.training.prior_data import PriorCorpus


def _smile(avatar, amplitude: float = 0.004) -> np.ndarray:
    """A ΔG [S, S, 3] that moves the lower face forward by up to ``amplitude`` metres."""
    size = avatar.g_mean.shape[0]
    v = (np.arange(size) + 0.5) / size
    delta = np.zeros((size, size, 3), np.float32)
    delta[..., 2] = amplitude * np.clip(v - 0.5, 0.0, None)[:, None] * 2.0
    return delta


def _head(avatar, delta: np.ndarray | None) -> torch.Tensor:
    out = avatar.decode_output(
        avatar.neutral_code(), avatar.forward_gaze(), torch.zeros(3), torch.tensor([0.0, 0.0, 0.6]), delta
    )
    return out.guide.canonical_head_vertices[0]


def test_a_tracked_avatar_places_its_head_by_the_driving_delta_and_a_decoded_one_ignores_it():
    avatar = tiny_avatar()
    delta = _smile(avatar)
    template = avatar.model.template
    decoded = _head(avatar, None)
    assert torch.equal(_head(avatar, delta), decoded)  # the paper's avatar: D_g, whatever ΔG says

    avatar.model.guide_geometry = GUIDE_TRACKED
    placed = _head(avatar, delta)
    g_mean = torch.as_tensor(avatar.g_mean).permute(2, 0, 1)[None]
    offsets = torch.as_tensor(delta).permute(2, 0, 1)[None]
    expected = weld_average(
        sample_uv_map(g_mean, template.head_uv) + sample_uv_map(offsets, template.head_uv), template.head_weld
    )[0]
    assert torch.allclose(placed, expected, atol=1e-6)
    assert (placed - decoded).abs().max() > 1e-3  # it is not D_g's head
    assert torch.equal(_head(avatar, None), decoded)  # driven by a code alone: decoded
    out = avatar.decode_output(
        avatar.neutral_code(), avatar.forward_gaze(), torch.zeros(3), torch.tensor([0.0, 0.0, 0.6]), delta
    )
    # L_geo still supervises D_g's own guide mesh, for the avatar driven by a code alone
    assert torch.equal(out.geometry_guide.canonical_head_vertices[0], decoded)

    frame = avatar.render(
        avatar.neutral_code(), avatar.forward_gaze(), torch.zeros(3), frontal_camera(32), delta_g=delta
    )
    assert frame.image.shape == (32, 32, 3) and torch.isfinite(frame.image).all()


def test_model_json_carries_the_choice_and_the_default_is_unchanged(tmp_path):
    description = model_description("tiny", 32, 24, 8)
    assert with_guide_geometry(description, GUIDE_DECODED) is description  # byte-identical model.json
    avatar = tiny_avatar()
    for choice in (GUIDE_DECODED, GUIDE_TRACKED):
        folder = tmp_path / choice
        folder.mkdir()
        torch.save(avatar.model.state_dict(), folder / "model.pt")
        (folder / "model.json").write_text(json.dumps(with_guide_geometry(description, choice)))
        model, _, _ = load_prior(folder, "s", "test")
        assert model.guide_geometry == choice
    (tmp_path / "bad").mkdir()
    torch.save(avatar.model.state_dict(), tmp_path / "bad" / "model.pt")
    (tmp_path / "bad" / "model.json").write_text(json.dumps({**description, "guide_geometry": "sideways"}))
    with pytest.raises(Exception, match="sideways"):
        load_prior(tmp_path / "bad", "s", "test")


def test_the_finetune_task_refuses_an_unknown_guide_geometry():
    avatar = tiny_avatar()
    with pytest.raises(ValueError, match="guide geometry"):
        FinetuneTask(
            PriorCorpus([]),
            avatar.model.state_dict(),
            avatar.model.config,
            avatar.template,
            guide_geometry="x",
        )
