"""Tests for uravatar.io: atomic writes, images, colour, arrays, meshes, manifests."""

from __future__ import annotations

import pickle
from pathlib import Path

import colour
import numpy as np
import pytest
import torch

from uravatar.io.arrays import load_npz, save_npz
from uravatar.io.atomic import (
    atomic_directory,
    atomic_path,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
)
from uravatar.io.color import (
    linear_to_srgb,
    linear_to_srgb_torch,
    linear_to_srgb_uint8,
    srgb_to_linear,
    srgb_to_linear_torch,
    srgb_uint8_to_linear,
    to_uint8,
    to_uint16,
)
from uravatar.io.errors import StageInputError
from uravatar.io.images import (
    contact_sheet,
    read_exr,
    read_exr_channels,
    read_hdr,
    read_linear_image,
    read_png,
    write_exr,
    write_hdr,
    write_png,
    write_preview_png,
)
from uravatar.io.manifest import (
    MANIFEST_NAME,
    StageRun,
    file_sha256,
    git_revision,
    path_digest,
    read_manifest,
)
from uravatar.io.meshes import load_mesh, load_vertices_ply, save_mesh, save_vertices_ply

HEIGHT, WIDTH = 12, 17
HALF_RTOL = 2.0**-10  # float16 has a 10-bit mantissa
RGBE_RTOL = 2.0**-7  # Radiance RGBE: 8-bit mantissa shared by the pixel's channels
SRGB_HALF_LINEAR = 0.21404114  # sRGB 0.5 decoded, IEC 61966-2-1
TORCH_ATOL = 1e-6


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def _dir_entries(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir())


# --------------------------------------------------------------------- errors


def test_stage_input_error_message_and_pickle():
    err = StageInputError("synth_phone", "demo", "config missing key 'fps'", "add fps to config.yaml")
    assert str(err) == ("[synth_phone] subject 'demo': config missing key 'fps'. Fix: add fps to config.yaml")
    assert isinstance(err, RuntimeError)
    assert (err.stage, err.subject) == ("synth_phone", "demo")
    clone = pickle.loads(pickle.dumps(err))
    assert str(clone) == str(err)


# --------------------------------------------------------------------- atomic


def test_atomic_path_keeps_suffix_and_replaces(tmp_path):
    final = tmp_path / "sub" / "video.mp4"
    with atomic_path(final) as tmp:
        assert tmp.parent == final.parent
        assert tmp.name.startswith(".video.tmp-") and tmp.suffix == ".mp4"
        tmp.write_bytes(b"one")
        assert not final.exists()
    assert final.read_bytes() == b"one"
    atomic_write_bytes(final, b"two")
    assert final.read_bytes() == b"two"
    assert _dir_entries(final.parent) == ["video.mp4"]


def test_atomic_path_failure_leaves_nothing(tmp_path):
    final = tmp_path / "out.txt"
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_path(final) as tmp:
            tmp.write_text("partial")
            raise RuntimeError("boom")
    assert _dir_entries(tmp_path) == []


def test_atomic_path_failure_keeps_previous(tmp_path):
    final = atomic_write_text(tmp_path / "out.txt", "old")
    with pytest.raises(ValueError):
        with atomic_path(final) as tmp:
            tmp.write_text("new")
            raise ValueError
    assert final.read_text() == "old"
    assert _dir_entries(tmp_path) == ["out.txt"]


def test_atomic_write_json_deterministic_numpy(tmp_path):
    obj = {"b": np.float32(1.5), "a": np.arange(3), "c": {"z": np.int64(2), "y": Path("p")}}
    first = atomic_write_json(tmp_path / "a.json", obj).read_bytes()
    second = atomic_write_json(tmp_path / "b.json", dict(reversed(list(obj.items())))).read_bytes()
    assert first == second
    assert first.decode().index('"a"') < first.decode().index('"b"')
    assert b'"y": "p"' in first


