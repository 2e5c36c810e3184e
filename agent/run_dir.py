"""The run directory: resolved config, metrics, and a resumable checkpoint.

    RUN_DIR/
      config.json      the resolved TrainConfig, written once when the run starts
      metrics.jsonl    one JSON object per training round ("kind": "train") and
                       per evaluation ("kind": "eval")
      checkpoint.pt    networks, optimisers, normalisers, replay, RNG states, counters
      events.out.tfevents.*
                       the metrics rows as TensorBoard scalars (``tensorboard`` setting;
                       ``agent.tensorboard_log``), rebuilt from metrics.jsonl when a
                       process starts training the run
      failure.json     why the last ``shepherd train`` of the run ended with an error
                       (``RunFailure``); removed when the run starts again

Every write is atomic (a temporary file, then a rename), so a run killed at any
moment leaves the previous checkpoint whole. One process at a time trains a run: it
holds a lock on the directory itself (``RunDirectory.hold``).
"""

from __future__ import annotations

import fcntl
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, get_args

import numpy as np
import torch

from agent.config import ConfigError, TrainConfig

if TYPE_CHECKING:
    from agent.tensorboard_log import TensorBoardLog

FORMAT = "shepherd-run/1"
FAILURE_FILE = "failure.json"
FAILURE_FORMAT = "shepherd-failure/1"


class RunDirError(ValueError):
    """The directory is not a Shepherd run, is unreadable, or disagrees with the request."""


