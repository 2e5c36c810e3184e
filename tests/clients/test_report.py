"""``shepherd report``: results pages rendered from stored runs, checked against the runs'
own metrics; the committed pages and the README's headline tables against a fresh render."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from agent.config import ConfigError
from clients.cli import main
from clients.report import BLOCK, PAGES, load_runs, render_pages, seeds_label, stale, write

ROOT = Path(__file__).resolve().parents[2]
GRIDS = ROOT / "docs" / "grids"
RESULTS = ROOT / "docs" / "results"
README = ROOT / "README.md"
PUSH = GRIDS / "push-300k" / "runs" / "FetchPush-v4"
RATE = re.compile(r"(?<![\d.])[01]\.\d{2}(?![\d.])")
"""A number written as a rate (0.37, 1.00): what hand-written prose must not hold."""


@pytest.fixture
def two_methods(tmp_path: Path) -> Path:
    """A grids folder holding four stored Push runs: none and qfilter, seeds 3 and 4."""
    for method in ("none", "qfilter"):
        for seed in (3, 4):
            src = PUSH / method / f"seed{seed}"
            shutil.copytree(
                src, tmp_path / "grids" / "push-300k" / "runs" / "FetchPush-v4" / method / src.name
            )
    return tmp_path / "grids"


def _success(method: str, seed: int) -> dict[int, float]:
    rows = [json.loads(line) for line in (PUSH / method / f"seed{seed}" / "metrics.jsonl").open()]
    return {r["env_steps"]: r["success_rate"] for r in rows if r["kind"] == "eval"}


def _mean_std(values: list[float]) -> str:
    return f"{np.mean(values):.2f} ± {np.std(values):.2f}"


def test_a_page_shows_the_means_its_runs_hold(two_methods, tmp_path):
    out = tmp_path / "results"
    texts = render_pages(two_methods, out, figures=False)
    page = texts[out / "push.md"]
    for method in ("none", "qfilter"):
        final = [_success(method, s)[300_000] for s in (3, 4)]
        first = [_success(method, s)[20_000] for s in (3, 4)]
        row = f"| `{method}` | 3, 4 | {_mean_std(first)} | **{_mean_std(final)}** |"
        assert row in page
        assert row in texts[out / "index.md"]  # the headline table
    # the methods with no stored run are left out, and the page says which runs it shows
    assert "`linear`" not in page
    assert "`none` seeds 3, 4; `qfilter` seeds 3, 4." in page
    # a reading, seed by seed, from the same numbers
    above = sum(_success("qfilter", s)[300_000] > _success("none", s)[300_000] for s in (3, 4))
    assert f"it is above on {above}, level on 0 and below on {2 - above}." in page
    guide = json.loads((PUSH / "qfilter" / "seed3" / "guide_q.json").read_text())
    assert f"The guide alone succeeds on {guide['guide_test_success']:.2f}" in page
    # a page of a grid that is not there says so, and renders nothing else
    assert (
        "_No stored runs of FetchPickAndPlace-v4 in the grid `fetch-300k`._"
        in texts[out / "pickandplace.md"]
    )


def test_the_per_seed_table_and_the_figures_numbers_come_from_the_runs(two_methods, tmp_path):
    out = tmp_path / "results"
    texts = render_pages(two_methods, out, figures=False)
    page = texts[out / "push.md"]
    for seed in (3, 4):
        last = _success("qfilter", seed)[300_000]
        assert re.search(rf"\| qfilter \| {seed} \| .* \*\*{last:.2f}\*\* \|", page)
    csv = texts[out / "figures" / "push-figure1.csv"].splitlines()
    at_end = [
        line for line in csv if line.startswith("1,FetchPush-v4,qfilter,,success_rate,300000,")
    ]
    final = [_success("qfilter", s)[300_000] for s in (3, 4)]
    assert at_end == [
        f"1,FetchPush-v4,qfilter,,success_rate,300000,{np.mean(final):.6g},{np.std(final):.6g},3 4"
    ]


def test_figures_are_drawn_where_the_pages_show_them(two_methods, tmp_path):
    out = tmp_path / "results"
    write(render_pages(two_methods, out, figures=True))
    assert (out / "figures" / "push-figure1.png").stat().st_size > 10_000
    assert "![FetchPush-v4](figures/push-figure1.png)" in (out / "push.md").read_text()


def test_prose_around_the_blocks_is_kept_and_the_blocks_rendered_anew(two_methods, tmp_path):
    out = tmp_path / "results"
    out.mkdir()
    (out / "push.md").write_text(
        "# Push\n\nWritten by hand.\n\n<!-- report:summary -->\nstale\n<!-- /report:summary -->\n\nAfter.\n"
    )
    text = render_pages(two_methods, out, figures=False)[out / "push.md"]
    assert text.startswith("# Push\n\nWritten by hand.\n\n<!-- report:summary -->\n\n| method |")
    assert text.endswith("<!-- /report:summary -->\n\nAfter.\n")
    assert "stale" not in text and "report:readings" not in text  # only the blocks it has


def test_a_page_naming_an_unknown_block_is_refused(two_methods, tmp_path):
    out = tmp_path / "results"
    out.mkdir()
    (out / "push.md").write_text("<!-- report:tabel -->\n<!-- /report:tabel -->\n")
    with pytest.raises(ConfigError, match="unknown block 'tabel'"):
        render_pages(two_methods, out, figures=False)


def test_a_misfiled_run_is_refused(two_methods):
    moved = two_methods / "push-300k" / "runs" / "FetchPush-v4" / "naive"
    (two_methods / "push-300k" / "runs" / "FetchPush-v4" / "none").rename(moved)
    with pytest.raises(Exception, match="holds a run of FetchPush-v4 none seed"):
        load_runs(two_methods)


def test_the_command_writes_then_checks(two_methods, tmp_path, capsys):
    out = tmp_path / "results"
    assert main(["report", str(two_methods), "-o", str(out), "--no-figures"]) == 0
    assert main(["report", str(two_methods), "-o", str(out), "--check"]) == 0
    page = out / "push.md"
    page.write_text(page.read_text().replace("**", "", 1))
    capsys.readouterr()
    assert main(["report", str(two_methods), "-o", str(out), "--check"]) == 1
    assert f"{page}: differs" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "nothing"), "-o", str(out)]) == 2


def test_seed_lists_read_as_ranges():
    assert seeds_label([4, 0, 1, 2, 3]) == "0-4"
    assert seeds_label([3, 4]) == "3, 4"
    assert seeds_label([0, 1, 2, 5]) == "0-2, 5"


# --- the committed pages ---------------------------------------------------------------------


def test_committed_results_pages_and_readme_equal_a_fresh_render():
    texts = render_pages(GRIDS, RESULTS, README, figures=False)
    assert stale(texts) == [], (
        "render them again: shepherd report docs/grids -o docs/results --readme README.md"
    )
    for page in PAGES:
        text = (RESULTS / f"{page.slug}.md").read_text()
        for image in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text):
            assert (RESULTS / image).is_file(), f"{page.slug}.md shows {image}, which is missing"


def _prose(text: str) -> str:
    """``text`` without its generated blocks, code, block quotes and tables."""
    text = BLOCK.sub("", text)
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    return "\n".join(line for line in text.splitlines() if not line.startswith((">", "|", "    ")))


@pytest.mark.parametrize("path", [README, *(RESULTS / f"{p.slug}.md" for p in PAGES)], ids=str)
def test_hand_written_prose_states_no_rate_the_runs_did_not_render(path):
    assert RATE.findall(_prose(path.read_text())) == []


def test_readme_is_a_front_door_whose_links_resolve():
    text = README.read_text()
    assert len(text.splitlines()) <= 300
    targets = re.findall(r"\]\(([^)\s]+)\)", text)
    assert targets
    for target in targets:
        if re.match(r"[a-z]+:", target):
            continue
        path = (ROOT / target.partition("#")[0]).resolve()
        assert path.exists(), f"README.md links to {target}, which does not exist"
    assert "./scripts/setup && .venv/bin/shepherd train" in text
    assert "./scripts/test" in text
