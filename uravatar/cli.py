"""The operator CLI: ``uravatar run | status | dag | clean | check | view``, a thin layer over Snakemake.

    uravatar run demo                     # one subject's chain (to 10_export and its evaluation)
    uravatar run --all --cores 8          # every target of the config
    uravatar run demo -n                  # the plan only
    uravatar status                       # subject × stage: done, stale, running, interrupted, failed, pending
    uravatar dag [--rulegraph] > dag.dot  # Snakemake's DAG (or rule graph) as dot
    uravatar clean demo --stage 04_mesh_track
    uravatar check VIDEO|FOLDER           # can this capture make an avatar? (seconds)
    uravatar view demo [--port 8000]      # serve the subject's browser viewer on localhost

Every command runs in the current directory (the workflow's working directory: config/,
results/, logs/); ``--snakefile`` points at the workflow (default: the package's checkout).
``run`` passes ``-n``, ``--unlock``, ``--rerun-incomplete``, ``--keep-going``, ``--cores``
and ``--profile`` through and writes a provenance file per run to results/provenance/.
``status`` reads ``snakemake --summary`` (which output is current, which an update would
redo) and the stage manifests' headline figures; a stage whose folder is missing and whose
log ends in a step's ``error:`` line is failed, with that line as the reason.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
import yaml

from uravatar.provenance import write_provenance
from uravatar.workflow_status import read_summary, snakemake_command, stage_statuses, status_table

CHECKOUT = Path(__file__).resolve().parents[1]


# The stage folders ``clean`` may delete, per kind of subject (the workflow's rules write these).
PHONE_STAGES = (
    "00_ingest",
    "01_landmarks",
    "02_colmap",
    "03_head_pose",
    "04_mesh_track",
    "05_albedo",
    "06_uv",
    "07_light_init",
    "08_light_fit",
    "09_finetune",
    "10_export",
    "11_baseline_flare",
    "12_eval",
    "12_eval_real",
)
STUDIO_STAGES = ("s01_track", "s02_uv")


class CleanRefused(ValueError):
    """``uravatar clean`` was asked for something outside a known subject's stage folders."""


def subject_targets(subject: str, workdir: Path) -> list[str]:
    """The final outputs of one subject's chain, from the sheets config/config.yaml names: a
    phone subject's 10_export and its evaluation (eval for a synthetic subject with held-out
    environments, eval_real for a real capture), a studio subject's s02_uv."""
    phone_sheet, studio_sheet = _sheet_paths(workdir)
    phone = _sheet(phone_sheet)
    studio = _sheet(studio_sheet)
    if subject in phone.index:
        row = phone.loc[subject]
        targets = [f"results/subjects/{subject}/10_export"]
        if row.get("source", "synthetic") != "synthetic":
            targets.append(f"results/subjects/{subject}/12_eval_real")
        elif str(row.get("heldout_environments", "")).strip():
            targets.append(f"results/subjects/{subject}/12_eval")
        return targets
    if subject in studio.index:
        return [f"results/studio/{subject}/s02_uv"]
    raise SystemExit(f"error: subject '{subject}' is in neither {phone_sheet} nor {studio_sheet}")


def _sheet_paths(workdir: Path) -> tuple[Path, Path]:
    """The phone and studio subject sheets config/config.yaml names (its defaults otherwise)."""
    names = {"subjects": "config/subjects.tsv", "studio": "config/studio.tsv"}
    config_path = workdir / "config" / "config.yaml"
    if config_path.is_file():
        loaded = yaml.safe_load(config_path.read_text()) or {}
        names.update({key: str(loaded[key]) for key in names if loaded.get(key)})
    return workdir / names["subjects"], workdir / names["studio"]


def _sheet(path: Path) -> pd.DataFrame:
    if not path.is_file():
        return pd.DataFrame(columns=["subject_id"]).set_index("subject_id")
    return pd.read_csv(path, sep="\t", dtype=str, keep_default_na=False).set_index("subject_id", drop=False)


