"""A trained prior on disk (prior_train's output folder): ``model.pt`` (state dict) beside
``model.json`` (the model preset and template sizes that rebuild the network), read by every
stage that uses the prior (prior_evaluate, light_fit, finetune)."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import torch

from uravatar.geometry.head_template import HeadTemplate, head_template
from uravatar.geometry.prior_layout import GRID_LAYOUT, PRIOR_LAYOUT
from uravatar.io.errors import StageInputError
from uravatar.model.config import ModelConfig, from_preset_name
from uravatar.model.prior import GUIDE_DECODED, GUIDE_GEOMETRIES, UniversalPrior
from uravatar.model.template import PriorTemplate

MODEL_FORMAT = "uravatar-prior"
MODEL_VERSION = 1
MODEL_FILE = "model.pt"
DESCRIPTION_FILE = "model.json"


def model_description(
    preset: str, columns: int, rows: int, eyes: int, gaussian_map_size: int | None = None
) -> dict:
    """model.json: enough to rebuild the network and its template for the checkpoint (the preset,
    and the face Gaussian map size when it is not the preset's)."""
    description = {
        "format": MODEL_FORMAT,
        "version": MODEL_VERSION,
        "model_preset": preset,
        "template": [columns, rows, eyes],
        "config": asdict(from_preset_name(preset, gaussian_map_size)),
        "uv_layout": PRIOR_LAYOUT.name,
    }
    if gaussian_map_size is not None:
        description["gaussian_map_size"] = int(gaussian_map_size)
    return description


def with_guide_geometry(description: dict, guide_geometry: str) -> dict:
    """A finetuned model's model.json: the prior's description and where its guide mesh's head
    comes from (``uravatar.model.prior.GUIDE_GEOMETRIES``; absent: decoded)."""
    return (
        description if guide_geometry == GUIDE_DECODED else {**description, "guide_geometry": guide_geometry}
    )


def description_config(description: dict) -> ModelConfig:
    """The ``ModelConfig`` a model.json describes."""
    return from_preset_name(description["model_preset"], description.get("gaussian_map_size"))


def load_model_description(folder: Path) -> dict:
    return json.loads((Path(folder) / DESCRIPTION_FILE).read_text())


def load_prior(folder: Path, subject: str, stage: str) -> tuple[UniversalPrior, HeadTemplate, dict]:
    """(the prior, its head template, its description) of a prior_train output folder; a missing
    or unreadable one is a ``StageInputError`` of ``stage`` naming the rule to rerun."""
    try:
        description = load_model_description(folder)
        layout = description.get("uv_layout", GRID_LAYOUT)  # absent: written before the layout moved
        if layout != PRIOR_LAYOUT.name:
            raise ValueError(
                f"it was trained on the UV layout {layout!r}, this code reads {PRIOR_LAYOUT.name!r}"
            )
        state = torch.load(Path(folder) / MODEL_FILE, map_location="cpu", weights_only=True)
        config = description_config(description)
        template = head_template(*description["template"])
        model = UniversalPrior(config, PriorTemplate(template, config))
        model.load_state_dict(state)
        model.guide_geometry = str(description.get("guide_geometry", GUIDE_DECODED))
        if model.guide_geometry not in GUIDE_GEOMETRIES:
            raise ValueError(f"guide_geometry {model.guide_geometry!r} is none of {GUIDE_GEOMETRIES}")
    except (OSError, ValueError, KeyError, TypeError, RuntimeError) as exc:
        raise StageInputError(
            stage,
            subject,
            f"{folder} holds no readable trained prior ({type(exc).__name__}: {exc})",
            f"rerun prior_train (delete {folder})",
        ) from exc
    return model, template, description
