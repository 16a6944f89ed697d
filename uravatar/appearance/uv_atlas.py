"""A UV atlas of the template from xatlas, computed once and cached, and its texel rasterization.

URAvatar's identity encoder reads T_mean and G_mean "unwrapped in a 1024² UV space"
(Sec. 3.2.1). The template's own grid UVs are a cylinder (stretched at the crown, a seam down
the back) made for procedural texturing; the atlas here cuts the welded template into
low-distortion charts (xatlas, Young 2018–) packed into a square map. It depends only on the
template and the settings, so it is built once and cached to a caller-given file whose key
(a hash of the inputs) is checked on load.

Layout convention (as everywhere in the project): uv in [0, 1], u to the right, v down, texel
(row i, column j) centred at uv = ((j + ½)/S, (i + ½)/S). Atlas faces keep the corner order of
their template faces, so barycentrics of a texel in its atlas face are barycentrics in the
template face ``face_ids[f]`` too: every UV map is a function of the shared surface points.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
import xatlas

from uravatar.geometry.rasterizer import rasterize_screen
from uravatar.io.arrays import load_npz, save_npz

ATLAS_FORMAT = "uravatar-uv-atlas-1"


@dataclass(frozen=True)
class UVAtlasSettings:
    """Fields:
    size: texels per side of the UV maps the atlas is packed for; default 256 (the scale
        preset's UV size; the paper's is 1024).
    padding: texels between charts (bilinear lookups and mip levels stay inside a chart);
        default 2.
    include_eyes: chart the eyeballs too (face_material 1); default True, so G maps cover
        the whole tracked mesh.
    max_iterations: xatlas chart-growing iterations; default 1 (its own default).
    """

    size: int = 256
    padding: int = 2
    include_eyes: bool = True
    max_iterations: int = 1


@dataclass(frozen=True)
class UVAtlas:
    """Fields:
    size: texels per side.
    uv: [A, 2] float64 atlas-vertex UVs in [0, 1].
    faces: [F', 3] int64 atlas-vertex ids per atlas face.
    face_ids: [F'] int64 template face of each atlas face (same corner order).
    vertex_ids: [A] int64 template vertex each atlas vertex copies (a welded vertex's
        canonical id).
    key: hex digest of the inputs the atlas was built from.
    """

    size: int
    uv: np.ndarray
    faces: np.ndarray
    face_ids: np.ndarray
    vertex_ids: np.ndarray
    key: str


@dataclass(frozen=True)
class AtlasTexels:
    """The atlas rasterized at its texel centres.

    Fields:
        face: [S, S] int64 template face of each texel, -1 in the gaps between charts.
        barycentrics: [S, S, 3] barycentrics in that face (template corner order).
    """

    face: np.ndarray
    barycentrics: np.ndarray

    @property
    def covered(self) -> np.ndarray:
        """[S, S] bool, texels inside a chart."""
        return self.face >= 0


def atlas_key(
    vertices: np.ndarray,
    faces: np.ndarray,
    weld: np.ndarray | None,
    face_material: np.ndarray | None,
    settings: UVAtlasSettings,
) -> str:
    """Hex digest identifying an atlas's inputs (template arrays, settings, xatlas version)."""
    h = hashlib.sha256(ATLAS_FORMAT.encode())
    for array in (np.asarray(vertices, np.float32), np.asarray(faces, np.int64)):
        h.update(np.ascontiguousarray(array).tobytes())
    if weld is not None:
        h.update(np.ascontiguousarray(np.asarray(weld, np.int64)).tobytes())
    if face_material is not None:
        h.update(np.ascontiguousarray(np.asarray(face_material, np.int64)).tobytes())
    h.update(repr(sorted(asdict(settings).items())).encode())
    h.update(getattr(xatlas, "__version__", "xatlas").encode())
    return h.hexdigest()


def build_uv_atlas(
    vertices: np.ndarray,
    faces: np.ndarray,
    weld: np.ndarray | None = None,
    face_material: np.ndarray | None = None,
    settings: UVAtlasSettings | None = None,
) -> UVAtlas:
    """Charts and packs the template with xatlas (deterministic for identical inputs).

    Seam duplicates and collapsed poles are first welded (``weld``, the template's canonical
    vertex ids), so xatlas sees one closed surface and places its own seams; faces that weld to
    a line are dropped.

    Args:
        vertices: [V, 3] template vertices (rest shape).
        faces: [F, 3] template faces.
        weld: [V] canonical vertex ids (``template.rig.weld``), or None.
        face_material: [F] (0 skin, 1 eye); eye faces are left out unless
            ``settings.include_eyes``. None: all faces.
        settings: ``UVAtlasSettings``.
    """
    st = settings or UVAtlasSettings()
    faces = np.asarray(faces, np.int64)
    ids = np.arange(len(vertices)) if weld is None else np.asarray(weld, np.int64)
    welded = ids[faces]
    keep = (welded[:, 0] != welded[:, 1]) & (welded[:, 1] != welded[:, 2]) & (welded[:, 2] != welded[:, 0])
    if face_material is not None and not st.include_eyes:
        keep &= np.asarray(face_material) == 0
    face_ids = np.flatnonzero(keep)
    used, compact = np.unique(welded[face_ids], return_inverse=True)
    compact = compact.reshape(-1, 3)

    atlas = xatlas.Atlas()
    atlas.add_mesh(
        np.ascontiguousarray(np.asarray(vertices, np.float32)[used]),
        np.ascontiguousarray(compact.astype(np.uint32)),
    )
    chart = xatlas.ChartOptions()
    chart.max_iterations = st.max_iterations
    pack = xatlas.PackOptions()
    pack.resolution = st.size
    pack.padding = st.padding
    pack.bilinear = True
    atlas.generate(chart, pack)
    vmapping, indices, uvs = atlas[0]
    if not np.array_equal(vmapping[indices], compact):
        raise RuntimeError(
            "xatlas changed the face order or corner order; cannot map atlas faces to the template"
        )
    # xatlas normalises u by the atlas width and v by its height; keep texels square.
    pixels = uvs.astype(np.float64) * np.array([atlas.width, atlas.height], np.float64)
    uv = pixels / float(max(atlas.width, atlas.height))
    return UVAtlas(
        size=st.size,
        uv=uv,
        faces=indices.astype(np.int64),
        face_ids=face_ids,
        vertex_ids=used[vmapping.astype(np.int64)],
        key=atlas_key(vertices, faces, weld, face_material, st),
    )


def save_uv_atlas(path: str | Path, atlas: UVAtlas) -> Path:
    """Writes the atlas as ``.npz`` (atomic, byte-deterministic)."""
    return save_npz(
        path,
        format=np.array(ATLAS_FORMAT),
        size=np.array(atlas.size),
        uv=atlas.uv,
        faces=atlas.faces,
        face_ids=atlas.face_ids,
        vertex_ids=atlas.vertex_ids,
        key=np.array(atlas.key),
    )


def load_uv_atlas(path: str | Path) -> UVAtlas:
    """Reads an atlas written by ``save_uv_atlas``."""
    z = load_npz(path)
    if str(z.get("format", "")) != ATLAS_FORMAT:
        raise ValueError(f"{path} is not a {ATLAS_FORMAT} file")
    return UVAtlas(
        size=int(z["size"]),
        uv=z["uv"],
        faces=z["faces"],
        face_ids=z["face_ids"],
        vertex_ids=z["vertex_ids"],
        key=str(z["key"]),
    )


def cached_uv_atlas(
    path: str | Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    weld: np.ndarray | None = None,
    face_material: np.ndarray | None = None,
    settings: UVAtlasSettings | None = None,
) -> UVAtlas:
    """The atlas stored at ``path`` if it was built from these inputs, else built and stored."""
    st = settings or UVAtlasSettings()
    path = Path(path)
    key = atlas_key(vertices, faces, weld, face_material, st)
    if path.exists():
        atlas = load_uv_atlas(path)
        if atlas.key == key:
            return atlas
    atlas = build_uv_atlas(vertices, faces, weld, face_material, st)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_uv_atlas(path, atlas)
    return atlas


def atlas_texels(atlas: UVAtlas) -> AtlasTexels:
    """Rasterizes the atlas in UV space at its texel centres (orthographic, float64)."""
    size = atlas.size
    xy = torch.as_tensor(atlas.uv * size - 0.5)
    frag = rasterize_screen(
        xy,
        torch.zeros(xy.shape[0], dtype=xy.dtype),
        torch.as_tensor(atlas.faces),
        size,
        size,
        perspective_correct=False,
    )
    tri = frag.triangle_id.numpy()
    face = np.where(tri >= 0, atlas.face_ids[np.where(tri >= 0, tri, 0)], -1)
    return AtlasTexels(face=face, barycentrics=frag.barycentrics.detach().numpy())


def interpolate_texels(texels: AtlasTexels, faces: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Per-vertex ``values [V, C]`` (or [K, V, C]) at every texel → [S, S, C] (or [K, S, S, C]);
    0 outside the charts."""
    covered = texels.covered
    corners = np.asarray(faces)[texels.face[covered]]  # [M, 3]
    b = texels.barycentrics[covered]
    values = np.asarray(values)
    at = np.einsum("mk,...mkc->...mc", b, values[..., corners, :])
    out = np.zeros(
        values.shape[:-2] + covered.shape + (values.shape[-1],), dtype=np.result_type(at, np.float32)
    )
    out[..., covered, :] = at
    return out


def resample_to_atlas(
    texture: np.ndarray, source_uv: np.ndarray, faces: np.ndarray, texels: AtlasTexels, wrap_u: bool = True
) -> np.ndarray:
    """A texture in another UV layout of the same mesh (e.g. the template's grid UVs) resampled
    into the atlas through the shared surface points: [T, T', C] → [S, S, C], bilinear.

    Args:
        texture: [T, T', C] map in the ``source_uv`` layout (row 0 at v = 0).
        source_uv: [V, 2] per-vertex UVs of that layout.
        faces: [F, 3] template faces.
        texels: ``atlas_texels`` of the target atlas.
        wrap_u: u wraps around (cylindrical layouts).
    """
    uv = interpolate_texels(texels, faces, np.asarray(source_uv, np.float64))
    covered = texels.covered
    grid = torch.as_tensor(uv[covered] * 2.0 - 1.0).view(1, 1, -1, 2)
    img = torch.as_tensor(np.ascontiguousarray(np.asarray(texture, np.float64))).permute(2, 0, 1)[None]
    if wrap_u:  # pad one column each side so bilinear lookups wrap across u = 0 / 1
        width = img.shape[-1]
        img = torch.cat([img[..., -1:], img, img[..., :1]], dim=-1)
        grid = grid.clone()
        grid[..., 0] = grid[..., 0] * width / (width + 2)
    sampled = F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=False)[
        0, :, 0
    ].T.numpy()
    out = np.zeros(covered.shape + (texture.shape[-1],))
    out[covered] = sampled
    return out
