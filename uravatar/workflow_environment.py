"""The environment the workflow's jobs inherit, set once when Snakemake reads the workflow."""

from __future__ import annotations

import os


def export_checkout(checkout: str) -> None:
    """Put ``checkout`` first on PYTHONPATH, so that every step runs this checkout's package
    whether or not it is installed (conda environments do not install it).

    Jobs inherit the variable (a cluster job reads the workflow again and sets it there), which
    keeps the checkout's path out of every rule's command: Snakemake reruns a job whose command
    changed, and a results folder would otherwise be remade when the code moves (a fresh clone,
    another node's mount)."""
    rest = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p and p != checkout]
    os.environ["PYTHONPATH"] = os.pathsep.join([checkout, *rest])
