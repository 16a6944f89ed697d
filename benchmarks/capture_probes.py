"""Captures an operator might bring that the shared clips do not show, made from ../shared/data/real,
each through `uravatar check` (the same checks 00_ingest stops on) side by side with the clip it
was made from: the verdict, the failed checks and the wall time.

    .venv/bin/python benchmarks/capture_probes.py --work /tmp/capture_probes [--real ../shared/data/real]

The probes: a 47 s clip (selfie_turns there and back twice), a 720x1280 portrait frame with the
face in its upper half, the landscape clip upscaled to 3840x2160, the selfie turned on its side
and upside down (a rotation flag lost), the man of expressions_plain at an eighth of the
exposure with sensor noise, two people side by side, one frame repeated for five seconds (a photo
made into a clip), a hand over the mouth on 40 % of the frames, and the selfie with its face
sliding out of the picture in the second half. The clips are written once into the work folder.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def read_clip(path: Path) -> tuple[list[np.ndarray], float]:
    reader = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = reader.read()
        if not ok:
            break
        frames.append(frame)
    fps = reader.get(cv2.CAP_PROP_FPS) or 30.0
    reader.release()
    return frames, fps


def write_clip(path: Path, frames: list[np.ndarray], fps: float) -> None:
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
    for frame in frames:
        writer.write(np.ascontiguousarray(frame))
    writer.release()


def _portrait(frame: np.ndarray) -> np.ndarray:
    fill = cv2.resize(cv2.GaussianBlur(frame, (0, 0), 15), (720, 1280))
    fill[200:920] = cv2.resize(frame, (720, 720))
    return fill


def _face_leaves(frames: list[np.ndarray]) -> list[np.ndarray]:
    out, half = [], len(frames) // 2
    for i, frame in enumerate(frames):
        if i > half:
            shift = min(frame.shape[1], (i - half) * 8)
            frame = np.roll(frame, shift, axis=1)
            frame[:, :shift] = 40
        out.append(frame)
    return out


def _occluded(frames: list[np.ndarray]) -> list[np.ndarray]:
    out = []
    for i, frame in enumerate(frames):
        frame = frame.copy()
        if 50 <= i < 125:
            cv2.rectangle(frame, (150, 300), (380, 480), (120, 150, 190), -1)
        out.append(frame)
    return out


def probes() -> dict[str, tuple[str, Callable[[list[np.ndarray]], list[np.ndarray]]]]:
    """name -> (source clip, frames -> frames)."""
    rng = np.random.default_rng(0)
    return {
        "long_47s": ("selfie_turns.mp4", lambda f: (f + f[::-1]) * 2),
        "portrait_720x1280": ("glasses_talking.mp4", lambda f: [_portrait(x) for x in f]),
        "uhd_3840x2160": (
            "landscape_small_face.mp4",
            lambda f: [cv2.resize(x, (3840, 2160), interpolation=cv2.INTER_LINEAR) for x in f],
        ),
        "sideways": ("selfie_turns.mp4", lambda f: [np.rot90(x) for x in f]),
        "upside_down": ("selfie_turns.mp4", lambda f: [x[::-1, ::-1] for x in f]),
        "dark_noisy": (
            "expressions_plain.mp4",
            lambda f: [np.clip(x * 0.12 + rng.normal(0, 3, x.shape), 0, 255).astype(np.uint8) for x in f],
        ),
        "two_people": (
            "glasses_talking.mp4",
            lambda f: [np.concatenate([x, x[:, ::-1]], axis=1) for x in f],
        ),
        "frozen_photo": ("selfie_turns.mp4", lambda f: [f[0]] * 150),
        "hand_over_mouth": ("glasses_talking.mp4", _occluded),
        "face_leaves": ("selfie_turns.mp4", _face_leaves),
    }


def check(path: Path) -> tuple[float, str, list[str]]:
    started = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "uravatar.cli", "check", str(path)], capture_output=True, text=True, cwd=REPO
    )
    wall = time.perf_counter() - started
    lines = [line.strip() for line in done.stdout.splitlines()]
    failed = [
        line[5:].split(":")[0] if ": " in line[5:40] else line[5:80]
        for line in lines
        if line.startswith("FAIL")
    ]
    verdict = "usable" if "usable: yes" in lines else "refused"
    verdict += "".join(f", {line.split(':')[0]}" for line in lines if line.startswith("turned "))
    return wall, verdict, failed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--real", type=Path, default=REPO.parent / "shared" / "data" / "real")
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    print("| clip | made from | uravatar check s | verdict | failed checks |")
    print("|---|---|---:|---|---|")
    sources_seen = set()
    for name, (source, transform) in probes().items():
        if source not in sources_seen:
            sources_seen.add(source)
            wall, verdict, failed = check(args.real / source)
            print(f"| {source} (as shared) | | {wall:.1f} | {verdict} | {', '.join(failed) or '-'} |")
        clip = args.work / f"{name}.mp4"
        if not clip.is_file():
            frames, fps = read_clip(args.real / source)
            write_clip(clip, transform(frames), fps)
        wall, verdict, failed = check(clip)
        print(f"| {name} | {source} | {wall:.1f} | {verdict} | {', '.join(failed) or '-'} |", flush=True)


if __name__ == "__main__":
    main()
