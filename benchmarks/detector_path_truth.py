"""Benchmark: the head pose of the synthetic still-camera scan against its truth, along both
landmark paths side by side. ``provided``: the scan's own landmarks (a synthetic capture carries
them; tests/test_still_camera_scan.py holds this path to the issue's tolerances). ``mediapipe``:
the same scan's video ingested as a plain clip, so 01_landmarks runs MediaPipe Face Mesh and every
later stage takes the detector path, the one every real clip takes and no other check measures
against truth. Both run 00_ingest → 01_landmarks → 02_colmap → 03_head_pose (and 04_mesh_track
with ``--mesh-track``) with the steps' own code.

Figures per path: head rotation error (median, max), the median pitch error, the slope of the
estimated pitch (and yaw) against the true one over the frames (1 when the estimate follows the
head; below 1 when it moves less than the head), neck and per-eye gaze errors (medians), and the
estimated focal length against the true one (over the long side of the recorded picture).

    .venv/bin/python benchmarks/detector_path_truth.py --work /tmp/detector_truth [--seed 11]
        [--neutral-frames 100] [--expression-frames 60] [--mesh-track]

The clip is 160 frames (5.3 s) by default: the capture check refuses clips under 3 s.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from uravatar.capture.pose_angles import head_yaw_pitch_roll
from uravatar.capture.pose_geometry import rotation_angle_deg
from uravatar.config import ScalePreset
from uravatar.geometry.head_template import head_template
from uravatar.io.arrays import load_npz
from uravatar.steps import colmap, head_pose, ingest, landmarks, mesh_track, synth_environment, synth_phone
from uravatar.synth.cheap_shading import CHEAP_SHADING
from uravatar.synth.scan_truth import selected_frame_truth

REPO = Path(__file__).resolve().parents[1]
SUBJECT = "still"


def synthesize(root: Path, seed: int, preset: ScalePreset) -> None:
    env = root / "sky_sun.exr"
    if (root / "phone" / "capture" / "video.mp4").is_file():
        return
    synth_environment.main(
        [
            "--name", "sky_sun", "--seed", "0", "--width", str(preset.environment_width), "--exr", str(env),
            "--preview", str(root / "sky_sun.png"), "--manifest", str(root / "sky_sun.json"),
        ]
    )  # fmt: skip
    synth_phone.main(
        [
            "--subject", SUBJECT, "--seed", str(seed), "--capture", "still_camera",
            "--light-transport", "rasterized", "--path-traced-spp", "64",
            "--environment", f"sky_sun={env}", "--preset-json", preset.to_json(),
            "--out", str(root / "phone"), "--threads", "2",
        ]
    )  # fmt: skip


def run_path(root: Path, path: str, preset: ScalePreset, with_mesh_track: bool) -> Path:
    """00–03 (and 04) of one landmark path into root/path; returns that folder."""
    s = root / path
    template = [
        "--template-columns", str(preset.template_columns), "--template-rows", str(preset.template_rows),
        "--eye-segments", str(preset.eye_segments),
    ]  # fmt: skip
    capture = root / "phone" / "capture"
    source = ["synthetic", str(capture)] if path == "provided" else ["video", str(capture / "video.mp4")]
    common = ["--subject", SUBJECT, "--threads", "2"]
    if not (s / "03_head_pose" / "poses.npz").is_file():
        ingest.main(
            [*common, "--source-kind", source[0], "--source", source[1], "--max-frames",
             str(preset.ingest_max_frames), "--min-frames", "8", "--working-pixels",
             str(preset.phone_width * preset.phone_height), "--out", str(s / "00_ingest")]
        )  # fmt: skip
        landmarks.main(
            [*common, "--ingest", str(s / "00_ingest"), "--min-frames", "8", "--out", str(s / "01_landmarks")]
        )
        colmap.main(
            [*common, "--ingest", str(s / "00_ingest"), "--landmarks", str(s / "01_landmarks"), *template,
             "--mask-mode", "static", "--out", str(s / "02_colmap")]
        )  # fmt: skip
        head_pose.main(
            [*common, "--ingest", str(s / "00_ingest"), "--landmarks", str(s / "01_landmarks"),
             "--colmap", str(s / "02_colmap"), *template, "--min-frames", "8", "--out", str(s / "03_head_pose")]
        )  # fmt: skip
    if with_mesh_track and not (s / "04_mesh_track" / "tracking.npz").is_file():
        mesh_track.main(
            [*common, "--ingest", str(s / "00_ingest"), "--landmarks", str(s / "01_landmarks"),
             "--head-pose", str(s / "03_head_pose"), *template, "--iterations-scale", "1.0",
             "--min-frames", "8", "--out", str(s / "04_mesh_track")]
        )  # fmt: skip
    return s


def _slope(true: np.ndarray, estimated: np.ndarray) -> float:
    return float(np.polyfit(true, estimated, 1)[0])


def figures(root: Path, s: Path, stage: str, template) -> dict:
    truth = selected_frame_truth(root / "phone" / "ground_truth", s / "00_ingest" / "frames.csv", template)
    name = "tracking.npz" if stage == "04_mesh_track" else "poses.npz"
    poses = load_npz(s / stage / name)
    head_pose_out = load_npz(s / "03_head_pose" / "poses.npz")
    true_ypr = np.degrees(head_yaw_pitch_roll(truth["head_R"]))
    ypr = np.degrees(head_yaw_pitch_roll(poses["head_R"]))
    rotation = rotation_angle_deg(truth["head_R"], poses["head_R"])
    neck = rotation_angle_deg(truth["neck"], Rotation.from_rotvec(head_pose_out["neck"]).as_matrix())
    cos = np.clip(np.sum(truth["gaze"] * head_pose_out["gaze"], axis=-1), -1.0, 1.0)
    gaze = np.degrees(np.arccos(cos))
    true_K = np.array(
        json.loads((root / "phone" / "ground_truth" / "cameras.json").read_text())["frames"][0]["K"]
    )
    capture = json.loads((s / "00_ingest" / "capture.json").read_text())
    long_side = max(
        capture.get("source_width", capture["width"]), capture.get("source_height", capture["height"])
    )
    report = json.loads((s / "03_head_pose" / "report.json").read_text())
    return {
        "landmarks": str(load_npz(s / "01_landmarks" / "landmarks.npz").get("source", "provided")),
        "rotation_median_deg": float(np.median(rotation)),
        "rotation_max_deg": float(rotation.max()),
        "pitch_error_median_deg": float(np.median(ypr[:, 1] - true_ypr[:, 1])),
        "pitch_slope": _slope(true_ypr[:, 1], ypr[:, 1]),
        "yaw_slope": _slope(true_ypr[:, 0], ypr[:, 0]),
        "neck_median_deg": float(np.median(neck)),
        "gaze_median_deg": [float(np.median(gaze[:, 0])), float(np.median(gaze[:, 1]))],
        "focal_over_long_side": report["intrinsics"]["focal_over_long_side"],
        "true_focal_over_long_side": float(true_K[0, 0] / long_side),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--work", type=Path, required=True, help="scratch folder (kept: a rerun reuses it)")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--neutral-frames", type=int, default=100)
    parser.add_argument("--expression-frames", type=int, default=60)
    parser.add_argument("--mesh-track", action="store_true", help="also run 04_mesh_track on both paths")
    args = parser.parse_args(argv)
    config = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    preset = dataclasses.replace(
        ScalePreset.from_config(config),
        neutral_frames=args.neutral_frames,
        expression_frames=args.expression_frames,
        **CHEAP_SHADING,
    )
    root = args.work / f"seed{args.seed}"
    synthesize(root, args.seed, preset)
    template = head_template(preset.template_columns, preset.template_rows, preset.eye_segments)
    stages = ["03_head_pose", "04_mesh_track"] if args.mesh_track else ["03_head_pose"]
    print(
        "| path | landmarks | stage | rotation median / max (deg) | pitch error median (deg) | pitch slope "
        "| yaw slope | neck median (deg) | gaze left / right median (deg) | focal / long side (true) |"
    )
    print("|---|---|---|---|---:|---:|---:|---:|---|---|")
    for path in ("provided", "mediapipe"):
        s = run_path(root, path, preset, args.mesh_track)
        for stage in stages:
            f = figures(root, s, stage, template)
            print(
                f"| {path} | {f['landmarks']} | {stage} | {f['rotation_median_deg']:.2f} / {f['rotation_max_deg']:.1f} "
                f"| {f['pitch_error_median_deg']:+.2f} | {f['pitch_slope']:.2f} | {f['yaw_slope']:.2f} "
                f"| {f['neck_median_deg']:.2f} | {f['gaze_median_deg'][0]:.1f} / {f['gaze_median_deg'][1]:.1f} "
                f"| {f['focal_over_long_side']:.3f} ({f['true_focal_over_long_side']:.3f}) |",
                flush=True,
            )
    print("\ntolerances (issue 16): head rotation 2 deg, gaze 5 deg, neck 3 deg (medians)")


if __name__ == "__main__":
    main()
