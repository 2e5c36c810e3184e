"""The compare view's numbers: each job's series, and the seeds of a group as mean +- 1 std
on a grid common to them."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest

from service.curves import Band, Series, aggregate, bands_csv, group_label, series_csv, series_of


def test_series_keeps_the_rows_of_its_kind_and_the_last_of_a_repeated_step() -> None:
    rows = [
        {"kind": "train", "env_steps": 100, "takeover_fraction": 0.5, "success_rate": 0.9},
        {"kind": "eval", "env_steps": 100, "success_rate": 0.25, "takeover_fraction": 0.1},
        {"kind": "eval", "env_steps": 200, "success_rate": None},
        {"kind": "eval", "env_steps": 300, "success_rate": 0.5},
        {"kind": "eval", "env_steps": 300, "success_rate": 0.75},
    ]
    assert series_of(rows, "success_rate") == Series((100, 300), (0.25, 0.75))
    assert series_of(rows, "takeover_fraction") == Series((100,), (0.5,))
    assert series_of(rows, "bc_loss") == Series((), ())


def test_seeds_at_the_same_steps_give_their_plain_mean_and_std() -> None:
    a = Series((1000, 2000, 3000), (0.0, 0.5, 1.0))
    b = Series((1000, 2000, 3000), (0.5, 0.5, 0.0))
    band = aggregate([a, b], 1000)
    assert band.env_steps == (1000, 2000, 3000)
    assert band.mean == pytest.approx((0.25, 0.5, 0.5))
    assert band.std == pytest.approx((0.25, 0.0, 0.5))  # ddof 0, as np.std
    assert band.n == (2, 2, 2)


def test_seeds_a_little_past_their_nominal_steps_are_read_off_at_the_grid() -> None:
    # Evaluations land up to an episode past every 1000 steps; the final one at 2950.
    a = Series((1040, 2010, 2950), (0.2, 0.4, 0.6))
    b = Series((1000, 2050, 2990), (0.0, 0.2, 0.4))
    band = aggregate([a, b], 1000)
    assert band.env_steps == (1000, 2000, 2990)
    at_2000 = [np.interp(2000, a.env_steps, a.values), np.interp(2000, b.env_steps, b.values)]
    assert band.mean[0] == pytest.approx(0.1)  # a held at its first value
    assert band.mean[1] == pytest.approx(np.mean(at_2000))
    assert band.std[1] == pytest.approx(np.std(at_2000))
    assert band.mean[2] == pytest.approx(0.5)  # a held at its last, 40 steps before


def test_a_seed_that_ran_less_counts_only_where_it_has_been() -> None:
    long = Series(tuple(range(100, 1001, 100)), tuple(float(i) for i in range(10)))
    short = Series((100, 200, 300), (10.0, 10.0, 10.0))
    band = aggregate([long, short], 100)
    assert band.env_steps == tuple(range(100, 1001, 100))
    assert band.n == (2, 2, 2) + (1,) * 7
    assert band.mean[:3] == pytest.approx((5.0, 5.5, 6.0))
    assert band.mean[3:] == pytest.approx(tuple(float(i) for i in range(3, 10)))
    assert band.std[3:] == pytest.approx((0.0,) * 7)


def test_no_rows_no_band_and_a_bad_step_is_refused() -> None:
    assert aggregate([Series((), ())], 100) == Band((), (), (), ())
    with pytest.raises(ValueError, match="at least 1 env step"):
        aggregate([Series((1,), (1.0,))], 0)


def test_groups_are_task_method_guide_and_supervisor() -> None:
    spec = {
        "task": "CartPoleGoal-v0",
        "method": "qfilter",
        "seed": 3,
        "guidance": {"guide": None},
        "supervisor": {"enabled": True, "estimator": "model"},
    }
    assert group_label(spec) == "CartPoleGoal-v0 · qfilter · supervisor model"
    off = {**spec, "guidance": {"guide": "my_guides:pid"}, "supervisor": {"enabled": False}}
    assert group_label(off) == "CartPoleGoal-v0 · qfilter · guide my_guides:pid · supervisor off"


def test_the_csv_holds_every_number_exactly() -> None:
    band = Band((1000, 2000), (0.1 + 0.2, 1 / 3), (0.0, 2 / 7), (2, 1))
    rows = list(csv.reader(io.StringIO(bands_csv([("g", {"success_rate": band})]))))
    assert rows[0] == ["group", "metric", "env_steps", "mean", "std", "n"]
    assert [float(r[3]) for r in rows[1:]] == list(band.mean)
    assert [float(r[4]) for r in rows[1:]] == list(band.std)
    each = series_csv([("j1", "g", {"bc_loss": Series((5, 6), (0.5, 1e-9))})])
    assert each.splitlines() == [
        "job_id,group,metric,env_steps,value",
        "j1,g,bc_loss,5,0.5",
        "j1,g,bc_loss,6,1e-09",
    ]
