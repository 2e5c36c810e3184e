"""A grid of runs (tasks x variants x seeds, optionally x one swept setting), run in parallel.

Each cell is an ordinary run directory under ``OUT/runs/TASK/VARIANT[/KEY=VALUE]/seedN``,
trained by ``shepherd train`` in its own process, so a cell can be inspected, plotted or
resumed on its own. Running the same grid again skips the cells that are complete and
resumes the others from their checkpoints: an interrupted grid goes on where it stopped.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import signal
import subprocess
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from agent.config import ConfigError, TrainConfig
from agent.guidance import method_of, methods
from agent.run_dir import RunDirectory
from controllers.guides import Proficiency, resolve_guide
from controllers.tasks import GymTask
from service.placement.process import Launcher, LocalLauncher
from service.runs.compose import flatten, resolve_resume
from service.runs.guide_eval import evaluate_guide


@dataclass(frozen=True)
class Variant:
    """A column of the grid: a method with the settings that make the variant."""

    name: str
    method: str
    settings: Mapping[str, Any]
    color: str
    """Matplotlib colour of its curves."""
    ablation_of: str | None = None
    """The variant it is an ablation of (the paper's Fig. 2 sets them side by side)."""


def variants() -> dict[str, Variant]:
    """Every registered method as it is, then the ablations each method declares."""
    table = {f.name: Variant(f.name, f.name, {}, f.color) for f in methods()}
    for f in methods():
        for a in f.ablations:
            table[a.name] = Variant(a.name, f.name, a.settings, a.color, ablation_of=f.name)
    return table


def ablation_of() -> dict[str, str]:
    """Ablation variant -> the variant it is compared against."""
    return {v.name: v.ablation_of for v in variants().values() if v.ablation_of is not None}


@dataclass(frozen=True)
class Cell:
    task: str
    variant: str
    seed: int
    sweep: tuple[str, Any] | None
    cfg: TrainConfig
    run_dir: Path

    @property
    def label(self) -> str:
        swept = "" if self.sweep is None else f" {self.sweep[0]}={self.sweep[1]}"
        return f"{self.task} {self.variant}{swept} seed {self.seed}"

    @property
    def log_path(self) -> Path:
        return self.run_dir.parent / f"{self.run_dir.name}.log"


@dataclass(frozen=True)
class GridSpec:
    tasks: tuple[str, ...]
    variants: tuple[str, ...]
    seeds: tuple[int, ...]
    steps: int
    eval_every: int | None = None
    settings: dict[str, Any] = field(default_factory=dict)
    sweep_key: str | None = None
    sweep_values: tuple[Any, ...] = ()

    def to_json(self) -> dict[str, Any]:
        return {
            "format": "shepherd-experiment/1",
            "tasks": list(self.tasks),
            "variants": list(self.variants),
            "seeds": list(self.seeds),
            "steps": self.steps,
            "eval_every": self.eval_every,
            "settings": self.settings,
            "sweep": None
            if self.sweep_key is None
            else {"key": self.sweep_key, "values": list(self.sweep_values)},
        }


def parse_list(text: str, what: str) -> list[str]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise ConfigError(f"--{what} needs at least one value")
    if len(set(items)) != len(items):
        raise ConfigError(f"--{what} lists a value twice: '{text}'")
    return items


def parse_sweep(text: str) -> tuple[str, tuple[Any, ...]]:
    key, sep, values = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"--sweep expects KEY=V1,V2,..., got '{text}'")
    parsed = []
    for item in parse_list(values, "sweep"):
        try:
            parsed.append(json.loads(item))
        except json.JSONDecodeError:
            parsed.append(item)
    return key.strip(), tuple(parsed)


