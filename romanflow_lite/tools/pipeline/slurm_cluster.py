"""A real single-node Slurm cluster in a scratch folder: Debian's munged, slurmctld and slurmd,
started as root without systemd, so that the Slurm executor can be tested (and tried) on one
machine against the real sbatch/squeue/scancel.

    python -m romanflow_lite.tools.pipeline.slurm_cluster start --dir /tmp/slurm
    eval "$(python -m romanflow_lite.tools.pipeline.slurm_cluster env --dir /tmp/slurm)"
    sbatch --wait job.sh; squeue; sacct -j 1
    python -m romanflow_lite.tools.pipeline.slurm_cluster status --dir /tmp/slurm
    python -m romanflow_lite.tools.pipeline.slurm_cluster stop --dir /tmp/slurm

Needs Debian's `slurmctld slurmd slurm-client munge` (`./run.sh setup` installs them as root)
and root: the daemons run as root (SlurmUser/SlurmdUser), so jobs run as root too.

Accounting: there is no slurmdbd, and Slurm 22.05's sacct reads only from slurmdbd (the text
storage it once had is gone; jobcomp/filetxt is written but sacct cannot read it), so the real
sacct fails with "Slurm accounting storage is disabled". submitit then warns on every poll and
leaves job.state at UNKNOWN; its result() still works from the result file, but a job that
dies without writing one (scancel, time limit, a killed process) would be waited on forever.
So `env` puts a stand-in `sacct` first on PATH that answers from `squeue --states=all`, which
keeps finished jobs for MinJobAge (an hour here): JobID, State, NodeList and a few more fields,
always in `--parsable2` form. `LocalCluster(..., sacct=False)` leaves the real one.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PACKAGES = "slurmctld slurmd slurm-client munge"
TOOLS = ("munged", "munge", "slurmctld", "slurmd", "sbatch", "sinfo", "squeue", "scancel",
         "sdiag")
STATE_FILE = "cluster.json"
# the daemons in the order they start; stop goes the other way
DAEMONS = ("munged", "slurmctld", "slurmd")
# finished jobs stay visible to squeue (and so to the stand-in sacct) this long
MIN_JOB_AGE_S = 3600


class SlurmClusterError(RuntimeError):
    """LocalCluster cannot start or stop; the message says why, with the daemons' log tails."""


def _search_path() -> str:
    # the daemons live in /usr/sbin, which a non-root PATH may lack
    return os.environ.get("PATH", os.defpath) + ":/usr/sbin:/sbin"


def why_unavailable() -> str | None:
    """None when LocalCluster can start here, else the reason (not root, tools missing)."""
    missing = [t for t in TOOLS if shutil.which(t, path=_search_path()) is None]
    if missing:
        return (f"Slurm is not installed ({', '.join(missing)} not found): install Debian's "
                f"{PACKAGES} (`./run.sh setup` does it when run as root)")
    if os.geteuid() != 0:
        return ("LocalCluster must run as root: its slurmctld and slurmd run as SlurmUser/"
                "SlurmdUser root (run the tests as root, or `sudo ./run.sh test`)")
    return None


def _tool(name: str) -> str:
    path = shutil.which(name, path=_search_path())
    if path is None:
        raise SlurmClusterError(why_unavailable() or f"{name} not found")
    return path


def short_hostname() -> str:
    """The node's name: slurmd matches NodeName against the short host name."""
    return socket.gethostname().split(".")[0]