def test_atomic_directory(tmp_path):
    final = tmp_path / "tree"
    with atomic_directory(final) as tmp:
        (tmp / "a.txt").write_text("a")
        assert not final.exists()
    assert _dir_entries(final) == ["a.txt"]

    with atomic_directory(final) as tmp:
        (tmp / "b.txt").write_text("b")
    assert _dir_entries(final) == ["b.txt"]

    with pytest.raises(KeyError):
        with atomic_directory(final) as tmp:
            (tmp / "c.txt").write_text("c")
            raise KeyError("x")
    assert _dir_entries(final) == ["b.txt"]
    assert _dir_entries(tmp_path) == ["tree"]


# --------------------------------------------------------------------- EXR


@pytest.mark.parametrize("channels", [1, 3, 4])
@pytest.mark.parametrize("half", [False, True])
def test_exr_round_trip(tmp_path, rng, channels, half):
    image = (rng.random((HEIGHT, WIDTH, channels)) * 4).astype(np.float32)
    path = write_exr(tmp_path / "img.exr", image, half=half)
    back = read_exr(path)
    assert back.dtype == np.float32 and back.shape == image.shape
    if half:
        np.testing.assert_allclose(back, image, rtol=HALF_RTOL)
    else:
        np.testing.assert_array_equal(back, image)
    expected_names = {1: {"Y"}, 3: set("RGB"), 4: set("RGBA")}[channels]
    assert set(read_exr_channels(path)) == expected_names


def test_exr_2d_and_named_channels(tmp_path, rng):
    gray = rng.random((HEIGHT, WIDTH)).astype(np.float32)
    assert read_exr(write_exr(tmp_path / "g.exr", gray, half=False)).shape == (HEIGHT, WIDTH, 1)

    names = ["normal.X", "normal.Y", "normal.Z", "mask", "depth"]
    image = rng.random((HEIGHT, WIDTH, len(names))).astype(np.float32)
    path = write_exr(tmp_path / "n.exr", image, half=False, channel_names=names)
    channels = read_exr_channels(path)
    for index, name in enumerate(names):
        np.testing.assert_array_equal(channels[name], image[:, :, index])
    stacked = read_exr(path)
    for index, name in enumerate(sorted(names)):
        np.testing.assert_array_equal(stacked[:, :, index], channels[name])
    with pytest.raises(ValueError):
        write_exr(tmp_path / "bad.exr", image)


def test_exr_byte_deterministic(tmp_path, rng):
    image = rng.random((HEIGHT, WIDTH, 3)).astype(np.float32)
    for half in (True, False):
        a = write_exr(tmp_path / "a.exr", image, half=half).read_bytes()
        b = write_exr(tmp_path / "b.exr", image.copy(), half=half).read_bytes()
        assert a == b


# --------------------------------------------------------------------- PNG / HDR


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("channels", [None, 3, 4])
def test_png_round_trip(tmp_path, rng, dtype, channels):
    shape = (HEIGHT, WIDTH) if channels is None else (HEIGHT, WIDTH, channels)
    image = rng.integers(0, np.iinfo(dtype).max, size=shape, endpoint=True).astype(dtype)
    path = write_png(tmp_path / "img.png", image)
    back = read_png(path)
    assert back.dtype == dtype
    np.testing.assert_array_equal(back, image)
    assert write_png(tmp_path / "again.png", image).read_bytes() == path.read_bytes()


def test_png_rgb_order(tmp_path):
    red = np.zeros((4, 4, 3), np.uint8)
    red[..., 0] = 255
    path = write_png(tmp_path / "red.png", red)
    import cv2  # OpenCV reads BGR: red must land in its last channel

    assert cv2.imread(str(path))[0, 0].tolist() == [0, 0, 255]
    assert read_png(path)[0, 0].tolist() == [255, 0, 0]


def test_hdr_round_trip(tmp_path, rng):
    image = (rng.random((HEIGHT, WIDTH, 3)) * 50).astype(np.float32)
    image[0, 0] = [1.0, 0.0, 0.0]  # pure red must stay red (channel order)
    path = write_hdr(tmp_path / "env.hdr", image)
    back = read_hdr(path)
    assert back.dtype == np.float32 and back.shape == image.shape
    tolerance = RGBE_RTOL * image.max(axis=-1, keepdims=True)
    assert np.all(np.abs(back - image) <= tolerance)
    assert back[0, 0].argmax() == 0
    assert write_hdr(tmp_path / "b.hdr", image).read_bytes() == path.read_bytes()


