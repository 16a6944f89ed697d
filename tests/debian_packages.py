"""Installing the Debian packages a test needs when their programs are missing (root only), for
the tests that drive real system programs (a one-node Slurm cluster, a headless Chromium).

`install_missing()` raises `PackagesUnavailable` with the reason whenever the programs cannot be
had (not root, no apt-get, a failed or slow install); the tests turn it into a skip.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path


class PackagesUnavailable(RuntimeError):
    """The programs are missing and cannot be installed here; the message says why."""


def install_missing(
    packages: Sequence[str], missing_programs: Callable[[], list[str]], timeout: float
) -> None:
    """Install ``packages`` with apt-get when ``missing_programs()`` names any (root only).

    Package scripts are kept from starting the distribution's own services (a policy-rc.d that
    denies them, only while installing and only where none exists). The install is tried from
    the present package lists first and after an ``apt-get update`` if that fails."""
    missing = missing_programs()
    if not missing:
        return
    what = f"programs missing ({', '.join(missing)})"
    if os.geteuid() != 0:
        raise PackagesUnavailable(f"{what} and not root, so apt-get cannot install {' '.join(packages)}")
    apt = shutil.which("apt-get")
    if apt is None:
        raise PackagesUnavailable(f"{what} and no apt-get to install {' '.join(packages)}")
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    policy = Path("/usr/sbin/policy-rc.d")
    made_policy = False
    deadline = time.monotonic() + timeout
    log: list[str] = []
    try:
        if not policy.exists():
            try:
                policy.write_text("#!/bin/sh\nexit 101\n")
                policy.chmod(0o755)
                made_policy = True
            except OSError:
                pass
        install = [apt, "install", "-y", "-q", "--no-install-recommends", *packages]
        for cmd in (install, [apt, "update", "-q"], install):
            left = deadline - time.monotonic()
            if left <= 0:
                raise PackagesUnavailable(f"{what}; apt-get did not finish in {timeout:.0f} s")
            try:
                result = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=left)
            except subprocess.TimeoutExpired:
                raise PackagesUnavailable(
                    f"{what}; `{' '.join(cmd)}` did not finish in {timeout:.0f} s"
                ) from None
            log.append(f"$ {' '.join(cmd)} -> {result.returncode}\n{result.stderr[-1500:]}")
            if cmd is install and result.returncode == 0:
                break
    finally:
        if made_policy:
            policy.unlink(missing_ok=True)
    still = missing_programs()
    if still:
        raise PackagesUnavailable(
            f"{what}; apt-get install {' '.join(packages)} failed, still missing {', '.join(still)}:\n"
            + "\n".join(log)
        )
