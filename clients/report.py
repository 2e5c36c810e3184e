"""The results pages, rendered from stored runs: what ``shepherd report GRIDS -o OUT`` writes.

``GRIDS`` holds experiment grids as ``shepherd experiment`` leaves them
(``GRIDS/NAME/runs/TASK/METHOD/seedN/``: each run's ``config.json`` and ``metrics.jsonl``,
and ``guide_q.json`` where its method fitted Q^G). Each page of ``PAGES`` is a Markdown file
in ``OUT`` whose generated parts sit between ``<!-- report:BLOCK -->`` and
``<!-- /report:BLOCK -->``: a render rewrites those parts from the runs and keeps the prose
around them as it is, so every table, figure, mean and sentence with a number on a page is
one its runs hold. A page that does not exist yet is written with its blocks alone.

The figures and per-seed tables are the experiment grid's own (``clients.figures``,
``clients.seed_tables``), drawn from the runs a page selects; the summaries, readings and
safety tables are computed here. Means and stds are over seeds (std with ddof 0, as the
figures draw them), at evaluations every selected seed of a method reached.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agent.config import ConfigError
from agent.run_dir import RunDirectory, RunDirError
from clients.figures import collect_series, figure1, figure2, write_csv
from clients.seed_tables import Rows, filter_fraction_bins, seed_tables, success_by_step
from service.runs.experiment import Cell, variants

BLOCK = re.compile(r"<!-- report:([a-z-]+) -->\n.*?<!-- /report:\1 -->", re.S)
"""A generated block of a page, as a render writes it (its name, then anything up to its end)."""
REACHED = 0.9
"""The test success whose first evaluation at or above it the summaries give."""


@dataclass(frozen=True)
class Page:
    """One results page: which stored runs it shows, and the blocks it has."""

    slug: str
    """The page's file name in OUT, without ``.md``; figures are named after it."""
    title: str
    grid: str = ""
    """The grid folder under GRIDS whose runs it shows."""
    task: str = ""
    methods: tuple[str, ...] = ()
    """The methods (grid variants) it shows, in its tables' order."""
    seeds: tuple[int, ...] | None = None
    """The seeds it shows; None: every stored seed of its methods."""
    blocks: tuple[str, ...] = ("runs", "summary", "readings", "figure", "seeds", "guide-q")
    figure: str = "figure1"
    """``figure1`` (success, BC loss, filter fraction) or ``figure2`` (the ablations)."""
    compare: tuple[tuple[str, str], ...] = ()
    """Pairs of methods whose final test success the readings set side by side, per seed."""
    headline: bool = False
    """Whether the results overview and the README give a headline table of it."""


TASK_METHODS = ("none", "linear", "naive", "qfilter")
PAGES: tuple[Page, ...] = (
    Page("index", "Results", blocks=("headline", "stored")),
    Page(
        "push",
        "FetchPush-v4",
        grid="push-300k",
        task="FetchPush-v4",
        methods=TASK_METHODS,
        compare=(("qfilter", "none"), ("naive", "none"), ("linear", "none"), ("qfilter", "naive")),
        headline=True,
    ),
    Page(
        "pickandplace",
        "FetchPickAndPlace-v4",
        grid="fetch-300k",
        task="FetchPickAndPlace-v4",
        methods=TASK_METHODS,
        compare=(("qfilter", "none"), ("linear", "none"), ("qfilter", "naive")),
        headline=True,
    ),
    Page(
        "slide",
        "FetchSlide-v4",
        grid="fetch-300k",
        task="FetchSlide-v4",
        methods=(*TASK_METHODS, "qfilter-min"),
        compare=(
            ("qfilter", "none"),
            ("naive", "none"),
            ("linear", "none"),
            ("qfilter-min", "none"),
            ("naive", "qfilter"),
        ),
        headline=True,
    ),
    Page(
        "ablations",
        "The paper's ablations (FetchPickAndPlace-v4)",
        grid="fetch-300k",
        task="FetchPickAndPlace-v4",
        methods=("none", "qfilter-nobc", "qfilter", "naive-qginit", "naive"),
        seeds=(0, 1, 2),
        figure="figure2",
        compare=(("qfilter-nobc", "qfilter"), ("qfilter-nobc", "none"), ("naive-qginit", "naive")),
    ),
    Page(
        "slow-guides",
        "Slow guides: qfilter-min",
        grid="fetch-300k",
        task="FetchSlide-v4",
        methods=("none", "naive", "qfilter", "qfilter-min"),
        compare=(("qfilter-min", "qfilter"), ("qfilter-min", "none"), ("qfilter-min", "naive")),
    ),
    Page("safety", "Safety", blocks=("safety",)),
)