def test_read_linear_image_dispatch(tmp_path, rng):
    linear = rng.random((HEIGHT, WIDTH, 3)).astype(np.float32)
    np.testing.assert_array_equal(
        read_linear_image(write_exr(tmp_path / "a.exr", linear, half=False)), linear
    )
    assert read_linear_image(write_hdr(tmp_path / "a.hdr", linear)).shape == linear.shape

    u8 = rng.integers(0, 255, size=(HEIGHT, WIDTH, 3), endpoint=True).astype(np.uint8)
    from_png = read_linear_image(write_png(tmp_path / "a.png", u8))
    np.testing.assert_allclose(from_png, srgb_uint8_to_linear(u8), atol=1e-7)

    u16 = np.full((HEIGHT, WIDTH, 4), 32768, np.uint16)
    from_png16 = read_linear_image(write_png(tmp_path / "b.png", u16))
    assert from_png16.shape == (HEIGHT, WIDTH, 3)
    np.testing.assert_allclose(from_png16, srgb_to_linear(np.float32(32768 / 65535)), rtol=1e-6)
    with pytest.raises(ValueError):
        read_linear_image(tmp_path / "a.tiff")


def test_preview_png(tmp_path):
    linear = np.full((HEIGHT, WIDTH, 3), SRGB_HALF_LINEAR / 2, np.float32)
    back = read_png(write_preview_png(tmp_path / "p.png", linear, exposure=2.0))
    assert back.dtype == np.uint8 and back.shape == linear.shape
    assert np.all(back == 128)  # 0.5 sRGB -> round(127.5)


def test_contact_sheet(rng):
    first = rng.integers(0, 255, size=(10, 16, 3), dtype=np.uint8)
    second = rng.integers(0, 255, size=(20, 32, 3), dtype=np.uint8)
    third = np.zeros((10, 16, 3), np.uint8)
    pad = 2
    sheet = contact_sheet([first, second, third], columns=2, pad=pad)
    assert sheet.dtype == np.uint8
    assert sheet.shape == (2 * 10 + 3 * pad, 2 * 16 + 3 * pad, 3)
    np.testing.assert_array_equal(sheet[pad : pad + 10, pad : pad + 16], first)
    labelled = contact_sheet([third, third], columns=2, labels=["a", "b"], pad=pad)
    assert labelled.shape == (10 + 2 * pad, 2 * 16 + 3 * pad, 3)
    assert labelled.max() > 0  # labels drew something


# --------------------------------------------------------------------- colour


def test_srgb_known_values_and_colour_science():
    assert srgb_to_linear(np.array([0.5]))[0] == pytest.approx(SRGB_HALF_LINEAR, abs=1e-6)
    x = np.linspace(0, 1, 1001)
    lin = srgb_to_linear(x)
    assert lin.dtype == np.float32
    np.testing.assert_allclose(lin, colour.cctf_decoding(x, function="sRGB"), atol=1e-7)
    np.testing.assert_allclose(linear_to_srgb(x), colour.cctf_encoding(x, function="sRGB"), atol=1e-7)
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(x)), x, atol=1e-6)
    assert linear_to_srgb(np.array([-1.0, 2.0])).tolist() == [0.0, 1.0]


def test_quantisation():
    assert to_uint8(np.array([-0.1, 0.0, 0.5, 1.0, 1.5, np.nan])).tolist() == [0, 0, 128, 255, 255, 0]
    assert to_uint16(np.array([0.0, 1.0])).tolist() == [0, 65535]
    assert linear_to_srgb_uint8(np.array([SRGB_HALF_LINEAR])).tolist() == [128]
    u8 = np.arange(256, dtype=np.uint8)
    np.testing.assert_array_equal(linear_to_srgb_uint8(srgb_uint8_to_linear(u8)), u8)
    with pytest.raises(TypeError):
        srgb_uint8_to_linear(np.zeros(3, np.float32))


