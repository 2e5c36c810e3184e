"""The actor's side of a child on a Ray node: one ``shepherd`` process, started and waited
on by one thread of the actor's own, so that it dies with that thread (``PR_SET_PDEATHSIG``)
and so with the actor.

Kept apart from ``ray_cluster`` (the starter's side) so that each new actor imports only
this and ``process``, not Shepherd's settings: every actor is a fresh Python process, and on
a small node what it imports is paid once per job.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from service.placement.process import start_local


def describe_node(ip: str, node_id: str) -> str:
    """A node as a job's record shows it: its address, and its id's first characters
    (two nodes on one machine share the address)."""
    return f"{ip} ({node_id[:8]})"


class ShepherdChild:
    """The actor's side: one ``shepherd`` process, started and waited on by one thread of
    the actor's own, so that it dies with that thread (``PR_SET_PDEATHSIG``)."""

    def __init__(self) -> None:
        self._proc: Any = None
        self._error: BaseException | None = None
        self._started = threading.Event()
        self._thread: threading.Thread | None = None

    def start(
        self, args: Sequence[str], stdin: bytes, log: str, env: Mapping[str, str], own: bool
    ) -> dict[str, Any]:
        import ray

        def run() -> None:
            try:
                # Under the node's own Python: sys.executable of the actor's process.
                self._proc = start_local(args, stdin, Path(log), env, own_session=own)
            except BaseException as exc:
                self._error = exc
            finally:
                self._started.set()
            if self._proc is not None:
                self._proc.wait()

        self._thread = threading.Thread(target=run, name="shepherd-child", daemon=True)
        self._thread.start()
        self._started.wait()
        if self._error is not None:
            raise self._error
        context = ray.get_runtime_context()
        node = describe_node(ray.util.get_node_ip_address(), context.get_node_id())
        return {"node": node, "pid": self._proc.pid}

    def wait(self) -> int:
        # Called at once after ``start``, and served beside it: wait for the child first.
        self._started.wait()
        assert self._thread is not None
        self._thread.join()
        return 127 if self._proc is None else self._proc.poll()

    def signal(self, sig: int) -> None:
        if self._proc is not None:
            self._proc.send_signal(sig)
