"""How a command ends on an exception: user mistakes in one line with exit status 2,
training that diverged with 1, an interrupt with 130; anything else is a crash, which
Python reports with its traceback."""

from __future__ import annotations

import traceback

from agent.config import ConfigError
from agent.run_dir import RunDirError, RunFailure
from agent.training import TrainingDiverged
from controllers.guides import GuideError
from controllers.tasks import UnknownTaskError
from service.store import DataDirBusy
from supervisor.lyapunov import EstimateError, NoModelError

USER_ERRORS = (
    ConfigError,
    RunDirError,
    UnknownTaskError,
    GuideError,
    DataDirBusy,
    NoModelError,
    EstimateError,
)
INTERRUPTED = "interrupted; continue with 'shepherd train --resume RUN_DIR'"


def failure_of(exc: BaseException) -> RunFailure:
    """How a command that raised ``exc`` ends: its one-line reason and exit status."""
    if isinstance(exc, USER_ERRORS):
        return RunFailure("user-error", str(exc), 2)
    if isinstance(exc, TrainingDiverged):
        return RunFailure("diverged", f"training diverged: {exc}", 1)
    if isinstance(exc, KeyboardInterrupt):
        return RunFailure("interrupted", INTERRUPTED, 130)
    # Python prints the traceback; its last line is what a reader of the log sees.
    shown = "".join(traceback.format_exception_only(type(exc), exc)).strip().splitlines()
    return RunFailure("crashed", shown[-1].strip() if shown else type(exc).__name__, 1)
