"""A ``shepherd`` child process as its starter sees it, wherever it runs.

The job runner and the experiment grid start each job or cell as ``python -m clients.cli
ARGS...``, its output in a log, and then only poll it, interrupt it (SIGINT, as Ctrl-C:
the run keeps its checkpoint) or kill it. ``ChildProcess`` is that much of a
``subprocess.Popen``; ``LocalLauncher`` starts one on this machine, as both did before
there was a choice, and ``service.placement.ray_cluster.RayLauncher`` on a Ray node.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO, Protocol

from service.transport.lifetime import dying_with


class ChildProcess(Protocol):
    """What a starter needs of its child: Popen's calls, and where the child runs."""

    @property
    def pid(self) -> int | None:
        """Its pid on its node; None while it waits for one."""

    @property
    def node(self) -> str | None:
        """The node it runs on (``ip (node id)`` on a cluster); None on this machine, or
        while it waits for a node."""

    @property
    def lost(self) -> str | None:
        """Why it is gone without an exit status of its own (its node was lost); None
        otherwise. A lost child's run resumes from its checkpoint elsewhere."""

    def poll(self) -> int | None: ...

    def wait(self, timeout: float | None = None) -> int:
        """Its exit status; ``subprocess.TimeoutExpired`` if it runs past ``timeout``."""

    def send_signal(self, sig: int) -> None: ...

    def kill(self) -> None: ...


class Launcher(Protocol):
    def head_answers(self) -> bool:
        """Whether what places the children is there (a cluster's head); always, here."""

    def start(
        self,
        args: Sequence[str],
        stdin: bytes,
        log: Path,
        env: Mapping[str, str],
        cpus: int,
        *,
        own_session: bool = False,
    ) -> ChildProcess:
        """``shepherd ARGS...`` with ``stdin`` written to it, its output appended to
        ``log``, ``env`` added to its environment, holding ``cpus`` cores; ``own_session``:
        a Ctrl-C at the starter's terminal does not reach it. OSError if it cannot start."""


class LocalProcess:
    """A child on this machine: a Popen that closes its log when it ends."""

    node = None
    lost = None

    def __init__(self, proc: subprocess.Popen[bytes], log: IO[bytes]) -> None:
        self._proc, self._log = proc, log

    @property
    def pid(self) -> int:
        return self._proc.pid

    def poll(self) -> int | None:
        rc = self._proc.poll()
        if rc is not None:
            self._log.close()
        return rc

    def wait(self, timeout: float | None = None) -> int:
        rc = self._proc.wait(timeout)
        self._log.close()
        return rc

    def send_signal(self, sig: int) -> None:
        with contextlib.suppress(ProcessLookupError):
            self._proc.send_signal(sig)

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            self._proc.kill()


class LocalLauncher:
    """Children on this machine, dying with it (``PR_SET_PDEATHSIG``): a starter killed
    outright leaves nothing training. ``cpus`` is not enforced: the starter counts them."""

    def head_answers(self) -> bool:
        """There is no cluster head to lose."""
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
    ) -> LocalProcess:
        return start_local(args, stdin, log, env, own_session=own_session)


def _interruptible(preexec: Callable[[], None]) -> Callable[[], None]:
    """``preexec`` and then SIGINT back to its default: a starter that ignores or blocks it
    (a Ray worker does) would pass that on through exec, and the child could then not be
    stopped as Ctrl-C stops it, keeping its checkpoint."""

    def run() -> None:
        preexec()
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})

    return run


def start_local(
    args: Sequence[str],
    stdin: bytes,
    log: Path,
    env: Mapping[str, str],
    *,
    own_session: bool = False,
) -> LocalProcess:
    """``shepherd ARGS`` under this Python on this machine, from the calling thread (the
    child dies when that thread ends: call it from one that lives as long as it should)."""
    log.parent.mkdir(parents=True, exist_ok=True)
    out = open(log, "ab")  # noqa: SIM115 (closed when the child ends)
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", "clients.cli", *args],
            stdin=subprocess.PIPE,
            stdout=out,
            stderr=subprocess.STDOUT,
            env={**os.environ, **env, "PYTHONUNBUFFERED": "1"},
            start_new_session=own_session,
            preexec_fn=_interruptible(dying_with(os.getpid())),
        )
    except OSError:
        out.close()
        raise
    assert proc.stdin is not None
    with contextlib.suppress(BrokenPipeError):
        proc.stdin.write(stdin)
    proc.stdin.close()
    return LocalProcess(proc, out)
