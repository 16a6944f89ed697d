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


def _keypoints(seed: int, count: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    kp = np.stack([rng.uniform(0, WIDTH, count), rng.uniform(0, HEIGHT, count), rng.uniform(0, 1, count)], axis=1)
    kp[0, 2] = 0.05  # below the validity threshold
    return kp.astype(np.float32)


def _write_zip(path: Path, entries: dict[str, bytes]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in entries.items():
            archive.writestr(name, data)


def _write_segment(folder: Path, ids: tuple[int, ...], first_output: int, kp_names: list[str], count: int, calib: str | None, masks: bool = True) -> tuple[np.ndarray, np.ndarray]:
    frames = {f"rgb/{i:06d}.png": _png(cv2.cvtColor(_frame(10 * (first_output + n)), cv2.COLOR_RGB2BGR)) for n, i in enumerate(ids)}
    # stored out of order: the reader must sort by frame number
    _write_zip(folder / "rgb.zip", dict(reversed(list(frames.items()))))
    kps = np.stack([_keypoints(first_output + n, count) for n in range(len(ids))])
    _write_zip(folder / "keypoints_2d.zip", {name: kps[n].tobytes() for n, name in enumerate(kp_names)})
    mask_values = np.stack([_mask(first_output + n) for n in range(len(ids))])
    if masks:
        _write_zip(folder / "segmentations_fgbg.zip", {f"segmentations_fgbg/{i:06d}.png": _png(mask_values[n]) for n, i in enumerate(ids)})
    if calib is not None:
        (folder / "calib.txt").write_text(calib)
    return kps, mask_values


def _write_capture(root: Path, count: int = 68) -> tuple[Path, np.ndarray, np.ndarray]:
    heads = root / "m--20230306--0000--ABC123--pilot--ProjectGoliath--iPhone" / "Heads"
    kp_n, masks_n = _write_segment(heads / "NeutralScan", NEUTRAL_IDS, 0, [f"keypoints_2d/{i:06d}.bin" for i in NEUTRAL_IDS], count, NEUTRAL_CALIB)
    # keypoint entries numbered from 0: matched to the frames by order
    kp_e, masks_e = _write_segment(heads / "Expression", EXPRESSION_IDS, len(NEUTRAL_IDS), [f"{n}.bin" for n in range(len(EXPRESSION_IDS))], count, EXPRESSION_CALIB)
    (heads / "Speech").mkdir()  # present but not asked for
    (heads / "frame_list.txt").write_text("0\n1\n")
    return heads, np.concatenate([kp_n, kp_e]), np.concatenate([masks_n, masks_e])


def test_import_writes_a_capture_bundle(tmp_path):
    heads, keypoints, masks = _write_capture(tmp_path)
    out = tmp_path / "bundle"
    import_step.main(["--heads", str(heads), "--subject", "ABC", "--out", str(out), "--segments", "NeutralScan,Expression,NeutralScanGaze"])

    capture = json.loads((out / "capture.json").read_text())
    assert capture["format"] == "uravatar-capture" and capture["version"] == 1
    assert capture["kind"] == "phone_frames" and capture["source"] == "goliath_phone" and capture["subject"] == "ABC"
    assert capture["frames"] == "frames" and capture["frame_count"] == 7
    assert (capture["width"], capture["height"]) == (WIDTH, HEIGHT)
    assert capture["fps"] == gp.GOLIATH_PHONE.default_fps
    assert capture["segments"] == [{"name": "NeutralScan", "start": 0, "end": 3}, {"name": "Expression", "start": 4, "end": 6}]
    assert any("NeutralScanGaze: skipped" in n for n in capture["goliath"]["notes"])
    assert capture["goliath"]["assumptions"]["keypoint_min_confidence"] == 0.1

    # frames in segment order, each segment sorted by frame number
    names = sorted(p.name for p in (out / "frames").iterdir())
    assert names == [f"{i:06d}.png" for i in range(7)]
    for i, name in enumerate(names):
        np.testing.assert_array_equal(read_png(out / "frames" / name), _frame(10 * i))

    # keypoints: iBUG-68 mapped to uravatar-70; invalid points get confidence 0
    assert capture["landmarks"] == {
        "file": "landmarks.npz", "provided": True, "exact": False, "layout": "uravatar-70", "count": 70,
        "source_layout": "ibug-68", "source_count": 68, "usable": True, "coordinates": "pixels",
    }
    lm = load_npz(out / "landmarks.npz")
    assert lm["points"].shape == (7, 70, 2) and lm["points"].dtype == np.float32
    np.testing.assert_array_equal(lm["points"][:, :68], keypoints[..., :2])
    expected_conf = np.where(keypoints[..., 2] > 0.1, keypoints[..., 2], 0)
    np.testing.assert_array_equal(lm["confidence"][:, :68], expected_conf)
    assert (lm["confidence"][:, 0] == 0).all() and (lm["confidence"][:, 68:] == 0).all()

    # masks: resized to the frames, foreground where value/255 > 0.5
    assert capture["masks"] == {"file": "masks.npz", "provided": True, "exact": False}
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
    assert gp.parse_keypoints(triples.tobytes(), "a.bin").tolist() == triples.tolist()
    buffer = io.BytesIO()
    np.save(buffer, triples[:, :2])
    np.testing.assert_array_equal(gp.parse_keypoints(buffer.getvalue(), "a.npy")[:, 2], [1, 1])
    text = "0.25, 0.5, 0.9\n0.75, 0.1, 0.2\n"
    np.testing.assert_allclose(gp.parse_keypoints(text.encode(), "a.txt"), triples)
    as_json = json.dumps({"keypoints": triples.tolist()}).encode()
    np.testing.assert_allclose(gp.parse_keypoints(as_json, "a.json"), triples)
    with pytest.raises(ValueError):
        gp.parse_keypoints(np.zeros(4, np.float32).tobytes(), "a.bin")
    points, conf, entry = gp.keypoints_to_bundle(triples[None], 100, 200)
    assert entry["coordinates"] == "normalised"
    np.testing.assert_allclose(points[0], [[25, 100], [75, 20]])


def test_478_keypoints_map_like_mediapipe():
    kp = np.concatenate([np.random.default_rng(0).uniform(10, 90, (1, 478, 2)), np.ones((1, 478, 1))], axis=2)
    points, conf, entry = gp.keypoints_to_bundle(kp.astype(np.float32), 100, 100)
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
    out = gp.parse_calib(text, 100, 120)
    assert out["parsed_as"] == parsed_as
    assert (out["fx"], out["fy"], out["cx"], out["cy"]) == pytest.approx(expected)
    assert gp.parse_calib("no numbers here", 100, 120) is None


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
    assert gp.frame_number("rgb/000123.png") == 123
    assert gp.frame_number("cam401645/frame_7_v2.png") == 2
    assert gp.frame_number("rgb/first.png") is None


def test_unreadable_keypoints_are_left_out_with_a_note(tmp_path):
    heads, _, _ = _write_capture(tmp_path)
    _write_zip(heads / "Expression" / "keypoints_2d.zip", {f"{n}.bin": np.zeros(4, np.float32).tobytes() for n in range(3)})
    capture = gp.import_goliath_phone(heads, tmp_path / "bundle", "s")
    assert "landmarks" not in capture and "masks" in capture
    assert any("keypoints_2d.zip unreadable" in n for n in capture["goliath"]["notes"])
