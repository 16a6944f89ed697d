"""Tests of the Goliath phone head capture reader on small captures written here in that layout
(../shared/GOLIATH.md, "Phone head capture")."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from uravatar.capture import goliath_phone as gp
from uravatar.capture import landmark_layouts as layouts
from uravatar.capture.goliath_phone.archive import frame_number
from uravatar.capture.goliath_phone.assumptions import GOLIATH_PHONE, GoliathPhoneAssumptions
from uravatar.capture.goliath_phone.calib import parse_calib
from uravatar.capture.goliath_phone.keypoints import keypoints_to_bundle, parse_keypoints
from uravatar.capture.goliath_phone.masks import classify_segmentation
from uravatar.io.arrays import load_npz
from uravatar.io.errors import StageInputError
from uravatar.io.images import read_png
from uravatar.io.manifest import read_manifest
from uravatar.steps import import_goliath_phone as import_step

WIDTH, HEIGHT = 32, 40
# segment → (zip entry frame numbers, keypoint entry names, calib.txt)
NEUTRAL_IDS = (10, 11, 12, 13)
EXPRESSION_IDS = (5, 6, 7)
NEUTRAL_CALIB = "# iPhone intrinsics\nfx: 30.5\nfy: 31.0\ncx: 15.5\ncy: 19.5\nwidth: 32\nheight: 40\n"
# a K matrix for the 2× native sensor, with its image size
EXPRESSION_CALIB = "64 80\n61.0 0.0 31.5\n0.0 62.0 39.5\n0.0 0.0 1.0\n"


def _png(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image)
    assert ok
    return data.tobytes()


def _frame(value: int) -> np.ndarray:
    """A frame whose colour encodes its position in the output (RGB = value, 255 − value, 3)."""
    rgb = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = value, 255 - value, 3
    return rgb


def _mask(seed: int) -> np.ndarray:
    """Grey mask with 0, 100 (background: ≤ 0.5·255) and 200 (foreground)."""
    return np.random.default_rng(seed).choice(np.array([0, 100, 200], np.uint8), (HEIGHT // 2, WIDTH // 2))


def _visualization(seed: int) -> np.ndarray:
    """A colour overlay as a segmentation tool draws one: a busy colour picture tinted where the
    mask is foreground (BGR uint8, the masks' size)."""
    rng = np.random.default_rng(100 + seed)
    picture = rng.integers(0, 256, (HEIGHT // 2, WIDTH // 2, 3)).astype(np.float32)
    tint = (_mask(seed) > 127)[..., None] * np.array([0, 0, 255], np.float32)
    return (0.5 * picture + 0.5 * tint).astype(np.uint8)


def _face70(seed: int = 0, swap_irises: bool = False) -> np.ndarray:
    """A plausible upright frontal face in uravatar-70 (iBUG-68, then the subject's left and
    right iris centres), in pixels of a WIDTH×HEIGHT frame, confidence 1: [70, 3] float32."""
    cx, cy, w, h = WIDTH / 2, HEIGHT / 2, WIDTH, HEIGHT
    t = np.pi - np.arange(17) * np.pi / 16  # image left → chin → image right
    jaw = np.stack([cx + 0.42 * w * np.cos(t), cy - 0.05 * h + 0.42 * h * np.sin(t)], 1)
    brows = np.stack([cx + np.linspace(-0.3, 0.3, 10) * w, np.full(10, cy - 0.28 * h)], 1)
    bridge = np.stack([np.full(4, cx), cy - 0.2 * h + np.arange(4) * 0.07 * h], 1)  # 30 = tip
    nostrils = np.stack([cx + np.linspace(-0.08, 0.08, 5) * w, np.full(5, cy + 0.04 * h)], 1)

    def ring(x: float, y: float, rx: float, ry: float, n: int) -> np.ndarray:
        a = np.pi - np.arange(n) * 2 * np.pi / n
        return np.stack([x + rx * np.cos(a), y - ry * np.sin(a)], 1)

    right_eye = ring(cx - 0.2 * w, cy - 0.15 * h, 0.08 * w, 0.025 * h, 6)
    left_eye = ring(cx + 0.2 * w, cy - 0.15 * h, 0.08 * w, 0.025 * h, 6)
    mouth = np.concatenate(
        [ring(cx, cy + 0.2 * h, 0.14 * w, 0.05 * h, 12), ring(cx, cy + 0.2 * h, 0.08 * w, 0.02 * h, 8)]
    )
    irises = [left_eye.mean(0), right_eye.mean(0)]
    if swap_irises:
        irises = irises[::-1]
    xy = np.concatenate([jaw, brows, bridge, nostrils, right_eye, left_eye, mouth, np.stack(irises)])
    xy += np.random.default_rng(seed).normal(0, 0.05, xy.shape)
    return np.concatenate([xy, np.ones((70, 1))], 1).astype(np.float32)


def _keypoints(seed: int, count: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    kp = np.stack(
        [rng.uniform(0, WIDTH, count), rng.uniform(0, HEIGHT, count), rng.uniform(0, 1, count)], axis=1
    )
    kp[0, 2] = 0.05  # below the validity threshold
    return kp.astype(np.float32)


def _write_zip(path: Path, entries: dict[str, bytes]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in entries.items():
            archive.writestr(name, data)


def _write_segment(
    folder: Path,
    ids: tuple[int, ...],
    first_output: int,
    kp_names: list[str],
    count: int,
    calib: str | None,
    masks: bool = True,
    visualizations: tuple[str, ...] = (),
    mask_name: str = "segmentations_fgbg/{i:06d}.png",
    face: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """One segment folder. `visualizations`: name templates ({i} = frame number) of colour
    overlay PNGs written into segmentations_fgbg.zip beside the masks (interleaved with them);
    `mask_name`: the masks' name template; `face`: plausible iBUG+iris faces as keypoints
    (count must be 70)."""
    frames = {
        f"rgb/{i:06d}.png": _png(cv2.cvtColor(_frame(10 * (first_output + n)), cv2.COLOR_RGB2BGR))
        for n, i in enumerate(ids)
    }
    # stored out of order: the reader must sort by frame number
    _write_zip(folder / "rgb.zip", dict(reversed(list(frames.items()))))
    if face:
        kps = np.stack([_face70(first_output + n) for n in range(len(ids))])
    else:
        kps = np.stack([_keypoints(first_output + n, count) for n in range(len(ids))])
    _write_zip(folder / "keypoints_2d.zip", {name: kps[n].tobytes() for n, name in enumerate(kp_names)})
    mask_values = np.stack([_mask(first_output + n) for n in range(len(ids))])
    if masks:
        entries = {}
        for n, i in enumerate(ids):
            entries[mask_name.format(i=i, n=n)] = _png(mask_values[n])
            entries.update(
                {
                    template.format(i=i, n=n): _png(_visualization(first_output + n))
                    for template in visualizations
                }
            )
        _write_zip(folder / "segmentations_fgbg.zip", entries)
    if calib is not None:
        (folder / "calib.txt").write_text(calib)
    return kps, mask_values


def _write_capture(root: Path, count: int = 68, **segment) -> tuple[Path, np.ndarray, np.ndarray]:
    """A two-segment capture; `segment` options go to both _write_segment calls."""
    heads = root / "m--20230306--0000--ABC123--pilot--ProjectGoliath--iPhone" / "Heads"
    kp_n, masks_n = _write_segment(
        heads / "NeutralScan",
        NEUTRAL_IDS,
        0,
        [f"keypoints_2d/{i:06d}.bin" for i in NEUTRAL_IDS],
        count,
        NEUTRAL_CALIB,
        **segment,
    )
    # keypoint entries numbered from 0: matched to the frames by order
    kp_e, masks_e = _write_segment(
        heads / "Expression",
        EXPRESSION_IDS,
        len(NEUTRAL_IDS),
        [f"{n}.bin" for n in range(len(EXPRESSION_IDS))],
        count,
        EXPRESSION_CALIB,
        **segment,
    )
    (heads / "Speech").mkdir()  # present but not asked for
    (heads / "frame_list.txt").write_text("0\n1\n")
    return heads, np.concatenate([kp_n, kp_e]), np.concatenate([masks_n, masks_e])


def test_import_writes_a_capture_bundle(tmp_path):
    heads, keypoints, masks = _write_capture(tmp_path)
    out = tmp_path / "bundle"
    import_step.main(
        [
            "--heads",
            str(heads),
            "--subject",
            "ABC",
            "--out",
            str(out),
            "--segments",
            "NeutralScan,Expression,NeutralScanGaze",
        ]
    )

    capture = json.loads((out / "capture.json").read_text())
    assert capture["format"] == "uravatar-capture" and capture["version"] == 1
    assert (
        capture["kind"] == "phone_frames"
        and capture["source"] == "goliath_phone"
        and capture["subject"] == "ABC"
    )
    assert capture["frames"] == "frames" and capture["frame_count"] == 7
    assert (capture["width"], capture["height"]) == (WIDTH, HEIGHT)
    assert capture["fps"] == GOLIATH_PHONE.default_fps
    assert capture["goliath"]["fps"]["source"] == "default"  # no rgb.mov, no frame times: said so
    assert any("30 fps assumed" in w for w in capture["goliath"]["warnings"])
    assert capture["segments"] == [
        {"name": "NeutralScan", "start": 0, "end": 3},
        {"name": "Expression", "start": 4, "end": 6},
    ]
    assert any("NeutralScanGaze: skipped" in n for n in capture["goliath"]["notes"])
    assert capture["goliath"]["assumptions"]["keypoint_min_confidence"] == 0.1

    # frames in segment order, each segment sorted by frame number
    names = sorted(p.name for p in (out / "frames").iterdir())
    assert names == [f"{i:06d}.png" for i in range(7)]
    for i, name in enumerate(names):
        np.testing.assert_array_equal(read_png(out / "frames" / name), _frame(10 * i))

    # keypoints: iBUG-68 mapped to uravatar-70; invalid points get confidence 0
    assert capture["landmarks"] == {
        "file": "landmarks.npz",
        "provided": True,
        "exact": False,
        "layout": "uravatar-70",
        "count": 70,
        "source_layout": "ibug-68",
        "source_count": 68,
        "usable": True,
        "coordinates": "pixels",
    }
    lm = load_npz(out / "landmarks.npz")
    assert lm["points"].shape == (7, 70, 2) and lm["points"].dtype == np.float32
    np.testing.assert_array_equal(lm["points"][:, :68], keypoints[..., :2])
    expected_conf = np.where(keypoints[..., 2] > 0.1, keypoints[..., 2], 0)
    np.testing.assert_array_equal(lm["confidence"][:, :68], expected_conf)
    assert (lm["confidence"][:, 0] == 0).all() and (lm["confidence"][:, 68:] == 0).all()

    # masks: resized to the frames, foreground where value/255 > 0.5
    assert capture["masks"] == {"file": "masks.npz", "provided": True, "exact": False}
    assert capture["goliath"]["segmentations"]["NeutralScan"] == {
        "masks": 4,
        "visualizations": 0,
        "unclear": 0,
        "frames": 4,
        "paired_by": "frame number",
    }
    got = load_npz(out / "masks.npz")["masks"]
    assert got.shape == (7, HEIGHT, WIDTH) and got.dtype == np.uint8
    big = np.stack([cv2.resize(m, (WIDTH, HEIGHT), interpolation=cv2.INTER_NEAREST) for m in masks])
    np.testing.assert_array_equal(got, np.where(big == 200, 255, 0))

    # intrinsics: NeutralScan's key-value calib as is; Expression's K for 64×80 halved
    intr = capture["provided_intrinsics"]
    assert (intr["fx"], intr["fy"], intr["cx"], intr["cy"]) == (30.5, 31.0, 15.5, 19.5)
    assert intr["parsed_as"] == "key_value" and not intr["scaled"] and intr["plausible"]
    expr = intr["segments"]["Expression"]
    assert expr["parsed_as"] == "matrix" and expr["scaled"] and expr["calib_size"] == [64, 80]
    assert expr["fx"] == pytest.approx(30.5) and expr["cx"] == pytest.approx(15.5)

    table = pd.read_csv(out / "source_frames.csv")
    assert table["segment"].tolist() == ["NeutralScan"] * 4 + ["Expression"] * 3
    assert table["entry"].tolist()[:2] == ["rgb/000010.png", "rgb/000011.png"]
    manifest = read_manifest(out)
    assert manifest["stage"] == "import_goliath_phone" and manifest["figures"]["frames"] == 7


def test_video_frames_unknown_keypoints_and_missing_masks(tmp_path):
    heads = tmp_path / "Heads"
    folder = heads / "NeutralScan"
    folder.mkdir(parents=True)
    writer = cv2.VideoWriter(str(folder / "rgb.mov"), cv2.VideoWriter_fourcc(*"mp4v"), 24.0, (WIDTH, HEIGHT))
    assert writer.isOpened()
    for n in range(5):
        writer.write(cv2.cvtColor(_frame(40 * n), cv2.COLOR_RGB2BGR))
    writer.release()
    kps = np.stack([_keypoints(n, 5) for n in range(5)])
    _write_zip(folder / "keypoints_2d.zip", {f"{n:06d}.bin": kps[n].tobytes() for n in range(5)})
    (folder / "calib.txt").write_text("some header we cannot read\n")

    capture = gp.import_goliath_phone(heads.parent, tmp_path / "bundle", "s", segments=("NeutralScan",))
    assert capture["frame_count"] == 5 and capture["fps"] == pytest.approx(24.0)
    assert capture["goliath"]["frames_from"] == {"NeutralScan": "rgb.mov"}
    assert capture["landmarks"]["layout"] == "goliath-unknown" and capture["landmarks"]["usable"] is False
    assert capture["landmarks"]["count"] == 5
    np.testing.assert_array_equal(load_npz(tmp_path / "bundle" / "landmarks.npz")["points"], kps[..., :2])
    assert "masks" not in capture and not (tmp_path / "bundle" / "masks.npz").exists()
    assert "provided_intrinsics" not in capture
    notes = " ".join(capture["goliath"]["notes"])
    assert "no segmentations_fgbg.zip" in notes and "calib.txt not parseable" in notes
    frame = read_png(tmp_path / "bundle" / "frames" / "000003.png")
    assert abs(int(frame[..., 0].mean()) - 120) < 12  # lossy video, right frame


def test_keypoint_formats_and_normalised_coordinates():
    triples = np.array([[0.25, 0.5, 0.9], [0.75, 0.1, 0.2]], np.float32)
    assert parse_keypoints(triples.tobytes(), "a.bin").tolist() == triples.tolist()
    buffer = io.BytesIO()
    np.save(buffer, triples[:, :2])
    np.testing.assert_array_equal(parse_keypoints(buffer.getvalue(), "a.npy")[:, 2], [1, 1])
    text = "0.25, 0.5, 0.9\n0.75, 0.1, 0.2\n"
    np.testing.assert_allclose(parse_keypoints(text.encode(), "a.txt"), triples)
    as_json = json.dumps({"keypoints": triples.tolist()}).encode()
    np.testing.assert_allclose(parse_keypoints(as_json, "a.json"), triples)
    with pytest.raises(ValueError):
        parse_keypoints(np.zeros(4, np.float32).tobytes(), "a.bin")
    points, conf, entry = keypoints_to_bundle(triples[None], 100, 200)
    assert entry["coordinates"] == "normalised"
    np.testing.assert_allclose(points[0], [[25, 100], [75, 20]])


def test_478_keypoints_map_like_mediapipe():
    kp = np.concatenate([np.random.default_rng(0).uniform(10, 90, (1, 478, 2)), np.ones((1, 478, 1))], axis=2)
    points, conf, entry = keypoints_to_bundle(kp.astype(np.float32), 100, 100)
    assert entry["source_layout"] == "mediapipe-478" and points.shape == (1, 70, 2)
    np.testing.assert_allclose(points, layouts.mediapipe_to_uravatar70(kp[..., :2].astype(np.float32)))


@pytest.mark.parametrize(
    ("text", "parsed_as", "expected"),
    [
        ("fx=100 fy=110 cx=50 cy=60", "key_value", (100, 110, 50, 60)),
        ("1 PINHOLE 200 240 100 110 49.5 59.5", "colmap", (50, 55, 24.5, 29.5)),
        ("100 110 50 60\n100 120\n", "four_numbers", (100, 110, 50, 60)),
    ],
)
def test_calib_formats(text, parsed_as, expected):
    out = parse_calib(text, 100, 120)
    assert out["parsed_as"] == parsed_as
    assert (out["fx"], out["fy"], out["cx"], out["cy"]) == pytest.approx(expected)
    assert parse_calib("no numbers here", 100, 120) is None


def test_unusable_input_is_a_stage_input_error(tmp_path):
    with pytest.raises(StageInputError, match="does not exist"):
        gp.import_goliath_phone(tmp_path / "missing", tmp_path / "out", "s")
    (tmp_path / "Heads" / "Speech").mkdir(parents=True)
    with pytest.raises(StageInputError, match="none of the segments") as error:
        gp.import_goliath_phone(tmp_path / "Heads", tmp_path / "out", "s")
    assert error.value.stage == "import_goliath_phone" and "Speech" in error.value.problem
    _write_zip(tmp_path / "Heads" / "NeutralScan" / "rgb.zip", {"rgb/000000.png": b"not a png"})
    with pytest.raises(StageInputError, match="cannot read the frames"):
        gp.import_goliath_phone(tmp_path / "Heads", tmp_path / "out", "s")
    assert not (tmp_path / "out").exists()


def test_frame_number():
    assert frame_number("rgb/000123.png") == 123
    assert frame_number("cam401645/frame_7_v2.png") == 2
    assert frame_number("rgb/first.png") is None


def test_unreadable_keypoints_are_left_out_with_a_note(tmp_path):
    heads, _, _ = _write_capture(tmp_path)
    _write_zip(
        heads / "Expression" / "keypoints_2d.zip",
        {f"{n}.bin": np.zeros(4, np.float32).tobytes() for n in range(3)},
    )
    capture = gp.import_goliath_phone(heads, tmp_path / "bundle", "s")
    assert "landmarks" not in capture and "masks" in capture
    assert any("keypoints_2d.zip unreadable" in n for n in capture["goliath"]["notes"])


# ----------------------------------------------------------------------------- checked guesses
def _write_video(path: Path, frames: int, fps: float) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (WIDTH, HEIGHT))
    assert writer.isOpened()
    for n in range(frames):
        writer.write(cv2.cvtColor(_frame(20 * n % 256), cv2.COLOR_RGB2BGR))
    writer.release()


def test_visualization_pngs_beside_masks_are_skipped(tmp_path, caplog):
    # the datasheet: segmentations_fgbg.zip holds segmentations *and visualizations*; here one
    # colour overlay per frame named so, and one whose name says nothing (told by content)
    heads, _, masks = _write_capture(
        tmp_path,
        visualizations=(
            "segmentations_fgbg/visualization/{i:06d}.png",
            "segmentations_fgbg/{i:06d}_color.png",
        ),
    )
    with caplog.at_level("WARNING", logger="uravatar.capture.goliath_phone"):
        capture = gp.import_goliath_phone(heads, tmp_path / "bundle", "ABC")
    got = load_npz(tmp_path / "bundle" / "masks.npz")["masks"]
    big = np.stack([cv2.resize(m, (WIDTH, HEIGHT), interpolation=cv2.INTER_NEAREST) for m in masks])
    np.testing.assert_array_equal(got, np.where(big == 200, 255, 0))
    assert capture["goliath"]["segmentations"]["NeutralScan"] == {
        "masks": 4,
        "visualizations": 8,
        "unclear": 0,
        "frames": 4,
        "paired_by": "frame number",
    }
    warned = [w for w in capture["goliath"]["warnings"] if "visualization PNGs" in w]
    assert len(warned) == 2 and "subject 'ABC'" in warned[0]
    assert (
        "skipped 8 visualization PNGs of segmentations_fgbg.zip (4 by name, 4 by content (colour overlays)"
        in warned[0]
    )
    assert "skipped 6 visualization PNGs" in warned[1]
    assert sum("visualization PNGs" in r.getMessage() for r in caplog.records) == 2


def test_masks_pair_by_frame_number_not_by_order(tmp_path):
    # masks numbered 0.. for frames numbered 10..: the counts line up, the numbers do not
    heads, _, _ = _write_capture(tmp_path, mask_name="segmentations_fgbg/{n:06d}.png")
    capture = gp.import_goliath_phone(heads, tmp_path / "bundle", "s")
    assert "masks" not in capture and not (tmp_path / "bundle" / "masks.npz").exists()
    warning = next(w for w in capture["goliath"]["warnings"] if "cannot pair" in w)
    assert (
        "segment NeutralScan" in warning
        and "4 masks (numbered 0..3), 0 visualizations, for 4 frames of rgb.zip (numbered 10..13)" in warning
    )
    assert "Fix: name each mask by its frame's number" in warning

    # half masks, half visualizations: 4 PNGs for 4 frames, which an order pairing would take
    folder = tmp_path / "half" / "NeutralScan"
    _write_segment(folder, NEUTRAL_IDS, 0, [f"{i:06d}.bin" for i in NEUTRAL_IDS], 68, None, masks=False)
    _write_zip(
        folder / "segmentations_fgbg.zip",
        {
            "fgbg/000010.png": _png(_mask(0)),
            "fgbg/000011.png": _png(_mask(1)),
            "fgbg/000012.png": _png(_visualization(2)),
            "fgbg/000013.png": _png(_visualization(3)),
        },
    )
    capture = gp.import_goliath_phone(tmp_path / "half", tmp_path / "bundle2", "s", segments=("NeutralScan",))
    assert "masks" not in capture
    warning = next(w for w in capture["goliath"]["warnings"] if "cannot pair" in w)
    assert (
        "2 masks (numbered 10..11), 2 visualizations, for 4 frames" in warning
        and "2 frames have no mask of their number (rgb/000012.png, rgb/000013.png)" in warning
    )


def test_classify_segmentation():
    rng = np.random.default_rng(0)
    binary = np.where(rng.uniform(size=(50, 60)) > 0.5, 255, 0).astype(np.uint8)
    soft = cv2.GaussianBlur(np.pad(np.full((30, 40), 255, np.uint8), 10), (5, 5), 0)  # anti-aliased edge
    assert classify_segmentation(binary)[0] == "mask"
    assert classify_segmentation(cv2.merge([soft, soft, soft]))[0] == "mask"  # RGB, equal channels
    assert classify_segmentation((binary.astype(np.uint16) * 257))[0] == "mask"
    assert classify_segmentation(_visualization(0))[0] == "visualization"
    photo = rng.integers(0, 256, (50, 60), dtype=np.uint8)
    assert classify_segmentation(photo)[0] == "unclear"  # grey, many levels, not near-binary
    coded = np.zeros((50, 60, 3), np.uint8)
    coded[binary > 0] = (0, 0, 255)
    kind, why = classify_segmentation(coded)
    assert kind == "unclear" and "colour-coded mask" in why


RGB_DEPTH_MATRIX = "rgb 64 80\ndepth 16 20\n{fx} 0.0 {cx}\n0.0 {fy} {cy}\n0.0 0.0 1.0\n"


@pytest.mark.parametrize(
    ("text", "calib_size"),
    [
        # K for the RGB size (64×80, frames 2× smaller), the depth size listed beside it
        (RGB_DEPTH_MATRIX.format(fx=61.0, fy=62.0, cx=31.5, cy=39.5), [64, 80]),
        # K for the depth size (16×20, frames 2× larger), as width/height keys
        (
            "rgb_width: 64\nrgb_height: 80\ndepth_width: 16\ndepth_height: 20\nfx: 15.25\nfy: 15.5\ncx: 7.5\ncy: 9.5\n",
            [16, 20],
        ),
        # sizes as W x H
        ("color resolution 64x80\ndepth resolution 16x20\n61.0 62.0 31.5 39.5\n", [64, 80]),
    ],
)
def test_calib_with_rgb_and_depth_sizes_is_scaled_to_the_rgb_frames(text, calib_size):
    out = parse_calib(text, WIDTH, HEIGHT)
    assert out["calib_size"] == calib_size and out["scaled"] and out["plausible"] and out["problem"] is None
    assert sorted((s["width"], s["height"]) for s in out["calib_sizes"]) == [(16, 20), (64, 80)]
    assert (out["fx"], out["fy"], out["cx"], out["cy"]) == pytest.approx((30.5, 31.0, 15.5, 19.5))
    assert "principal point" in out["calib_size_from"]


def test_calib_with_sizes_the_intrinsics_fit_none_or_both_of_is_implausible(tmp_path):
    both = parse_calib("rgb 64 80\ndepth 60 76\n61 62 31 39\n", WIDTH, HEIGHT)
    assert not both["plausible"] and not both["scaled"] and both["calib_size"] is None
    assert (
        "lists 2 image sizes (64x80 (rgb), 60x76 (depth))" in both["problem"]
        and "near the centre of 2 of them" in both["problem"]
    )
    neither = parse_calib("rgb 64 80\ndepth 16 20\n61 62 5 5\n", WIDTH, HEIGHT)
    assert not neither["plausible"] and "near the centre of none of them" in neither["problem"]

    heads, _, _ = _write_capture(tmp_path)
    (heads / "Expression" / "calib.txt").write_text(
        RGB_DEPTH_MATRIX.format(fx=61.0, fy=62.0, cx=31.5, cy=39.5)
    )
    (heads / "NeutralScan" / "calib.txt").write_text("rgb 64 80\ndepth 60 76\n61 62 31 39\n")
    capture = gp.import_goliath_phone(heads, tmp_path / "bundle", "s")
    intr = capture["provided_intrinsics"]
    assert not intr["plausible"]  # NeutralScan's, first: not used downstream
    assert (
        intr["segments"]["Expression"]["fx"] == pytest.approx(30.5)
        and intr["segments"]["Expression"]["plausible"]
    )
    assert any(
        "segment NeutralScan: calib.txt lists 2 image sizes" in w for w in capture["goliath"]["warnings"]
    )
    assert any(
        "Expression: calib.txt intrinsics taken as for principal point" in n
        for n in capture["goliath"]["notes"]
    )


def test_unknown_keypoint_suffix_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"suffix \.kp is not a keypoint format we read \(\.bin, \.npy"):
        parse_keypoints(np.zeros(6, np.float32).tobytes(), "000010.kp")
    heads, keypoints, _ = _write_capture(tmp_path)
    kp_zip = heads / "Expression" / "keypoints_2d.zip"
    _write_zip(kp_zip, {f"kp/{i:06d}.kp": keypoints[4 + n].tobytes() for n, i in enumerate(EXPRESSION_IDS)})
    with pytest.raises(StageInputError) as error:
        gp.import_goliath_phone(heads, tmp_path / "bundle", "s")
    assert error.value.subject == "s"
    assert (
        "3 entries with suffixes we do not read (.kp: kp/000005.kp, kp/000006.kp, kp/000007.kp)"
        in error.value.problem
    )
    assert "we read .bin, .npy, .txt, .csv, .json" in error.value.problem
    assert "keypoint_raw_suffixes" in error.value.fix
    assert not (tmp_path / "bundle").exists()

    # the suffix made known: read as raw float32 triples
    raw_kp = GoliathPhoneAssumptions(keypoint_raw_suffixes=(".bin", ".kp"))
    capture = gp.import_goliath_phone(heads, tmp_path / "bundle", "s", assumptions=raw_kp)
    np.testing.assert_array_equal(
        load_npz(tmp_path / "bundle" / "landmarks.npz")["points"][:, :68], keypoints[..., :2]
    )

    # unknown entries beside readable ones that cover every frame: skipped with a warning
    _write_zip(
        kp_zip,
        {
            **{f"{n}.bin": keypoints[4 + n].tobytes() for n in range(3)},
            "readme.md": b"# keypoints",
            "meta.yaml": b"a: 1",
        },
    )
    capture = gp.import_goliath_phone(heads, tmp_path / "bundle", "s")
    assert capture["landmarks"]["source_layout"] == "ibug-68"
    assert any(
        "skipped" in w and "2 entries with suffixes we do not read (.md, .yaml" in w
        for w in capture["goliath"]["warnings"]
    )


def test_70_points_must_look_like_ibug_plus_irises(tmp_path):
    faces = np.stack([_face70(n) for n in range(4)])
    faces[1, :, 2] = 0  # a frame without a face is not checked
    points, _, entry = keypoints_to_bundle(faces, WIDTH, HEIGHT)
    assert entry["layout"] == "uravatar-70" and entry["usable"] and entry["source_layout"] == "uravatar-70"
    assert entry["layout_check"]["passed"] and entry["layout_check"]["frames_checked"] == 3
    np.testing.assert_allclose(points, faces[..., :2])
    swapped = np.stack([_face70(n, swap_irises=True) for n in range(4)])
    _, _, entry = keypoints_to_bundle(swapped, WIDTH, HEIGHT)
    assert (
        entry["layout"] == "goliath-unknown"
        and entry["layout_check"]["failed"] == ["irises_in_eyes"]
        and entry["layout_check"]["irises_swapped"]
    )

    # a 70-point file of some other layout: kept raw, with a warning naming what failed
    heads, _, _ = _write_capture(tmp_path, count=70)
    for folder, ids in (("NeutralScan", NEUTRAL_IDS), ("Expression", EXPRESSION_IDS)):
        other = np.random.default_rng(len(ids)).uniform(0, WIDTH, (len(ids), 70, 3)).astype(np.float32)
        other[..., 2] = 1
        _write_zip(
            heads / folder / "keypoints_2d.zip",
            {f"{i:06d}.bin": other[n].tobytes() for n, i in enumerate(ids)},
        )
    capture = gp.import_goliath_phone(heads, tmp_path / "bundle", "s")
    assert capture["landmarks"]["layout"] == "goliath-unknown" and capture["landmarks"]["usable"] is False
    warning = next(w for w in capture["goliath"]["warnings"] if "do not look like iBUG-68 + irises" in w)
    assert (
        "eyes_above_mouth" in warning
        and "of the 7 frames with all points valid" in warning
        and "Fix: check the keypoint layout" in warning
    )

    # plausible faces through the importer: taken as uravatar-70
    _write_segment(
        tmp_path / "faces" / "NeutralScan",
        NEUTRAL_IDS,
        0,
        [f"{i:06d}.bin" for i in NEUTRAL_IDS],
        70,
        None,
        face=True,
    )
    capture = gp.import_goliath_phone(tmp_path / "faces", tmp_path / "bundle", "s", segments=("NeutralScan",))
    assert capture["landmarks"]["layout"] == "uravatar-70" and capture["landmarks"]["usable"]


def test_frame_rate_of_rgb_mov_is_checked_against_rgb_zip(tmp_path):
    heads = tmp_path / "Heads"
    folder = heads / "NeutralScan"
    _write_segment(folder, NEUTRAL_IDS, 0, [f"{i:06d}.bin" for i in NEUTRAL_IDS], 68, None)

    _write_video(folder / "rgb.mov", len(NEUTRAL_IDS), 24.0)  # same frames: the rate is taken
    capture = gp.import_goliath_phone(heads, tmp_path / "bundle", "s", segments=("NeutralScan",))
    assert capture["fps"] == pytest.approx(24.0) and capture["goliath"]["frames_from"] == {
        "NeutralScan": "rgb.zip"
    }
    record = capture["goliath"]["fps"]["segments"]["NeutralScan"]
    assert (
        record["source"] == "rgb.mov"
        and record["checked"]
        and record["video_frames"] == record["frames"] == 4
    )
    assert not any("frame rate" in w for w in capture["goliath"]["warnings"])

    _write_video(folder / "rgb.mov", 12, 24.0)  # 12 video frames for rgb.zip's 4
    capture = gp.import_goliath_phone(heads, tmp_path / "bundle", "s", segments=("NeutralScan",))
    assert (
        capture["fps"] == pytest.approx(24.0)
        and capture["goliath"]["fps"]["source"] == "NeutralScan: rgb.mov"
    )
    record = capture["goliath"]["fps"]["segments"]["NeutralScan"]
    assert not record["checked"] and record["video_frames"] == 12
    warning = next(w for w in capture["goliath"]["warnings"] if "frame rate" in w)
    assert (
        "frames come from rgb.zip (4 frames) but the frame rate 24 fps from rgb.mov, which has 12 frames"
        in warning
        and "Fix:" in warning
    )

    # frame times of rgb.zip's frames win over rgb.mov (here in ms, 60 fps)
    _write_zip(
        folder / "rgb.zip",
        {
            **{f"rgb/{i:06d}.png": _png(_frame(n)) for n, i in enumerate(NEUTRAL_IDS)},
            "rgb/timestamps.txt": b"frame,time_ms\n10,0\n11,16.667\n12,33.333\n13,50.0\n",
        },
    )
    capture = gp.import_goliath_phone(heads, tmp_path / "bundle", "s", segments=("NeutralScan",))
    assert capture["fps"] == pytest.approx(60.0, rel=1e-3)
    assert capture["goliath"]["fps"]["segments"]["NeutralScan"] == {
        "fps": pytest.approx(60.0, rel=1e-3),
        "source": "rgb.zip:rgb/timestamps.txt",
        "unit": "ms",
        "checked": True,
    }
    assert not any("frame rate" in w for w in capture["goliath"]["warnings"])
