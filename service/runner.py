"""Job processes: each job trains in its own ``shepherd train`` child, never in the API.

One thread (not the event loop) starts queued jobs up to the concurrency limit, watches
its children and records how each ended. A child gets its spec on stdin, as
``service/runs/experiment.py`` starts grid cells, and resumes with ``shepherd train --resume``
when its run directory already holds a run. A job with workers gets ``--workers N`` (and
``--connect`` to the service's router, when it runs one for remote workers); its process
writes its workers to ``RUN_DIR/workers/status.json``, which ``live()`` reads. A child
that fails says why in ``RUN_DIR/failure.json`` (``--failure-file``), which the runner
reads for the job's reason. It reports the phase it is in (Q^G's fit, the RoA
calibration, training) to ``runs/JOB.progress.json`` (``--progress-file``), which
``phase()`` reads for the job's progress.

Durability: children die with the service (``PR_SET_PDEATHSIG`` on Linux), so a
killed service leaves no training process behind; a restarted service first makes
sure that no process of an earlier life still writes a job's run directory, then
queues the jobs that were running so they resume from their last checkpoints.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import signal
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agent.run_dir import FAILURE_FILE, RunDirectory, RunDirError, RunFailure
from service.placement.process import ChildProcess, Launcher, LocalLauncher
from service.progress import PhaseRecord, read_phase
from service.store import Job, JobStore
from service.transport.lifetime import dying_with
from service.transport.router import SupervisedRouter
from service.transport.worker_status import read_status, status_path

logger = logging.getLogger("shepherd.jobs")


def run_dir_of(data_dir: Path, job_id: str) -> Path:
    return data_dir / "runs" / job_id


def log_of(data_dir: Path, job_id: str) -> Path:
    return data_dir / "runs" / f"{job_id}.log"


def progress_file_of(data_dir: Path, job_id: str) -> Path:
    """Where the job's process keeps the phase it is in (``service.progress.PhaseFile``):
    beside its log, since the supervisor's calibration runs before its run directory is
    written."""
    return data_dir / "runs" / f"{job_id}.progress.json"


def job_failure_reason(run_dir: Path, log: Path, returncode: int) -> str:
    """Why a job process failed: the record it wrote (``RunFailure``), else how it ended."""
    failure = RunFailure.read(run_dir / FAILURE_FILE)
    return failure.describe() if failure is not None else exit_reason(returncode, log)


def exit_reason(returncode: int, log: Path) -> str:
    """How a process that left no failure record ended (killed, or dead before its
    ``main`` could write one): its exit status or signal, and where its log is. The log
    is pointed at, not read: what a process says there is for people."""
    if returncode < 0:
        return f"job process killed by {signal.Signals(-returncode).name}"
    return f"job process exited with status {returncode} without a failure record; see {log}"


def _process_writes(pid: int, run_dir: Path) -> bool:
    """Whether ``pid`` is alive and is a training process of ``run_dir`` (a pid may have
    been reused by something else since it was stored)."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError, PermissionError):
        return False
    return state != "Z" and str(run_dir).encode() in cmdline


def ensure_no_writer(pid: int | None, run_dir: Path, timeout_s: float = 30.0) -> None:
    """Kill an earlier life's training process of ``run_dir`` and wait until it is gone."""
    if pid is None or not _process_writes(pid, run_dir):
        return
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + timeout_s
    while _process_writes(pid, run_dir):
        if time.monotonic() > deadline:
            raise RuntimeError(f"process {pid} still writes {run_dir} after SIGKILL")
        time.sleep(0.05)


def wait_unheld(run_dir: Path, timeout_s: float = 60.0) -> None:
    """Wait until no process holds ``run_dir`` for training (``RunDirectory.hold``), as an
    earlier life's process on a cluster node lets go when Ray ends the actor whose owner,
    the service, died."""
    if not run_dir.is_dir():
        return
    run = RunDirectory(run_dir)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            run.hold()
        except RunDirError:
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"{run_dir} is still trained by an earlier process after {timeout_s:.0f} s"
                ) from None
            time.sleep(0.2)
        else:
            run.release()
            return


@dataclass
class _Child:
    job_id: str
    proc: ChildProcess
    started_at: float
    workers: int = 0
    interrupted_at: float | None = None
    recorded: bool = False
    """Whether the store has its pid and node (a cluster's child has them once placed)."""


