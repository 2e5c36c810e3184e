"""Children on the nodes of a Ray cluster: Ray places each, Ray queues what does not fit.

Each child is a Ray actor (``ShepherdChild``) holding the CPUs it asks for, which starts
the same ``shepherd`` command line a local child runs, under the node's own Python, with
its output in the log under the storage path. Ray decides where and when: a child that
does not fit waits in Ray's scheduler, not in ours. The actor keeps the child as a local
child of its own (``start_local``, dying with the actor's thread), so a killed actor or a
lost node leaves nothing training, and the child's run directory, on storage every node
shares, holds the checkpoint that a resume elsewhere continues from.

Ray is an optional extra (``pip install -e ".[cluster]"``); nothing here imports it until
a cluster is asked for.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from agent.config import ConfigError
from service.placement.ray_actor import describe_node

RAY_MISSING = (
    "--ray needs Ray, which Shepherd installs as an extra: pip install -e '.[cluster]' "
    "(ray==2.60.0)"
)


def _ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ConfigError(RAY_MISSING) from None
    return ray


def connect(address: str) -> None:
    """Join the Ray cluster at ``address`` (``auto``: the one started on this machine) as
    a driver; ConfigError in one line if there is none."""
    ray = _ray()
    if ray.is_initialized():
        return
    _reachable(address)
    # Ray's driver ends its process after 60 s without the head (the GCS); a service must
    # outlive it, to say so (``RayLauncher.head_answers``) rather than vanish.
    os.environ.setdefault("RAY_gcs_rpc_server_reconnect_timeout_s", str(10**7))
    try:
        ray.init(address=address, logging_level="ERROR", log_to_driver=False)
    except Exception as exc:  # ConnectionError, ValueError, RuntimeError: all say "none there"
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"cannot join the Ray cluster at '{address}': {first}") from None


def _reachable(address: str) -> None:
    """A HOST:PORT address answers: Ray itself would retry a dead one for minutes."""
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or "://" in address:
        return  # ``auto``, or a scheme of Ray's: Ray says at once when none is there
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=5).close()
    except OSError as exc:
        raise ConfigError(
            f"cannot join the Ray cluster at '{address}': nothing answers there "
            f"({exc.strerror or exc}); start one with `ray start --head`"
        ) from None


def nodes() -> list[dict[str, Any]]:
    """The cluster's live nodes as Ray lists them."""
    return [n for n in _ray().nodes() if n.get("Alive")]


def describe_cluster(address: str) -> str:
    """The joined cluster as a command's first line names it: its address, nodes, CPUs."""
    live = nodes()
    cpus = sum(n["Resources"].get("CPU", 0) for n in live)
    return f"the Ray cluster at {address} ({len(live)} nodes, {cpus:g} CPUs)"


_actor_class: Any = None


def _actor() -> Any:
    global _actor_class
    if _actor_class is None:
        # Threads: ``wait`` blocks while ``signal`` must still be served.
        from service.placement.ray_actor import ShepherdChild

        _actor_class = _ray().remote(max_concurrency=4, max_restarts=0)(ShepherdChild)
    return _actor_class


