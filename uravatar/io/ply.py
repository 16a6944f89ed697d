"""Standard 3D Gaussian Splatting PLY files (Kerbl et al. 2023), readable by common 3DGS viewers.

Layout: binary little-endian, one ``vertex`` element per Gaussian, every property float32, in the
order of the reference implementation:

    x y z  nx ny nz  f_dc_0..2  f_rest_0..(3·(K−1)−1)  opacity  scale_0..2  rot_0..3

* f_dc / f_rest are SH colour coefficients (K = (degree+1)² per channel; the SH convention is
  that of ``uravatar.render.sh``, which equals the 3DGS one). f_rest is channel-major: all R
  coefficients of bands ≥ 1, then all G, then all B, i.e. f_rest_{c·(K−1) + j} = sh_rest[:, j, c].
* opacity is stored as a logit, scales as natural logs, rot as a (w, x, y, z) quaternion.
* normals are unused by 3DGS renderers (the reference writes zeros) but kept for tools that
  read them.

In memory the API uses linear scales, opacities in (0, 1) and unit quaternions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO, TypeVar

import numpy as np

from uravatar.io.atomic import atomic_path

if TYPE_CHECKING:  # torch tensors are accepted but this io module does not need torch itself
    import torch

_Colour = TypeVar("_Colour")  # numpy array, torch tensor or float: the arithmetic is generic

SH_C0 = 0.28209479177387814  # Y_00 = 1/(2√π): 3DGS colour = SH_C0 · f_dc + 0.5
# Opacities are clipped into [ε, 1 − ε] before the logit so 0 or 1 give finite values;
# 1e-6 keeps the logit (±13.8) well inside float32 and the opacity error far below 8-bit display.
OPACITY_EPS = 1e-6
_PLY_FORMAT = "binary_little_endian"
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_QUAT_EPS = 1e-12  # guards normalisation of an all-zero quaternion


@dataclass(frozen=True)
class GaussianPly:
    """Gaussians read from a 3DGS PLY, float32 numpy.

    Fields:
        means: [N, 3] centres.
        quats: [N, 4] unit rotation quaternions (w, x, y, z).
        scales: [N, 3] linear (exp of the stored log) axis scales.
        opacities: [N] in (0, 1) (sigmoid of the stored logit).
        sh_dc: [N, 3] degree-0 SH colour coefficients.
        sh_rest: [N, K−1, 3] higher-band SH coefficients ([N, 0, 3] for a degree-0 file).
        normals: [N, 3] stored normals, or None when the file has none.
    """

    means: np.ndarray
    quats: np.ndarray
    scales: np.ndarray
    opacities: np.ndarray
    sh_dc: np.ndarray
    sh_rest: np.ndarray
    normals: np.ndarray | None = None

    @property
    def count(self) -> int:
        """Number of Gaussians N."""
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        """SH degree d with (d+1)² = K coefficients per channel."""
        return math.isqrt(self.sh_rest.shape[1] + 1) - 1


def rgb_to_sh_dc(rgb: _Colour) -> _Colour:
    """3DGS degree-0 coefficient of a colour: (rgb − 0.5) / SH_C0."""
    return (rgb - 0.5) / SH_C0


def sh_dc_to_rgb(sh_dc: _Colour) -> _Colour:
    """Inverse of ``rgb_to_sh_dc``: SH_C0 · sh_dc + 0.5."""
    return sh_dc * SH_C0 + 0.5


def _as_float64(name: str, array: np.ndarray | torch.Tensor, shape: tuple[int | None, ...]) -> np.ndarray:
    """numpy float64 copy of an array or torch tensor, shape-checked (None = any size)."""
    if hasattr(array, "detach"):
        array = array.detach().cpu().numpy()
    out = np.asarray(array, dtype=np.float64)
    if out.ndim != len(shape) or any(want is not None and got != want for got, want in zip(out.shape, shape)):
        raise ValueError(f"{name} must have shape {shape}, got {out.shape}")
    return out


def gaussian_ply_property_names(sh_rest_count: int, with_normals: bool = True) -> list[str]:
    """Property names in file order for K−1 = ``sh_rest_count`` higher-band coefficients."""
    names = ["x", "y", "z"]
    if with_normals:
        names += ["nx", "ny", "nz"]
    names += [f"f_dc_{i}" for i in range(3)]
    names += [f"f_rest_{i}" for i in range(3 * sh_rest_count)]
    names += ["opacity"] + [f"scale_{i}" for i in range(3)] + [f"rot_{i}" for i in range(4)]
    return names


def write_gaussian_ply(
    path: str | Path,
    means: np.ndarray | torch.Tensor,
    quats: np.ndarray | torch.Tensor,
    scales: np.ndarray | torch.Tensor,
    opacities: np.ndarray | torch.Tensor,
    sh_dc: np.ndarray | torch.Tensor,
    sh_rest: np.ndarray | torch.Tensor | None = None,
    normals: np.ndarray | torch.Tensor | None = None,
) -> Path:
    """Write Gaussians as a standard 3DGS PLY, atomically. Arrays may be numpy or torch.

    Args:
        means: [N, 3] centres.
        quats: [N, 4] (w, x, y, z) rotations; normalised before writing.
        scales: [N, 3] linear scales (> 0), written as log.
        opacities: [N] in (0, 1), written as logit (clipped to [OPACITY_EPS, 1 − OPACITY_EPS]).
        sh_dc: [N, 3] degree-0 SH coefficients (see ``rgb_to_sh_dc``).
        sh_rest: [N, K−1, 3] higher bands (K−1 = 3, 8, 15 for degree 1, 2, 3), or None (degree 0).
        normals: [N, 3] or None (zeros are written, as the reference implementation does).

    Returns:
        ``path`` as a Path.
    """
    means = _as_float64("means", means, (None, 3))
    count = means.shape[0]
    quats = _as_float64("quats", quats, (count, 4))
    scales = _as_float64("scales", scales, (count, 3))
    opacities = _as_float64("opacities", opacities, (count,))
    sh_dc = _as_float64("sh_dc", sh_dc, (count, 3))
    rest = np.zeros((count, 0, 3)) if sh_rest is None else _as_float64("sh_rest", sh_rest, (count, None, 3))
    if math.isqrt(rest.shape[1] + 1) ** 2 != rest.shape[1] + 1:
        raise ValueError(
            f"sh_rest has {rest.shape[1]} coefficients; K−1 with K a square (3, 8, 15, ...) expected"
        )
    normals = np.zeros((count, 3)) if normals is None else _as_float64("normals", normals, (count, 3))
    if np.any(scales <= 0):
        raise ValueError("scales must be positive (they are stored as logs)")
    clipped = np.clip(opacities, OPACITY_EPS, 1.0 - OPACITY_EPS)
    columns = [
        means,
        normals,
        sh_dc,
        rest.transpose(0, 2, 1).reshape(count, -1),  # channel-major, as 3DGS stores f_rest
        np.log(clipped / (1.0 - clipped))[:, None],
        np.log(scales),
        quats / np.maximum(np.linalg.norm(quats, axis=1, keepdims=True), _QUAT_EPS),
    ]
    data = np.ascontiguousarray(np.concatenate(columns, axis=1), dtype="<f4")
    names = gaussian_ply_property_names(rest.shape[1])
    header = (
        "\n".join(
            ["ply", f"format {_PLY_FORMAT} 1.0", f"element vertex {count}"]
            + [f"property float {name}" for name in names]
            + ["end_header"]
        )
        + "\n"
    )
    final = Path(path)
    with atomic_path(final) as tmp:
        with open(tmp, "wb") as handle:
            handle.write(header.encode("ascii"))
            handle.write(data.tobytes())
    return final


def _parse_header(handle: BinaryIO) -> tuple[list[tuple[str, int, list[tuple[str, str]]]], int]:
    """Elements [(name, count, [(property, numpy type)])] and the byte offset of the body."""
    if handle.readline().strip() != b"ply":
        raise ValueError("not a PLY file (missing 'ply' magic)")
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    while True:
        line = handle.readline()
        if not line:
            raise ValueError("PLY header has no end_header")
        words = line.decode("ascii").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            return elements, handle.tell()
        if words[0] == "format":
            if words[1] != _PLY_FORMAT:
                raise ValueError(f"only {_PLY_FORMAT} PLY files are supported, got {words[1]}")
        elif words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            if words[1] == "list":
                raise ValueError(f"list property {words[-1]!r} is not supported in a Gaussian PLY")
            elements[-1][2].append((words[2], "<" + _PLY_TYPES[words[1]]))


def read_gaussian_ply(path: str | Path) -> GaussianPly:
    """Read a 3DGS PLY (any property order/extra properties) into a ``GaussianPly``.

    Stored log-scales, logit opacities and unnormalised quaternions are converted back to
    linear scales, opacities in (0, 1) and unit quaternions.
    """
    with open(path, "rb") as handle:
        elements, offset = _parse_header(handle)
        body = handle.read()
    skipped = 0  # elements before "vertex" (fixed-size only) are stepped over
    for name, element_count, properties in elements:
        dtype = np.dtype(properties)
        if name == "vertex":
            count = element_count
            vertices = np.frombuffer(body, dtype=dtype, count=count, offset=skipped)
            break
        skipped += element_count * dtype.itemsize
    else:
        raise ValueError(f"{path} has no vertex element")
    fields = set(vertices.dtype.names)

    def stack(names: list[str]) -> np.ndarray:
        missing = [name for name in names if name not in fields]
        if missing:
            raise ValueError(f"{path} lacks properties {missing}")
        columns = [vertices[name].astype(np.float32) for name in names]
        return np.stack(columns, axis=-1) if columns else np.zeros((count, 0), np.float32)

    rest_count = sum(1 for name in fields if name.startswith("f_rest_"))
    if rest_count % 3:
        raise ValueError(f"{path} has {rest_count} f_rest properties, not a multiple of 3")
    rest = (
        stack([f"f_rest_{i}" for i in range(rest_count)])
        .reshape(count, 3, rest_count // 3)
        .transpose(0, 2, 1)
    )
    quats = stack([f"rot_{i}" for i in range(4)])
    opacity_logits = stack(["opacity"])[:, 0]
    return GaussianPly(
        means=stack(["x", "y", "z"]),
        quats=quats / np.maximum(np.linalg.norm(quats, axis=1, keepdims=True), _QUAT_EPS),
        scales=np.exp(stack([f"scale_{i}" for i in range(3)])),
        opacities=(1.0 / (1.0 + np.exp(-opacity_logits.astype(np.float64)))).astype(np.float32),
        sh_dc=stack([f"f_dc_{i}" for i in range(3)]),
        sh_rest=np.ascontiguousarray(rest),
        normals=stack(["nx", "ny", "nz"]) if {"nx", "ny", "nz"} <= fields else None,
    )