HEAD_CHECK_S = 5.0
"""How often the runner asks whether a cluster's head still answers (a TCP connect)."""


@dataclass
class RunnerSettings:
    data_dir: Path
    max_jobs: int
    poll_seconds: float = 0.5
    stop_grace_seconds: float = 60.0
    """How long a stopped job may take to exit after SIGINT before it is killed."""
    env: dict[str, str] = field(default_factory=dict)
    """Extra environment for job processes."""
    worker_listen: tuple[str, ...] = ()
    """Where the service's router takes remote workers; empty: no router, and a job's
    workers are its local ones only."""
    max_workers_total: int | None = None
    """The most local simulator workers of all running jobs together; None: no cap."""
    storage: Path | None = None
    """Where the jobs' run directories, logs and phase files live (``STORAGE/runs``);
    None: the data directory. On a cluster, a filesystem every node shares."""
    ray_address: str | None = None
    """The Ray cluster that places the job processes (each holding 1 + its workers' CPUs,
    queued by Ray until they fit); None: this machine, ``max_jobs`` at once."""

    @property
    def runs_root(self) -> Path:
        """What ``run_dir_of`` and the other paths of a job are under."""
        return self.storage or self.data_dir


class JobProcesses:
    """The ``shepherd train`` children of one service: the command line of each job, its
    start with its spec on stdin and its output in its log, and what it writes back (its
    simulator workers, and why it failed)."""

    def __init__(
        self, settings: RunnerSettings, router: SupervisedRouter | None, launcher: Launcher
    ) -> None:
        self.settings = settings
        self.router = router
        self.launcher = launcher

    def command(self, job: Job) -> tuple[list[str], bytes]:
        """``shepherd train``'s arguments for the job, and what goes to its stdin."""
        root = self.settings.runs_root
        run_dir = run_dir_of(root, job.id)
        failure = run_dir / FAILURE_FILE
        cmd = ["train", "--no-progress"]
        cmd += ["--failure-file", str(failure)]
        cmd += ["--progress-file", str(progress_file_of(root, job.id))]
        if job.workers:
            # Not part of the spec: where episodes are simulated does not change them, so
            # a resume gets the same flags and its stored config still agrees.
            cmd += ["--workers", str(job.workers)]
            if self.router is not None:
                cmd += ["--connect", self.router.connect]
        if (run_dir / "config.json").exists():
            RunFailure.clear(failure)  # how the last attempt ended is not this one's reason
            return [*cmd, "--resume", str(run_dir)], b""
        if run_dir.exists():
            shutil.rmtree(run_dir)  # left by a process killed before it wrote its config
        return [*cmd, "--config", "-", "--run-dir", str(run_dir)], json.dumps(job.spec).encode()

    def start(self, job: Job) -> _Child:
        """The job's process, its spec written; OSError if it cannot start."""
        args, stdin = self.command(job)
        # The phase an earlier attempt reached is not where this one is.
        progress_file_of(self.settings.runs_root, job.id).unlink(missing_ok=True)
        proc = self.launcher.start(
            args,
            stdin,
            log_of(self.settings.runs_root, job.id),
            self.settings.env,
            cpus=1 + job.workers,
            # Its own session: a Ctrl-C at the service's terminal reaches the service, which
            # then decides what its children do.
            own_session=True,
        )
        return _Child(job.id, proc, time.time(), job.workers)

    def simulators(self, child: _Child) -> list[dict[str, Any]]:
        """The child's simulator workers, live and lost, as it last wrote them."""
        if child.workers == 0:
            return []
        run_dir = run_dir_of(self.settings.runs_root, child.job_id)
        return read_status(status_path(run_dir), child.proc.pid or 0)

    def failure_reason(self, job_id: str, returncode: int) -> str:
        run_dir, log = (f(self.settings.runs_root, job_id) for f in (run_dir_of, log_of))
        return job_failure_reason(run_dir, log, returncode)


