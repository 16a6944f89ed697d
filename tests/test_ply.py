"""Standard 3DGS PLY writer/reader."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from uravatar.io.ply import (
    SH_C0,
    GaussianPly,
    gaussian_ply_property_names,
    read_gaussian_ply,
    rgb_to_sh_dc,
    sh_dc_to_rgb,
    write_gaussian_ply,
)
from uravatar.render.sh import sh_basis


def _gaussians(count: int, rest: int | None, seed: int = 0) -> dict[str, np.ndarray | None]:
    rng = np.random.default_rng(seed)
    return dict(
        means=rng.normal(size=(count, 3)),
        quats=rng.normal(size=(count, 4)),
        scales=np.exp(rng.uniform(-6, -1, size=(count, 3))),
        opacities=rng.uniform(0.01, 0.99, size=count),
        sh_dc=rng.normal(size=(count, 3)),
        sh_rest=None if rest is None else rng.normal(scale=0.2, size=(count, rest, 3)),
        normals=rng.normal(size=(count, 3)),
    )


def _minimal_ply_parse(path) -> tuple[list[str], dict[str, np.ndarray]]:
    """A deliberately naive parser, as a viewer would do it: float32 LE columns after the header."""
    raw = path.read_bytes()
    header, body = raw.split(b"end_header\n", 1)
    lines = header.decode("ascii").splitlines()
    assert lines[0] == "ply" and lines[1] == "format binary_little_endian 1.0"
    count = int(next(line for line in lines if line.startswith("element vertex")).split()[2])
    names = [line.split()[2] for line in lines if line.startswith("property float")]
    table = np.frombuffer(body, dtype="<f4").reshape(count, len(names))
    return names, {name: table[:, i] for i, name in enumerate(names)}


def test_round_trip_degree3(tmp_path) -> None:
    g = _gaussians(50, 15)
    path = write_gaussian_ply(tmp_path / "g.ply", **g)
    back = read_gaussian_ply(path)
    assert isinstance(back, GaussianPly) and back.count == 50 and back.sh_degree == 3
    np.testing.assert_allclose(back.means, g["means"], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(
        back.quats, g["quats"] / np.linalg.norm(g["quats"], axis=1, keepdims=True), atol=1e-6
    )
    np.testing.assert_allclose(back.scales, g["scales"], rtol=1e-5)
    np.testing.assert_allclose(back.opacities, g["opacities"], rtol=1e-5)
    np.testing.assert_allclose(back.sh_dc, g["sh_dc"], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(back.sh_rest, g["sh_rest"], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(back.normals, g["normals"], rtol=1e-6, atol=1e-7)
    assert [p.name for p in tmp_path.iterdir()] == ["g.ply"]  # atomic: no temp file left behind


def test_header_names_order_and_count(tmp_path) -> None:
    path = write_gaussian_ply(tmp_path / "g.ply", **_gaussians(7, 15))
    header = path.read_bytes().split(b"end_header\n", 1)[0].decode("ascii").splitlines()
    assert header[:3] == ["ply", "format binary_little_endian 1.0", "element vertex 7"]
    properties = header[3:]
    assert all(line.startswith("property float ") for line in properties)
    names = [line.split()[2] for line in properties]
    expected = (
        ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
        + [f"f_rest_{i}" for i in range(45)]
        + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    )
    assert names == expected == gaussian_ply_property_names(15)
    assert len(path.read_bytes().split(b"end_header\n", 1)[1]) == 7 * len(names) * 4


def test_independent_parser_sees_3dgs_values(tmp_path) -> None:
    g = _gaussians(20, 8, seed=1)
    path = write_gaussian_ply(tmp_path / "g.ply", **g)
    names, columns = _minimal_ply_parse(path)
    assert len(names) == 3 + 3 + 3 + 24 + 1 + 3 + 4
    np.testing.assert_allclose(np.stack([columns[k] for k in "xyz"], 1), g["means"], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(
        np.stack([columns[f"f_dc_{c}"] for c in range(3)], 1), g["sh_dc"], rtol=1e-6, atol=1e-7
    )
    for channel in range(3):  # channel-major: all R, then all G, then all B
        for coefficient in range(8):
            np.testing.assert_allclose(
                columns[f"f_rest_{channel * 8 + coefficient}"],
                g["sh_rest"][:, coefficient, channel],
                rtol=1e-6,
                atol=1e-7,
            )
    logit = np.log(g["opacities"] / (1 - g["opacities"]))
    np.testing.assert_allclose(columns["opacity"], logit, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        np.stack([columns[f"scale_{i}"] for i in range(3)], 1), np.log(g["scales"]), rtol=1e-6
    )
    quats = np.stack([columns[f"rot_{i}"] for i in range(4)], 1)
    np.testing.assert_allclose(
        quats, g["quats"] / np.linalg.norm(g["quats"], axis=1, keepdims=True), atol=1e-6
    )


def test_degree0_torch_inputs_and_defaults(tmp_path) -> None:
    g = _gaussians(5, None, seed=2)
    tensors = {k: (None if v is None else torch.from_numpy(v)) for k, v in g.items()}
    tensors["normals"] = None
    tensors["opacities"] = torch.tensor([0.0, 1.0, 0.5, 0.2, 0.9], dtype=torch.float64)
    path = write_gaussian_ply(tmp_path / "g.ply", **tensors)
    names, columns = _minimal_ply_parse(path)
    assert not any(name.startswith("f_rest") for name in names)
    assert np.all(columns["nx"] == 0) and np.isfinite(columns["opacity"]).all()
    back = read_gaussian_ply(path)
    assert back.sh_rest.shape == (5, 0, 3) and back.sh_degree == 0
    assert 0 < back.opacities[0] < 1e-5 and 1 - 1e-5 < back.opacities[1] < 1


def test_invalid_inputs(tmp_path) -> None:
    g = _gaussians(4, 15)
    with pytest.raises(ValueError, match="positive"):
        write_gaussian_ply(tmp_path / "a.ply", **{**g, "scales": np.zeros((4, 3))})
    with pytest.raises(ValueError, match="sh_rest"):
        write_gaussian_ply(tmp_path / "b.ply", **{**g, "sh_rest": np.zeros((4, 5, 3))})
    with pytest.raises(ValueError, match="quats"):
        write_gaussian_ply(tmp_path / "c.ply", **{**g, "quats": np.zeros((4, 3))})
    assert list(tmp_path.iterdir()) == []


def test_reader_handles_foreign_layout(tmp_path) -> None:
    """Another tool's file: a comment, double x, an extra property and an element before vertex."""
    count = 3
    rng = np.random.default_rng(3)
    dtype = np.dtype(
        [("rot_0", "<f4"), ("rot_1", "<f4"), ("rot_2", "<f4"), ("rot_3", "<f4"), ("x", "<f8"), ("y", "<f4"), ("z", "<f4"),
         ("f_dc_0", "<f4"), ("f_dc_1", "<f4"), ("f_dc_2", "<f4"), ("opacity", "<f4"), ("scale_0", "<f4"),
         ("scale_1", "<f4"), ("scale_2", "<f4"), ("extra", "<u1")]
    )  # fmt: skip
    rows = np.zeros(count, dtype)
    for name in dtype.names:
        rows[name] = rng.uniform(0.1, 1.0, count) if name != "extra" else 7
    header = ["ply", "format binary_little_endian 1.0", "comment made elsewhere", "element camera 1", "property int id",
              f"element vertex {count}"]  # fmt: skip
    types = {"<f4": "float", "<f8": "double", "|u1": "uchar"}
    header += [f"property {types[dtype[name].str]} {name}" for name in dtype.names] + ["end_header"]
    path = tmp_path / "foreign.ply"
    path.write_bytes(("\n".join(header) + "\n").encode() + np.int32(42).tobytes() + rows.tobytes())
    back = read_gaussian_ply(path)
    np.testing.assert_allclose(back.means[:, 0], rows["x"], rtol=1e-6)
    np.testing.assert_allclose(back.scales[:, 1], np.exp(rows["scale_1"]), rtol=1e-6)
    assert back.normals is None and back.sh_rest.shape == (count, 0, 3)


def test_sh_dc_colour_conversion() -> None:
    assert SH_C0 == pytest.approx(float(sh_basis(np.array([[0.0, 0.0, 1.0]]), 0)[0, 0]), abs=1e-15)
    assert SH_C0 == pytest.approx(1 / (2 * math.sqrt(math.pi)), abs=1e-16)
    rgb = np.random.default_rng(4).uniform(size=(10, 3))
    np.testing.assert_allclose(sh_dc_to_rgb(rgb_to_sh_dc(rgb)), rgb, atol=1e-15)
    assert float(rgb_to_sh_dc(torch.tensor(0.5))) == 0.0