# --- the runs -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Run:
    """A stored run: its grid cell (task, variant, seed, config), metrics rows and Q^G report."""

    grid: str
    cell: Cell
    rows: Rows
    guide_q: dict[str, Any] | None

    @property
    def success(self) -> dict[int, float]:
        return success_by_step(self.rows)

    @property
    def evals(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if r.get("kind") == "eval"]

    @property
    def train(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if r.get("kind") == "train"]


def _seed_of(run_dir: Path) -> int:
    match = re.fullmatch(r"seed(\d+)", run_dir.name)
    if match is None:
        raise RunDirError(f"'{run_dir}' is not named seedN")
    return int(match.group(1))


def _run_order(run_dir: Path) -> tuple[str, str, int]:
    """``runs/TASK/VARIANT/seedN``: its task, variant and seed, which sort it."""
    return run_dir.parent.parent.name, run_dir.parent.name, _seed_of(run_dir)


def load_runs(grids: Path) -> dict[str, list[Run]]:
    """Every stored run of each grid under ``grids`` (a folder with ``runs/``), by grid name.

    A run is ``runs/TASK/VARIANT/seedN`` with a ``config.json`` (swept runs, one level
    deeper, are not read); its folder must agree with its config, so that a misfiled run
    cannot be shown as another method's.
    """
    if not grids.is_dir():
        raise ConfigError(f"'{grids}' is not a folder of experiment grids")
    table = variants()
    out: dict[str, list[Run]] = {}
    for grid in sorted(p for p in grids.iterdir() if (p / "runs").is_dir()):
        runs = []
        dirs = [c.parent for c in (grid / "runs").glob("*/*/seed*/config.json")]
        for run_dir in sorted(dirs, key=_run_order):
            run = RunDirectory.open(run_dir)
            cfg = run.load_config()
            task, variant, seed = _run_order(run_dir)
            if variant not in table:
                raise RunDirError(f"'{run_dir}': '{variant}' is no method or ablation")
            if (cfg.task, cfg.method, cfg.seed) != (task, table[variant].method, seed):
                raise RunDirError(
                    f"'{run_dir}' holds a run of {cfg.task} {cfg.method} seed {cfg.seed}"
                )
            q_path = run_dir / "guide_q.json"
            guide_q = json.loads(q_path.read_text()) if q_path.is_file() else None
            cell = Cell(task, variant, seed, None, cfg, run_dir)
            runs.append(Run(grid.name, cell, run.read_metrics(), guide_q))
        out[grid.name] = runs
    return out


def page_runs(page: Page, runs: dict[str, list[Run]]) -> dict[str, list[Run]]:
    """The page's runs by method, in the page's order; methods with no stored run left out."""
    by_method: dict[str, list[Run]] = {}
    for method in page.methods:
        chosen = [
            r
            for r in runs.get(page.grid, [])
            if r.cell.task == page.task
            and r.cell.variant == method
            and (page.seeds is None or r.cell.seed in page.seeds)
        ]
        if chosen:
            by_method[method] = chosen
    return by_method


# --- numbers --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Stat:
    """A mean +- std over seeds (std with ddof 0)."""

    mean: float
    std: float
    n: int

    @classmethod
    def of(cls, values: Iterable[float]) -> Stat:
        v = np.asarray(list(values), dtype=float)
        return cls(float(v.mean()), float(v.std()), len(v))

    def __str__(self) -> str:
        return self.fmt(2)

    def fmt(self, digits: int) -> str:
        return f"{self.mean:.{digits}f} ± {self.std:.{digits}f}"


def steps_label(n: int) -> str:
    return f"{n / 1000:g}k" if n >= 1000 else str(n)


