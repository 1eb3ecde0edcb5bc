"""A real single-node SLURM for the tests: munged, slurmctld and slurmd of Debian's packages, started
on this host in a temporary folder of their own and stopped afterwards.

Nothing of the system's configuration is used or touched: munged gets its own key, socket, pid, seed
and log files; slurm.conf names this host as the controller and the one node (2 CPUs, in partition
``cpu``), free TCP ports, and state, spool, pid and log paths in the folder. The clients (sbatch,
squeue, scontrol, scancel, sinfo) find it through ``SLURM_CONF``; jobs inherit the submitter's
environment (sbatch's default ``--export=ALL``). Accounting is off (``sacct`` does not work): job
states come from ``scontrol show job``.

``start_cluster()`` returns a :class:`SlurmCluster`, or raises :class:`Unavailable` with the reason
(not root, a binary missing, a daemon that did not come up); ``cluster.stop()`` cancels every job,
then ends the daemons it started, by the pids in their pid files. ``python tests/slurm_cluster.py``
starts one and prints an ``export SLURM_CONF=…`` line, for trying things by hand (Ctrl-C stops it).
"""

from __future__ import annotations

import atexit
import os
import re
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

BINARIES = ("munged", "munge", "unmunge", "slurmctld", "slurmd", "sinfo", "sbatch", "squeue", "scontrol", "scancel")
DEBIAN_PACKAGES = "slurmctld slurmd munge slurm-client"
PARTITION = "cpu"
CPUS = 2
# states after which a job runs no more (PENDING with DependencyNeverSatisfied is settled too: see
# SlurmCluster.settled)
FINAL = {"COMPLETED", "FAILED", "CANCELLED", "TIMEOUT", "NODE_FAIL", "OUT_OF_MEMORY", "PREEMPTED", "BOOT_FAIL"}
FINAL |= {"DEADLINE"}

SLURM_CONF = """\
# written by tests/slurm_cluster.py: a one-node cluster on this host, everything under {base}
ClusterName=sft3dtest
SlurmctldHost={host}
SlurmUser=root
SlurmdUser=root
SlurmctldPort={ctld_port}
SlurmdPort={slurmd_port}
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket={munge_socket}
StateSaveLocation={base}/state
SlurmdSpoolDir={base}/spool
SlurmctldPidFile={base}/slurmctld.pid
SlurmdPidFile={base}/slurmd.pid
SlurmctldLogFile={base}/log/slurmctld.log
SlurmdLogFile={base}/log/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
PlugStackConfig={base}/plugstack.conf
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
SwitchType=switch/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
SchedulerType=sched/builtin
# a job whose dependency is met starts at the controller's next background pass (1 s), not 3 s later
SchedulerParameters=batch_sched_delay=0
ReturnToService=2
SlurmdParameters=config_overrides
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
JobAcctGatherType=jobacct_gather/none
# a finished job's record stays this long (its state is read with scontrol); SIGKILL follows the
# SIGTERM of scancel or the time limit after KillWait seconds; no grace past --time
MinJobAge={min_job_age}
KillWait={kill_wait}
OverTimeLimit=0
InactiveLimit=0
DefMemPerCPU={mem_per_cpu}
NodeName={host} CPUs={cpus} RealMemory={real_memory} State=UNKNOWN
PartitionName={partition} Nodes={host} Default=YES State=UP MaxTime=INFINITE
"""


class Unavailable(Exception):
    """SLURM cannot run here (the message says why)."""


def why_unavailable() -> str | None:
    """Why this machine cannot start the test cluster, or None."""
    missing = [b for b in BINARIES if shutil.which(b) is None and not Path("/usr/sbin", b).exists()]
    if missing:
        return f"SLURM is not installed ({', '.join(missing)} not found; Debian: apt-get install {DEBIAN_PACKAGES})"
    if os.geteuid() != 0:
        return "the test SLURM runs its daemons as root (SlurmUser=root, jobs as root); this is not root"
    return None


def _exe(name: str) -> str:
    return shutil.which(name) or str(Path("/usr/sbin", name))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("", 0))
        return s.getsockname()[1]


def _mem_total_mb() -> int:
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemTotal:"):
            return int(line.split()[1]) // 1024
    return 4096


def _alive(pid: int, name: str | None = None) -> bool:
    """The process lives (a zombie does not) and, when ``name`` is given, is that program."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        comm = Path(f"/proc/{pid}/comm").read_text().strip()
    except (OSError, IndexError):
        return False
    return state not in ("Z", "X") and (name is None or comm == name)


def wait_for(condition, timeout: float, what: str, interval: float = 0.1):
    """Poll ``condition()`` until it returns something truthy (returned), or raise TimeoutError."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what}: not within {timeout:.0f} s")
        time.sleep(interval)


