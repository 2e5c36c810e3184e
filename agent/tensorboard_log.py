"""The run's metrics rows as TensorBoard scalars, written beside ``metrics.jsonl``.

Every numeric field of a row becomes a scalar tagged by the row's kind, at the row's env
steps: ``train/critic_loss``, ``train/qfilter_fraction``, ``train/takeover_fraction``,
``eval/success_rate``, ``eval/safety_violations/gripper_outside_its_workspace``. So
``tensorboard --logdir runs/`` shows each run directory as a run, side by side.

``metrics.jsonl`` stays the record; the event file is rebuilt from it whenever a process
starts training the run (the earlier event files are removed, the rows it keeps written
again, then each new row as it comes). A resume first drops the rows after its checkpoint
(``RunDirectory.truncate_metrics``) and writes them again as it retrains, so rebuilding keeps
each row in TensorBoard exactly once; a run killed before its writer flushed gets its last
rows back at the resume too. The rebuilt rows carry the rebuild's wall time: TensorBoard's
Step axis is env steps, and ``train/wall_time`` is the run's own clock.

The writer is tensorboardX's (numpy and protobuf, no TensorFlow, no TensorBoard): a thread
of its own serialises and writes the events, so a row costs the training loop only the
hand-over: 2.3 ms for a FetchPush-v4 round's 19 scalars at the paper's settings, against
an 11 s round on a loaded 2-core machine, and 5.5 ms a row with the thread's work
(``bench/tensorboard_cost.py``). Rebuilding costs that much a kept row: a 300k-step run's
315 rows, under 2 s.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

EVENT_FILE_GLOB = "events.out.tfevents.*"
FLUSH_SECONDS = 10
"""How stale a live TensorBoard may see the run (tensorboardX's default: 120 s)."""


def scalars(row: dict[str, Any]) -> dict[str, float]:
    """The row's numeric fields under ``KIND/FIELD`` tags; its step (``env_steps``), text,
    lists (takeover states), missing values (None: a task without success) and booleans
    are not scalars."""
    kind = row.get("kind", "train")
    return {
        f"{kind}/{key}": float(value)
        for key, value in row.items()
        if key != "env_steps"
        and isinstance(value, int | float)
        and not isinstance(value, bool)
        and math.isfinite(value)
    }


class TensorBoardLog:
    """The event file of one process's training of a run."""

    def __init__(self, directory: Path, rows: Iterable[dict[str, Any]]) -> None:
        """Replace the event files in ``directory`` by one that holds ``rows`` (the rows the
        run keeps), to which later rows are added."""
        from tensorboardX import SummaryWriter

        for stale in directory.glob(EVENT_FILE_GLOB):
            stale.unlink()
        self._writer = SummaryWriter(str(directory), flush_secs=FLUSH_SECONDS)
        for row in rows:
            self.write(row)

    def write(self, row: dict[str, Any]) -> None:
        step = int(row["env_steps"])
        for tag, value in scalars(row).items():
            self._writer.add_scalar(tag, value, step)

    def close(self) -> None:
        """Write what is queued and close the file."""
        self._writer.close()