def seeds_label(seeds: Sequence[int]) -> str:
    """``0-4``, ``3, 4``, ``0-2, 5``: a sorted seed list, runs of three or more as ranges."""
    seeds = sorted(seeds)
    parts: list[str] = []
    start = 0
    for i in range(1, len(seeds) + 1):
        if i == len(seeds) or seeds[i] != seeds[i - 1] + 1:
            run = seeds[start:i]
            if len(run) >= 3:
                parts.append(f"{run[0]}-{run[-1]}")
            else:
                parts += [str(s) for s in run]
            start = i
    return ", ".join(parts)


def shared_steps(runs: Sequence[Run]) -> list[int]:
    """The evaluations (env steps) every one of ``runs`` reached."""
    if not runs:
        return []
    return sorted(set.intersection(*(set(r.success) for r in runs)))


def success_at(runs: Sequence[Run], step: int) -> Stat:
    return Stat.of(r.success[step] for r in runs)


def first_reaching(runs: Sequence[Run], level: float = REACHED) -> int | None:
    """The first shared evaluation at which the mean over ``runs`` is at least ``level``."""
    for step in shared_steps(runs):
        if success_at(runs, step).mean >= level - 1e-9:
            return step
    return None


def filter_sixths(runs: Sequence[Run]) -> tuple[float, float] | None:
    """The filter fraction in the first and the last sixth of the budget, mean over seeds;
    None for a method that logs none."""
    firsts, lasts = [], []
    for r in runs:
        bins = filter_fraction_bins(r.rows, r.cell.cfg.steps)
        if bins[0] is None or bins[-1] is None:
            return None
        firsts.append(bins[0])
        lasts.append(bins[-1])
    return float(np.mean(firsts)), float(np.mean(lasts))


def unsafe_test(run: Run, key: str = "safety_violations") -> int | None:
    """Unsafe test episodes over every evaluation (None where the run did not log ``key``)."""
    if any(key not in r for r in run.evals):
        return None
    return sum(int(r[key] or 0) for r in run.evals)


def test_episodes(run: Run) -> int:
    return sum(int(r.get("episodes") or run.cell.cfg.schedule.test_set_size) for r in run.evals)


def unsafe_training(run: Run) -> int:
    return sum(int(r.get("safety_violations") or 0) for r in run.train)


def training_episodes(run: Run) -> int:
    return max((int(r.get("episodes") or 0) for r in run.train), default=0)


def guide_success(runs: Iterable[Run]) -> float | None:
    """The guide's own test success as the runs' Q^G reports measured it, if they agree."""
    values = {r.guide_q["guide_test_success"] for r in runs if r.guide_q}
    return values.pop() if len(values) == 1 else None


# --- blocks ---------------------------------------------------------------------------------


@dataclass
class Context:
    """What every block of a render reads: the runs, and where the page is written."""

    grids: Path
    out: Path
    runs: dict[str, list[Run]]
    figures: bool
    written: dict[Path, str] = field(default_factory=dict)
    """CSV files the blocks produced, by path, for the caller to write or check."""


def _no_runs(page: Page) -> str:
    return f"_No stored runs of {page.task} in the grid `{page.grid}`._"


def _grid_link(ctx: Context, grid: str, base: Path) -> str:
    readme = ctx.grids / "README.md"
    if readme.is_file():
        return f"[`{grid}`]({os.path.relpath(readme, base).replace(os.sep, '/')})"
    return f"`{grid}`"


def block_runs(page: Page, ctx: Context) -> str:
    by_method = page_runs(page, ctx.runs)
    if not by_method:
        return _no_runs(page)
    everything = [r for rs in by_method.values() for r in rs]
    budgets = sorted({r.cell.cfg.steps for r in everything})
    every = sorted({r.cell.cfg.schedule.eval_every for r in everything})
    pairs = sorted({r.cell.cfg.schedule.test_set_size for r in everything})
    methods = "; ".join(
        f"`{m}` seeds {seeds_label([r.cell.seed for r in rs])}" for m, rs in by_method.items()
    )
    lines = [
        f"Stored runs: the grid {_grid_link(ctx, page.grid, ctx.out)}, "
        f"`runs/{page.task}/`: {methods}.",
        f"Each run: {' or '.join(steps_label(b) for b in budgets)} env steps, evaluated every "
        f"{' or '.join(steps_label(e) for e in every)} env steps on "
        f"{' or '.join(map(str, pairs))} fixed test pairs.",
    ]
    if (guide := guide_success(everything)) is not None:
        lines.append(
            f"The guide alone succeeds on {guide:.2f} of the test pairs (the runs' `guide_q.json`)."
        )
    return "\n".join(lines)


