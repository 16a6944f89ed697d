"""A throwaway one-node Slurm cluster for tests, from Debian's packages (slurmctld, slurmd, munge).

Everything the cluster writes lives under one folder: its own munge key and socket, slurm.conf
and cgroup.conf, state, spool, pid and log files. The daemons listen on free ports picked at
start, so a site's own Slurm or munge (if any) is neither used nor disturbed, and nothing under
/etc or /run is written. Clients reach the test cluster through `SlurmCluster.env`: SLURM_CONF,
and first on PATH a folder of wrappers of the client commands that set SLURM_CONF themselves
(snakemake-executor-plugin-slurm-jobstep 0.6.1 strips every SLURM_* variable but a few job ids
from the environment of the `srun` it runs inside a job, and on a node without
/etc/slurm/slurm.conf that srun then finds no configuration).

Configuration as checked on Debian 12's slurm-wlm 22.05 as root in a container:
proctrack/linuxproc, task/none, no accounting storage (so no sacct: job state comes from squeue,
and MinJobAge keeps finished jobs listed).

`start_cluster()` raises `ClusterUnavailable` with the reason whenever the cluster cannot be had
(packages missing and not installable, not root, a daemon that does not come up); tests turn it
into a skip.
"""

from __future__ import annotations

import os
import shlex
import shutil
import socket
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

from debian_packages import PackagesUnavailable, install_missing

PACKAGES = ("slurm-wlm", "munge")
DAEMONS = ("munged", "slurmctld", "slurmd")
CLIENTS = ("sbatch", "squeue", "sinfo", "scontrol", "srun", "scancel")
SBIN = ("/usr/sbin", "/sbin")
PARTITION = "test"
MIN_JOB_AGE_S = 900  # finished jobs stay in squeue this long (the plugin polls squeue)
INSTALL_TIMEOUT_S = 300


class ClusterUnavailable(RuntimeError):
    """The test cluster cannot run here; the message says why (a skip reason)."""


def _which(name: str) -> str | None:
    path = os.pathsep.join([os.environ.get("PATH", ""), *SBIN])
    return shutil.which(name, path=path)


def _missing_programs() -> list[str]:
    return [name for name in (*DAEMONS, *CLIENTS) if _which(name) is None]


def ensure_installed(timeout: float = INSTALL_TIMEOUT_S) -> None:
    """Install slurm-wlm and munge with apt-get when their programs are missing (root only)."""
    try:
        install_missing(PACKAGES, _missing_programs, timeout)
    except PackagesUnavailable as why:
        raise ClusterUnavailable(f"Slurm/munge {why}") from None


def _free_ports(count: int) -> list[int]:
    socks, ports = [], []
    try:
        for _ in range(count):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
            ports.append(s.getsockname()[1])
    finally:
        for s in socks:
            s.close()
    return ports


def _memory_mb() -> int:
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemTotal:"):
            return int(line.split()[1]) // 1024
    return 2048


@dataclass
class SlurmCluster:
    """A running one-node cluster: `env` is the environment its clients need (SLURM_CONF)."""

    root: Path
    conf: Path
    bin: Path
    node: str
    cpus: int
    real_memory_mb: int
    partition: str = PARTITION
    env: dict[str, str] = field(default_factory=dict)
    processes: dict[str, subprocess.Popen] = field(default_factory=dict)

    def run(self, *cmd: str, timeout: float = 30) -> subprocess.CompletedProcess[str]:
        return subprocess.run(list(cmd), env=self.env, capture_output=True, text=True, timeout=timeout)

    def logs(self) -> str:
        parts = []
        for name in ("munged.log", "slurmctld.log", "slurmd.log"):
            path = self.root / name
            if path.is_file():
                parts.append(
                    f"--- {name} (tail)\n" + "\n".join(path.read_text(errors="replace").splitlines()[-40:])
                )
        return "\n".join(parts)

    def job(self, jobid: str) -> dict[str, str]:
        """`scontrol show job` as a mapping (JobState, JobName, Partition, NodeList, ...)."""
        out = self.run("scontrol", "-o", "show", "job", jobid).stdout
        fields = {}
        for token in out.split():
            key, sep, value = token.partition("=")
            if sep:
                fields[key] = value
        return fields

    def stop(self) -> None:
        """Cancel what is left in the queue, then stop the daemons this cluster started
        (SIGTERM, then SIGKILL), newest first."""
        ctld = self.processes.get("slurmctld")
        if ctld is not None and ctld.poll() is None:
            try:
                self.run("scancel", "--partition", self.partition, timeout=15)
                _wait(lambda: not self.run("squeue", "-h", "-t", "PD,R,CG", timeout=10).stdout.strip(), 20)
            except (OSError, subprocess.SubprocessError):
                pass
        for name in reversed(list(self.processes)):
            proc = self.processes[name]
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=10)
        self.processes.clear()