def usable_memory_mb(meminfo: str = "/proc/meminfo") -> int:
    """MemTotal in MiB less 5%: slurmd drains a node whose RealMemory exceeds what it finds."""
    for line in Path(meminfo).read_text().splitlines():
        if line.startswith("MemTotal:"):
            return int(int(line.split()[1]) / 1024 * 0.95)
    raise SlurmClusterError(f"no MemTotal line in {meminfo}")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def slurm_conf(folder: Path, *, node: str, cpus: int, memory_mb: int, partition: str,
               munge_socket: str, ports: tuple[int, int], first_job_id: int = 1) -> str:
    """The slurm.conf of a one-node cluster whose state, spool, pid and log files lie in folder."""
    ctld_port, slurmd_port = ports
    return f"""\
# written by romanflow_lite.tools.pipeline.slurm_cluster (LocalCluster)
ClusterName=romanflow
SlurmctldHost={node}(127.0.0.1)
SlurmctldPort={ctld_port}
SlurmdPort={slurmd_port}
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket={munge_socket}
StateSaveLocation={folder}/state
SlurmdSpoolDir={folder}/spool
SlurmctldPidFile={folder}/slurmctld.pid
SlurmdPidFile={folder}/slurmd.pid
SlurmctldLogFile={folder}/slurmctld.log
SlurmdLogFile={folder}/slurmd.log
# no cgroups in a container: track job processes by parent pid, bind nothing
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
# a node that was down comes back when its slurmd registers
ReturnToService=2
# no slurmdbd: sacct cannot work (see the module docstring); completions go to a text file
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/filetxt
JobCompLoc={folder}/jobcomp.txt
MailProg=/bin/true
# schedule a new job at once, not up to 3 s later (batch_sched_delay's default)
SchedulerParameters=batch_sched_delay=0
MinJobAge={MIN_JOB_AGE_S}
# submitit caches job states by id for the whole process: ids of two clusters must not meet
FirstJobId={first_job_id}
# scancel's SIGTERM is followed by SIGKILL after this many seconds (default 30)
KillWait=5
NodeName={node} NodeAddr=127.0.0.1 CPUs={cpus} RealMemory={memory_mb} State=UNKNOWN
PartitionName={partition} Nodes={node} Default=YES MaxTime=INFINITE State=UP
"""


def _alive(pid: int, marker: str) -> bool:
    """Whether pid is still one of our daemons (its command line names marker), not a zombie
    and not a process that reused the pid."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return marker in cmdline and stat.rsplit(")", 1)[1].split()[0] != "Z"


def _step_sids(conf: str) -> set[int]:
    """The sids (os.getsid) of the live slurmstepd processes that this cluster's
    slurmd started (their environment names its slurm.conf)."""
    sids = set()
    for d in Path("/proc").iterdir():
        try:
            if (not d.name.isdigit() or not _alive(int(d.name), "slurmstepd")
                    or not (d / "cmdline").read_bytes().startswith(b"slurmstepd")):
                continue
            if f"SLURM_CONF={conf}".encode() in (d / "environ").read_bytes().split(b"\0"):
                sids.add(os.getsid(int(d.name)))
        except OSError:
            continue
    return sids


def _kill_steps(conf: str) -> None:
    """SIGKILL what jobs left after their cluster stopped: slurmstepd setsid()s and outlives
    slurmd, and a job's processes share its sid."""
    sids = _step_sids(conf)
    for d in Path("/proc").iterdir() if sids else ():
        try:
            if d.name.isdigit() and os.getsid(int(d.name)) in sids:
                os.kill(int(d.name), signal.SIGKILL)
        except OSError:
            pass


def _tail(path: Path, lines: int = 15) -> str:
    try:
        text = path.read_text(errors="replace").splitlines()[-lines:]
    except OSError:
        return f"  ({path.name}: none)"
    return "\n".join([f"  --- {path}"] + [f"  {line}" for line in text])


