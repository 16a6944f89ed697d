"""An upper bound on the CPU threads every step and training run uses, from the environment.

Steps fix their torch thread count (``--threads``) so outputs are reproducible. Where several
steps share the cores (the test runner's side-by-side workers, ``bin/run-tests``), two-thread
steps on two busy cores measured several times slower than one-thread steps (OpenMP barriers
waiting on a core another process holds), so ``URAVATAR_MAX_THREADS`` caps the count.
"""

from __future__ import annotations

import os

MAX_THREADS_ENV = "URAVATAR_MAX_THREADS"


def capped_threads(requested: int) -> int:
    """``requested`` (at least 1), no more than URAVATAR_MAX_THREADS where it is set."""
    threads = max(1, int(requested))
    cap = os.environ.get(MAX_THREADS_ENV, "").strip()
    if cap:
        try:
            threads = min(threads, max(1, int(cap)))
        except ValueError:
            raise ValueError(f"{MAX_THREADS_ENV}={cap!r} is not a whole number of threads") from None
    return threads
