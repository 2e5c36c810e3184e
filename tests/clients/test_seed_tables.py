"""The per-seed tables of an experiment grid, on run directories with hand-written rows."""

from agent.run_dir import RunDirectory
from clients.seed_tables import chosen_evaluations, filter_fraction_bins, seed_tables
from service.runs.experiment import GridSpec, build_cells


def test_seven_evaluations_are_the_first_the_last_and_evenly_between():
    assert chosen_evaluations([10, 20, 30]) == [10, 20, 30]
    every_20k = list(range(20_000, 300_001, 20_000))  # 15 evaluations
    assert chosen_evaluations(every_20k) == [
        20_000,
        60_000,
        120_000,
        160_000,
        200_000,
        260_000,
        300_000,
    ]


def test_filter_fraction_is_averaged_per_sixth_of_the_budget():
    rows = [
        {"kind": "train", "env_steps": s, "qfilter_fraction": s / 600} for s in range(100, 601, 100)
    ]
    rows.append({"kind": "eval", "env_steps": 600, "success_rate": 1.0})
    assert filter_fraction_bins(rows, 600) == [1 / 6, 2 / 6, 3 / 6, 4 / 6, 5 / 6, 1.0]
    # a run still going: the sixths it has not reached are empty
    assert filter_fraction_bins(rows[:2], 600)[2:] == [None] * 4


def test_one_row_per_seed_and_the_mean_at_the_last_shared_evaluation(tmp_path):
    spec = GridSpec(tasks=("FetchReach-v4",), variants=("none", "qfilter"), seeds=(0, 1), steps=600)
    cells = build_cells(spec, tmp_path)
    success = {("none", 0): 0.1, ("none", 1): 0.3, ("qfilter", 0): 0.9, ("qfilter", 1): 0.7}
    for cell in cells:
        run = RunDirectory.create(cell.run_dir, cell.cfg)
        last = 600 if (cell.variant, cell.seed) != ("qfilter", 1) else 300  # one run behind
        for step in range(100, last + 1, 100):
            train = {"kind": "train", "env_steps": step}
            if cell.variant == "qfilter":
                train["qfilter_fraction"] = 0.5
            run.append_metrics(train)
            if step % 300 == 0:
                run.append_metrics(
                    {
                        "kind": "eval",
                        "env_steps": step,
                        "success_rate": success[cell.variant, cell.seed] * step / 600,
                        "safety_violations": cell.seed + 1,
                    }
                )
    lines = seed_tables(cells).splitlines()
    assert lines[0] == "## FetchReach-v4"
    assert lines[2] == (
        "| method | seed | test success at 300, 600 | filter fraction, mean per 100 "
        "| unsafe test episodes, all evaluations |"
    )
    assert lines[4:8] == [
        "| none | 0 | 0.05 **0.10** |  | 2 |",
        "| none | 1 | 0.15 **0.30** |  | 4 |",
        "| qfilter | 0 | 0.45 **0.90** | 0.50 0.50 0.50 0.50 0.50 0.50 | 2 |",
        "| qfilter | 1 | 0.35 - | 0.50 0.50 0.50 - - - | 2 |",
    ]
    assert lines[9] == (
        "Test success, mean +- std over the seeds: none 0.20 +- 0.10 at 600 (2 seeds); "
        "qfilter 0.40 +- 0.05 at 300 (2 seeds)."
    )


def test_no_rows_no_table(tmp_path):
    spec = GridSpec(tasks=("FetchReach-v4",), variants=("none",), seeds=(0,), steps=600)
    assert seed_tables(build_cells(spec, tmp_path)) == ""
