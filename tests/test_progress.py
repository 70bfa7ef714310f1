"""The main job's progress pieces without a run: the policy assets' step lines, the time-left estimate and the
console's phase lines (the whole path, from a training run's event log to the console, is in
tests/test_dagster_flow.py)."""

import io

from assets_defs.main_job import PhaseBars
from assets_defs.progress import duration_words, parse_step_line, seconds_left, step_line, step_reporter
from assets_defs.run import PhaseStatus


def test_step_lines_round_trip_and_other_messages_do_not_parse():
    assert parse_step_line(step_line("policy_xd_replay", "push_plate", 40, 150)) == \
        ("policy_xd_replay", "push_plate", 40, 150)
    for message in (None, "", "training policy_naive[push_plate] step 4", "Finished execution of step"):
        assert parse_step_line(message) is None


def test_step_reporter_logs_the_first_and_last_step_and_at_most_once_per_interval():
    now, lines = [0.0], []
    report = step_reporter(lines.append, "policy_naive", "push_plate", every_s=1.0, clock=lambda: now[0])
    for step in range(1, 11):
        report(step, 10)
        now[0] += 0.3  # 0.3 s per step
    steps = [parse_step_line(line)[2] for line in lines]
    assert steps == [1, 5, 9, 10]  # 1 at 0 s, 5 at 1.2 s, 9 at 2.4 s, and the last


def test_seconds_left_schedules_queued_runs_on_the_first_free_slot():
    assert seconds_left([10, 5], [20, 20], slots=2) == 30  # 5 + 20 and 10 + 20
    assert seconds_left([10], [20, 20], slots=1) == 50
    assert seconds_left([], [7, 7, 7], slots=2) == 14
    assert seconds_left([], [], slots=2) == 0
    assert [duration_words(s) for s in (44.6, 185, 3720)] == ["45 s", "3 min 05 s", "1 h 02 min"]


def _status(done, running, steps=0, left=None, elapsed=0.0):
    return PhaseStatus("training", done, 3, elapsed, running, steps, 300, left)


def test_phase_bars_off_a_terminal_print_news_not_every_update():
    out = io.StringIO()
    bars = PhaseBars(stream=out, every_s=3600)
    bars(_status(0, []))
    bars(_status(0, ["push_plate policy_naive step 1/100"], 1))
    bars(_status(0, ["push_plate policy_naive step 50/100"], 50, 200.0))  # same policy: no new line
    bars(_status(3, [], 300, 0.0, 70.0))
    lines = out.getvalue().splitlines()
    assert len(lines) == 2, lines  # the phase's start and its end (the new policy came within a second)
    assert lines[0].startswith("  training    [") and "0/3 runs" in lines[0] and "policy steps 0/300" in lines[0]
    assert "3/3 runs 70 s" in lines[-1] and "left" not in lines[-1] and "now:" not in lines[-1]
    line = bars.line(_status(1, ["push_plate policy_naive step 50/100", "pan_on_plate kstar_classifier"], 150,
                             130.0, 60.0))
    assert line.endswith("1/3 runs 60 s · policy steps 150/300 · about 2 min 10 s left · now: push_plate "
                         "policy_naive step 50/100, pan_on_plate kstar_classifier"), line
