"""The 00_ingest stage: sources (bundle, video, frames, DNG, EXR), rotation, selection, bad input.

Every capture here is made by the test itself: a micro synthetic bundle (module fixture),
mp4 files written by OpenCV (rotation metadata patched into the container's track header,
since OpenCV cannot write it and no ffmpeg binary is installed), DNG stills written byte by
byte (no tifffile), EXR/PNG/JPEG frames. The real phone clip in ../shared/data/real is used
when present.
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import wave
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import rawpy

from conftest import REAL_DATA, REPO, synthesize_phone_scan
from uravatar.capture.frame_sources import VideoSource
from uravatar.capture.ingest_writer import CSV_COLUMNS
from uravatar.capture.selection import (
    REASON_BLURRY,
    REASON_DUPLICATE,
    REASON_SELECTED,
    REASONS,
    SelectionSettings,
    measure_frame,
    select_frames,
)
from uravatar.capture.video import normalise_rotation, probe_video, rotate_frame
from uravatar.io.arrays import load_npz
from uravatar.io.color import linear_to_srgb_uint8, srgb_uint8_to_linear
from uravatar.io.errors import StageInputError
from uravatar.io.images import read_exr, read_png, write_exr, write_png
from uravatar.steps import ingest

SEED = 5
SUBJECT = "p1"
BUNDLE_MAX_FRAMES = 8
BUNDLE_MIN_FRAMES = 4


def _run_ingest(
    kind: str, source: Path, out: Path, max_frames: int, min_frames: int, *extra: str, subject: str = SUBJECT
) -> dict:
    # Decoding and selection are tested here on faceless test patterns: the capture checks and the
    # face crop (tests/test_capture_check.py) are skipped.
    ingest.main(
        [
            "--subject",
            subject,
            "--source-kind",
            kind,
            "--source",
            str(source),
            "--max-frames",
            str(max_frames),
            "--min-frames",
            str(min_frames),
            "--working-pixels",
            "57600",
            "--out",
            str(out),
            "--threads",
            "1",
            "--no-check",
            *extra,
        ]
    )
    return json.loads((out / "capture.json").read_text())


def _table(out: Path) -> pd.DataFrame:
    return pd.read_csv(out / "frames.csv", keep_default_na=False, na_values=[""])


def _decode_all(path: Path) -> list[np.ndarray]:
    """Every frame as OpenCV decodes it by default (auto-rotation on), RGB."""
    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, bgr = capture.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    capture.release()
    return frames


# ----------------------------------------------------------------------------- synthetic bundle


@pytest.fixture(scope="module")
def bundle(tmp_path_factory, micro_preset) -> Path:
    root = tmp_path_factory.mktemp("ingest_world")
    synthesize_phone_scan(root, SUBJECT, SEED, micro_preset)
    return root / "phone" / "capture"


@pytest.fixture(scope="module")
def ingested(bundle, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ingest_out") / "subjects" / SUBJECT / "00_ingest"
    _run_ingest("synthetic", bundle, out, BUNDLE_MAX_FRAMES, BUNDLE_MIN_FRAMES)
    return out


def test_bundle_ingest_writes_the_contract(bundle, ingested, micro_preset):
    record = json.loads((ingested / "capture.json").read_text())
    source = json.loads((bundle / "capture.json").read_text())
    table = _table(ingested)
    assert list(table.columns) == list(CSV_COLUMNS)
    assert len(table) == source["frame_count"] == record["source_frame_count"]
    selected = table[table["selected"]]
    k = len(selected)
    assert BUNDLE_MIN_FRAMES <= k <= BUNDLE_MAX_FRAMES and record["selected_count"] == k
    assert selected["output"].tolist() == list(range(k))  # time order
    assert (table.loc[~table["selected"], "output"] == -1).all()
    assert set(table["reason"]) <= set(REASONS)
    assert (selected["reason"] == REASON_SELECTED).all() and (
        table.loc[~table["selected"], "reason"] != REASON_SELECTED
    ).all()
    assert record["width"] == micro_preset.phone_width and record["height"] == micro_preset.phone_height
    assert record["rotation_deg"] == 0 and record["fps"] == micro_preset.phone_fps and record["codec"]
    assert (
        record["source_kind"] == "synthetic"
        and record["selected_source_indices"] == selected["index"].tolist()
    )
    np.testing.assert_allclose(
        table["timestamp_s"], np.arange(len(table)) / micro_preset.phone_fps, atol=1e-3
    )
    assert (ingested / "manifest.json").is_file()

    decoded = _decode_all(bundle / source["video"])
    for k_out, index in enumerate(selected["index"]):
        png = read_png(ingested / "frames" / f"{k_out:05d}.png")
        np.testing.assert_array_equal(png, decoded[index])
        linear = read_exr(ingested / "linear" / f"{k_out:05d}.exr")
        np.testing.assert_allclose(linear, srgb_uint8_to_linear(png), rtol=2e-3, atol=1e-4)  # half floats
    assert len(list((ingested / "frames").iterdir())) == len(list((ingested / "linear").iterdir())) == k


def test_bundle_annotations_and_segments_follow_the_selection(bundle, ingested):
    record = json.loads((ingested / "capture.json").read_text())
    source = json.loads((bundle / "capture.json").read_text())
    picks = np.array(record["selected_source_indices"])
    landmarks, truth = load_npz(ingested / "provided_landmarks.npz"), load_npz(bundle / "landmarks.npz")
    np.testing.assert_array_equal(landmarks["points"], truth["points"][picks])
    np.testing.assert_array_equal(landmarks["confidence"], truth["confidence"][picks])
    assert str(landmarks["layout"]) == source["landmarks"]["layout"]
    masks = load_npz(ingested / "provided_masks.npz")["masks"]
    np.testing.assert_array_equal(masks, load_npz(bundle / "masks.npz")["masks"][picks])
    assert (
        record["provided"]["landmarks"]["file"] == "provided_landmarks.npz"
        and record["provided"]["masks"]["exact"] is False
    )

    table = _table(ingested)
    for segment, mapped in zip(source["segments"], record["segments"]):
        inside = [k for k, i in enumerate(picks) if segment["start"] <= i <= segment["end"]]
        assert mapped["name"] == segment["name"] and mapped["count"] == len(inside)
        assert (mapped["start"], mapped["end"]) == ((inside[0], inside[-1]) if inside else (None, None))
        rows = table[(table["index"] >= segment["start"]) & (table["index"] <= segment["end"])]
        assert (rows["segment"] == segment["name"]).all()
    assert sum(m["count"] for m in record["segments"]) == len(picks)


# ----------------------------------------------------------------------------- selection


def _orbit_sequence(count: int, height: int = 60, width: int = 80, seed: int = 0) -> list[np.ndarray]:
    """A textured scene panning sideways over time, as a head does in an orbit scan."""
    rng = np.random.default_rng(seed)
    texture = cv2.GaussianBlur(
        rng.uniform(0, 255, (height, width + 4 * count)).astype(np.float32), (0, 0), 1.0
    )
    return [
        cv2.cvtColor(np.clip(texture[:, 4 * i : 4 * i + width], 0, 255).astype(np.uint8), cv2.COLOR_GRAY2RGB)
        for i in range(count)
    ]


def _stats(frames: list[np.ndarray], settings: SelectionSettings, fps: float = 30.0):
    return [measure_frame(i, i / fps, f, settings) for i, f in enumerate(frames)]


def test_selection_keeps_the_sharpest_frame_of_each_bin_across_the_sweep():
    count, bins = 40, 8
    settings = SelectionSettings(max_frames=bins, min_frames=2)
    rng = np.random.default_rng(3)
    frames = _orbit_sequence(count)
    sigmas = rng.uniform(0.0, 1.2, count)
    heavy = [3, 17, 31]
    sigmas[heavy] = 4.0
    frames = [cv2.GaussianBlur(f, (0, 0), s) if s > 0.05 else f for f, s in zip(frames, sigmas)]
    stats = _stats(frames, settings)
    decisions = select_frames(stats, settings)
    yaw = np.linspace(-65.0, 65.0, count)  # the orbit's yaw grows with time
    chosen = [d for d in decisions if d.selected]
    assert len(chosen) == bins
    for d in chosen:
        in_bin = [
            s.sharpness
            for s, e in zip(stats, decisions)
            if e.time_bin == d.time_bin and e.reason != REASON_BLURRY
        ]
        assert stats[d.index].sharpness == max(in_bin)
    assert {d.time_bin for d in chosen} == set(range(bins))  # first and last bins represented
    per_bin = count // bins
    assert yaw[chosen[0].index] <= yaw[per_bin - 1] and yaw[chosen[-1].index] >= yaw[count - per_bin]
    assert all(decisions[i].reason == REASON_BLURRY for i in heavy)
    assert all(d.reason in REASONS for d in decisions)


def test_selection_drops_repeated_frames_as_near_duplicates():
    count, bins = 40, 8
    settings = SelectionSettings(max_frames=bins, min_frames=2)
    frames = _orbit_sequence(count, seed=1)
    frozen = range(10, 20)  # the phone froze: bins 2 and 3 repeat one picture
    frames = [frames[10] if i in frozen else f for i, f in enumerate(frames)]
    decisions = select_frames(_stats(frames, settings), settings)
    kept = [d.index for d in decisions if d.selected]
    assert len(kept) == bins - 1 and 10 in kept
    assert all(decisions[i].reason == REASON_DUPLICATE for i in frozen if i != 10)
    assert not any(d.selected for d in decisions if d.time_bin == 3)


def test_sharpness_does_not_depend_on_resolution():
    rng = np.random.default_rng(0)
    scene = cv2.GaussianBlur(rng.uniform(0, 255, (960, 1280)).astype(np.float32), (0, 0), 3.0)
    scene = np.clip((scene - scene.mean()) * 4 + 128, 0, 255).astype(np.uint8)
    smaller = cv2.resize(scene, (960, 720), interpolation=cv2.INTER_AREA)  # same scene, 3/4 resolution
    settings = SelectionSettings()
    big_s, small_s = (
        measure_frame(0, 0.0, cv2.cvtColor(im, cv2.COLOR_GRAY2RGB), settings).sharpness
        for im in (scene, smaller)
    )
    assert small_s == pytest.approx(big_s, rel=0.05)
    raw = [cv2.Laplacian(im.astype(np.float32) / 255, cv2.CV_32F, ksize=1).var() for im in (scene, smaller)]
    assert raw[1] > 2 * raw[0]  # without the resampling the score would follow the resolution


# ----------------------------------------------------------------------------- video and rotation


def _boxes(data: bytes, start: int, end: int):
    position = start
    while position < end:
        size, kind = struct.unpack(">I4s", data[position : position + 8])
        yield position, size, kind.decode("latin-1")
        position += size


def _find_box(data: bytes, path: list[str], start: int = 0, end: int | None = None) -> tuple[int, int]:
    for offset, size, kind in _boxes(data, start, len(data) if end is None else end):
        if kind == path[0]:
            return (offset, size) if len(path) == 1 else _find_box(data, path[1:], offset + 8, offset + size)
    raise KeyError(path)


def _set_mp4_rotation(path: Path, clockwise_deg: int) -> None:
    """Write the display matrix of a quarter-turn rotation into the video track header, as
    phones (and `ffmpeg -metadata:s:v rotate=...`) do."""
    data = bytearray(path.read_bytes())
    offset, _ = _find_box(bytes(data), ["moov", "trak", "tkhd"])
    version = data[offset + 8]
    matrix_at = offset + 12 + (36 if version == 0 else 48)
    cos, sin = {0: (1, 0), 90: (0, 1), 180: (-1, 0), 270: (0, -1)}[clockwise_deg]
    fixed = 1 << 16
    matrix = (cos * fixed, sin * fixed, 0, -sin * fixed, cos * fixed, 0, 0, 0, 1 << 30)
    data[matrix_at : matrix_at + 36] = struct.pack(">9i", *matrix)
    path.write_bytes(bytes(data))


def _faststart(data: bytes) -> bytes:
    """Move the moov index before the media data (chunk offsets shifted), like
    `-movflags faststart`, so a truncated file still opens."""
    top = list(_boxes(data, 0, len(data)))
    m_off, m_size, _ = next(b for b in top if b[2] == "moov")
    moov = bytearray(data[m_off : m_off + m_size])

    def shift(start: int, end: int) -> None:
        for offset, size, kind in _boxes(bytes(moov), start, end):
            if kind in ("trak", "mdia", "minf", "stbl"):
                shift(offset + 8, offset + size)
            elif kind == "stco":
                (entries,) = struct.unpack(">I", moov[offset + 12 : offset + 16])
                for e in range(entries):
                    at = offset + 16 + 4 * e
                    moov[at : at + 4] = struct.pack(">I", struct.unpack(">I", moov[at : at + 4])[0] + m_size)

    shift(8, len(moov))
    head = [data[o : o + s] for o, s, k in top if k == "ftyp"]
    rest = [data[o : o + s] for o, s, k in top if k not in ("ftyp", "moov")]
    return b"".join(head + [bytes(moov)] + rest)


def _write_video(path: Path, count: int = 20, width: int = 64, height: int = 48) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (width, height))
    assert writer.isOpened()
    for i in range(count):
        frame = np.full((height, width, 3), 40, np.uint8)
        frame[:10, :20] = 255  # top-left marker shows the orientation
        x = 2 * i % (width - 12)
        frame[28:40, x : x + 12] = (0, 0, 255)  # moving: frames are not duplicates
        writer.write(frame)
    writer.release()


def test_rotate_frame_and_normalise_rotation():
    image = np.arange(6).reshape(2, 3)
    assert rotate_frame(image, 0) is image
    np.testing.assert_array_equal(rotate_frame(image, 90), np.rot90(image, -1))
    np.testing.assert_array_equal(rotate_frame(image, 180), np.rot90(image, 2))
    np.testing.assert_array_equal(rotate_frame(image, 270), np.rot90(image, 1))
    assert [normalise_rotation(a) for a in (-90, 450, 89.6, float("nan"))] == [270, 90, 90, 0]


def test_video_rotation_metadata_is_applied_exactly_once(tmp_path):
    video = tmp_path / "portrait.mp4"
    _write_video(video)
    raw = _decode_all(video)
    _set_mp4_rotation(video, 90)
    info = probe_video(video, "rot")
    assert (info.rotation_deg, info.coded_width, info.coded_height, info.width, info.height) == (
        90,
        64,
        48,
        48,
        64,
    )
    ours = [f.srgb for f in VideoSource(video, "rot").frames()]
    opencv_auto = _decode_all(video)  # OpenCV 4.12 rotates by itself by default
    assert len(ours) == len(raw) == 20
    for mine, auto, unrotated in zip(ours, opencv_auto, raw):
        assert mine.shape == (64, 48, 3)
        np.testing.assert_array_equal(mine, auto)
        np.testing.assert_array_equal(mine, np.rot90(unrotated, -1))
    assert ours[0][:20, -10:].mean() > 200  # the top-left marker is now top-right

    out = tmp_path / "out"
    record = _run_ingest("video", video, out, 5, 2, subject="rot")
    assert (record["width"], record["height"], record["rotation_deg"]) == (48, 64, 90)
    assert record["codec"] and record["fps"] == pytest.approx(30.0)
    first = int(_table(out).query("selected")["index"].iloc[0])
    np.testing.assert_array_equal(read_png(out / "frames" / "00000.png"), ours[first])


# ----------------------------------------------------------------------------- stills folders

TIFF_SHORT, TIFF_LONG, TIFF_RATIONAL, TIFF_SRATIONAL, TIFF_BYTE, TIFF_ASCII = 3, 4, 5, 10, 1, 2
XYZ_TO_LINEAR_SRGB = (3.2406, -1.5372, -0.4986, -0.9689, 1.8758, 0.0415, 0.0557, -0.2040, 1.0570)
AS_SHOT_NEUTRAL = (0.5, 1.0, 0.8)


def _rationals(values, signed: bool) -> bytes:
    fractions = [Fraction(v).limit_denominator(10000) for v in values]
    return b"".join(struct.pack("<ii" if signed else "<II", f.numerator, f.denominator) for f in fractions)


def _write_dng(path: Path, cfa: np.ndarray) -> None:
    """A minimal uncompressed RGGB CFA DNG 1.4 (little-endian TIFF). ColorMatrix1 is
    XYZ -> linear sRGB, so camera RGB is linear sRGB and LibRaw's output equals the white-
    balanced raw values."""
    height, width = cfa.shape
    pixels = cfa.astype("<u2").tobytes()
    ascii_ = lambda s: s.encode() + b"\0"  # noqa: E731
    tags = [
        (254, TIFF_LONG, 1, struct.pack("<I", 0)),
        (256, TIFF_LONG, 1, struct.pack("<I", width)),
        (257, TIFF_LONG, 1, struct.pack("<I", height)),
        (258, TIFF_SHORT, 1, struct.pack("<H", 16)),
        (259, TIFF_SHORT, 1, struct.pack("<H", 1)),
        (262, TIFF_SHORT, 1, struct.pack("<H", 32803)),  # CFA
        (271, TIFF_ASCII, 9, ascii_("Uravatar")),
        (272, TIFF_ASCII, 8, ascii_("TestCam")),
        (273, TIFF_LONG, 1, None),  # strip offset, filled in below
        (274, TIFF_SHORT, 1, struct.pack("<H", 1)),
        (277, TIFF_SHORT, 1, struct.pack("<H", 1)),
        (278, TIFF_LONG, 1, struct.pack("<I", height)),
        (279, TIFF_LONG, 1, struct.pack("<I", len(pixels))),
        (284, TIFF_SHORT, 1, struct.pack("<H", 1)),
        (33421, TIFF_SHORT, 2, struct.pack("<HH", 2, 2)),
        (33422, TIFF_BYTE, 4, bytes([0, 1, 1, 2])),  # RGGB
        (50706, TIFF_BYTE, 4, bytes([1, 4, 0, 0])),
        (50707, TIFF_BYTE, 4, bytes([1, 1, 0, 0])),
        (50708, TIFF_ASCII, 17, ascii_("Uravatar TestCam")),
        (50714, TIFF_SHORT, 1, struct.pack("<H", 0)),
        (50717, TIFF_LONG, 1, struct.pack("<I", 65535)),
        (50721, TIFF_SRATIONAL, 9, _rationals(XYZ_TO_LINEAR_SRGB, True)),
        (50728, TIFF_RATIONAL, 3, _rationals(AS_SHOT_NEUTRAL, False)),
        (50778, TIFF_SHORT, 1, struct.pack("<H", 21)),  # D65
    ]
    ifd_offset = 8
    cursor = ifd_offset + 2 + 12 * len(tags) + 4
    blobs, fields = [], []
    for tag, kind, count, value in tags:
        if value is not None and len(value) > 4:
            fields.append(struct.pack("<I", cursor))
            blobs.append(value + b"\0" * (len(value) % 2))
            cursor += len(blobs[-1])
        else:
            fields.append(value)
    fields = [struct.pack("<I", cursor) if f is None else f.ljust(4, b"\0") for f in fields]
    entries = b"".join(struct.pack("<HHI", t, k, c) + f for (t, k, c, _), f in zip(tags, fields))
    header = (
        b"II*\0"
        + struct.pack("<I", ifd_offset)
        + struct.pack("<H", len(tags))
        + entries
        + struct.pack("<I", 0)
    )
    path.write_bytes(header + b"".join(blobs) + pixels)


def _block_scene(rng: np.random.Generator, height: int, width: int, block: int) -> np.ndarray:
    levels = rng.uniform(0.05, 0.6, (height // block, width // block))
    return np.kron(levels, np.ones((block, block)))


def _mosaic(scene: np.ndarray) -> np.ndarray:
    """Grey scene -> RGGB raw as the camera records it under the as-shot illuminant."""
    gains = np.empty_like(scene)
    gains[0::2, 0::2], gains[0::2, 1::2] = AS_SHOT_NEUTRAL[0], AS_SHOT_NEUTRAL[1]
    gains[1::2, 0::2], gains[1::2, 1::2] = AS_SHOT_NEUTRAL[1], AS_SHOT_NEUTRAL[2]
    return np.round(scene * gains * 65535)


def test_dng_stills_ingest_as_linear(tmp_path):
    rng = np.random.default_rng(7)
    folder, block = tmp_path / "dng", 8
    folder.mkdir()
    scenes = [_block_scene(rng, 48, 64, block) for _ in range(4)]
    for i, scene in enumerate(scenes):
        _write_dng(folder / f"IMG_{i:04d}.DNG", _mosaic(scene))
    with rawpy.imread(str(folder / "IMG_0000.DNG")) as raw:
        assert raw.raw_image.shape == (48, 64) and raw.camera_whitebalance[:3] == pytest.approx(
            [2.0, 1.0, 1.25]
        )
    out = tmp_path / "out"
    record = _run_ingest("dng", folder, out, 4, 3, "--fps", "2", subject="dng")
    assert (record["width"], record["height"], record["source_frame_count"]) == (64, 48, 4)
    table = _table(out)
    np.testing.assert_allclose(table["timestamp_s"], [0.0, 0.5, 1.0, 1.5])
    centres = (slice(block // 2 - 1, None, block), slice(block // 2 - 1, None, block))
    for k, index in enumerate(table.query("selected")["index"]):
        linear = read_exr(out / "linear" / f"{k:05d}.exr")
        expected = scenes[index][centres]
        for channel in range(3):  # white-balanced, linear (gamma 1), grey stays grey
            np.testing.assert_allclose(linear[centres][..., channel], expected, rtol=0.02, atol=2e-3)
        srgb = read_png(out / "frames" / f"{k:05d}.png")
        assert np.abs(srgb.astype(int) - linear_to_srgb_uint8(linear).astype(int)).max() <= 1


def test_exr_stills_ingest_unchanged(tmp_path):
    rng = np.random.default_rng(8)
    folder = tmp_path / "exr"
    frames = [
        np.repeat(_block_scene(rng, 32, 48, 4)[:, :, None] * 3.0, 3, axis=2).astype(np.float32)
        for _ in range(5)
    ]
    for i, image in enumerate(frames):
        write_exr(folder / f"f{i:03d}.exr", image)
    out = tmp_path / "out"
    record = _run_ingest("exr", folder, out, 5, 3, subject="exr")
    assert record["source_frame_count"] == 5 and record["fps"] is None
    table = _table(out)
    assert table["timestamp_s"].isna().all()  # no clock for stills without --fps
    for k, index in enumerate(table.query("selected")["index"]):
        source = read_exr(folder / f"f{index:03d}.exr")
        np.testing.assert_array_equal(
            read_exr(out / "linear" / f"{k:05d}.exr"), source
        )  # HDR values > 1 kept
        np.testing.assert_array_equal(read_png(out / "frames" / f"{k:05d}.png"), linear_to_srgb_uint8(source))


def test_png_and_jpeg_frames_ingest_in_name_order(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    frames = _orbit_sequence(6, seed=4)
    for i, image in enumerate(frames):
        name = folder / (f"frame_{i:02d}.png" if i % 2 else f"frame_{i:02d}.jpg")
        if i % 2:
            write_png(name, image)
        else:
            cv2.imwrite(str(name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    (folder / "notes.txt").write_text("not a frame")
    out = tmp_path / "out"
    record = _run_ingest("frames", folder, out, 6, 3, "--fps", "10", subject="stills")
    assert record["source_frame_count"] == 6 and record["codec"] == "jpg/png"
    table = _table(out)
    np.testing.assert_allclose(table["timestamp_s"], np.arange(6) / 10)
    for k, index in enumerate(table.query("selected")["index"]):
        name = folder / (f"frame_{index:02d}.png" if index % 2 else f"frame_{index:02d}.jpg")
        expected = cv2.cvtColor(cv2.imread(str(name)), cv2.COLOR_BGR2RGB)
        png = read_png(out / "frames" / f"{k:05d}.png")
        np.testing.assert_array_equal(png, expected)
        np.testing.assert_allclose(
            read_exr(out / "linear" / f"{k:05d}.exr"), srgb_uint8_to_linear(png), rtol=2e-3, atol=1e-4
        )


def test_unreadable_and_odd_sized_frames_are_skipped_with_a_reason(tmp_path):
    folder = tmp_path / "frames"
    for i, image in enumerate(_orbit_sequence(5, seed=6)):
        write_png(folder / f"{i:02d}.png", image)
    (folder / "02.png").write_bytes(b"\x89PNG broken")
    write_png(folder / "03.png", _orbit_sequence(1, height=30, width=40)[0])
    out = tmp_path / "out"
    record = _run_ingest("frames", folder, out, 5, 3, subject="stills")
    table = _table(out).set_index("index")
    assert table.loc[2, "reason"] == "unreadable" and table.loc[3, "reason"] == "size_mismatch"
    assert np.isnan(table.loc[2, "sharpness"]) and record["selected_count"] == 3
    assert table.query("selected").index.tolist() == [0, 1, 4]


# ----------------------------------------------------------------------------- bad input


def _zero_length(folder: Path) -> tuple[str, Path]:
    path = folder / "empty.mp4"
    path.write_bytes(b"")
    return "video", path


def _text_as_mp4(folder: Path) -> tuple[str, Path]:
    path = folder / "notes.mp4"
    path.write_text("this is not a video\n")
    return "video", path


def _cut_index(folder: Path) -> tuple[str, Path]:
    _write_video(folder / "whole.mp4")
    data = (folder / "whole.mp4").read_bytes()
    path = folder / "cut.mp4"
    path.write_bytes(data[: len(data) // 2])  # the moov index at the end is lost
    return "video", path


def _cut_media(folder: Path) -> tuple[str, Path]:
    _write_video(folder / "whole.mp4", count=30)
    data = _faststart((folder / "whole.mp4").read_bytes())
    path = folder / "cut_faststart.mp4"
    path.write_bytes(data[: int(len(data) * 0.7)])  # opens, but decodes short
    return "video", path


def _audio_only(folder: Path) -> tuple[str, Path]:
    path = folder / "voice.m4a"
    with wave.open(str(path), "wb") as sound:
        sound.setnchannels(1)
        sound.setsampwidth(2)
        sound.setframerate(8000)
        sound.writeframes(np.zeros(8000, "<i2").tobytes())
    return "video", path


def _two_frames(folder: Path) -> tuple[str, Path]:
    frames = folder / "two"
    for i, image in enumerate(_orbit_sequence(2)):
        write_png(frames / f"{i}.png", image)
    return "frames", frames


def _frozen(folder: Path) -> tuple[str, Path]:
    frames = folder / "frozen"
    still = _orbit_sequence(1)[0]
    for i in range(30):  # one picture, thirty times: a photo made into a clip
        write_png(frames / f"{i:02d}.png", still)
    return "frames", frames


@pytest.mark.parametrize(
    "make, cause",
    [
        (_zero_length, "empty"),
        (_text_as_mp4, "cannot open"),
        (_cut_index, "cannot open"),
        (_cut_media, "truncated"),
        (_audio_only, "cannot open"),
        (_two_frames, "only 2 usable frames"),
        (_frozen, "the picture barely changes"),
    ],
    ids=[
        "zero_length",
        "text_named_mp4",
        "truncated_index",
        "truncated_media",
        "audio_only",
        "two_frames",
        "frozen",
    ],
)
def test_bad_input_fails_cleanly(tmp_path, make, cause):
    kind, source = make(tmp_path)
    out = tmp_path / "results" / "subjects" / "bad" / "00_ingest"
    with pytest.raises(StageInputError) as caught:
        _run_ingest(kind, source, out, 8, 3, subject="bad")
    error = caught.value
    assert error.stage == "ingest" and error.subject == "bad" and error.fix
    message = str(error)
    assert "[ingest] subject 'bad'" in message and "Fix:" in message and cause in message
    assert not out.exists() and not (out.parent.exists() and any(out.parent.iterdir()))


def test_cli_exits_2_with_one_line(tmp_path):
    _, source = _text_as_mp4(tmp_path)
    out = tmp_path / "out"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "uravatar.steps.ingest",
            "--subject",
            "bad",
            "--source-kind",
            "video",
            "--source",
            str(source),
            "--max-frames",
            "8",
            "--min-frames",
            "3",
            "--working-pixels",
            "57600",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert result.returncode == 2
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "[ingest] subject 'bad'" in errors[0] and "Fix:" in errors[0]
    assert "Traceback" not in result.stderr and not out.exists()


def test_min_frames_above_max_frames_is_rejected(tmp_path):
    _, source = _two_frames(tmp_path)
    with pytest.raises(StageInputError, match="exceeds max_frames"):
        _run_ingest("frames", source, tmp_path / "out", 4, 6, subject="bad")


# ----------------------------------------------------------------------------- real data

REAL_VIDEO = REAL_DATA / "selfie_turns.mp4"


@pytest.mark.skipif(not REAL_VIDEO.is_file(), reason="real phone clip not present in ../shared/data/real")
def test_real_selfie_video_ingests(tmp_path, capsys):
    cap = 12
    out = tmp_path / "real"
    record = _run_ingest("video", REAL_VIDEO, out, cap, 6, subject="real")
    table = _table(out)
    chosen = table.query("selected")
    assert record["selected_count"] == len(chosen) and 6 <= len(chosen) <= cap
    assert (
        record["source_frame_count"] == len(table)
        and record["source_frame_count"] >= record["container_frame_count"] - 2
    )
    duration = float(table["timestamp_s"].max())
    assert (
        chosen["timestamp_s"].min() <= duration / cap
        and chosen["timestamp_s"].max() >= duration * (cap - 1) / cap
    )
    assert record["width"] > 0 and record["height"] > 0 and record["codec"]
    with capsys.disabled():
        print(
            f"\nreal clip: codec {record['codec']}, {record['fps']:.3f} fps, {record['width']}x{record['height']}, rotation {record['rotation_deg']}, {record['source_frame_count']} frames decoded ({record['container_frame_count']} in container), selected {len(chosen)} spanning {chosen['timestamp_s'].min():.2f}-{chosen['timestamp_s'].max():.2f} s of {duration:.2f} s, reasons {record['reasons']}"
        )