class LocalCluster:
    """A one-node Slurm cluster with its files in `folder`; a context manager.

        with LocalCluster(tmp_path / "slurm") as cluster:
            os.environ.update(cluster.env)     # submitit runs sbatch/squeue/sacct with os.environ
            executor = submitit.AutoExecutor(folder=tmp_path / "jobs")
            executor.update_parameters(slurm_partition=cluster.partition, cpus_per_task=1)
            job = executor.submit(f, 3)
            # or: subprocess.run(["sbatch", "--wait", "job.sh"], env={**os.environ, **cluster.env})

    Constructor: LocalCluster(folder, *, partition="debug", cpus=os.cpu_count(),
    memory_mb=usable_memory_mb(), sacct=True, timeout_s=60.0). `folder` is created; it holds
    slurm.conf, the munge key, state/, spool/, bin/sacct (the stand-in), the daemons' logs
    (slurmctld.log, slurmd.log; munged.stderr, slurmctld.stderr, slurmd.stderr with what
    failed early), jobcomp.txt (one line per finished job) and cluster.json (the pids, for
    `stop` and `status` from another process). munged's socket lives in a fresh
    /tmp/romanflow-munge-* folder instead (removed by stop), since munged wants every folder
    above its socket searchable by all.

    After start() (or `with`):
      env        {"SLURM_CONF": <folder>/slurm.conf, "PATH": <folder>/bin first when sacct=True}:
                 what sbatch, squeue, sinfo, scancel, srun, sacct and submitit need; jobs
                 inherit it through sbatch's default --export=ALL
      partition  the one (default) partition; node, cpus, memory_mb: the node's name and size
      conf       the slurm.conf path; folder: the scratch folder
      status()   {"munged": bool, "slurmctld": bool, "slurmd": bool, "node": sinfo's state}
    stop() (also on leaving `with`, whatever the body raised): cancels every job, waits for
    running ones to end, stops slurmd, slurmctld and munged (SIGTERM, then SIGKILL after 10 s)
    and leaves no daemon of this cluster behind; it is a no-op when nothing runs. The folder is
    kept for its logs. start() raises SlurmClusterError when not root, when Slurm is not
    installed (naming the packages and `./run.sh setup`), when this folder's cluster already
    runs, or when the node is not idle within timeout_s (with the tails of the daemons' logs).

    Each cluster has its own munged, key, socket and free TCP ports, so two clusters do not
    share state; they would still compete for the same CPUs.
    """

    def __init__(self, folder: str | os.PathLike, *, partition: str = "debug",
                 cpus: int | None = None, memory_mb: int | None = None, sacct: bool = True,
                 timeout_s: float = 60.0):
        self.folder = Path(folder).absolute()
        self.partition = partition
        self.node = short_hostname()
        self.cpus = cpus or os.cpu_count() or 1
        self.memory_mb = memory_mb or usable_memory_mb()
        self.sacct = sacct
        self.timeout_s = timeout_s
        self.conf = self.folder / "slurm.conf"
        self._procs: dict[str, subprocess.Popen] = {}
        self._path = os.environ.get("PATH", os.defpath)  # before a caller puts env in os.environ

    @property
    def env(self) -> dict[str, str]:
        env = {"SLURM_CONF": str(self.conf)}
        if self.sacct:
            env["PATH"] = f"{self.folder / 'bin'}:{self._path}"
        return env

    def __enter__(self) -> LocalCluster:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---- start

    def start(self) -> LocalCluster:
        reason = why_unavailable()
        if reason:
            raise SlurmClusterError(reason)
        if any(self.status()[name] for name in DAEMONS):
            raise SlurmClusterError(
                f"a LocalCluster already runs in {self.folder}: stop it first "
                f"(python -m {__spec__.name} stop --dir {self.folder})")
        try:
            self._start()
        except BaseException:
            self.stop()
            raise
        return self

    def _start(self) -> None:
        for sub in ("state", "spool", "bin"):
            (self.folder / sub).mkdir(parents=True, exist_ok=True)
        # munged refuses a socket below a folder that others cannot search (pytest's tmp_path)
        munge_dir = Path(tempfile.mkdtemp(prefix="romanflow-munge-", dir="/tmp"))
        munge_dir.chmod(0o711)
        socket_path = str(munge_dir / "munge.socket")
        self._save_state({"munge_dir": str(munge_dir), "pids": {}})
        key = self.folder / "munge.key"
        if not key.exists():
            # a key of this cluster's own: it never depends on (or leaks) the machine's key
            key.touch(mode=0o600)
            key.write_bytes(os.urandom(128))
        self.conf.write_text(slurm_conf(
            self.folder, node=self.node, cpus=self.cpus, memory_mb=self.memory_mb,
            partition=self.partition, munge_socket=socket_path,
            ports=(_free_port(), _free_port()), first_job_id=random.randrange(1, 50_000_000)))
        if self.sacct:
            stand_in = self.folder / "bin" / "sacct"
            stand_in.write_text(f"#!/bin/sh\nexec '{sys.executable}' -m {__spec__.name} "
                                f"sacct \"$@\"\n")
            stand_in.chmod(0o755)

        self._spawn("munged", [
            _tool("munged"), "--foreground", f"--key-file={key}", f"--socket={socket_path}",
            f"--pid-file={munge_dir / 'munged.pid'}",
            f"--seed-file={self.folder / 'munged.seed'}"], marker=socket_path)
        self._wait("munged answers", lambda: subprocess.run(
            [_tool("munge"), "--socket", socket_path, "--no-input"],
            capture_output=True).returncode == 0)
        # -c: a new cluster each start, not the jobs of the last one in this folder
        self._spawn("slurmctld", [_tool("slurmctld"), "-D", "-c", "-f", str(self.conf)],
                    marker=str(self.conf))
        self._spawn("slurmd", [_tool("slurmd"), "-D", "-f", str(self.conf), "-N", self.node],
                    marker=str(self.conf))
        self._wait(f"node {self.node} is idle", lambda: self._node_state() == "idle")
        # until its first scheduling pass (2-3 s after start) slurmctld lets a new job wait
        # for it; sbatch --wait then polls only after 10 s
        self._wait("slurmctld has scheduled once", self._scheduler_ran)

    def _spawn(self, name: str, argv: list[str], marker: str) -> None:
        # setsid: Ctrl-C in the caller's terminal does not reach the daemon
        with open(self.folder / f"{name}.stderr", "wb") as err:
            proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                    stderr=err, start_new_session=True, env=self._daemon_env())
        self._procs[name] = proc
        state = self._load_state()
        state["pids"][name] = {"pid": proc.pid, "marker": marker}
        self._save_state(state)

    def _daemon_env(self) -> dict[str, str]:
        return {**os.environ, "SLURM_CONF": str(self.conf), "PATH": _search_path()}

    def _wait(self, what: str, ready) -> None:
        deadline = time.monotonic() + self.timeout_s
        while True:
            for name, proc in self._procs.items():
                if proc.poll() is not None:
                    raise SlurmClusterError(
                        f"{name} exited with status {proc.returncode} while waiting until "
                        f"{what}:\n{self.log_tails()}")
            if ready():
                return
            if time.monotonic() > deadline:
                raise SlurmClusterError(
                    f"timed out after {self.timeout_s:.0f} s waiting until {what} "
                    f"(sinfo: {self._node_state() or 'no answer'}):\n{self.log_tails()}")
            time.sleep(0.2)

    def _node_state(self) -> str:
        try:
            out = subprocess.run([_tool("sinfo"), "--noheader", "--Node", "--nodes", self.node,
                                  "--format=%T"], capture_output=True, text=True, timeout=10,
                                 env={**os.environ, **self.env})
        except subprocess.TimeoutExpired:
            return ""
        return out.stdout.strip() if out.returncode == 0 else ""

    def _scheduler_ran(self) -> bool:
        try:
            out = subprocess.run([_tool("sdiag")], capture_output=True, text=True, timeout=10,
                                 env={**os.environ, **self.env})
        except subprocess.TimeoutExpired:
            return False
        cycles = re.search(r"Main schedule statistics.*?Total cycles:\s*(\d+)", out.stdout, re.S)
        return bool(cycles) and int(cycles.group(1)) > 0

    def log_tails(self, lines: int = 20) -> str:
        """The last lines each daemon wrote, for error messages: in the foreground they copy
        their log to stderr, which also holds what fails before the log file opens."""
        return "\n".join(_tail(self.folder / f"{d}.stderr", lines) for d in DAEMONS)

    # ---- state shared with `stop`/`status` in another process

    def _load_state(self) -> dict:
        try:
            return json.loads((self.folder / STATE_FILE).read_text())
        except (OSError, ValueError):
            return {"munge_dir": None, "pids": {}}

    def _save_state(self, state: dict) -> None:
        tmp = self.folder / f"{STATE_FILE}.tmp"
        tmp.write_text(json.dumps(state, indent=1))
        tmp.replace(self.folder / STATE_FILE)

    def _running(self, name: str, state: dict) -> bool:
        if name in self._procs:
            return self._procs[name].poll() is None
        entry = state["pids"].get(name)
        return bool(entry) and _alive(entry["pid"], entry["marker"])

    def status(self) -> dict:
        """Which of this folder's daemons run, and the node's state as sinfo reports it."""
        state = self._load_state()
        out = {name: self._running(name, state) for name in DAEMONS}
        out["node"] = self._node_state() if out["slurmctld"] else ""
        return out

    # ---- stop

    def stop(self) -> None:
        state = self._load_state()
        try:
            if self._running("slurmctld", state) and self._running("slurmd", state):
                self._cancel_all()
        finally:
            survivors = [name for name in reversed(DAEMONS) if not self._terminate(name, state)]
            _kill_steps(str(self.conf))
            if survivors:
                raise SlurmClusterError(f"{', '.join(survivors)} survived SIGKILL "
                                        f"(pids in {self.folder / STATE_FILE})")
            if state.get("munge_dir"):
                shutil.rmtree(state["munge_dir"], ignore_errors=True)
            (self.folder / STATE_FILE).unlink(missing_ok=True)
            self._procs.clear()

    def _cancel_all(self, wait_s: float = 15.0) -> None:
        env = {**os.environ, **self.env}
        run = dict(capture_output=True, text=True, timeout=15, env=env)
        try:
            # every job, whoever submitted it: root may cancel them all
            out = subprocess.run([_tool("squeue"), "--noheader", "--format=%A"], **run)
            jobs = out.stdout.split() if out.returncode == 0 else []
            if jobs:
                subprocess.run([_tool("scancel"), *jobs], **run)
            # slurmd ends a job's processes through its slurmstepd; stopping slurmd before
            # that would leave them running
            deadline = time.monotonic() + wait_s
            while time.monotonic() < deadline:
                out = subprocess.run([_tool("squeue"), "--noheader", "--format=%A",
                                      "--states=RUNNING,COMPLETING,CONFIGURING"], **run)
                if out.returncode != 0 or not out.stdout.strip():
                    return
                time.sleep(0.2)
        except subprocess.TimeoutExpired:
            pass

    def _terminate(self, name: str, state: dict, grace_s: float = 10.0) -> bool:
        """SIGTERM, then SIGKILL after grace_s; whether the daemon is gone."""
        entry = state["pids"].get(name)
        proc = self._procs.get(name)
        if entry is None and proc is None:
            return True
        pid = proc.pid if proc else entry["pid"]
        for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 5.0)):
            if not self._running(name, state):
                break
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                break
            deadline = time.monotonic() + wait_s
            while self._running(name, state) and time.monotonic() < deadline:
                time.sleep(0.05)
        return not self._running(name, state)