class JobRunner:
    """Starts, watches and stops the job processes of one service."""

    def __init__(self, store: JobStore, settings: RunnerSettings) -> None:
        self.store = store
        self.settings = settings
        self._children: dict[str, _Child] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="shepherd-jobs", daemon=True)
        self.router = (
            SupervisedRouter(
                settings.worker_listen,
                settings.data_dir / "router.log",
                preexec_fn=dying_with(os.getpid()),
            )
            if settings.worker_listen
            else None
        )
        self._head_checked = -HEAD_CHECK_S
        self.cluster_lost: str | None = None
        """Why the cluster's head is gone, once it stopped answering; None while it answers
        (and always, on one machine)."""
        # On a cluster, joining it (ConfigError if it cannot) comes with the runner.
        self.processes = JobProcesses(settings, self.router, self._launcher())

    def _launcher(self) -> Launcher:
        if self.settings.ray_address is None:
            return LocalLauncher()
        from service.placement.ray_cluster import RayLauncher

        return RayLauncher(self.settings.ray_address)

    # -- lifecycle -----------------------------------------------------------------

    def start(self) -> None:
        """Start the workers' router (RouterError if it cannot), then the jobs."""
        if self.router is not None:
            self.router.start()
        self.recover()
        self._thread.start()

    def shutdown(self) -> None:
        """Interrupt the children and queue their jobs again, to resume on the next start;
        then stop the router, which carried the jobs' last word to their remote workers."""
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join()
        if self.router is not None:
            self.router.stop()

    def wake(self) -> None:
        """Look at the store now rather than at the next poll (a job was submitted or stopped)."""
        self._wake.set()

    def recover(self) -> None:
        """After a restart (or a kill): what the last life left running resumes."""
        for job in self.store.with_status("running", "stopping"):
            run_dir = run_dir_of(self.settings.runs_root, job.id)
            if job.node is None:  # a process on this machine
                ensure_no_writer(job.pid, run_dir)
            else:  # on a node: it dies with the actor the last life owned, soon after it
                wait_unheld(run_dir)
            if job.status == "stopping":
                self.store.transition(job.id, ("stopping",), "stopped", pid=None)
            else:
                self.store.transition(job.id, ("running",), "queued", pid=None)

    def live(self) -> list[dict[str, Any]]:
        """The job processes running now, each followed by its simulator workers: live,
        and those it lost, as the job process last wrote them."""
        with self._lock:
            children = list(self._children.values())
        out: list[dict[str, Any]] = []
        for c in children:
            out.append(
                {
                    "kind": "job-process",
                    "job_id": c.job_id,
                    "pid": c.proc.pid,
                    "node": c.proc.node,
                    "started_at": c.started_at,
                }
            )
            simulators = self.processes.simulators(c)
            out += [{"kind": "simulator", "job_id": c.job_id, **w} for w in simulators]
        return out

    def live_workers(self, job_id: str) -> int:
        """What collects the job's episodes now: its live simulator workers, or, for a job
        without workers, its own process while it runs."""
        with self._lock:
            child = self._children.get(job_id)
        if child is None:
            return 0
        if child.workers == 0:
            return 1 if child.proc.pid is not None else 0  # on a cluster: once placed
        return sum(bool(w.get("live")) for w in self.processes.simulators(child))

    def phase(self, job_id: str) -> PhaseRecord | None:
        """The phase the job's process last reported (its last attempt's, once it ended);
        None before it reported one."""
        return read_phase(progress_file_of(self.settings.runs_root, job_id))

    # -- the loop ------------------------------------------------------------------

    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                try:
                    self._tick()
                except Exception:  # a full disk, say: keep supervising what runs
                    logger.exception("job runner tick failed")
                self._wake.wait(self.settings.poll_seconds)
                self._wake.clear()
        finally:
            self._interrupt_all()

    def _tick(self) -> None:
        for child in list(self._children.values()):
            if not child.recorded and child.proc.pid is not None:
                child.recorded = True
                self.store.set_pid(child.job_id, child.proc.pid, child.proc.node)
            rc = child.proc.poll()
            if rc is not None:
                self._finished(child, rc)
        self._stop_requested()
        if self.router is not None:
            self.router.check()
        if not self._cluster_answers():
            return  # nothing can start, and what runs cannot be told from what was lost
        for job in self.store.with_status("queued"):
            if not self._fits(job):
                break  # queued jobs start in order: a later one does not overtake
            self._launch(job)

    def _cluster_answers(self) -> bool:
        """On a cluster, whether its head answers; once it does not, every running job says
        so in its reason, and the service's health (``cluster_lost``) too. A driver cannot
        join a head that comes back (it is a new cluster), so that lasts until a restart."""
        now = time.monotonic()
        if self.cluster_lost is None and now - self._head_checked >= HEAD_CHECK_S:
            self._head_checked = now
            answers = self.processes.launcher.head_answers()
        else:
            answers = True
        if self.cluster_lost is None and not answers:
            self.cluster_lost = (
                f"the Ray head at {self.settings.ray_address} stopped answering at "
                f"{time.strftime('%H:%M:%S')}; restart shepherd serve once it is back, and "
                "the jobs resume from their checkpoints"
            )
            logger.error("%s", self.cluster_lost)
        if self.cluster_lost is None:
            return True
        for job in self.store.with_status("running"):
            if job.reason != self.cluster_lost:
                self.store.transition(job.id, ("running",), "running", reason=self.cluster_lost)
        return False

    def _fits(self, job: Job) -> bool:
        """Whether the job may start now: on a cluster always (Ray queues what does not
        fit its nodes), here within ``max_jobs`` and the workers' cap."""
        if self.settings.ray_address is not None:
            return True
        return len(self._children) < self.settings.max_jobs and self._workers_fit(job)

    def _workers_fit(self, job: Job) -> bool:
        """Whether the job's local workers fit under the service's total beside those
        of the running jobs."""
        cap = self.settings.max_workers_total
        running = sum(child.workers for child in self._children.values())
        return cap is None or running + job.workers <= cap

    def _stop_requested(self) -> None:
        """SIGINT the children of stopping jobs, as Ctrl-C (the checkpoint is kept), and
        kill those still running after the grace period."""
        stopping = {j.id for j in self.store.with_status("stopping")}
        now = time.monotonic()
        for job_id, child in list(self._children.items()):
            if job_id not in stopping:
                continue
            if child.interrupted_at is None:
                child.proc.send_signal(signal.SIGINT)
                child.interrupted_at = now
            elif now - child.interrupted_at > self.settings.stop_grace_seconds:
                child.proc.kill()

    def _launch(self, job: Job) -> None:
        # Claim first: a stop that lands between the claim and the start is seen next tick.
        if not self.store.transition(
            job.id,
            ("queued",),
            "running",
            started_at=time.time(),
            attempts=job.attempts + 1,
            node=None,
            reason=None,  # why it waited (a lost cluster) is not this attempt's
        ):
            return
        try:
            child = self.processes.start(job)
        except OSError as exc:
            # Claimed as running, it must not stay so without a process.
            reason = f"cannot start the job process: {exc}"
            self.store.transition(job.id, ("running",), "failed", reason=reason)
            return
        if child.proc.pid is not None:  # here at once; on a cluster once Ray places it
            child.recorded = True
            self.store.set_pid(job.id, child.proc.pid, child.proc.node)
        with self._lock:
            self._children[job.id] = child

    def _finished(self, child: _Child, rc: int) -> None:
        with self._lock:
            del self._children[child.job_id]
        job = self.store.get(child.job_id)
        if job is None:
            return
        if child.proc.lost is not None and job.status == "running":
            # Not the job's failure: it resumes from its checkpoint where Ray puts it next.
            logger.warning("job %s %s; queued to resume", job.id, child.proc.lost)
            self.store.transition(job.id, ("running",), "queued", pid=None)
        elif rc == 0:
            self.store.transition(job.id, ("running", "stopping"), "succeeded", pid=None)
        elif job.status == "stopping":
            self.store.transition(job.id, ("stopping",), "stopped", pid=None)
        else:
            reason = self.processes.failure_reason(job.id, rc)
            self.store.transition(job.id, ("running",), "failed", pid=None, reason=reason)

    def _interrupt_all(self) -> None:
        """On shutdown: SIGINT every child, wait, and queue the running jobs again."""
        children = list(self._children.values())
        for child in children:
            child.proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + self.settings.stop_grace_seconds
        for child in children:
            try:
                rc = child.proc.wait(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                child.proc.kill()
                rc = child.proc.wait()
            job = self.store.get(child.job_id)
            if job is not None and rc == 0:
                self.store.transition(job.id, ("running", "stopping"), "succeeded", pid=None)
            elif job is not None:
                self.store.transition(job.id, ("stopping",), "stopped", pid=None)
                self.store.transition(job.id, ("running",), "queued", pid=None)
        with self._lock:
            self._children.clear()
