"""Errors raised by pipeline stages when their inputs are unusable."""

from __future__ import annotations

MESSAGE_FORMAT = "[{stage}] subject '{subject}': {problem}. Fix: {fix}"


class StageInputError(RuntimeError):
    """Bad input for a pipeline stage.

    Message format: ``"[{stage}] subject '{subject}': {problem}. Fix: {fix}"``.
    The parts stay available as attributes so callers (and tests) can inspect
    them without parsing the message.
    """

    def __init__(self, stage: str, subject: str, problem: str, fix: str) -> None:
        self.stage = stage
        self.subject = subject
        self.problem = problem
        self.fix = fix
        super().__init__(MESSAGE_FORMAT.format(stage=stage, subject=subject, problem=problem, fix=fix))

    def __reduce__(self):  # keep picklable (multiprocessing) despite the custom __init__
        return (type(self), (self.stage, self.subject, self.problem, self.fix))


def rerun_fix(subject: str, folder: str, results: str = "results/subjects") -> str:
    """The fix for an upstream stage's output that is missing, unreadable or stale."""
    return f"rerun the stage that writes {folder} (delete {results}/{subject}/{folder} and run the workflow again)"


def upstream_error(
    stage: str, subject: str, problem: str, folder: str, results: str = "results/subjects"
) -> StageInputError:
    """The one error for "the upstream stage's output is missing or stale: rerun it": ``stage``
    reads ``folder`` of ``subject`` and found ``problem``."""
    return StageInputError(stage, subject, problem, rerun_fix(subject, folder, results))
