"""The prior's UV layout: the template's head UVs stretched by ``uravatar.geometry.prior_layout``
(row 0 at v = 0), as a ``UVAtlas``.

The universal prior reads T_mean, G_mean and ΔG in the template grid's UV space with the face
stretched over more of it, which covers the unit square (``uravatar.model``; the guide mesh samples its maps at the vertex UVs). The
per-subject 06_uv maps use the xatlas atlas instead, which packs eyeballs and avoids the grid's
stretched poles for baking. Wrapping the grid's UVs as an atlas lets the same baking code
(``unwrap_frames``, ``geometry_maps``) write maps in the prior's layout.
"""

from __future__ import annotations

import numpy as np

from uravatar.appearance.uv_atlas import UVAtlas
from uravatar.geometry.head_template import HeadTemplate
from uravatar.geometry.prior_layout import PRIOR_LAYOUT, prior_uv

TEMPLATE_LAYOUT_KEY = "template-grid-uv"


def template_uv_atlas(template: HeadTemplate, size: int) -> UVAtlas:
    """The head's skin faces at their template UVs, ``size`` texels per side."""
    n_head = template.num_head_vertices
    face_ids = np.flatnonzero((template.face_material == 0) & (template.faces < n_head).all(1))
    return UVAtlas(
        size=int(size),
        uv=prior_uv(template)[:n_head],
        faces=np.asarray(template.faces[face_ids], np.int64),
        face_ids=face_ids.astype(np.int64),
        vertex_ids=np.asarray(template.rig.weld[:n_head], np.int64),
        key=f"{TEMPLATE_LAYOUT_KEY}-{PRIOR_LAYOUT.name}-{size}",
    )
