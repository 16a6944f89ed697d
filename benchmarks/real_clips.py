"""Every real clip in ../shared/data/real through the geometry chain the workflow runs (ingest →
landmarks → colmap (capture mode) → head_pose → mesh_track), with the ground-truth-free figures
per clip side by side: mode, frames kept, head pose against a frontal view, gaze convergence,
neck, the tracker's landmark error, IoU, mask agreement, expression offsets, its gates, and the
wall time of each stage.

    .venv/bin/python benchmarks/real_clips.py [--real ../shared/data/real] [--work /tmp/real_clips]
        [--max-frames 60] [--iterations-scale 1.0] [--clips selfie_turns,glasses_talking]

A stage that rejects its input stops that clip's chain; the row says which stage and why.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from uravatar.io.errors import StageInputError
from uravatar.steps import colmap, head_pose, ingest, landmarks, mesh_track

REPO = Path(__file__).resolve().parents[1]
TEMPLATE = ["--template-columns", "96", "--template-rows", "72", "--eye-segments", "16"]


def run_clip(source: Path, root: Path, max_frames: int, iterations_scale: float) -> dict:
    common = ["--subject", source.stem, "--threads", "1"]
    stages = [
        ("00_ingest", ingest.main, ["--source-kind", "video", "--source", str(source), "--max-frames", str(max_frames), "--min-frames", "8"]),
        ("01_landmarks", landmarks.main, ["--ingest", str(root / "00_ingest"), "--min-frames", "8"]),
        ("02_colmap", colmap.main, ["--ingest", str(root / "00_ingest"), "--landmarks", str(root / "01_landmarks"), *TEMPLATE]),
        ("03_head_pose", head_pose.main, ["--ingest", str(root / "00_ingest"), "--landmarks", str(root / "01_landmarks"), "--colmap", str(root / "02_colmap"), *TEMPLATE]),
        ("04_mesh_track", mesh_track.main, ["--ingest", str(root / "00_ingest"), "--landmarks", str(root / "01_landmarks"), "--head-pose", str(root / "03_head_pose"), *TEMPLATE, "--iterations-scale", str(iterations_scale)]),
    ]
    row: dict = {"clip": source.name, "times_s": {}, "stopped": None}
    for name, main, args in stages:
        started = time.perf_counter()
        try:
            if not (root / name / "manifest.json").is_file():
                main([*common, *args, "--out", str(root / name)])
        except StageInputError as error:
            row["stopped"] = f"{name}: {error}"
            break
        finally:
            row["times_s"][name] = round(time.perf_counter() - started, 1)
    if (root / "00_ingest" / "capture.json").is_file():
        capture = json.loads((root / "00_ingest" / "capture.json").read_text())
        row["frames"] = f"{capture['selected_count']} of {capture['container_frame_count']}, {capture['width']}x{capture['height']}"
    if (root / "02_colmap" / "capture_mode.json").is_file():
        row["mode"] = json.loads((root / "02_colmap" / "capture_mode.json").read_text())["mode"]
    if (root / "03_head_pose" / "report.json").is_file():
        r = json.loads((root / "03_head_pose" / "report.json").read_text())
        row.update(head_vs_camera_deg=r["head_vs_camera_deg"], gaze=r["gaze"]["convergence"], neck_max_deg=r["neck"]["max_deg"], neck_measured_frames=r["neck"]["measured_frames"], segments=r["found_segments"], warnings=r["warnings"], focal_over_long_side=r["intrinsics"]["focal_over_long_side"])
    if (root / "04_mesh_track" / "report.json").is_file():
        r = json.loads((root / "04_mesh_track" / "report.json").read_text())
        row.update(landmark_px=r["landmark_reprojection_px"], iou=r["silhouette_iou"]["median"], mask_agreement=r["mask_agreement"], expression_offset_mm=r["expression_offset_mm"]["median"], gates=r["gates"]["passed"])
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--real", type=Path, default=REPO.parent / "shared" / "data" / "real")
    parser.add_argument("--work", type=Path, default=Path("/tmp/real_clips"))
    parser.add_argument("--max-frames", type=int, default=60)
    parser.add_argument("--iterations-scale", type=float, default=1.0)
    parser.add_argument("--clips", default="", help="comma-separated stems (default: every .mp4)")
    args = parser.parse_args()
    wanted = {c for c in args.clips.split(",") if c}
    clips = sorted(p for p in args.real.glob("*.mp4") if not wanted or p.stem in wanted)
    if not clips:
        raise SystemExit(f"no clips in {args.real}")
    rows = [run_clip(clip, args.work / clip.stem, args.max_frames, args.iterations_scale) for clip in clips]
    for row in rows:
        print(json.dumps(row, indent=1, default=str))
    print("\n| clip | mode | head yaw / pitch / roll (median deg) | gaze to lens (deg) | converging | neck max (deg) | landmark p50 / p90 (px) | outside / face cover | expr. offsets (mm) | gates | stopped |")
    print("|---|---|---|---|---:|---:|---|---|---:|---|---|")
    for r in rows:
        h, g, lm, ma = r.get("head_vs_camera_deg"), r.get("gaze"), r.get("landmark_px"), r.get("mask_agreement")
        print(
            f"| {r['clip']} | {r.get('mode', '-')} | "
            + (f"{h['yaw_median']:.1f} / {h['pitch_median']:.1f} / {h['roll_median']:.1f}" if h else "-") + " | "
            + (f"{g['to_camera_deg_median']:.1f}" if g and g["to_camera_deg_median"] is not None else "-") + " | "
            + (f"{g['converging_fraction']:.2f}" if g and g["converging_fraction"] is not None else "-") + " | "
            + (f"{r['neck_max_deg']:.1f}" if "neck_max_deg" in r else "-") + " | "
            + (f"{lm['median']:.1f} / {lm['p90']:.1f}" if lm else "-") + " | "
            + (f"{ma['outside_median']:.3f} / {ma['face_coverage_median']:.2f}" if ma else "-") + " | "
            + (f"{r['expression_offset_mm']:.1f}" if "expression_offset_mm" in r else "-") + " | "
            + (str(r.get("gates", "-"))) + " | " + (r["stopped"] or "") + " |"
        )


if __name__ == "__main__":
    main()
