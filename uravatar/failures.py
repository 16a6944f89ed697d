"""The per-subject failure summary a run prints when jobs failed (Snakefile ``onerror``).

A step that rejects its input ends its log (``logs/<rule>/<subject>.log``) with one line
``error: [<stage>] subject '<id>': <problem>. Fix: <fix>`` (``uravatar.steps._common.run_cli``);
anything else that killed a job leaves a traceback, whose last line is shown. The failed jobs
are the ``Error in rule`` blocks of Snakemake's own log for this run, so a job killed by a
signal (the OOM killer, a cluster's preemption), whose log ends without either, is counted and
named too. Without Snakemake's log, the step logs written during this run are read instead, so
an old failure that was since fixed is not reported.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

# Snakemake's job error block names the job's log: "Error in rule R:" ... "    log: PATH (check ...)"
_ERROR_BLOCK = re.compile(r"^Error in rule (\S+?):?(?:, jobid: \d+)?\s*$")
_LOG_LINE = re.compile(r"^\s+log: (\S+)")
KILLED = "the job ended without a step error or traceback in its log: killed by a signal (the OOM killer, a cluster's preemption, Ctrl-C) or by a crash below Python; rerun it, with more memory if it was the OOM killer"


@dataclass(frozen=True)
class Failure:
    subject: str
    rule: str
    message: str


def _last_error(text: str) -> str | None:
    lines = [line.rstrip() for line in text.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("error:")]
    if errors:
        return errors[-1][len("error:") :].strip()
    if any(line.startswith("Traceback") for line in lines):
        return lines[-1]
    return None


def recent_failures(logs: Path, since: float) -> list[Failure]:
    """Failures in ``logs/<rule>/<subject>.log`` files modified at or after ``since`` (epoch s)."""
    out = []
    for path in sorted(Path(logs).glob("*/*.log")):
        if path.stat().st_mtime < since:
            continue
        message = _last_error(path.read_text(errors="replace"))
        if message:
            out.append(Failure(subject=path.stem, rule=path.parent.name, message=message))
    return out


def failed_job_logs(snakemake_log: str) -> list[tuple[str, Path | None]]:
    """(rule, the job's log or None) of every failed job in the text of Snakemake's log."""
    out: list[tuple[str, Path | None]] = []
    lines = snakemake_log.splitlines()
    for i, line in enumerate(lines):
        match = _ERROR_BLOCK.match(line)
        if not match:
            continue
        log = None
        for following in lines[i + 1 : i + 12]:
            if _ERROR_BLOCK.match(following):
                break
            found = _LOG_LINE.match(following)
            if found:
                log = Path(found.group(1).rstrip(","))
                break
        if (match.group(1), log) not in out:
            out.append((match.group(1), log))
    return out


def run_failures(
    snakemake_logs: str | Path | list | None, logs: Path, since: float, workdir: Path = Path(".")
) -> list[Failure]:
    """Every failed job of this run: from Snakemake's log(s) (``onerror``'s ``log``) when
    readable, each with its step log's error or ``KILLED``; else :func:`recent_failures`."""
    paths = [snakemake_logs] if isinstance(snakemake_logs, (str, Path)) else list(snakemake_logs or [])
    text = ""
    for path in paths:
        try:
            text += Path(path).read_text(errors="replace") + "\n"
        except OSError:
            continue
    jobs = failed_job_logs(text)
    if not jobs:
        return recent_failures(logs, since)
    out = []
    for rule, log in jobs:
        message = None
        if log is not None and (workdir / log).is_file():
            message = _last_error((workdir / log).read_text(errors="replace"))
        out.append(
            Failure(subject=log.stem if log is not None else "?", rule=rule, message=message or KILLED)
        )
    return out


def failure_summary(failures: list[Failure]) -> str:
    if not failures:
        return "uravatar: jobs failed without a step error in their logs (see Snakemake's log above)"
    subjects = sorted({f.subject for f in failures})
    lines = [f"uravatar: {len(failures)} job(s) failed for {len(subjects)} subject(s):"]
    for subject in subjects:
        for f in (f for f in failures if f.subject == subject):
            lines.append(f"  {subject}: {f.rule}: {f.message}")
    lines.append("Fix the inputs named above and rerun; finished stages are not recomputed.")
    return "\n".join(lines)
