"""Mesh I/O through trimesh (.ply / .obj / .glb), always with ``process=False``.

``process=False`` matters: trimesh would otherwise merge duplicate vertices and
drop unreferenced ones, breaking the fixed vertex indexing that registrations
and UV layouts rely on.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from uravatar.io.atomic import atomic_write_bytes, atomic_write_text
from uravatar.io.color import to_uint8

MESH_SUFFIXES = (".ply", ".obj", ".glb")
TEXTURED_SUFFIXES = (".obj", ".glb")
OBJ_DIGITS = 8
TEXTURE_NAME_SUFFIX = "_texture"  # OBJ sidecar: {stem}_texture.png next to {stem}.mtl
VERTEX_DIMS = 3
FACE_CORNERS = 3
UV_DIMS = 2
TEXTURE_CHANNELS = (3, 4)
COLOR_CHANNELS = (3, 4)


def _check_shape(name: str, array: np.ndarray, rows: int | None, cols: tuple[int, ...]) -> None:
    if array.ndim == 2 and array.shape[1] in cols and (rows is None or array.shape[0] == rows):
        return
    expected = f"[{rows if rows is not None else 'N'}, {'|'.join(map(str, cols))}]"
    raise ValueError(f"{name} must have shape {expected}, got {array.shape}")


def _build_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    uv: np.ndarray | None,
    texture: np.ndarray | None,
    vertex_colors: np.ndarray | None,
    material_name: str,
) -> trimesh.Trimesh:
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    _check_shape("vertices", vertices, None, (VERTEX_DIMS,))
    _check_shape("faces", faces, None, (FACE_CORNERS,))
    num_vertices = len(vertices)
    if faces.size and (faces.min() < 0 or faces.max() >= num_vertices):
        raise ValueError(f"face indices must lie in [0, {num_vertices}), got [{faces.min()}, {faces.max()}]")
    if texture is not None and vertex_colors is not None:
        raise ValueError("pass either texture (with uv) or vertex_colors, not both")
    if texture is not None and uv is None:
        raise ValueError("a texture needs per-vertex uv coordinates")

    visual = None
    if uv is not None:
        uv = np.asarray(uv, dtype=np.float64)
        _check_shape("uv", uv, num_vertices, (UV_DIMS,))
        material = None
        if texture is not None:
            texture = np.asarray(texture)
            valid_shape = texture.ndim == 3 and texture.shape[2] in TEXTURE_CHANNELS
            if texture.dtype != np.uint8 or not valid_shape:
                raise ValueError(f"texture must be uint8 [H, W, 3|4], got {texture.dtype} {texture.shape}")
            material = trimesh.visual.material.SimpleMaterial(
                image=Image.fromarray(texture), name=material_name
            )
        visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, visual=visual, process=False, validate=False)
    if vertex_colors is not None:
        colors = np.asarray(vertex_colors)
        _check_shape("vertex_colors", colors, num_vertices, COLOR_CHANNELS)
        if colors.dtype != np.uint8:
            colors = to_uint8(colors)  # float colours are taken as [0, 1]
        mesh.visual = trimesh.visual.ColorVisuals(mesh=mesh, vertex_colors=colors)
    return mesh


def save_mesh(
    path: str | Path,
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    uv: np.ndarray | None = None,
    texture: np.ndarray | None = None,
    vertex_colors: np.ndarray | None = None,
) -> Path:
    """Save a triangle mesh; format by suffix (.ply binary, .obj, .glb). Atomic.

    Args:
        vertices: [V, 3] float positions.
        faces: [F, 3] int vertex indices.
        uv: [V, 2] float per-vertex texture coordinates.
        texture: uint8 [H, W, 3|4] image (needs ``uv``; .obj / .glb only). For
            .obj it is written as ``{stem}_texture.png`` next to ``{stem}.mtl``.
        vertex_colors: [V, 3|4] uint8, or float in [0, 1].

    Output bytes are deterministic for identical input (trimesh writes no
    timestamps in these formats).
    """
    final = Path(path)
    suffix = final.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise ValueError(f"unsupported mesh suffix {final.suffix!r}; expected one of {MESH_SUFFIXES}")
    if texture is not None and suffix not in TEXTURED_SUFFIXES:
        raise ValueError(f"{suffix} cannot carry a texture image; use one of {TEXTURED_SUFFIXES}")
    material_name = f"{final.stem}{TEXTURE_NAME_SUFFIX}"
    mesh = _build_mesh(vertices, faces, uv, texture, vertex_colors, material_name)

    if suffix == ".obj":
        text, sidecars = trimesh.exchange.obj.export_obj(
            mesh,
            include_normals=False,
            return_texture=True,
            write_texture=False,
            digits=OBJ_DIGITS,
            mtl_name=f"{final.stem}.mtl",
        )
        # sidecars first: once the .obj exists under its name, what it references exists too
        for name, data in sorted(sidecars.items()):
            atomic_write_bytes(final.parent / name, data)
        return atomic_write_text(final, text)
    data = mesh.export(file_type=suffix.lstrip("."))
    return atomic_write_bytes(final, data)


def load_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Load a mesh without merging or reordering vertices.

    Returns:
        vertices float64 [V, 3], faces int64 [F, 3]. Multi-node .glb scenes are
        concatenated (node transforms applied).
    """
    mesh = trimesh.load(Path(path), process=False, force="mesh", maintain_order=True)
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def save_vertices_ply(path: str | Path, vertices: np.ndarray) -> Path:
    """Write vertices only, [V, 3], as binary little-endian float32 PLY (x, y, z).

    This is the layout of Goliath's per-frame registration vertices.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    _check_shape("vertices", vertices, None, (VERTEX_DIMS,))
    data = trimesh.PointCloud(vertices).export(file_type="ply", encoding="binary")
    return atomic_write_bytes(path, data)


def load_vertices_ply(path: str | Path) -> np.ndarray:
    """Read the vertex positions of any PLY (faces ignored) as float32 [V, 3]."""
    geometry = trimesh.load(Path(path), file_type="ply", process=False)
    return np.asarray(geometry.vertices, dtype=np.float32)
