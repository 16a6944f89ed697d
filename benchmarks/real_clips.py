"""Every real clip in ../shared/data/real through the workflow, as an operator would run them: one
subject-sheet row per clip (`source: video`), the default config, Snakemake to each subject's
10_export and eval_real. Then the ground-truth-free figures per clip side by side: capture mode,
frames kept, crop, head pose against a frontal view, gaze (angle to the lens, vergence), neck,
the tracker's landmark error on fitted and held-out landmarks, IoU and mask agreement, expression
offsets, its gates, self-reenactment PSNR / SSIM of ours, the zero-shot prior and the FLARE-style
baseline, and each stage's wall time (Snakemake's benchmark files).

    .venv/bin/python benchmarks/real_clips.py --work /tmp/real_clips [--real ../shared/data/real]
        [--clips selfie_turns,glasses_talking] [--cores 2] [--report-only]

The work folder keeps everything: a second call reuses the trained prior and every finished
stage (the studio corpus and prior_train take most of a first run: about half an hour on 2 cores).
A clip that a stage rejects shows that stage's error line instead of figures.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STAGES = (
    "ingest",
    "landmarks",
    "colmap",
    "head_pose",
    "mesh_track",
    "albedo",
    "uv_unwrap",
    "light_init",
    "light_fit",
    "finetune",
    "baseline_fit",
    "export",
    "eval_real",
)


def _json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def _seconds(work: Path, rule: str, subject: str) -> float | None:
    path = work / "results" / "benchmarks" / rule / f"{subject}.tsv"
    if not path.is_file():
        return None
    with path.open() as handle:
        rows = list(csv.DictReader(handle, delimiter="\t"))
    return float(rows[-1]["s"]) if rows else None


def _failure(work: Path, subject: str) -> str | None:
    for rule in STAGES:
        log = work / "logs" / rule / f"{subject}.log"
        if log.is_file():
            errors = [line for line in log.read_text().splitlines() if line.startswith("error: ")]
            if errors:
                return f"{rule}: {errors[-1][7:]}"
    return None


def figures(work: Path, subject: str) -> dict:
    s = work / "results" / "subjects" / subject
    row: dict = {
        "subject": subject,
        "stopped": _failure(work, subject),
        "seconds": {rule: _seconds(work, rule, subject) for rule in STAGES},
    }
    capture = _json(s / "00_ingest" / "capture.json")
    if capture:
        row["frames"] = f"{capture['selected_count']} of {capture['container_frame_count']}"
        row["size"] = (
            f"{capture['source_width']}x{capture['source_height']} -> {capture['width']}x{capture['height']}"
        )
    mode = _json(s / "02_colmap" / "capture_mode.json")
    if mode:
        row["mode"] = mode["mode"]
    head = _json(s / "03_head_pose" / "report.json")
    if head:
        row.update(
            head=head["head_vs_camera_deg"],
            gaze=head["gaze"]["convergence"],
            neck_max_deg=head["neck"]["max_deg"],
            neck_frames=head["neck"]["measured_frames"],
            warnings=head["warnings"],
            focal=head["intrinsics"]["focal_over_long_side"],
            focal_interval=head["intrinsics"].get("focal_interval_over_long_side"),
        )
    track = _json(s / "04_mesh_track" / "report.json")
    if track:
        row.update(
            landmarks=track["landmark_reprojection_px"],
            heldout=track.get("heldout_landmark_reprojection_px"),
            iou=track["silhouette_iou"]["median"],
            agreement=track["mask_agreement"],
            offsets=track["expression_offset_mm"]["median"],
            gates=track["gates"]["passed"],
        )
    evaluation = _json(s / "12_eval_real" / "manifest.json")
    if evaluation:
        row["reenactment"] = {
            k: v
            for k, v in evaluation["figures"].items()
            if k.endswith(("_psnr", "_ssim", "_l1")) or k in ("frames", "ours_beats_baseline_psnr")
        }
    row["exported"] = (s / "10_export" / "manifest.json").is_file()
    return row


def table(rows: list[dict]) -> str:
    head = (
        "| clip | mode | frames | head yaw / pitch / roll (deg) | gaze to lens (deg) | vergence (deg) | neck max (deg) | landmarks fit / held-out p50 (px) | IoU | outside / face cover | expr. (mm) | gates | PSNR ours / zero-shot / baseline | SSIM ours / baseline | export |\n"
        "|---|---|---|---|---:|---:|---:|---|---:|---|---:|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        if r.get("stopped") and "mode" not in r:
            lines.append(f"| {r['subject']} | stopped: {r['stopped']} |" + " |" * 14)
            continue
        h, g, lm, ho, ag, re = (
            r.get("head"),
            r.get("gaze"),
            r.get("landmarks"),
            r.get("heldout"),
            r.get("agreement"),
            r.get("reenactment"),
        )
        cells = [
            r["subject"],
            r.get("mode", "-"),
            r.get("frames", "-"),
            f"{h['yaw_median']:.1f} / {h['pitch_median']:.1f} / {h['roll_median']:.1f}" if h else "-",
            f"{g['to_camera_deg_median']:.1f}" if g and g.get("to_camera_deg_median") is not None else "-",
            f"{g['vergence_deg_median']:.1f}" if g and g.get("vergence_deg_median") is not None else "-",
            f"{r['neck_max_deg']:.1f}" if "neck_max_deg" in r else "-",
            f"{lm['median']:.2f} / {ho['median']:.2f}"
            if lm and ho and ho.get("median") is not None
            else (f"{lm['median']:.2f} / -" if lm else "-"),
            f"{r['iou']:.2f}" if "iou" in r else "-",
            f"{ag['outside_median']:.3f} / {ag['face_coverage_median']:.2f}" if ag else "-",
            f"{r['offsets']:.1f}" if "offsets" in r else "-",
            str(r.get("gates", "-")),
            f"{re['ours_psnr']:.2f} / {re.get('zero_shot_psnr', float('nan')):.2f} / {re['baseline_psnr']:.2f}"
            if re
            else "-",
            f"{re['ours_ssim']:.4f} / {re['baseline_ssim']:.4f}" if re else "-",
            "yes" if r.get("exported") else ("stopped: " + r["stopped"] if r.get("stopped") else "no"),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def times(rows: list[dict]) -> str:
    lines = ["| clip | " + " | ".join(STAGES) + " |", "|---|" + "---:|" * len(STAGES)]
    for r in rows:
        lines.append(
            f"| {r['subject']} | "
            + " | ".join("-" if r["seconds"][k] is None else f"{r['seconds'][k]:.0f}" for k in STAGES)
            + " |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--real", type=Path, default=REPO.parent / "shared" / "data" / "real")
    parser.add_argument(
        "--work",
        type=Path,
        required=True,
        help="the workflow's working directory (created; reused when it exists)",
    )
    parser.add_argument("--clips", default="", help="comma-separated stems (default: every .mp4)")
    parser.add_argument("--cores", default="2")
    parser.add_argument(
        "--report-only",
        action="store_true",
        help="collect the figures of an earlier run without running Snakemake",
    )
    args = parser.parse_args()
    wanted = {c for c in args.clips.split(",") if c}
    clips = sorted(p for p in args.real.glob("*.mp4") if not wanted or p.stem in wanted)
    if not clips:
        raise SystemExit(f"no clips in {args.real}")
    work = args.work
    if not args.report_only:
        if not (work / "config").is_dir():
            shutil.copytree(REPO / "config", work / "config")
        sheet = "subject_id\tsource\tpath\tseed\tenvironment\theldout_environments\n" + "".join(
            f"{c.stem}\tvideo\t{c.resolve()}\t0\tsky_sun\t\n" for c in clips
        )
        (work / "config" / "subjects.tsv").write_text(sheet)
        targets = [
            f"results/subjects/{c.stem}/{stage}" for c in clips for stage in ("10_export", "12_eval_real")
        ]
        command = [
            sys.executable,
            "-m",
            "snakemake",
            "-s",
            str(REPO / "Snakefile"),
            "-d",
            str(work),
            "--workflow-profile",
            str(REPO / "workflow" / "profiles" / "default"),
            "--cores",
            args.cores,
            "--keep-going",
            *targets,
        ]
        print(" ".join(command), flush=True)
        subprocess.call(command)
    rows = [figures(work, c.stem) for c in clips]
    print(json.dumps(rows, indent=1, default=str))
    print()
    print(table(rows))
    print()
    print(times(rows))


if __name__ == "__main__":
    main()