def _passthrough(args: argparse.Namespace) -> list[str]:
    extra = []
    for flag in ("dry_run", "unlock", "rerun_incomplete", "keep_going"):
        if getattr(args, flag):
            extra.append(
                {
                    "dry_run": "-n",
                    "unlock": "--unlock",
                    "rerun_incomplete": "--rerun-incomplete",
                    "keep_going": "--keep-going",
                }[flag]
            )
    extra += ["--cores", str(args.cores)]
    if args.profile:
        extra += ["--profile", args.profile]
    elif (args.snakefile.parent / "workflow" / "profiles" / "default").is_dir():
        extra += ["--workflow-profile", str(args.snakefile.parent / "workflow" / "profiles" / "default")]
    return extra


def cmd_run(args: argparse.Namespace) -> int:
    workdir = Path.cwd()
    if not args.all and not args.subject:
        raise SystemExit("error: name a SUBJECT or pass --all")
    targets = [] if args.all else subject_targets(args.subject, workdir)
    if not args.dry_run and not args.unlock:
        path = write_provenance(workdir / "results" / "provenance", CHECKOUT, workdir)
        print(f"provenance: {path}", file=sys.stderr)
    return subprocess.call(
        snakemake_command(args.snakefile, ["-d", str(workdir), *_passthrough(args), *targets])
    )


def cmd_status(args: argparse.Namespace) -> int:
    workdir = Path.cwd()
    statuses = stage_statuses(read_summary(args.snakefile, workdir), workdir)
    if args.subject:
        statuses = [s for s in statuses if s.subject == args.subject]
    print(status_table(statuses))
    return 1 if any(s.state == "failed" for s in statuses) else 0


def cmd_dag(args: argparse.Namespace) -> int:
    return subprocess.call(
        snakemake_command(
            args.snakefile,
            ["-d", str(Path.cwd()), "--rulegraph" if args.rulegraph else "--dag", "--quiet", "all"],
        )
    )


def clean_target(subject: str, stage: str, workdir: Path) -> Path:
    """The one folder ``uravatar clean SUBJECT --stage STAGE`` may delete: SUBJECT must be in a
    sheet, STAGE a stage name of its kind of subject, and the folder, links resolved, inside the
    subject's results folder inside ``workdir``/results. Anything else is ``CleanRefused``."""
    phone_sheet, studio_sheet = _sheet_paths(workdir)
    if subject in _sheet(phone_sheet).index:
        root, known = workdir / "results" / "subjects" / subject, PHONE_STAGES
    elif subject in _sheet(studio_sheet).index:
        root, known = workdir / "results" / "studio" / subject, STUDIO_STAGES
    else:
        raise CleanRefused(
            f"subject '{subject}' is in neither {phone_sheet} nor {studio_sheet}; nothing was deleted"
        )
    if stage not in known:
        raise CleanRefused(
            f"'{stage}' is not a stage of subject '{subject}'; its stages are {', '.join(known)}; nothing was deleted"
        )
    results = (workdir / "results").resolve()
    folder = root / stage
    for path in (root, folder):
        if path.exists() or path.is_symlink():
            resolved = path.resolve()
            if not resolved.is_relative_to(results) or (
                path is folder and not resolved.is_relative_to(root.resolve())
            ):
                raise CleanRefused(
                    f"{path.relative_to(workdir)} resolves to {resolved}, outside the subject's results folder (a link?); remove it by hand; nothing was deleted"
                )
    return folder


def cmd_clean(args: argparse.Namespace) -> int:
    workdir = Path.cwd()
    try:
        folder = clean_target(args.subject, args.stage, workdir)
    except CleanRefused as refused:
        print(f"error: uravatar clean: {refused}", file=sys.stderr)
        return 2
    if not folder.exists():
        print(f"nothing to clean: {folder.relative_to(workdir)} does not exist")
        return 0
    shutil.rmtree(folder) if folder.is_dir() else folder.unlink()
    print(f"removed {folder.relative_to(workdir)}")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    from uravatar.capture.preflight import preflight

    usable = True
    for path in args.paths:
        found = preflight(Path(path), max_frames=args.max_frames, working_pixels=args.working_pixels)
        print("\n".join(found.lines()))
        usable &= found.usable
    return 0 if usable else 1


