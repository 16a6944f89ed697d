"""Typed views of the validated workflow configuration.

The scale preset is the one place sizes come from: config.yaml's `presets` block defines
tiny, small and paper, `scale` picks one, and every stage derives its sizes from the
ScalePreset built here.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from typing import Any


@dataclass(frozen=True)
class ScalePreset:
    """Sizes of one scale preset (see config/config.yaml for the values of each preset).

    Fields:
        name: tiny, small or paper.
        ingest_max_frames: most frames ingest keeps from a phone scan.
        phone_width, phone_height: phone video frame size in pixels (portrait, W < H).
        phone_fps: phone video frame rate.
        neutral_frames: frames of the neutral orbit segment (camera sweeps ±orbit_yaw_deg).
        expression_frames: frames of the expression/gaze segment.
        orbit_yaw_deg: half-range of the neutral orbit's yaw sweep.
        studio_subjects: size of the synthetic studio corpus the default sheet lists.
        studio_views, studio_frames: cameras and frames per studio capture.
        studio_width, studio_height: studio image size.
        studio_lights: point lights in the studio rig.
        heldout_views, heldout_frames: views and frames per held-out relighting capture.
        template_columns, template_rows: template grid resolution (head+neck+shoulders).
        eye_segments: eyeball sphere segments around.
        texture_size, eye_texture_size: ground-truth material map sizes.
        environment_width: lat-long width of procedural environments (height = width / 2).
        environment_lights: median-cut lights per environment in the GT renderer (power of 2).
        shadow_map_size: GT shadow map texels per side.
        supersample: GT renderer supersampling factor.
    """

    name: str
    ingest_max_frames: int
    phone_width: int
    phone_height: int
    phone_fps: float
    neutral_frames: int
    expression_frames: int
    orbit_yaw_deg: float
    studio_subjects: int
    studio_views: int
    studio_frames: int
    studio_width: int
    studio_height: int
    studio_lights: int
    heldout_views: int
    heldout_frames: int
    template_columns: int
    template_rows: int
    eye_segments: int
    texture_size: int
    eye_texture_size: int
    environment_width: int
    environment_lights: int
    shadow_map_size: int
    supersample: int

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> "ScalePreset":
        name = config["scale"]
        return cls.from_dict(name, config["presets"][name])

    @classmethod
    def from_dict(cls, name: str, values: dict[str, Any]) -> "ScalePreset":
        known = {f.name for f in fields(cls)} - {"name"}
        missing = known - set(values)
        if missing:
            raise ValueError(f"scale preset {name!r} lacks {', '.join(sorted(missing))}")
        return cls(name=name, **{k: values[k] for k in known})

    @classmethod
    def from_json(cls, text: str) -> "ScalePreset":
        values = json.loads(text)
        return cls.from_dict(values.pop("name"), values)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


# Side of the maps the universal prior reads (T_mean / G_mean at its Gaussian map size, ΔG at its
# expression encoder's input; the larger of the two) per model preset, so the workflow can size
# studio_uv's maps without importing torch (uravatar.model pulls it in; a 342-subject dry run
# would pay seconds for it). tests/test_studio_prior.py checks it against uravatar.model.config.
PRIOR_MAP_SIZES = {"tiny": 64, "small": 256, "paper": 1024}


def prior_map_size(scale: str, gaussian_map_size: int | None = None) -> int:
    """Side of the prior's input maps for a scale preset whose face Gaussian maps may be resized
    (prior_train.gaussian_map_size): never below what the preset's expression encoder reads."""
    return max(PRIOR_MAP_SIZES[scale], int(gaussian_map_size or 0))
