"""A real two-node Ray cluster on loopback only, for the cluster tests.

``LoopbackCluster`` starts a network namespace of its own that holds only ``lo`` (``unshare
--net``), and in it a Ray head and a second node (``ray start``, each with its own CPUs);
every command of a test then runs inside that namespace (``nsenter``), so that neither Ray
nor Shepherd can reach or be reached past this machine, and both nodes are at 127.0.0.1.
Needs root (to make the namespace) and Ray (the ``cluster`` extra).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

RAY = str(Path(sys.executable).with_name("ray"))
PORT = 6390


def why_not() -> str | None:
    """Why a loopback cluster cannot run here (None: it can)."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return "Ray is not installed (pip install -e '.[cluster]')"
    if shutil.which("unshare") is None or shutil.which("nsenter") is None:
        return "unshare and nsenter (util-linux) are needed"
    probe = subprocess.run(["unshare", "--net", "true"], capture_output=True)
    if probe.returncode != 0:
        return f"cannot make a network namespace: {probe.stderr.decode().strip()}"
    return None


class LoopbackCluster:
    """A namespace with loopback only, holding a Ray head and one more node."""

    def __init__(self, cpus: Sequence[int] = (1, 1)) -> None:
        self.cpus = tuple(cpus)
        # Ray's sockets live under its temp dir: a short path keeps them under 108 bytes.
        self.temp = Path(tempfile.mkdtemp(prefix="shray", dir="/tmp"))
        self.holder: subprocess.Popen[bytes] | None = None
        self.address = f"127.0.0.1:{PORT}"

    def env(self) -> dict[str, str]:
        return {
            **os.environ,
            "RAY_USAGE_STATS_ENABLED": "0",
            "PYTHONUNBUFFERED": "1",
            # Ray's own probe for the machine's address has nowhere to go in here.
            "RAY_NODE_IP_ADDRESS": "127.0.0.1",
        }

    def command(self, argv: Sequence[str]) -> list[str]:
        """``argv`` run inside the namespace."""
        assert self.holder is not None
        return ["nsenter", f"--net=/proc/{self.holder.pid}/ns/net", "--", *argv]

    def run(
        self, argv: Sequence[str], timeout: float = 300, **kw: object
    ) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            self.command(argv),
            env=self.env(),
            capture_output=True,
            text=True,
            timeout=timeout,
            **kw,  # type: ignore[call-overload]
        )

    def popen(self, argv: Sequence[str], **kw: object) -> subprocess.Popen[bytes]:
        return subprocess.Popen(self.command(argv), env=self.env(), **kw)  # type: ignore[call-overload]

    def start(self) -> None:
        self.holder = subprocess.Popen(
            ["unshare", "--net", "--", "sh", "-c", "ip link set lo up && exec sleep 100000"]
        )
        deadline = time.monotonic() + 10
        while self.run(["ip", "-o", "link", "show", "lo"]).stdout.find("UP") < 0:
            if time.monotonic() > deadline:
                raise RuntimeError("loopback did not come up in the namespace")
            time.sleep(0.05)
        if not self.cpus:
            return  # a namespace with no cluster in it
        common = ["--node-ip-address", "127.0.0.1", "--disable-usage-stats"]
        common += ["--object-store-memory", str(100 * 2**20)]
        head = [RAY, "start", "--head", "--port", str(PORT), "--num-cpus", str(self.cpus[0])]
        head += ["--include-dashboard=false", "--temp-dir", str(self.temp), *common]
        self._checked(head)
        for n in self.cpus[1:]:
            self._checked([RAY, "start", "--address", self.address, "--num-cpus", str(n), *common])

    def raylets(self) -> set[int]:
        """The pids of the namespace's raylets (one per node)."""
        assert self.holder is not None
        ns = os.readlink(f"/proc/{self.holder.pid}/ns/net")
        found = set()
        for pid in self._in_namespace(ns):
            with contextlib.suppress(OSError):
                if Path(f"/proc/{pid}/comm").read_text().strip() == "raylet":
                    found.add(pid)
        return found

    def add_node(self, cpus: int) -> int:
        """One more node with ``cpus`` CPUs; its raylet's pid (SIGKILL it to lose the node)."""
        before = self.raylets()
        common = ["--node-ip-address", "127.0.0.1", "--disable-usage-stats"]
        common += ["--object-store-memory", str(100 * 2**20)]
        self._checked([RAY, "start", "--address", self.address, "--num-cpus", str(cpus), *common])
        (new,) = self.raylets() - before
        return new

    def _checked(self, argv: Sequence[str]) -> None:
        done = self.run(argv, timeout=180)
        if done.returncode != 0:
            raise RuntimeError(f"{' '.join(argv)} failed:\n{done.stdout}\n{done.stderr}")

    def nodes(self) -> list[dict[str, object]]:
        """Ray's list of the cluster's live nodes, asked from inside the namespace."""
        code = (
            f"import json, ray; ray.init(address={self.address!r}, logging_level='ERROR'); "
            "print(json.dumps([{'ip': n['NodeManagerAddress'], 'id': n['NodeID'], "
            "'cpus': n['Resources'].get('CPU', 0)} for n in ray.nodes() if n['Alive']]))"
        )
        done = self.run([sys.executable, "-c", code], timeout=120)
        assert done.returncode == 0, done.stderr
        return json.loads(done.stdout.strip().splitlines()[-1])

    def _in_namespace(self, ns: str) -> list[int]:
        assert self.holder is not None
        found = []
        for entry in os.listdir("/proc"):
            if entry.isdigit() and int(entry) != self.holder.pid:
                with contextlib.suppress(OSError):
                    if os.readlink(f"/proc/{entry}/ns/net") == ns:
                        found.append(int(entry))
        return found

    def stop(self) -> None:
        if self.holder is None:
            return
        # Not ``ray stop``, which stops every Ray process of the machine, other tests'
        # clusters too: what runs in this namespace is found by its network namespace.
        ns = os.readlink(f"/proc/{self.holder.pid}/ns/net")
        for sig in (signal.SIGTERM, signal.SIGKILL):
            for pid in self._in_namespace(ns):
                with contextlib.suppress(OSError):
                    os.kill(pid, sig)
            deadline = time.monotonic() + 10
            while self._in_namespace(ns) and time.monotonic() < deadline:
                time.sleep(0.1)
        self.holder.kill()
        self.holder.wait()
        self.holder = None
        shutil.rmtree(self.temp, ignore_errors=True)


@contextlib.contextmanager
def loopback_cluster(cpus: Sequence[int] = (1, 1)) -> Iterator[LoopbackCluster]:
    cluster = LoopbackCluster(cpus)
    try:
        cluster.start()
        yield cluster
    finally:
        cluster.stop()