def summary_table(by_method: dict[str, list[Run]]) -> str:
    """Method, seeds, test success at the first and last shared evaluations, the first
    evaluation at which the mean reaches ``REACHED``, the filter fraction's first and last
    sixth, and unsafe test episodes per run."""
    rows = []
    firsts = {min(shared_steps(rs), default=0) for rs in by_method.values()} - {0}
    lasts = {max(shared_steps(rs), default=0) for rs in by_method.values()} - {0}
    first = steps_label(min(firsts)) if len(firsts) == 1 else "first evaluation"
    last = steps_label(max(lasts)) if len(lasts) == 1 else "last evaluation"
    header = (
        f"| method | seeds | test success at {first} | at {last} | mean first ≥ {REACHED:.1f} "
        "| filter fraction, first → last sixth | unsafe test episodes per run |"
    )
    for method, runs in by_method.items():
        steps = shared_steps(runs)
        if not steps:
            continue
        reached = first_reaching(runs)
        sixths = filter_sixths(runs)
        unsafe = [unsafe_test(r) for r in runs]
        per_run = (
            f"{Stat.of(u for u in unsafe if u is not None).mean:.1f} of {test_episodes(runs[0])}"
            if all(u is not None for u in unsafe)
            else "not logged"
        )
        rows.append(
            f"| `{method}` | {seeds_label([r.cell.seed for r in runs])} "
            f"| {success_at(runs, steps[0])} | **{success_at(runs, steps[-1])}** "
            f"| {'never' if reached is None else steps_label(reached)} "
            f"| {'—' if sixths is None else f'{sixths[0]:.2f} → {sixths[1]:.2f}'} | {per_run} |"
        )
    return "\n".join([header, "| --- | --- | --- | --- | --- | --- | --- |", *rows])


def block_summary(page: Page, ctx: Context) -> str:
    by_method = page_runs(page, ctx.runs)
    if not by_method:
        return _no_runs(page)
    return (
        summary_table(by_method)
        + "\n\nTest success is the mean ± std over the seeds (std with ddof 0); the filter "
        "fraction is the share of each minibatch where the method's BC indicator holds, the "
        "mean over the training rounds of the first and of the last sixth of the budget."
    )


def _compare(a: str, b: str, by_method: dict[str, list[Run]]) -> str | None:
    if a not in by_method or b not in by_method:
        return None
    ra, rb = by_method[a], by_method[b]
    steps = sorted(set(shared_steps(ra)) & set(shared_steps(rb)))
    if not steps:
        return None
    step = steps[-1]
    sa, sb = success_at(ra, step), success_at(rb, step)
    of_b = {r.cell.seed: r.success[step] for r in rb}
    pairs = [(r.success[step], of_b[r.cell.seed]) for r in ra if r.cell.seed in of_b]
    above = sum(x > y for x, y in pairs)
    level = sum(x == y for x, y in pairs)
    below = len(pairs) - above - level
    # As the means read at two decimals: a lead the table does not show is no lead.
    ma, mb = round(sa.mean, 2), round(sb.mean, 2)
    where = "above" if ma > mb else "below" if ma < mb else "level with"
    text = (
        f"At {steps_label(step)}, `{a}` ({sa}, {sa.n} seeds) is {where} `{b}` ({sb}, {sb.n} seeds)"
    )
    if pairs:
        text += (
            f"; seed by seed ({len(pairs)} seeds both ran) it is above on {above}, level on "
            f"{level} and below on {below}"
        )
    return text + "."


def _first_ranking(by_method: dict[str, list[Run]]) -> str | None:
    firsts = {m: shared_steps(rs)[0] for m, rs in by_method.items() if shared_steps(rs)}
    if len(firsts) < 2 or len(set(firsts.values())) != 1:
        return None
    step = next(iter(firsts.values()))
    ranked = sorted(firsts, key=lambda m: -success_at(by_method[m], step).mean)
    return (
        f"At {steps_label(step)}, the first evaluation, the means rank "
        + ", ".join(f"`{m}` {success_at(by_method[m], step).mean:.2f}" for m in ranked)
        + "."
    )