# ---- the stand-in sacct

# sacct's field names that squeue can answer, and squeue's format letter for each
SQUEUE_FIELDS = {"JobID": "%i", "JobIDRaw": "%A", "JobName": "%j", "Partition": "%P",
                 "State": "%T", "NodeList": "%N", "Reason": "%r", "Elapsed": "%M",
                 "AllocCPUS": "%C", "Start": "%S", "End": "%e", "Submit": "%V"}
SEP = "\x1f"  # between squeue's fields: no job name contains it


def sacct_stand_in(argv: list[str]) -> str:
    """What `sacct argv` prints, answered from `squeue --states=all`: the jobs that squeue
    still knows (MinJobAge), one line per job or array task, always in --parsable2 form."""
    p = argparse.ArgumentParser(prog="sacct (LocalCluster's stand-in)")
    p.add_argument("-o", "--format", default="JobID,JobName,Partition,State,NodeList")
    p.add_argument("-j", "--jobs", action="append", default=[])
    p.add_argument("-n", "--noheader", action="store_true")
    for flag in ("-P", "--parsable2", "-p", "--parsable", "-X", "--allocations", "-a",
                 "--allusers"):
        p.add_argument(flag, action="store_true", dest=flag.strip("-").replace("-", "_"))
    args, _ = p.parse_known_args(argv)
    fields = [f.split("%")[0] for f in args.format.split(",") if f]
    unknown = [f for f in fields if f not in SQUEUE_FIELDS]
    if unknown:
        raise SystemExit(f"sacct (LocalCluster's stand-in, from squeue) knows no field "
                         f"{', '.join(unknown)}; it knows {', '.join(SQUEUE_FIELDS)}")
    fmt = SEP.join(SQUEUE_FIELDS[f] for f in fields)
    ids = [j for arg in args.jobs for j in arg.split(",") if j] or [None]
    lines = [] if args.noheader else ["|".join(fields)]
    for job in ids:
        # one squeue per id: squeue rejects a whole list when one id is no longer known
        argv_q = ["squeue", "--noheader", "--states=all", f"--format={fmt}"]
        out = subprocess.run(argv_q + ([f"--jobs={job}"] if job else []),
                             capture_output=True, text=True)
        lines += [line.replace(SEP, "|") for line in out.stdout.splitlines() if line]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog=f"python -m {__spec__.name}",
        description="A single-node Slurm cluster (munged, slurmctld, slurmd as root) whose "
                    "files live in --dir.")
    p.add_argument("command", choices=["start", "stop", "status", "env", "sacct"],
                   help="start, stop or show the cluster; env prints the `export` lines "
                        "that sbatch and submitit need")
    p.add_argument("--dir", type=Path, help="the cluster's scratch folder")
    p.add_argument("--partition", default="debug", help="the partition's name (start)")
    args, rest = p.parse_known_args(argv)
    if args.command == "sacct":  # the stand-in that `env` puts on PATH
        sys.stdout.write(sacct_stand_in(rest))
        return 0
    if rest:
        p.error(f"unrecognized arguments: {' '.join(rest)}")
    if args.dir is None:
        p.error("--dir is required")
    cluster = LocalCluster(args.dir, partition=args.partition)
    try:
        if args.command == "start":
            t0 = time.monotonic()
            cluster.start()
            print(f"started in {time.monotonic() - t0:.1f} s; node {cluster.node} "
                  f"({cluster.cpus} CPUs, {cluster.memory_mb} MB), partition "
                  f"{cluster.partition}", file=sys.stderr)
        if args.command in ("start", "env"):
            for k, v in cluster.env.items():
                print(f"export {k}='{v}'")
        elif args.command == "stop":
            t0 = time.monotonic()
            cluster.stop()
            print(f"stopped in {time.monotonic() - t0:.1f} s", file=sys.stderr)
        elif args.command == "status":
            status = cluster.status()
            print(" ".join(f"{k}={'up' if v is True else 'down' if v is False else v or '-'}"
                           for k, v in status.items()))
            return 0 if all(status[d] for d in DAEMONS) else 1
    except SlurmClusterError as e:
        print(f"slurm_cluster: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