def build_cells(spec: GridSpec, out: Path) -> list[Cell]:
    """Every cell's validated config and run directory; raises ConfigError naming a bad one."""
    table = variants()
    unknown = [v for v in spec.variants if v not in table]
    if unknown:
        raise ConfigError(
            f"unknown variant(s) {', '.join(unknown)}; choose from {', '.join(table)}"
        )
    if any(s < 0 for s in spec.seeds):
        raise ConfigError("--seeds must be non-negative integers")
    base = TrainConfig.build({})  # the paper's settings, as `shepherd train --task` starts from
    sweep_points: list[tuple[str, Any] | None] = (
        [None] if spec.sweep_key is None else [(spec.sweep_key, v) for v in spec.sweep_values]
    )
    cells = []
    for task in spec.tasks:
        for variant in spec.variants:
            method, variant_settings = table[variant].method, table[variant].settings
            for point in sweep_points:
                for seed in spec.seeds:
                    overrides: dict[str, Any] = {
                        "task": task,
                        "method": method,
                        "seed": seed,
                        "steps": spec.steps,
                        **variant_settings,
                        **spec.settings,
                    }
                    if spec.eval_every is not None:
                        overrides["schedule.eval_every"] = spec.eval_every
                    where = out / "runs" / task / variant
                    if point is not None:
                        overrides[point[0]] = point[1]
                        where = where / f"{point[0]}={point[1]}"
                    cfg = base.with_overrides(overrides)
                    cells.append(Cell(task, variant, seed, point, cfg, where / f"seed{seed}"))
    return cells


def cell_state(cell: Cell) -> str:
    """'new', 'partial' or 'complete'; raises if the stored run is not this cell's."""
    if not (cell.run_dir / "config.json").exists():
        return "new"
    stored = RunDirectory.open(cell.run_dir).load_config()
    # The same cell (only the budget may have grown), or an error naming the difference.
    resolve_resume(stored, flatten(cell.cfg.model_dump()))
    return "complete" if done_steps(cell) >= cell.cfg.steps else "partial"


def done_steps(cell: Cell) -> int:
    """Env steps the cell has evaluated up to (0 if none): what a resume keeps at least."""
    path = cell.run_dir / "metrics.jsonl"
    if not path.exists():
        return 0
    rows = RunDirectory(cell.run_dir).read_metrics()
    return max((int(r["env_steps"]) for r in rows if r.get("kind") == "train"), default=0)


def _train_args(cell: Cell, state: str) -> list[str]:
    """``shepherd train`` for the cell; a new run reads its whole config from stdin."""
    args = ["train", "--no-progress"]
    if state == "new":
        return [*args, "--config", "-", "--run-dir", str(cell.run_dir)]
    return [*args, "--resume", str(cell.run_dir), "--steps", str(cell.cfg.steps)]


def cell_cpus(cell: Cell) -> int:
    """The cores a cell's process holds: its torch threads (one, the paper's default)."""
    return max(1, cell.cfg.torch_threads)


@dataclass
class GridProgress:
    total_steps: int
    done: int
    running: list[str]
    finished: list[str]
    failed: list[tuple[Cell, int]]