def _atomic_write(path: Path, write: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


FailureKind = Literal["user-error", "diverged", "interrupted", "crashed"]
"""A refused request or setting (exit 2), non-finite training (1), SIGINT (130), or any
other exception (1, with Python's traceback in the log)."""

_SERVICE_REASONS: dict[str, str] = {
    "user-error": "{reason}",
    "diverged": "{reason}",
    # What the service said of these when it read them from the process's last log line.
    "interrupted": "job process exited with status {exit_status}: shepherd: {reason}",
    "crashed": "job process exited with status {exit_status}: {reason}",
}


@dataclass(frozen=True)
class RunFailure:
    """Why a training process ended with an error, as it writes it to ``failure.json``
    for whoever launched it (the service's job runner reads it, not the log)."""

    kind: FailureKind
    reason: str
    """One line: the error message (``shepherd: error: REASON``), or for a crash the
    exception as the traceback's last line shows it."""
    exit_status: int

    def describe(self) -> str:
        """The reason a service job that ended so fails with."""
        return _SERVICE_REASONS[self.kind].format(**asdict(self))

    def write(self, path: Path) -> None:
        document = {"format": FAILURE_FORMAT, **asdict(self)}
        path.parent.mkdir(parents=True, exist_ok=True)
        _atomic_write(path, lambda f: f.write(json.dumps(document, indent=2).encode()))

    @classmethod
    def read(cls, path: Path) -> RunFailure | None:
        """The record at ``path``; None when there is none or it is not one (a process
        killed before it could write one leaves none)."""
        try:
            document = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            return None
        if not isinstance(document, dict) or document.get("format") != FAILURE_FORMAT:
            return None
        valid = (
            document.get("kind") in get_args(FailureKind)
            and isinstance(document.get("reason"), str)
            and isinstance(document.get("exit_status"), int)
        )
        return cls(document["kind"], document["reason"], document["exit_status"]) if valid else None

    @staticmethod
    def clear(path: Path) -> None:
        """Remove an earlier record: the run starts again."""
        path.unlink(missing_ok=True)


def _to_storable(obj: Any) -> Any:
    """numpy arrays to tensors (so the checkpoint loads with ``weights_only=True``)."""
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(obj if obj.flags.c_contiguous else obj.copy())
    if isinstance(obj, dict):
        return {k: _to_storable(v) for k, v in obj.items()}
    return obj


def _from_storable(obj: Any, numpy_keys: bool) -> Any:
    if isinstance(obj, torch.Tensor) and numpy_keys:
        return obj.numpy()
    if isinstance(obj, dict):
        return {k: _from_storable(v, numpy_keys) for k, v in obj.items()}
    return obj


class RunDirectory:
    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._hold: int | None = None
        self._scalars: TensorBoardLog | None = None

    def hold(self) -> None:
        """Take the run for this process's training, until ``release``. A second trainer
        on the same directory (a resume started while the run still trains) would write
        every metrics row twice and overwrite the first one's checkpoints, so it is
        refused. The lock is on the directory, which adds no file to it, and it goes with
        the process that holds it, even when that process is SIGKILLed."""
        if self._hold is not None:
            return
        fd = os.open(self.path, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise RunDirError(
                f"'{self.path}' is being trained by another process; "
                "wait for it to end, or stop it, before resuming"
            ) from None
        self._hold = fd

    def release(self) -> None:
        """Leave the run: its event file closed (everything queued written), its lock let go."""
        self.close_scalar_log()
        if self._hold is not None:
            os.close(self._hold)
            self._hold = None

    @property
    def config_path(self) -> Path:
        return self.path / "config.json"

    @property
    def metrics_path(self) -> Path:
        return self.path / "metrics.jsonl"

    @property
    def checkpoint_path(self) -> Path:
        return self.path / "checkpoint.pt"

    @property
    def failure_path(self) -> Path:
        return self.path / FAILURE_FILE

    @classmethod
    def create(cls, path: Path, cfg: TrainConfig) -> RunDirectory:
        """Start a new run in ``path``, which must not hold anything yet."""
        run = cls(path)
        if run.path.exists() and not run.path.is_dir():
            raise RunDirError(f"run directory '{path}' is a file")
        if run.path.is_dir() and any(run.path.iterdir()):
            if run.config_path.exists():
                raise RunDirError(
                    f"'{path}' already holds a run; continue it with "
                    f"--resume {path}, or choose another --run-dir"
                )
            raise RunDirError(
                f"'{path}' is not empty and holds no Shepherd run; choose an empty or new directory"
            )
        run.path.mkdir(parents=True, exist_ok=True)
        run.write_config(cfg)
        return run

    def write_config(self, cfg: TrainConfig) -> None:
        document = {"format": FORMAT, "config": cfg.model_dump(mode="json")}
        _atomic_write(self.config_path, lambda f: f.write(json.dumps(document, indent=2).encode()))

    @classmethod
    def open(cls, path: Path) -> RunDirectory:
        run = cls(path)
        if not run.path.is_dir():
            raise RunDirError(f"run directory '{path}' does not exist")
        if not run.config_path.is_file():
            raise RunDirError(f"'{path}' is not a Shepherd run directory (no config.json)")
        return run

    def load_config(self) -> TrainConfig:
        try:
            document = json.loads(self.config_path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise RunDirError(f"cannot read {self.config_path}: {exc}") from None
        if not isinstance(document, dict) or document.get("format") != FORMAT:
            raise RunDirError(f"{self.config_path} is not a Shepherd run config")
        try:
            return TrainConfig.build(document["config"])
        except ConfigError as exc:
            raise RunDirError(f"{self.config_path} holds an invalid config: {exc}") from None

    def append_metrics(self, row: dict[str, Any]) -> None:
        """Add a row to metrics.jsonl and, once ``start_scalar_log`` has been called, to
        the TensorBoard event file: every row goes to both, through here alone."""
        with open(self.metrics_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        if self._scalars is not None:
            self._scalars.write(row)

    def start_scalar_log(self) -> None:
        """Mirror the metrics rows as TensorBoard scalars from now on: the event files are
        rebuilt from the rows metrics.jsonl keeps (after a resume's truncation), so each row
        is in them once, and every later row is added as it is appended."""
        from agent.tensorboard_log import TensorBoardLog

        self.close_scalar_log()
        self._scalars = TensorBoardLog(self.path, self.read_metrics())

    def close_scalar_log(self) -> None:
        if self._scalars is not None:
            self._scalars.close()
            self._scalars = None

    def read_metrics(self) -> list[dict[str, Any]]:
        if not self.metrics_path.exists():
            return []
        rows = []
        with open(self.metrics_path) as f:
            for number, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError:
                    # A run killed mid-write leaves at most one torn last line.
                    raise RunDirError(f"{self.metrics_path}:{number} is not valid JSON") from None
        return rows

    def truncate_metrics(self, env_steps: int) -> None:
        """Keep the rows written up to the checkpoint at ``env_steps``; a resumed run
        writes the later ones again."""
        if not self.metrics_path.exists():
            return
        kept = []
        for line in self.metrics_path.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if row.get("env_steps", 0) <= env_steps:
                kept.append(line + "\n")
        _atomic_write(self.metrics_path, lambda f: f.write("".join(kept).encode()))

    def save_checkpoint(self, state: dict[str, Any]) -> None:
        _atomic_write(self.checkpoint_path, lambda f: torch.save(_to_storable(state), f))

    def load_checkpoint(self) -> dict[str, Any] | None:
        if not self.checkpoint_path.exists():
            return None
        try:
            state = torch.load(self.checkpoint_path, weights_only=True)
        except Exception as exc:
            raise RunDirError(f"cannot read checkpoint {self.checkpoint_path}: {exc}") from None
        # Replay arrays and normaliser sums go back to numpy; network state stays torch.
        learner = state["learner"]
        for key in ("buffer", "obs_norm", "goal_norm"):
            learner[key] = _from_storable(learner[key], numpy_keys=True)
        return state
