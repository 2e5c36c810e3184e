"""Progress, metrics pages and failure reasons, from the files a job process writes."""

import json

from service.progress import page_rows, progress_of, read_complete_rows
from service.runner import exit_reason


def train(step, **extra):
    return {"kind": "train", "env_steps": step, "wall_time": step / 100.0, **extra}


def evaluation(step, success):
    return {"kind": "eval", "env_steps": step, "success_rate": success}


def test_progress_reports_what_the_rows_carry():
    rows = [
        train(1000, bc_loss=0.5, qfilter_fraction=0.25),
        evaluation(1000, 0.1),
        train(2000, bc_loss=0.4, qfilter_fraction=0.5, takeover_fraction=0.02, safety_violations=1),
    ]
    p = progress_of(rows, 10_000, live_workers=1)
    assert (p.env_steps, p.total_steps, p.fraction) == (2000, 10_000, 0.2)
    assert p.steps_per_second == 100.0 and p.eta_seconds == 80.0
    assert (p.success_rate, p.success_rate_at) == (0.1, 1000)
    assert (p.bc_loss, p.qfilter_fraction) == (0.4, 0.5)
    assert (p.takeover_fraction, p.safety_violations, p.live_workers) == (0.02, 1.0, 1)


def test_progress_of_a_job_that_has_not_started():
    p = progress_of([], 500, live_workers=0)
    assert (p.env_steps, p.eta_seconds, p.success_rate, p.bc_loss) == (0, None, None, None)
    assert p.takeover_fraction is None and p.safety_violations is None


def test_pages_never_split_a_step_and_end_with_no_cursor():
    rows = [train(100), train(200), evaluation(200, 0.5), train(300), evaluation(300, 1.0)]
    page, cursor = page_rows(rows, after_step=0, limit=2, kind=None)
    assert page == rows[:3] and cursor == 200  # the round at 200 and its evaluation
    page, cursor = page_rows(rows, after_step=cursor, limit=2, kind=None)
    assert page == rows[3:] and cursor is None
    assert page_rows(rows, 0, 10, "eval") == ([rows[2], rows[4]], None)


def test_a_line_being_written_or_torn_is_left_out(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text(
        json.dumps(train(100))
        + "\n"
        + '{"kind": "tr\n'
        + json.dumps(train(200))
        + "\n"
        + '{"kind": "train", "env_st'
    )
    assert read_complete_rows(path) == [train(100), train(200)]
    assert read_complete_rows(tmp_path / "none.jsonl") == []


def test_a_process_without_a_failure_record_is_described_by_how_it_ended(tmp_path):
    log = tmp_path / "job.log"
    log.write_text("shepherd: error: training diverged: critic_loss not finite\n")
    assert exit_reason(1, log) == (
        f"job process exited with status 1 without a failure record; see {log}"
    )
    assert exit_reason(-9, tmp_path / "none.log") == "job process killed by SIGKILL"


def test_the_unsupervised_policys_success_is_reported_beside_the_supervised_one():
    from service.progress import progress_of

    rows = [
        {"kind": "train", "env_steps": 1000, "wall_time": 10.0},
        {"kind": "eval", "env_steps": 1000, "success_rate": 0.7, "success_rate_unsupervised": 0.2},
    ]
    assert progress_of(rows, 2000, 1).success_rate_unsupervised == 0.2
    rows[1].pop("success_rate_unsupervised")  # unsupervised runs evaluate once
    assert progress_of(rows, 2000, 1).success_rate_unsupervised is None