class RayProcess:
    """The starter's side: a child as ``ChildProcess`` describes it, answered by its actor."""

    def __init__(self, actor: Any, started: Any, ended: Any) -> None:
        self._actor, self._started, self._ended = actor, started, ended
        self._where: dict[str, Any] | None = None
        self._rc: int | None = None
        self._lost: str | None = None
        self._killed = False
        """Killed by its starter (a stop, or a grace period run out), not lost."""

    def _placed(self) -> bool:
        if self._where is None:
            ray = _ray()
            ready, _ = ray.wait([self._started], timeout=0)
            if ready:
                try:
                    self._where = ray.get(self._started)
                except Exception:  # its start failed, or its node went: poll says how
                    return False
        return self._where is not None

    @property
    def pid(self) -> int | None:
        return self._where["pid"] if self._placed() and self._where else None

    @property
    def node(self) -> str | None:
        return self._where["node"] if self._placed() and self._where else None

    @property
    def lost(self) -> str | None:
        return self._lost

    def poll(self) -> int | None:
        if self._rc is not None:
            return self._rc
        ray = _ray()
        self._placed()
        ready, _ = ray.wait([self._ended], timeout=0)
        if ready:
            self._rc = self._outcome()
        return self._rc

    def _outcome(self) -> int:
        ray = _ray()
        try:
            return int(ray.get(self._ended))
        except ray.exceptions.RayActorError as exc:
            if self._killed:
                return -signal.SIGKILL
            self._lost = (
                f"lost with its node {self.node} ({type(exc).__name__})"
                if self.node is not None
                else f"lost before it started, its node gone ({type(exc).__name__})"
            )
            return -signal.SIGKILL

    def wait(self, timeout: float | None = None) -> int:
        if self._rc is not None:
            return self._rc
        ray = _ray()
        ready, _ = ray.wait([self._ended], timeout=timeout)
        if not ready:
            raise subprocess.TimeoutExpired("shepherd (on Ray)", timeout or 0.0)
        self._rc = self._outcome()
        return self._rc

    def send_signal(self, sig: int) -> None:
        if self._rc is not None:
            return
        if not self._placed():
            # Still waiting for a node: nothing runs yet, so nothing to interrupt.
            self.kill()
            return
        self._actor.signal.remote(sig)

    def kill(self) -> None:
        """The actor and its child: the child dies with the actor's thread."""
        self._killed = True
        _ray().kill(self._actor, no_restart=True)


class RayLauncher:
    """Children placed by the Ray cluster this process joined (``connect``), each holding
    ``cpus`` of a node's CPUs, spread over the nodes."""

    def __init__(self, address: str) -> None:
        connect(address)
        host, _, port = _ray().get_runtime_context().gcs_address.rpartition(":")
        self._head = (host, int(port))

    def head_answers(self) -> bool:
        """Whether the cluster's head (its GCS) takes a connection now."""
        try:
            socket.create_connection(self._head, timeout=2).close()
        except OSError:
            return False
        return True

    def start(
        self,
        args: Sequence[str],
        stdin: bytes,
        log: Path,
        env: Mapping[str, str],
        cpus: int,
        *,
        own_session: bool = False,
    ) -> RayProcess:
        actor = (
            _actor()
            .options(
                num_cpus=cpus,
                scheduling_strategy="SPREAD",
                name=f"shepherd-{uuid.uuid4().hex[:12]}",
            )
            .remote()
        )
        started = actor.start.remote(list(args), stdin, str(log), dict(env), own_session)
        return RayProcess(actor, started, actor.wait.remote())


def check_storage(path: Path, option: str = "--storage") -> None:
    """Every live node can write under ``path``, and this machine reads what each wrote:
    the run directories there are shared. ConfigError naming the first node that cannot."""
    ray = _ray()
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(
            f"{option} '{path}': cannot make it here ({exc.strerror or exc})"
        ) from None
    token = uuid.uuid4().hex

    def probe(folder: str, name: str, text: str) -> str | None:
        try:
            (Path(folder) / name).write_text(text)
        except OSError as exc:
            return f"{type(exc).__name__}: {exc.strerror or exc}"
        return None

    remote_probe = ray.remote(num_cpus=0, max_retries=0)(probe)
    checks = []
    for node in nodes():
        node_id = node["NodeID"]
        strategy = NodeAffinitySchedulingStrategy(node_id, soft=False)
        name = f".shepherd-probe-{token}-{node_id[:12]}"
        ref = remote_probe.options(scheduling_strategy=strategy).remote(str(path), name, node_id)
        checks.append((describe_node(node["NodeManagerAddress"], node_id), name, node_id, ref))
    try:
        for where, name, node_id, ref in checks:
            error = ray.get(ref, timeout=120)
            if error is not None:
                raise ConfigError(f"{option} '{path}': node {where} cannot write it ({error})")
            probe_file = path / name
            if not probe_file.exists() or probe_file.read_text() != node_id:
                raise ConfigError(
                    f"{option} '{path}': node {where} wrote it, but this machine does not "
                    "see what it wrote; every node needs the same shared filesystem there"
                )
    finally:
        for _, name, _, _ in checks:
            (path / name).unlink(missing_ok=True)
