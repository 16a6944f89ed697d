"""The failure summary a run prints (uravatar.failures, the Snakefile's onerror): every failed
job is counted, a job killed by a signal included, read from a real Snakemake run."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

from uravatar.failures import KILLED, failed_job_logs

REPO = Path(__file__).resolve().parents[1]

SNAKEFILE = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    sys.path.insert(0, {repo!r})
    from uravatar.failures import failure_summary, run_failures

    RUN_STARTED = time.time()

    onerror:
        print(failure_summary(run_failures(log, Path("logs"), RUN_STARTED)), file=sys.stderr)

    rule all:
        input: "out/a", "out/b", "out/c", "out/d"

    rule rejects:
        output: "out/{{name,a}}"
        log: "logs/rejects/{{name}}.log"
        shell: "echo \\"error: [ingest] subject '{{wildcards.name}}': no face found. Fix: reshoot\\" > {{log}}; exit 1"

    rule crashes:
        output: "out/{{name,b}}"
        log: "logs/crashes/{{name}}.log"
        shell: "{python} -c 'raise MemoryError(\\"boom\\")' 2> {{log}}"

    rule killed:
        output: "out/{{name,c}}"
        log: "logs/killed/{{name}}.log"
        shell: "echo working > {{log}}; kill -9 $$"

    rule fine:
        output: "out/{{name,d}}"
        shell: "touch {{output}}"
    """
)


def test_every_failed_job_is_counted_a_killed_one_included(tmp_path):
    (tmp_path / "Snakefile").write_text(SNAKEFILE.format(repo=str(REPO), python=sys.executable))
    result = subprocess.run(
        [sys.executable, "-m", "snakemake", "-s", "Snakefile", "--cores", "1", "--keep-going"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode != 0
    text = result.stderr
    assert "uravatar: 3 job(s) failed for 3 subject(s):" in text, text[-3000:]
    assert "a: rejects: [ingest] subject 'a': no face found. Fix: reshoot" in text
    assert "b: crashes: MemoryError: boom" in text
    assert f"c: killed: {KILLED}" in text
    assert (tmp_path / "out" / "d").is_file()


def test_error_blocks_are_read_with_their_logs():
    log = "\n".join(
        [
            "Error in rule finetune:",
            "    jobid: 3",
            "    output: results/subjects/demo/09_finetune",
            "    log: logs/finetune/demo.log (check log file(s) for error details)",
            "Error in rule evaluate:",
            "    jobid: 4",
            "Error in rule finetune:",
            "    log: logs/finetune/demo.log (check log file(s) for error details)",
        ]
    )
    assert failed_job_logs(log) == [("finetune", Path("logs/finetune/demo.log")), ("evaluate", None)]