def _reaching(by_method: dict[str, list[Run]]) -> str | None:
    parts = []
    for method, runs in by_method.items():
        steps = shared_steps(runs)
        if not steps:
            continue
        reached = first_reaching(runs)
        if reached is not None:
            parts.append(f"`{method}` at {steps_label(reached)}")
            continue
        best = max(steps, key=lambda s: (success_at(runs, s).mean, -s))
        parts.append(
            f"`{method}` never (its highest mean is {success_at(runs, best).mean:.2f}, "
            f"at {steps_label(best)})"
        )
    if not parts:
        return None
    return f"The mean test success first reaches {REACHED:.2f}: " + "; ".join(parts) + "."


def _filter_trends(by_method: dict[str, list[Run]]) -> str | None:
    trends = []
    for method, runs in by_method.items():
        sixths = filter_sixths(runs)
        if sixths is not None:
            trends.append(f"`{method}` {sixths[0]:.2f} → {sixths[1]:.2f}")
    if not trends:
        return None
    return (
        "The filter fraction, mean over the seeds, from the first sixth of the budget to the "
        "last: " + ", ".join(trends) + "."
    )


def _against_guide(by_method: dict[str, list[Run]]) -> str | None:
    guide = guide_success(r for rs in by_method.values() for r in rs)
    if guide is None:
        return None
    parts = []
    for method, runs in by_method.items():
        steps = shared_steps(runs)
        if steps:
            last = [r.success[steps[-1]] for r in runs]
            above, level = sum(x > guide for x in last), sum(x == guide for x in last)
            parts.append(f"`{method}` above on {above}, level on {level} of {len(runs)}")
    return (
        f"Against the guide alone ({guide:.2f}), seed by seed at the last evaluation: "
        + "; ".join(parts)
        + "."
    )


def readings(page: Page, by_method: dict[str, list[Run]]) -> list[str]:
    """Sentences read off the tables: each comparison, the order at the first evaluation,
    when each mean first reaches ``REACHED``, the filter fractions, the guide alone."""
    out = [_compare(a, b, by_method) for a, b in page.compare]
    out += [f(by_method) for f in (_first_ranking, _reaching, _filter_trends, _against_guide)]
    return [s for s in out if s is not None]


def block_readings(page: Page, ctx: Context) -> str:
    by_method = page_runs(page, ctx.runs)
    if not by_method:
        return _no_runs(page)
    return "\n".join(f"- {s}" for s in readings(page, by_method))


def _cells(by_method: dict[str, list[Run]]) -> tuple[list[Cell], dict[Path, Rows]]:
    runs = [r for rs in by_method.values() for r in rs]
    return [r.cell for r in runs], {r.cell.run_dir: r.rows for r in runs}


def block_figure(page: Page, ctx: Context) -> str:
    by_method = page_runs(page, ctx.runs)
    if not by_method:
        return _no_runs(page)
    cells, rows_of = _cells(by_method)
    series = collect_series(cells, rows_of=rows_of)
    name = f"{page.slug}-{page.figure}"
    png = ctx.out / "figures" / f"{name}.png"
    if page.figure == "figure2":
        drawn = [s for s in series if s.metric == "success_rate"]
        caption = (
            "Test success against env steps: each ablation (dashed) beside the method it "
            "ablates and the unguided `none`; mean ± 1 std over the seeds (the legends count "
            "them)."
        )
        draw = figure2
    else:
        drawn = series
        caption = (
            "Test success, BC loss and filter fraction against env steps; mean ± 1 std over "
            "the seeds (the legends count them)."
        )
        draw = figure1
    if ctx.figures:
        draw(series, png)
    with tempfile.TemporaryDirectory() as tmp:
        csv_path = write_csv(drawn, Path(tmp) / "figure.csv", page.figure.removeprefix("figure"))
        ctx.written[ctx.out / "figures" / f"{name}.csv"] = csv_path.read_text()
    return (
        f"![{page.title}](figures/{name}.png)\n\n{caption} "
        f"The numbers drawn: [`figures/{name}.csv`](figures/{name}.csv)."
    )