def test_torch_srgb_matches_colour_science():
    x = np.linspace(0, 1, 4097)
    xt = torch.from_numpy(x.astype(np.float32))
    np.testing.assert_allclose(
        srgb_to_linear_torch(xt).numpy(), colour.cctf_decoding(x, function="sRGB"), atol=TORCH_ATOL
    )
    np.testing.assert_allclose(
        linear_to_srgb_torch(xt).numpy(), colour.cctf_encoding(x, function="sRGB"), atol=TORCH_ATOL
    )
    grad_input = torch.tensor([0.0, 0.002, 0.5, 1.0], requires_grad=True)
    (linear_to_srgb_torch(grad_input).sum() + srgb_to_linear_torch(grad_input).sum()).backward()
    assert torch.isfinite(grad_input.grad).all()


# --------------------------------------------------------------------- npz


def test_npz_round_trip_and_determinism(tmp_path, rng):
    arrays = {"points": rng.random((50, 3)), "ids": np.arange(7, dtype=np.int32), "scalar": np.float32(2)}
    path = save_npz(tmp_path / "a.npz", **arrays)
    loaded = load_npz(path)
    assert sorted(loaded) == sorted(arrays)
    for name, value in arrays.items():
        np.testing.assert_array_equal(loaded[name], value)
        assert loaded[name].dtype == np.asarray(value).dtype
    reordered = dict(reversed(list(arrays.items())))
    assert save_npz(tmp_path / "b.npz", **reordered).read_bytes() == path.read_bytes()
    other_suffix = save_npz(tmp_path / "c.bin", **arrays)
    assert other_suffix.read_bytes() == path.read_bytes()
    with pytest.raises(TypeError):
        save_npz(tmp_path / "d.npz", bad=np.array([object()]))
    assert not (tmp_path / "d.npz").exists()


# --------------------------------------------------------------------- meshes


def _mesh(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    vertices = rng.random((10, 3))
    vertices[9] = vertices[0]  # duplicate position: must not be merged
    faces = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6], [6, 7, 8], [8, 9, 0]])
    uv = rng.random((10, 2))
    return vertices, faces, uv


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".glb"])
def test_mesh_round_trip(tmp_path, rng, suffix):
    vertices, faces, uv = _mesh(rng)
    path = save_mesh(tmp_path / f"m{suffix}", vertices, faces)
    loaded_v, loaded_f = load_mesh(path)
    assert loaded_v.shape == vertices.shape
    np.testing.assert_allclose(loaded_v, vertices, atol=1e-6)
    np.testing.assert_array_equal(loaded_f, faces)
    again = save_mesh(tmp_path / f"again{suffix}", vertices, faces)
    assert again.read_bytes() == path.read_bytes()

    colors = rng.integers(0, 255, size=(10, 4), dtype=np.uint8)
    coloured = save_mesh(tmp_path / f"c{suffix}", vertices, faces, vertex_colors=colors)
    assert load_mesh(coloured)[0].shape == vertices.shape


@pytest.mark.parametrize("suffix", [".obj", ".glb"])
def test_textured_mesh_round_trip(tmp_path, rng, suffix):
    import trimesh

    vertices, faces, uv = _mesh(rng)
    texture = rng.integers(0, 255, size=(8, 8, 3), dtype=np.uint8)
    path = save_mesh(tmp_path / f"head{suffix}", vertices, faces, uv=uv, texture=texture)
    loaded_v, loaded_f = load_mesh(path)
    np.testing.assert_allclose(loaded_v, vertices, atol=1e-6)
    np.testing.assert_array_equal(loaded_f, faces)
    mesh = trimesh.load(path, process=False, force="mesh", maintain_order=True)
    np.testing.assert_allclose(mesh.visual.uv, uv, atol=1e-6)
    image = mesh.visual.material.image if suffix == ".obj" else mesh.visual.material.baseColorTexture
    np.testing.assert_array_equal(np.asarray(image.convert("RGB")), texture)
    if suffix == ".obj":
        assert _dir_entries(tmp_path) == ["head.mtl", "head.obj", "head_texture.png"]