def _write_config(root: Path, node: str, cpus: int, memory_mb: int, munge_socket: Path) -> Path:
    ctld_port, slurmd_port = _free_ports(2)
    for sub in ("state", "spool"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    conf = root / "slurm.conf"
    conf.write_text(
        "\n".join(
            [
                "# One-node test cluster (tests/slurm_cluster.py).",
                "ClusterName=uravatartest",
                f"SlurmctldHost={node}(127.0.0.1)",
                "SlurmUser=root",
                "SlurmdUser=root",
                f"SlurmctldPort={ctld_port}",
                f"SlurmdPort={slurmd_port}",
                "AuthType=auth/munge",
                "CredType=cred/munge",
                f"AuthInfo=socket={munge_socket}",
                f"StateSaveLocation={root / 'state'}",
                f"SlurmdSpoolDir={root / 'spool'}",
                f"SlurmctldPidFile={root / 'slurmctld.pid'}",
                f"SlurmdPidFile={root / 'slurmd.pid'}",
                f"SlurmctldLogFile={root / 'slurmctld.log'}",
                f"SlurmdLogFile={root / 'slurmd.log'}",
                "SlurmctldDebug=info",
                "SlurmdDebug=info",
                "ProctrackType=proctrack/linuxproc",
                "TaskPlugin=task/none",
                "JobAcctGatherType=jobacct_gather/none",
                "AccountingStorageType=accounting_storage/none",
                "JobCompType=jobcomp/none",
                "MpiDefault=none",
                "SwitchType=switch/none",
                "SchedulerType=sched/backfill",
                "SelectType=select/cons_tres",
                "SelectTypeParameters=CR_CPU",
                f"MinJobAge={MIN_JOB_AGE_S}",
                "ReturnToService=2",
                "SlurmdTimeout=300",
                "InactiveLimit=0",
                "KillWait=5",
                "MailProg=/bin/true",
                f"NodeName={node} NodeAddr=127.0.0.1 CPUs={cpus} RealMemory={memory_mb} State=UNKNOWN",
                f"PartitionName={PARTITION} Nodes={node} Default=YES MaxTime=INFINITE State=UP OverSubscribe=NO",
                "",
            ]
        )
    )
    # Read by slurmd only where a cgroup plugin is configured (none is); kept harmless.
    (root / "cgroup.conf").write_text(
        "CgroupAutomount=no\nConstrainCores=no\nConstrainRAMSpace=no\nConstrainDevices=no\n"
    )
    return conf


def _write_client_wrappers(folder: Path, conf: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name in CLIENTS:
        wrapper = folder / name
        wrapper.write_text(
            f'#!/bin/sh\nSLURM_CONF={shlex.quote(str(conf))} exec {shlex.quote(_which(name))} "$@"\n'
        )
        wrapper.chmod(0o755)
    return folder


def _make_munge_key(key: Path) -> None:
    mungekey = _which("mungekey")
    made = False
    if mungekey is not None:
        made = (
            subprocess.run(
                [mungekey, "--create", f"--keyfile={key}"], capture_output=True, timeout=30
            ).returncode
            == 0
        )
    if not made:
        key.write_bytes(os.urandom(1024))
    key.chmod(0o400)


def _wait(predicate, timeout: float, interval: float = 0.5) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if predicate():
                return True
        except (OSError, subprocess.SubprocessError):
            pass
        time.sleep(interval)
    return False


def start_cluster(root: Path, timeout: float = 90) -> SlurmCluster:
    """Start munged, slurmctld and slurmd under `root`; return once the node is idle."""
    if os.geteuid() != 0:
        raise ClusterUnavailable("the test cluster runs its daemons as root (SlurmUser=root); not root here")
    ensure_installed()
    root.mkdir(parents=True, exist_ok=True)
    root.chmod(0o700)  # munged refuses a socket folder others can write to
    node = socket.gethostname().split(".")[0]
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    memory_mb = max(256, min(_memory_mb() // 2, 8192))
    munge_socket = root / "munge.socket"
    conf = _write_config(root, node, cpus, memory_mb, munge_socket)
    bin_dir = _write_client_wrappers(root / "bin", conf)
    env = dict(os.environ, SLURM_CONF=str(conf), PATH=f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}")
    # The submitting process must not look like a Slurm job itself.
    for key in [
        k for k in env if k.startswith(("SLURM_", "SBATCH_", "SRUN_", "SQUEUE_")) and k != "SLURM_CONF"
    ]:
        del env[key]
    cluster = SlurmCluster(root, conf, bin_dir, node, cpus, memory_mb, env=env)
    try:
        key = root / "munge.key"
        _make_munge_key(key)
        logs = {name: open(root / f"{name}.out", "w") for name in DAEMONS}
        try:
            _start_daemons(cluster, logs, key, munge_socket, timeout)
        finally:
            for handle in logs.values():
                handle.close()
    except BaseException:
        cluster.stop()
        raise
    return cluster


def _start_daemons(cluster: SlurmCluster, logs: dict, key: Path, munge_socket: Path, timeout: float) -> None:
    root, conf, env, node, procs = cluster.root, cluster.conf, cluster.env, cluster.node, cluster.processes

    def start(name: str, *args: str) -> None:
        procs[name] = subprocess.Popen(
            [_which(name), *args],
            stdout=logs[name],
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )

    def failed(name: str, what: str) -> ClusterUnavailable:
        code = procs[name].poll()
        exited = f" (exited with {code})" if code is not None else ""
        return ClusterUnavailable(
            f"{name} {what}{exited}:\n{(root / f'{name}.out').read_text(errors='replace')}\n{cluster.logs()}"
        )

    # --force: munged otherwise refuses a socket folder that not everyone can enter (pytest's
    # temporary folders are 0700); only root uses this one.
    start(
        "munged",
        "--foreground",
        "--force",
        f"--socket={munge_socket}",
        f"--key-file={key}",
        f"--pid-file={root / 'munged.pid'}",
        f"--log-file={root / 'munged.log'}",
        f"--seed-file={root / 'munged.seed'}",
    )
    if (
        not _wait(lambda: munge_socket.exists() or procs["munged"].poll() is not None, 20)
        or not munge_socket.exists()
    ):
        raise failed("munged", "did not open its socket")

    start("slurmctld", "-D", "-f", str(conf))

    def ping() -> bool:
        return (
            procs["slurmctld"].poll() is not None
            or "UP" in cluster.run("scontrol", "ping", timeout=10).stdout
        )

    if not _wait(ping, timeout) or procs["slurmctld"].poll() is not None:
        raise failed("slurmctld", "did not answer `scontrol ping`")

    start("slurmd", "-D", "-N", node, "-f", str(conf))

    def idle() -> bool:
        if procs["slurmd"].poll() is not None:
            return True
        return (
            cluster.run("sinfo", "-h", "-N", "-n", node, "-o", "%t", timeout=10)
            .stdout.strip()
            .startswith("idle")
        )

    if not _wait(idle, timeout) or procs["slurmd"].poll() is not None:
        try:
            state = cluster.run("sinfo", "-N", "-l", timeout=10).stdout
        except (OSError, subprocess.SubprocessError) as error:
            state = f"(sinfo failed: {error})"
        raise failed("slurmd", f"did not bring node {node} to idle\n{state}")
