"""Child processes that die with the process that started them.

The service's job processes and router, and a grid's cells, are separate processes so a
crash in one cannot take the others down; but a parent that is killed outright (SIGKILL,
the OOM killer) runs no cleanup, and its children would go on training or routing with
nobody to watch them. ``dying_with`` arms ``PR_SET_PDEATHSIG`` in the child (Linux;
elsewhere a no-op), so the kernel kills it when its parent goes.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
from collections.abc import Callable

_PR_SET_PDEATHSIG = 1


def dying_with(parent: int) -> Callable[[], None]:
    """A ``preexec_fn`` for ``subprocess.Popen``: the child gets SIGKILL when the thread of
    ``parent`` that started it ends, so start children from a thread that lives as long as
    they should."""
    if not sys.platform.startswith("linux"):
        return lambda: None
    # Resolved here, in the parent: loading a library between fork and exec of a threaded
    # process could wait forever on a loader lock that another thread held at the fork.
    prctl = ctypes.CDLL(None, use_errno=True).prctl

    def arm() -> None:
        prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
        if os.getppid() != parent:
            os._exit(1)  # the parent died between fork and prctl: no orphan either

    return arm