def test_mesh_rejects_bad_input(tmp_path, rng):
    vertices, faces, uv = _mesh(rng)
    texture = np.zeros((4, 4, 3), np.uint8)
    with pytest.raises(ValueError):
        save_mesh(tmp_path / "m.ply", vertices, faces, uv=uv, texture=texture)
    with pytest.raises(ValueError):
        save_mesh(tmp_path / "m.stl", vertices, faces)
    with pytest.raises(ValueError):
        save_mesh(tmp_path / "m.obj", vertices, faces + 10)
    assert _dir_entries(tmp_path) == []


def test_vertices_ply(tmp_path, rng):
    vertices = rng.random((100, 3)).astype(np.float32)
    vertices[5] = vertices[6]
    path = save_vertices_ply(tmp_path / "000001.ply", vertices)
    header = path.read_bytes().split(b"end_header\n")[0].decode()
    assert "format binary_little_endian 1.0" in header
    assert "element vertex 100" in header and "element face" not in header
    assert "property float x" in header
    loaded = load_vertices_ply(path)
    assert loaded.dtype == np.float32
    np.testing.assert_array_equal(loaded, vertices)
    mesh_path = save_mesh(tmp_path / "mesh.ply", *_mesh(rng)[:2])
    assert load_vertices_ply(mesh_path).shape == (10, 3)


# --------------------------------------------------------------------- manifest


def test_path_digest(tmp_path):
    file = tmp_path / "d" / "a.bin"
    atomic_write_bytes(file, b"hello")
    assert file_sha256(file) == path_digest(file)
    before = path_digest(file.parent)
    atomic_write_text(file.parent / MANIFEST_NAME, "{}")
    assert path_digest(file.parent) == before  # manifests are ignored
    atomic_write_bytes(file.parent / "sub" / "b.bin", b"x")
    assert path_digest(file.parent) != before
    with pytest.raises(FileNotFoundError):
        path_digest(tmp_path / "missing")


def test_stage_run_manifest(tmp_path):
    config = atomic_write_text(tmp_path / "config.yaml", "fps: 30\n")
    out_dir = tmp_path / "out"
    atomic_write_bytes(out_dir / "frames.npz", b"data")

    run = StageRun(stage="synth_phone", subject="demo")
    run.add_input("config", config)
    run.add_output("frames", out_dir)
    run.params = {"root": tmp_path, "scale": np.float32(0.5), "size": np.array([2, 3])}
    run.figures["frames"] = 90
    written = run.write(out_dir / MANIFEST_NAME)
    manifest = read_manifest(out_dir)
    assert manifest == read_manifest(written)

    assert manifest["schema_version"] == 1
    assert (manifest["stage"], manifest["subject"]) == ("synth_phone", "demo")
    assert manifest["inputs"]["config"] == file_sha256(config)
    assert manifest["outputs"]["frames"] == path_digest(out_dir)
    assert manifest["params"] == {"root": str(tmp_path), "scale": 0.5, "size": [2, 3]}
    assert manifest["figures"] == {"frames": 90}
    assert manifest["wall_time_s"] >= 0
    assert {"numpy", "uravatar", "trimesh"} <= set(manifest["versions"])
    assert "pycolmap" not in manifest["versions"] or manifest["versions"]["pycolmap"]
    assert set(manifest["git"]) == {"commit", "dirty"}
    assert manifest["python"] and manifest["platform"] and manifest["started_utc"].endswith("+00:00")

    atomic_write_text(config, "fps: 60\n")
    rerun = StageRun(stage="synth_phone", subject="demo")
    assert rerun.add_input("config", config) != manifest["inputs"]["config"]


def test_git_revision_never_fails(tmp_path):
    outside = git_revision(tmp_path)
    assert outside["commit"] == "unknown" or len(outside["commit"]) == 40
    info = git_revision()
    assert isinstance(info["commit"], str) and info["dirty"] in (True, False, None)