@dataclass
class Job:
    """One job or array task as ``scontrol show job`` reports it."""

    id: str  # 12 or 12_3 (array task)
    job_id: int  # SLURM's own id of this job / array task
    state: str
    reason: str
    exit_code: str  # status:signal
    fields: dict[str, str] = field(repr=False, default_factory=dict)


@dataclass
class SlurmCluster:
    base: Path
    conf: Path
    host: str
    env: dict[str, str]  # os.environ with SLURM_CONF: for the clients and what they submit
    pid_files: list[Path]

    def client(self, *args: str, check: bool = True, timeout: float = 60, **kw) -> subprocess.CompletedProcess:
        """A SLURM client command (``sbatch``, ``squeue`` …) against this cluster."""
        r = subprocess.run(
            [_exe(args[0]), *args[1:]], capture_output=True, text=True, env=self.env, timeout=timeout, **kw
        )
        if check and r.returncode != 0:
            raise RuntimeError(f"{' '.join(args)}: exit {r.returncode}: {r.stderr.strip()}")
        return r

    def jobs(self, *ids: int | str) -> list[Job]:
        """Every job and array task of the given job ids (array tasks one by one, as their
        ``ArrayJobId_ArrayTaskId``); a purged record (older than MinJobAge) is left out."""
        out: list[Job] = []
        for jid in ids:
            r = self.client("scontrol", "-o", "show", "job", str(jid), check=False)
            for line in r.stdout.splitlines():
                f = dict(m.groups() for m in re.finditer(r"(\w+)=(\S*)", line))
                if "JobId" not in f:
                    continue
                name = f"{f['ArrayJobId']}_{f['ArrayTaskId']}" if "ArrayTaskId" in f else f["JobId"]
                out.append(Job(name, int(f["JobId"]), f["JobState"], f.get("Reason", ""), f.get("ExitCode", ""), f))
        return out

    @staticmethod
    def settled(job: Job) -> bool:
        """Runs no more: a final state, or pending on a dependency that failed."""
        return job.state in FINAL or (job.state == "PENDING" and job.reason == "DependencyNeverSatisfied")

    def wait_settled(self, ids, timeout: float = 180) -> dict[str, Job]:
        """Poll until every job of ``ids`` (array tasks included) is settled; by id."""

        def done():
            jobs = self.jobs(*ids)
            # an array's tasks that have not started yet are one PENDING record (e.g. 12_[1-3])
            return {j.id: j for j in jobs} if jobs and all(map(self.settled, jobs)) else None

        return wait_for(done, timeout, f"SLURM jobs {ids} settled", interval=0.25)

    def cancel_all(self, timeout: float = 60) -> None:
        """Cancel every job and wait until none is left running or pending."""
        self.client("scancel", "--user", "root", check=False)
        wait_for(
            lambda: not self.client("squeue", "-h", "-o", "%i", check=False).stdout.strip(),
            timeout,
            "every job cancelled",
            interval=0.25,
        )

    def node_state(self) -> str:
        return self.client("sinfo", "-h", "-N", "-o", "%T", check=False).stdout.strip()

    def stop(self) -> None:
        """Cancel the jobs, then end every daemon this cluster started (by its pid file), and any
        job step of its slurmd left over; remove the folder. Safe to call twice."""
        if not self.base.exists():
            return
        try:
            self.cancel_all()
        except (TimeoutError, RuntimeError, subprocess.TimeoutExpired):
            pass
        finally:
            stop_daemons(self.pid_files)
            for pid in _step_daemons(self.conf):  # started by our slurmd (they outlive it by design)
                os.kill(pid, signal.SIGKILL)
            shutil.rmtree(self.base, ignore_errors=True)


def _step_daemons(conf: Path) -> list[int]:
    """Live slurmstepd processes of the slurmd that read ``conf`` (it passes SLURM_CONF on)."""
    mark = f"SLURM_CONF={conf}".encode()
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if (entry / "comm").read_text().strip() == "slurmstepd" and mark in (entry / "environ").read_bytes().split(
                b"\0"
            ):
                if _alive(int(entry.name)):
                    out.append(int(entry.name))
        except OSError:
            continue
    return out


def stop_daemons(pid_files: list[Path], timeout: float = 30) -> None:
    """SIGTERM the daemon of each pid file (``munged.pid``: munged …), last started first, if that pid
    still is that program; SIGKILL it if it lives on after ``timeout``."""
    for pf in reversed(pid_files):
        try:
            pid = int(pf.read_text().split()[0])
        except (OSError, ValueError, IndexError):
            continue
        if not _alive(pid, pf.stem):
            continue
        os.kill(pid, signal.SIGTERM)
        try:
            wait_for(lambda: not _alive(pid, pf.stem), timeout, f"{pf.stem} (pid {pid}) ended")
        except TimeoutError:
            os.kill(pid, signal.SIGKILL)