class _Child:
    """One cell's ``shepherd train`` process, wherever the launcher runs it, its output
    going to the cell's log."""

    def __init__(self, cell: Cell, launcher: Launcher) -> None:
        self.cell = cell
        state = cell_state(cell)
        self.resumed = state == "partial"
        if state == "new" and cell.run_dir.exists():
            shutil.rmtree(cell.run_dir)  # left by a run killed before it wrote its config
        stdin = json.dumps(cell.cfg.model_dump(mode="json")).encode() if state == "new" else b""
        self.proc = launcher.start(
            _train_args(cell, state), stdin, cell.log_path, {}, cell_cpus(cell)
        )
        self.node_told = False

    def interrupt(self) -> None:
        """As Ctrl-C would; the run keeps its last checkpoint."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)

    def stop(self) -> None:
        """Interrupt, then wait (and kill what is still running after 30 s)."""
        self.interrupt()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=30)


def _collect(
    running: list[_Child],
    todo: list[Cell],
    finished: list[str],
    failed: list[tuple[Cell, int]],
    say: Callable[[str], None],
) -> None:
    """Look at each running cell once: where it was placed, and how it ended (a cell lost
    with its node goes back to the front of the queue, to resume)."""
    for child in list(running):
        if not child.node_told and child.proc.node is not None:
            child.node_told = True
            say(f"{child.cell.label} runs on node {child.proc.node}")
        rc = child.proc.poll()
        if rc is None:
            continue
        running.remove(child)
        if child.proc.lost is not None:
            todo.insert(0, child.cell)
            say(f"{child.cell.label} {child.proc.lost}; it resumes from its checkpoint")
        elif rc == 0:
            finished.append(child.cell.label)
            say(f"finished {child.cell.label}")
        else:
            failed.append((child.cell, rc))
            say(f"FAILED {child.cell.label} (exit {rc}); see {child.cell.log_path}")


def run_grid(
    cells: list[Cell],
    parallel: int,
    on_update: Callable[[GridProgress], None] | None = None,
    on_event: Callable[[str], None] | None = None,
    poll_seconds: float = 2.0,
    launcher: Launcher | None = None,
) -> list[tuple[Cell, int]]:
    """Train every cell that is not complete, ``parallel`` at a time.

    Returns the cells that failed with their exit status; a failed cell does not stop the
    others. Interrupting (Ctrl-C) stops the children; their checkpoints stay for a resume.
    On a cluster (``launcher`` a ``RayLauncher``), a cell whose node is lost resumes from
    its checkpoint wherever Ray places it next.
    """
    launcher = launcher or LocalLauncher()
    say = on_event or (lambda _msg: None)
    todo = [c for c in cells if cell_state(c) != "complete"]
    finished = [c.label for c in cells if c not in todo]
    if finished:
        say(f"{len(finished)} of {len(cells)} runs already complete")
    running: list[_Child] = []
    failed: list[tuple[Cell, int]] = []
    try:
        while todo or running:
            while todo and len(running) < parallel:
                child = _Child(todo.pop(0), launcher)
                running.append(child)
                say(f"{'resuming' if child.resumed else 'starting'} {child.cell.label}")
            _collect(running, todo, finished, failed, say)
            if on_update is not None:
                done = sum(min(done_steps(c), c.cfg.steps) for c in cells)
                labels = [c.cell.label for c in running]
                total = sum(c.cfg.steps for c in cells)
                on_update(GridProgress(total, done, labels, finished, failed))
            if running:
                time.sleep(poll_seconds)
    finally:
        for child in running:
            child.interrupt()  # all at once, then each waited for
        for child in running:
            child.stop()
    return failed


def write_spec(spec: GridSpec, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "experiment.json").write_text(json.dumps(spec.to_json(), indent=2) + "\n")


def completed_cells(cells: Iterable[Cell]) -> list[Cell]:
    return [c for c in cells if (c.run_dir / "metrics.jsonl").exists()]


def validate_cells(cells: list[Cell]) -> dict[Path, str]:
    """Check every cell before any starts: its task exists, its guide resolves, and a run
    already stored under its directory is this cell's. Returns each cell's state."""
    for task in sorted({c.task for c in cells}):
        GymTask(task).env.close()  # an unknown id fails here, naming close matches
    for c in cells:
        if method_of(c.cfg.method).needs_guide:
            g = c.cfg.guidance
            resolve_guide(c.task, g.guide, Proficiency(g.gain_scale, g.noise_std, g.random_prob))
    return {c.run_dir: cell_state(c) for c in cells}


def guide_success_by_point(
    cells: list[Cell], out: Path, episodes: int
) -> dict[tuple[str, Any], float]:
    """The guide's own test success at each sweep point (a guided cell's guide), cached in
    ``OUT/guide_success.json``."""
    path = out / "guide_success.json"
    stored: dict[str, float] = json.loads(path.read_text()) if path.exists() else {}
    result: dict[tuple[str, Any], float] = {}
    for c in cells:
        if c.sweep is None or not method_of(c.cfg.method).needs_guide:
            continue
        if (c.task, c.sweep[1]) in result:
            continue
        g = c.cfg.guidance
        proficiency = Proficiency(g.gain_scale, g.noise_std, g.random_prob)
        guide = resolve_guide(c.task, g.guide, proficiency)
        # By the guide's name, which carries a built-in guide's version.
        key = json.dumps([c.task, guide.name, asdict(proficiency), episodes])
        if key not in stored:
            task = GymTask(c.task)
            stored[key] = evaluate_guide(task, guide, episodes).success_rate
            task.env.close()
        result[(c.task, c.sweep[1])] = stored[key]
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(stored, indent=2) + "\n")
    return result