def viewer_folder(subject: str, workdir: Path) -> Path:
    """A subject's exported viewer (10_export/viewer with its index.html); ``FileNotFoundError``
    saying what to run where it has not been exported."""
    folder = workdir / "results" / "subjects" / subject / "10_export" / "viewer"
    if not (folder / "index.html").is_file():
        raise FileNotFoundError(
            f"{folder.relative_to(workdir)}/index.html does not exist: run `uravatar run {subject}` first "
            "(10_export writes the viewer)"
        )
    return folder


def cmd_view(args: argparse.Namespace) -> int:
    import functools
    import http.server

    try:
        folder = viewer_folder(args.subject, Path.cwd())
    except FileNotFoundError as missing:
        print(f"error: uravatar view: {missing}", file=sys.stderr)
        return 2
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(folder))
    with http.server.ThreadingHTTPServer(("127.0.0.1", args.port), handler) as server:
        print(
            f"viewer of {args.subject}: http://127.0.0.1:{server.server_address[1]}/index.html (Ctrl-C stops)"
        )
        sys.stdout.flush()
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            pass
    return 0


def parser() -> argparse.ArgumentParser:
    top = argparse.ArgumentParser(
        prog="uravatar", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    top.add_argument(
        "--snakefile",
        type=Path,
        default=CHECKOUT / "Snakefile",
        help="the workflow's Snakefile (default: %(default)s)",
    )
    sub = top.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run one subject's chain or everything")
    run.add_argument("subject", nargs="?")
    run.add_argument("--all", action="store_true", help="every target of the config")
    run.add_argument("-n", "--dry-run", action="store_true")
    run.add_argument("--unlock", action="store_true")
    run.add_argument("--rerun-incomplete", action="store_true")
    run.add_argument("--keep-going", action="store_true")
    run.add_argument("--cores", default="all")
    run.add_argument("--profile", default=None)
    run.set_defaults(func=cmd_run)
    status = sub.add_parser(
        "status", help="subject × stage: done, stale, running, interrupted, failed, pending"
    )
    status.add_argument("subject", nargs="?")
    status.set_defaults(func=cmd_status)
    dag = sub.add_parser("dag", help="print the job DAG (or --rulegraph) as dot")
    dag.add_argument("--rulegraph", action="store_true")
    dag.set_defaults(func=cmd_dag)
    clean = sub.add_parser(
        "clean",
        help="delete one stage folder of a subject in a sheet (it reruns next time); nothing outside results/",
    )
    clean.add_argument("subject")
    clean.add_argument("--stage", required=True, help="a stage folder name, e.g. 04_mesh_track or s01_track")
    clean.set_defaults(func=cmd_clean)
    check = sub.add_parser(
        "check",
        help="can this capture make an avatar? the ingest checks, crop and capture mode, in seconds; exit status 1 when not",
    )
    check.add_argument("paths", nargs="+", help="video files or frame folders")
    check.add_argument(
        "--max-frames",
        type=int,
        default=60,
        help="frames selected and checked (the tiny preset's ingest_max_frames)",
    )
    check.add_argument(
        "--working-pixels",
        type=int,
        default=57600,
        help="pixel budget of the face crop (the preset's phone_width x phone_height)",
    )
    check.set_defaults(func=cmd_check)
    view = sub.add_parser("view", help="serve a subject's browser viewer (10_export/viewer) on localhost")
    view.add_argument("subject")
    view.add_argument("--port", type=int, default=8000, help="0 picks a free port")
    view.set_defaults(func=cmd_view)
    return top


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