def block_seeds(page: Page, ctx: Context) -> str:
    by_method = page_runs(page, ctx.runs)
    if not by_method:
        return _no_runs(page)
    cells, rows_of = _cells(by_method)
    text = seed_tables(cells, rows_of).strip()
    # Its heading names the task, which the page's own title does already.
    heading, _, body = text.partition("\n")
    return body.strip() if heading.startswith("## ") else text


def block_guide_q(page: Page, ctx: Context) -> str:
    reports: dict[int, dict[str, Any]] = {}
    for runs in page_runs(page, ctx.runs).values():
        for r in runs:
            if r.guide_q is not None:
                reports.setdefault(r.cell.seed, r.guide_q)
    if not reports:
        return "_No run of this page fitted Q^G._"
    lines = [
        "| seed | guide env steps | V^G(s0) error | mean abs error | correlation | horizon |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for seed, q in sorted(reports.items()):
        lines.append(
            f"| {seed} | {steps_label(int(q['env_steps']))} | {q['v0_mean_error']:+.2f} "
            f"| {q['v0_mean_abs_error']:.2f} | {q['v0_correlation']:.2f} | {q['v0_horizon']} |"
        )
    return "\n".join(lines) + (
        "\n\nQ^G's predicted V^G(s0) against the guide's Monte-Carlo discounted return on the "
        "test pairs, run for `horizon` steps (each seed's `guide_q.json`); the guide env steps "
        "are not counted in the runs' env steps."
    )


def headline(ctx: Context, base: Path) -> str:
    """A table per headline page: each method's test success at the first and last
    evaluation, with a link to the page (relative to ``base``, the folder of the file)."""
    parts = []
    for page in PAGES:
        if not page.headline:
            continue
        link = os.path.relpath(ctx.out / f"{page.slug}.md", base).replace(os.sep, "/")
        by_method = page_runs(page, ctx.runs)
        parts.append(f"**[{page.title}]({link})**")
        parts.append("")
        if not by_method:
            parts += [_no_runs(page), ""]
            continue
        lines = []
        steps = {m: shared_steps(rs) for m, rs in by_method.items()}
        firsts = {s[0] for s in steps.values() if s}
        lasts = {s[-1] for s in steps.values() if s}
        first = steps_label(min(firsts)) if len(firsts) == 1 else "first evaluation"
        last = steps_label(max(lasts)) if len(lasts) == 1 else "last evaluation"
        lines.append(f"| method | seeds | test success at {first} | at {last} |")
        lines.append("| --- | --- | --- | --- |")
        for method, runs in by_method.items():
            if steps[method]:
                lines.append(
                    f"| `{method}` | {seeds_label([r.cell.seed for r in runs])} "
                    f"| {success_at(runs, steps[method][0])} "
                    f"| **{success_at(runs, steps[method][-1])}** |"
                )
        parts += [*lines, ""]
    return "\n".join(parts).strip()


def block_headline(page: Page, ctx: Context) -> str:
    pairs = sorted(
        {
            r.cell.cfg.schedule.test_set_size
            for p in PAGES
            if p.headline
            for rs in page_runs(p, ctx.runs).values()
            for r in rs
        }
    )
    where = f"the {' or '.join(map(str, pairs))} fixed test pairs" if pairs else "the test pairs"
    return (
        headline(ctx, ctx.out) + f"\n\nTest success on {where}, mean ± std over the stored seeds."
    )


def block_stored(page: Page, ctx: Context) -> str:
    lines = []
    for grid, runs in ctx.runs.items():
        lines.append(f"- {_grid_link(ctx, grid, ctx.out)}: {len(runs)} runs.")
        tasks: dict[str, dict[str, list[int]]] = {}
        for r in runs:
            tasks.setdefault(r.cell.task, {}).setdefault(r.cell.variant, []).append(r.cell.seed)
        for task, by_variant in tasks.items():
            methods = "; ".join(f"`{v}` seeds {seeds_label(s)}" for v, s in by_variant.items())
            lines.append(f"    - {task}: {methods}.")
    return "\n".join(lines) if lines else "_No stored runs._"


def _predicates(runs: Sequence[Run]) -> list[str]:
    names = sorted({k for r in runs for row in r.evals for k in row if "safety_violations/" in k})
    return [n for n in names if not n.startswith("safety_violations_")]


def block_safety(page: Page, ctx: Context) -> str:
    parts = []
    for source in PAGES:
        if not source.headline:
            continue
        by_method = page_runs(source, ctx.runs)
        parts.append(f"### {source.task}")
        parts.append("")
        if not by_method:
            parts += [_no_runs(source), ""]
            continue
        everything = [r for rs in by_method.values() for r in rs]
        predicates = _predicates(everything)
        names = [p.removeprefix("safety_violations/").replace("_", " ") for p in predicates]
        parts.append(
            "| method | seeds | unsafe test episodes per run | "
            + "".join(f"{n} | " for n in names)
            + "unsafe training episodes per run |"
        )
        parts.append("| --- " * (4 + len(names)) + "|")
        for method, runs in by_method.items():
            cells = []
            for key in ["safety_violations", *predicates]:
                counts = [unsafe_test(r, key) for r in runs]
                cells.append(
                    "not logged"
                    if any(c is None for c in counts)
                    else Stat.of(c for c in counts if c is not None).fmt(1)
                )
            cells[0] += f" of {test_episodes(runs[0])}"
            train = Stat.of(unsafe_training(r) for r in runs)
            parts.append(
                f"| `{method}` | {seeds_label([r.cell.seed for r in runs])} | "
                + " | ".join(cells)
                + f" | {train.fmt(1)} of {training_episodes(runs[0])} |"
            )
        parts.append("")
    return "\n".join(parts).strip() + (
        "\n\nMean ± std over the seeds of each run's unsafe episodes: test episodes over every "
        "evaluation, and by predicate (an episode in which two fired counts under each), and "
        "training episodes over the whole run; a predicate is 'not logged' where the runs were "
        "made by code that did not yet count it."
    )


BLOCKS: dict[str, Callable[[Page, Context], str]] = {
    "runs": block_runs,
    "summary": block_summary,
    "readings": block_readings,
    "figure": block_figure,
    "seeds": block_seeds,
    "guide-q": block_guide_q,
    "headline": block_headline,
    "stored": block_stored,
    "safety": block_safety,
}


# --- pages ----------------------------------------------------------------------------------


def wrap(name: str, text: str) -> str:
    return f"<!-- report:{name} -->\n\n{text.strip()}\n\n<!-- /report:{name} -->"


def skeleton(page: Page) -> str:
    return f"# {page.title}\n\n" + "\n\n".join(wrap(b, "") for b in page.blocks) + "\n"


def fill(template: str, render: Callable[[str], str], where: str) -> str:
    """``template`` with each generated block rendered anew; the rest kept as it is."""

    def one(match: re.Match[str]) -> str:
        name = match.group(1)
        if name not in BLOCKS:
            raise ConfigError(f"{where}: unknown block '{name}'; blocks: {', '.join(BLOCKS)}")
        return wrap(name, render(name))

    return BLOCK.sub(one, template)


def render_pages(
    grids: Path, out: Path, readme: Path | None = None, figures: bool = True
) -> dict[Path, str]:
    """The text of every page, CSV and (with ``readme``) the README, rendered from the runs
    under ``grids``; PNGs are written under ``out/figures`` as they are drawn (``figures``)."""
    ctx = Context(grids, out, load_runs(grids), figures)
    texts: dict[Path, str] = {}
    for page in PAGES:
        path = out / f"{page.slug}.md"
        template = path.read_text() if path.is_file() else skeleton(page)

        def render(name: str, page: Page = page) -> str:
            return BLOCKS[name](page, ctx)

        texts[path] = fill(template, render, str(path))
    if readme is not None:
        template = readme.read_text()
        if "<!-- report:headline -->" not in template:
            raise ConfigError(f"{readme} has no '<!-- report:headline -->' block")

        def readme_block(name: str) -> str:
            if name != "headline":
                raise ConfigError(f"{readme}: only the 'headline' block is rendered there")
            return headline(ctx, readme.parent)

        texts[readme] = fill(template, readme_block, str(readme))
    texts.update(ctx.written)
    return texts


def stale(texts: dict[Path, str]) -> list[Path]:
    """The files whose text on disk differs from ``texts`` (or that are missing)."""
    return [p for p, t in texts.items() if not p.is_file() or p.read_text() != t]


def write(texts: dict[Path, str]) -> list[Path]:
    """Write the files that changed; return them."""
    changed = stale(texts)
    for path in changed:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(texts[path])
    return changed