def start_cluster(
    base: Path | None = None, *, min_job_age: int = 300, kill_wait: int = 5, timeout: float = 60
) -> SlurmCluster:
    """munged, slurmctld and slurmd in ``base`` (default: a new folder in /tmp), the node idle."""
    reason = why_unavailable()
    if reason:
        raise Unavailable(reason)
    # munged wants the socket's folder and those above it searchable by all; pytest's tmp folders
    # are 0700, so the folder is made here (short paths: a unix socket's path is ≤ 107 bytes)
    base = Path(base or tempfile.mkdtemp(prefix="sft3d-slurm-", dir="/tmp"))
    base.chmod(0o755)
    for sub in ("state", "spool", "log", "munge"):
        (base / sub).mkdir(exist_ok=True)
    (base / "plugstack.conf").write_text("")
    pid_files: list[Path] = []
    try:
        sock = _start_munged(base, pid_files, timeout)
        host = socket.gethostname().split(".")[0]
        real_memory = min(20000, _mem_total_mb() // 2)
        conf = base / "slurm.conf"
        conf.write_text(
            SLURM_CONF.format(
                base=base,
                host=host,
                ctld_port=_free_port(),
                slurmd_port=_free_port(),
                munge_socket=sock,
                min_job_age=min_job_age,
                kill_wait=kill_wait,
                mem_per_cpu=real_memory // CPUS,
                cpus=CPUS,
                real_memory=real_memory,
                partition=PARTITION,
            )
        )
        env = dict(os.environ, SLURM_CONF=str(conf))
        for daemon in ("slurmctld", "slurmd"):
            pid_files.append(base / f"{daemon}.pid")
            r = subprocess.run(
                [_exe(daemon), "-f", str(conf)], capture_output=True, text=True, env=env, timeout=timeout
            )
            if r.returncode != 0:
                raise Unavailable(f"{daemon} did not start: {r.stderr.strip() or r.stdout.strip()} (log: {base}/log)")
        cluster = SlurmCluster(base, conf, host, env, pid_files)
        try:
            wait_for(lambda: cluster.node_state() == "idle", timeout, f"node {host} idle in sinfo")
        except TimeoutError as e:
            log = (base / "log" / "slurmd.log").read_text()[-2000:] if (base / "log" / "slurmd.log").exists() else ""
            raise Unavailable(f"{e} (sinfo: {cluster.node_state()!r}; slurmd.log ends: {log})") from None
        return cluster
    except BaseException:
        stop_daemons(pid_files)
        shutil.rmtree(base, ignore_errors=True)
        raise


def _start_munged(base: Path, pid_files: list[Path], timeout: float) -> Path:
    """munged with its own key, socket, pid, seed and log files; returns its socket once a
    credential made through it decodes."""
    key, sock = base / "munge.key", base / "munge" / "munge.socket"
    key.write_bytes(os.urandom(1024))
    key.chmod(0o600)
    pid_files.append(base / "munged.pid")
    r = subprocess.run(
        [_exe("munged"), f"--socket={sock}", f"--key-file={key}", f"--pid-file={base}/munged.pid"]
        + [f"--log-file={base}/log/munged.log", f"--seed-file={base}/munged.seed"],
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    if r.returncode != 0:
        raise Unavailable(f"munged did not start: {r.stderr.strip()}")

    def decodes() -> bool:
        cred = subprocess.run([_exe("munge"), "-n", "-S", str(sock)], capture_output=True, timeout=timeout)
        if cred.returncode != 0:
            return False
        return (
            subprocess.run([_exe("unmunge"), "-S", str(sock)], input=cred.stdout, capture_output=True).returncode == 0
        )

    try:
        wait_for(decodes, timeout, "munge -n | unmunge")
    except TimeoutError as e:
        raise Unavailable(str(e)) from None
    return sock


@pytest.fixture(scope="session")
def slurm_cluster() -> Iterator[SlurmCluster]:
    """The session's SLURM (started on first use, stopped at the end of the session). Skips where
    SLURM is not installed or this is not root; a cluster that does not come up is an error."""
    reason = why_unavailable()
    if reason:
        pytest.skip(reason)
    cluster = start_cluster()
    atexit.register(cluster.stop)  # also when the session ends without its teardown
    try:
        yield cluster
    finally:
        cluster.stop()


@pytest.fixture
def slurm(slurm_cluster, monkeypatch) -> Iterator[SlurmCluster]:
    """``slurm_cluster`` with ``SLURM_CONF`` set for the test (its sbatch and what that submits); no
    job of the test is left after it."""
    monkeypatch.setenv("SLURM_CONF", str(slurm_cluster.conf))
    yield slurm_cluster
    slurm_cluster.cancel_all()


if __name__ == "__main__":
    c = start_cluster()
    print(f"export SLURM_CONF={c.conf}", flush=True)
    try:
        signal.pause()
    except KeyboardInterrupt:
        pass
    finally:
        c.stop()
