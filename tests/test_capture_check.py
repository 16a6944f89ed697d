"""Captures that cannot make an avatar, made from the real clips of ../shared/data/real (skips
where absent): a clip with no face, a tiny face, a 2-second clip and a fully blurred one. Each
must be named as such by ``uravatar check`` in seconds, and 00_ingest (the first stage) must
stop on it with the same reason, writing nothing (a dark clip and a clip with two people too); a clip whose rotation flag was lost is turned upright; a good clip passes both and is cropped to the
preset's pixel budget. Plus the blur metric and the crop on constructed images."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import REPO
from uravatar.capture import capture_check as cc
from uravatar.capture.face_measures import blur_metric
from uravatar.io.errors import StageInputError

REAL = REPO.parent / "shared" / "data" / "real"
needs_real = pytest.mark.skipif(not REAL.is_dir(), reason=f"{REAL} is absent")


def _write_clip(source: Path, out: Path, frames: int, transform) -> Path:
    reader = cv2.VideoCapture(str(source))
    fps = reader.get(cv2.CAP_PROP_FPS) or 25.0
    writer = None
    for _ in range(frames):
        ok, frame = reader.read()
        if not ok:
            break
        frame = transform(frame)
        if writer is None:
            writer = cv2.VideoWriter(
                str(out), cv2.VideoWriter_fourcc(*"mp4v"), fps, (frame.shape[1], frame.shape[0])
            )
        writer.write(frame)
    reader.release()
    writer.release()
    return out


BAD_CLIPS = {
    # the room beside the woman of the landscape clip: no face at all
    "faceless": (
        "landscape_small_face.mp4",
        150,
        lambda f: np.ascontiguousarray(f[:, :360]),
        "face_fraction",
    ),
    # the selfie shrunk until the face is about 50 px
    "tiny_face": (
        "selfie_turns.mp4",
        150,
        lambda f: cv2.resize(f, (96, 96), interpolation=cv2.INTER_AREA),
        "face_px",
    ),
    # 2 seconds of the talking man
    "two_seconds": ("glasses_talking.mp4", 50, lambda f: f, "duration_s"),
    # the selfie out of focus
    "blurred": ("selfie_turns.mp4", 150, lambda f: cv2.GaussianBlur(f, (0, 0), 6), "blur"),
    # the man making expressions at an eighth of the exposure: the head still moves, so frame
    # selection must not take the dim frames for a phone held still
    "dark": (
        "expressions_plain.mp4",
        150,
        lambda f: np.clip(f.astype(np.float32) * 0.12, 0, 255).astype(np.uint8),
        "face_grey",
    ),
    # the talking man beside his mirror image: two people in view
    "two_people": (
        "glasses_talking.mp4",
        150,
        lambda f: np.ascontiguousarray(np.concatenate([f, f[:, ::-1]], axis=1)),
        "second_face",
    ),
}


@needs_real
@pytest.mark.parametrize("name", sorted(BAD_CLIPS))
def test_a_capture_that_cannot_work_is_named_by_check_and_by_ingest(tmp_path, name):
    source, frames, transform, failing = BAD_CLIPS[name]
    clip = _write_clip(REAL / source, tmp_path / f"{name}.mp4", frames, transform)
    _named_by_check_and_by_ingest(clip, name, failing, tmp_path)


def _hlg_copy(source: Path, out: Path) -> Path:
    """The clip with its container's colour description saying HLG, as an iPhone's HDR video
    does (only the colr box's transfer code changes; the pictures stay)."""
    data = bytearray(source.read_bytes())
    at = data.find(b"colrnclx")
    assert at > 0, f"{source} has no colr box to edit"
    data[at + 10 : at + 12] = (18).to_bytes(2, "big")
    out.write_bytes(bytes(data))
    return out


@needs_real
def test_an_hdr_video_is_refused_by_check_and_by_ingest_and_sdr_passes(tmp_path):
    from uravatar.capture.video_colour import read_colour_description

    sdr = read_colour_description(REAL / "landscape_small_face.mp4")
    assert sdr is not None and (sdr.primaries, sdr.transfer, sdr.matrix) == (1, 1, 1) and sdr.hdr is None
    assert read_colour_description(REAL / "selfie_turns.mp4") is None  # says nothing: taken as SDR
    clip = _hlg_copy(REAL / "landscape_small_face.mp4", tmp_path / "hdr.mov")
    assert read_colour_description(clip).hdr.startswith("HLG")
    _named_by_check_and_by_ingest(clip, "hdr", "sdr", tmp_path)


def _named_by_check_and_by_ingest(clip: Path, name: str, failing: str, tmp_path: Path) -> None:
    """`uravatar check` fails the clip on check ``failing`` with reshoot advice, and 00_ingest
    stops on the same words without leaving its folder."""
    started = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "uravatar.cli", "check", str(clip)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    wall = time.perf_counter() - started
    print(f"\n{name}: uravatar check in {wall:.1f} s\n{done.stdout}")
    assert done.returncode == 1, done.stdout + done.stderr
    failed = [line for line in done.stdout.splitlines() if line.strip().startswith("FAIL")]
    assert any(line.strip().startswith(f"FAIL {failing}") for line in failed), done.stdout
    assert all("Reshoot:" in line for line in failed if not line.strip().startswith("FAIL ["))
    assert "usable: NO" in done.stdout

    from uravatar.steps import ingest

    out = tmp_path / "00_ingest"
    with pytest.raises(StageInputError) as caught:
        ingest.main(
            [
                "--subject",
                name,
                "--source-kind",
                "video",
                "--source",
                str(clip),
                "--max-frames",
                "60",
                "--min-frames",
                "8",
                "--working-pixels",
                "57600",
                "--out",
                str(out),
            ]
        )
    assert caught.value.stage == "ingest" and "cannot make an avatar" in caught.value.problem
    reason = (
        next(line for line in failed if line.strip().startswith(f"FAIL {failing}"))
        .split(": ", 1)[1]
        .split(". Reshoot")[0]
    )
    assert reason in caught.value.problem  # the same words in both places
    assert not out.exists()


@needs_real
@pytest.mark.parametrize(
    "turn, transform",
    [(180, lambda f: np.ascontiguousarray(f[::-1, ::-1])), (90, lambda f: np.ascontiguousarray(np.rot90(f)))],
    ids=["upside_down", "on_its_side"],
)
def test_a_clip_whose_rotation_flag_was_lost_is_turned_upright(tmp_path, turn, transform):
    """Face Mesh fits an upright mesh to an upside-down face without complaint (its forehead
    point on the mouth); the face detector's score at each quarter turn finds the turn, and
    check and ingest both decode the video turned so."""
    from uravatar.capture.face_detection import face_orientation
    from uravatar.steps import ingest

    clip = _write_clip(REAL / "selfie_turns.mp4", tmp_path / "turned.mp4", 150, transform)
    done = subprocess.run(
        [sys.executable, "-m", "uravatar.cli", "check", str(clip)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0 and f"turned {turn}° clockwise" in done.stdout, done.stdout + done.stderr
    out = tmp_path / "00_ingest"
    ingest.main(
        ["--subject", "turned", "--source-kind", "video", "--source", str(clip), "--max-frames", "24"]
        + ["--min-frames", "8", "--working-pixels", "57600", "--out", str(out)]
    )
    capture = json.loads((out / "capture.json").read_text())
    assert capture["rotation_deg"] == turn and capture["assessment"]["turned_upright_deg"] == turn
    frame = cv2.cvtColor(cv2.imread(str(out / "frames" / "00010.png")), cv2.COLOR_BGR2RGB)
    scores = face_orientation().scores(frame)
    assert scores[0] > max(scores[90], scores[180], scores[270]) + 0.05, scores


@needs_real
def test_a_good_clip_passes_and_is_cropped_to_the_pixel_budget(tmp_path):
    from uravatar.steps import ingest

    out = tmp_path / "00_ingest"
    ingest.main(
        [
            "--subject",
            "ok",
            "--source-kind",
            "video",
            "--source",
            str(REAL / "landscape_small_face.mp4"),
            "--max-frames",
            "24",
            "--min-frames",
            "8",
            "--working-pixels",
            "57600",
            "--out",
            str(out),
        ]
    )
    capture = json.loads((out / "capture.json").read_text())
    assert capture["assessment"]["passed"]
    assert capture["source_width"] == 1280 and capture["width"] * capture["height"] <= 57600 * 1.02
    x0, y0, x1, y1 = capture["crop"]["box"]
    assert 0 <= x0 < x1 <= 1280 and 0 <= y0 < y1 <= 720 and (x1 - x0) < 1280  # the face, not the room
    frame = cv2.imread(str(out / "frames" / "00000.png"))
    assert frame.shape[:2] == (capture["height"], capture["width"])


def test_blur_metric_orders_sharp_and_blurred():
    rng = np.random.default_rng(0)
    sharp = cv2.resize(
        rng.integers(0, 255, (32, 32)).astype(np.float32), (128, 128), interpolation=cv2.INTER_NEAREST
    )
    values = [blur_metric(cv2.GaussianBlur(sharp, (0, 0), s) if s else sharp) for s in (0, 1, 2, 4)]
    assert values == sorted(values) and values[0] < 0.3 and values[-1] > 0.7
    assert blur_metric(np.full((64, 64), 100.0)) == 1.0


def test_crop_centres_the_faces_and_keeps_inside_the_frame():
    boxes = np.array([[900.0, 100.0, 1000.0, 220.0], [910.0, 110.0, 1010.0, 230.0]])
    plan = cc.plan_crop(boxes, 1024, 768, cc.CropSettings(margin=0.6, working_pixels=10000))
    x0, y0, x1, y1 = plan.box
    assert x1 <= 1024 and x1 - x0 == y1 - y0  # shifted inside, square
    assert x0 <= 900 and x1 >= 1010 and y0 <= 100 and y1 >= 230
    assert plan.width * plan.height <= 10000 * 1.05 and abs(plan.scale - plan.width / (x1 - x0)) < 1e-9
    K = {"fx": 800.0, "fy": 800.0, "cx": 511.5, "cy": 383.5}
    out = cc.crop_intrinsics(K, plan, 1024, 768)
    # the principal point moves with the crop and scales with it
    assert (
        abs(out["cx"] - ((511.5 + 0.5 - x0) * plan.scale - 0.5)) < 1e-9
        and abs(out["fx"] - 800.0 * plan.scale) < 1e-9
    )


@needs_real
def test_exif_focal_length_of_stills_becomes_the_intrinsics_moved_with_the_crop(tmp_path):
    """Stills carrying FocalLengthIn35mmFilm (as phones write): f_px = f35 / 43.27 × diagonal,
    then moved with the face crop; 03_head_pose takes them as provided intrinsics."""
    from PIL import Image

    from uravatar.capture.exif_intrinsics import FULL_FRAME_DIAGONAL_MM
    from uravatar.steps import ingest

    folder = tmp_path / "stills"
    folder.mkdir()
    reader = cv2.VideoCapture(str(REAL / "glasses_talking.mp4"))
    for i in range(100):
        ok, frame = reader.read()
        assert ok
        exif = Image.Exif()
        exif.get_ifd(0x8769)[0xA405] = 26  # a phone's main camera
        Image.fromarray(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)).save(
            folder / f"{i:04d}.jpg", exif=exif, quality=95
        )
    reader.release()
    out = tmp_path / "00_ingest"
    ingest.main(
        [
            "--subject",
            "stills",
            "--source-kind",
            "frames",
            "--source",
            str(folder),
            "--fps",
            "25",
            "--max-frames",
            "24",
            "--min-frames",
            "8",
            "--working-pixels",
            "57600",
            "--out",
            str(out),
        ]
    )
    capture = json.loads((out / "capture.json").read_text())
    k = capture["provided_intrinsics"]
    expected = 26 / FULL_FRAME_DIAGONAL_MM * np.hypot(512, 512) * capture["crop"]["scale"]
    assert k["source"].startswith("exif") and k["plausible"] and abs(k["fx"] - expected) < 1e-6
    assert (k["width"], k["height"]) == (capture["width"], capture["height"])
