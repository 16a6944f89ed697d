"""The per-subject failure summary a run prints when jobs failed (Snakefile ``onerror``).

A step that rejects its input ends its log (``logs/<rule>/<subject>.log``) with one line
``error: [<stage>] subject '<id>': <problem>. Fix: <fix>`` (``uravatar.steps._common.run_cli``);
anything else that killed a job leaves a traceback, whose last line is shown. Only logs written
during this run count, so an old failure that was since fixed is not reported.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Failure:
    subject: str
    rule: str
    message: str


def _last_error(text: str) -> str | None:
    lines = [line.rstrip() for line in text.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("error:")]
    if errors:
        return errors[-1][len("error:"):].strip()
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
