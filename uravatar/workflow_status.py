"""What ``uravatar status`` shows: one row per stage folder of the workflow (subjects, studio
subjects, the prior) with its state (done, stale, running, interrupted, failed, pending), read
from ``snakemake --summary``, Snakemake's incomplete markers and locks, the stage manifests'
headline figures and the rules' logs (``uravatar.cli``)."""

from __future__ import annotations

import base64
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from uravatar.io.manifest import MANIFEST_NAME

# Headline figures shown per stage (the first ones present in its manifest).
HEADLINES = (
    "capture_mode",
    "gates_passed",
    "ours_psnr",
    "baseline_psnr",
    "selected_count",
    "frames",
    "registered",
    "tracked",
    "landmark_reprojection_median_px",
    "silhouette_iou_median",
    "coverage_face",
    "lights",
    "samples",
    "steps",
    "final_loss",
    "prior_mae",
)


def snakemake_command(snakefile: Path, extra: list[str]) -> list[str]:
    return [sys.executable, "-m", "snakemake", "-s", str(snakefile), *extra]


@dataclass(frozen=True)
class StageStatus:
    subject: str
    stage: str
    state: str
    detail: str


def read_summary(snakefile: Path, workdir: Path) -> pd.DataFrame:
    """``snakemake --summary`` as a table (output_file, date, rule, log-file(s), status, plan)."""
    result = subprocess.run(
        snakemake_command(snakefile, ["-d", str(workdir), "--summary", "--nolock", "--quiet"]),
        capture_output=True,
        text=True,
    )
    if result.returncode != 0:
        raise SystemExit(f"error: snakemake --summary failed:\n{result.stderr[-2000:]}")
    lines = [line for line in result.stdout.splitlines() if "\t" in line]
    if not lines:
        return pd.DataFrame(columns=["output_file", "date", "rule", "log-file(s)", "status", "plan"])
    rows = [line.split("\t") for line in lines[1:]]
    return pd.DataFrame(rows, columns=lines[0].split("\t")[: len(rows[0])] if rows else lines[0].split("\t"))


def _stage_of(path: str) -> tuple[str, str] | None:
    parts = Path(path).parts
    if len(parts) >= 4 and parts[0] == "results" and parts[1] in ("subjects", "studio"):
        return parts[2], parts[3]
    if len(parts) >= 3 and parts[0] == "results" and parts[1] == "prior":
        return "corpus", f"prior/{parts[2]}"
    return None


def _failure(workdir: Path, logs: str) -> str | None:
    for log in (s.strip() for s in logs.split(",")):
        path = workdir / log
        if log and path.is_file():
            errors = [
                line for line in path.read_text(errors="replace").splitlines() if line.startswith("error:")
            ]
            if errors:
                return errors[-1][len("error:") :].strip()
    return None


def _headline(folder: Path) -> str:
    manifest = folder / MANIFEST_NAME
    if not manifest.is_file():
        return ""
    figures = json.loads(manifest.read_text()).get("figures", {})
    shown = [
        f"{k}={figures[k]:.4g}" if isinstance(figures[k], float) else f"{k}={figures[k]}"
        for k in HEADLINES
        if k in figures and not isinstance(figures[k], (list, dict))
    ]
    return ", ".join(shown[:3])


def started_outputs(workdir: Path) -> set[str]:
    """Outputs whose job has started and not finished: Snakemake's incomplete markers
    (.snakemake/incomplete/, one file per output, named by the urlsafe base64 of its path, split
    into '@'-prefixed parts where it exceeds a file name's length)."""
    root = workdir / ".snakemake" / "incomplete"
    found = set()
    for path in root.rglob("*") if root.is_dir() else ():
        if path.is_file() and path.name != "migration_underway":
            encoded = "".join(part.lstrip("@") for part in path.relative_to(root).parts)
            try:
                found.add(base64.urlsafe_b64decode(encoded).decode())
            except (ValueError, UnicodeDecodeError):
                continue
    return found


def workflow_locked(workdir: Path) -> bool:
    """A Snakemake process holds the working directory (its lock files exist)."""
    locks = workdir / ".snakemake" / "locks"
    return locks.is_dir() and any(locks.glob("*.lock"))


def stage_statuses(summary: pd.DataFrame, workdir: Path) -> list[StageStatus]:
    """One row per stage folder the workflow knows (subjects, studio subjects, the prior).
    States: done, stale, running (its job started and a Snakemake process holds the directory),
    interrupted (started, no Snakemake running: rerun with --rerun-incomplete), failed, pending."""
    out = []
    started, locked = started_outputs(workdir), workflow_locked(workdir)
    for output_file, _, _, logs, status, plan, *_ in summary.itertuples(index=False, name=None):
        where = _stage_of(output_file)
        if where is None:
            continue
        subject, stage = where
        folder = workdir / output_file
        status, plan = str(status), str(plan)
        if str(output_file) in started:
            state, detail = (
                ("running", "its job has started (a killed run leaves its lock: uravatar run --unlock)")
                if locked
                else ("interrupted", "started, no Snakemake running: uravatar run --rerun-incomplete")
            )
        elif status == "ok" and plan == "no update":
            state, detail = "done", _headline(folder)
        elif folder.exists():
            state, detail = "stale", f"{status}; {plan}"
        else:
            reason = _failure(workdir, str(logs))
            state, detail = ("failed", reason) if reason else ("pending", "not run yet")
        out.append(StageStatus(subject, stage, state, detail))
    return out


def status_table(statuses: list[StageStatus]) -> str:
    if not statuses:
        return "no stages found (is this the workflow's working directory?)"
    frame = (
        pd.DataFrame([s.__dict__ for s in statuses])
        .drop_duplicates(["subject", "stage"])
        .sort_values(["subject", "stage"], kind="stable")
    )
    width = {c: max(len(c), frame[c].astype(str).str.len().max()) for c in ("subject", "stage", "state")}
    lines = [
        f"{'subject':<{width['subject']}}  {'stage':<{width['stage']}}  {'state':<{width['state']}}  detail"
    ]
    for s in frame.itertuples(index=False):
        lines.append(
            f"{s.subject:<{width['subject']}}  {s.stage:<{width['stage']}}  {s.state:<{width['state']}}  {s.detail}"
        )
    return "\n".join(lines)
