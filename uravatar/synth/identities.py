"""Seeded procedural identities of the synthetic world (``uravatar.headmodel.rig.Identity``)."""

from __future__ import annotations

import numpy as np

from uravatar.headmodel import topology as tpl
from uravatar.headmodel.rig import Identity

_HAIR_COLORS = np.array(
    [[0.02, 0.015, 0.01], [0.08, 0.045, 0.02], [0.22, 0.13, 0.05], [0.35, 0.28, 0.16], [0.18, 0.05, 0.02]]
)
_IRIS_COLORS = np.array(
    [[0.08, 0.04, 0.015], [0.12, 0.20, 0.30], [0.10, 0.16, 0.06], [0.20, 0.12, 0.04], [0.22, 0.26, 0.30]]
)


def sample_identity(seed: int) -> Identity:
    """Draws an identity from `seed` (numpy PCG64, so stable across platforms)."""
    rng = np.random.default_rng(seed)

    def around(spread: float) -> float:
        return float(np.clip(1.0 + spread * rng.standard_normal(), 1.0 - 2.5 * spread, 1.0 + 2.5 * spread))

    hair = _HAIR_COLORS[rng.integers(len(_HAIR_COLORS))] * around(0.15)
    iris = _IRIS_COLORS[rng.integers(len(_IRIS_COLORS))] * around(0.15)
    shirt = rng.uniform(0.05, 0.6, size=3)
    return Identity(
        seed=seed,
        head_scale=(around(0.05), around(0.04), around(0.04)),
        jaw_width=around(0.08),
        nose_height=around(0.15),
        nose_length=around(0.08),
        brow=around(0.25),
        cheek=around(0.25),
        lips=around(0.2),
        chin=around(0.25),
        ear=around(0.15),
        eye_spacing=tpl.EYE_AZIMUTH * around(0.04),
        skin_tone=float(rng.uniform(0.0, 1.0)),
        redness=float(rng.uniform(0.2, 1.0)),
        freckles=float(rng.uniform(0.0, 1.0) ** 2),
        hair_color=tuple(float(c) for c in hair),
        iris_color=tuple(float(c) for c in iris),
        shirt_color=tuple(float(c) for c in shirt),
        hairline=float(rng.normal(0.0, 0.006)),
        asymmetry_seed=int(rng.integers(2**31)),
    )
