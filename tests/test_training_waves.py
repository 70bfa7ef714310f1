"""The main job's training phase on a pool of runs: each task's fan-in first, then its policies split across the
pool's slots, so that three tasks on two cores keep both cores busy (assets_defs.run.training_waves)."""

import dagster as dg

from assets_defs.progress import seconds_left
from assets_defs.run import POLICY_METHOD, policy_cost, training_waves
from pipeline.config import load_config

TASKS = ("push_plate", "pan_on_plate", "close_drawer")
FAN_IN = [dg.AssetKey(name) for name in ("training_chunks", "keypoint_chunks", "classifier", "kstar")]
POLICIES = [dg.AssetKey(name) for name in sorted(POLICY_METHOD)]


def _cost():
    cfg = load_config("main_job")
    return lambda asset: policy_cost(cfg, asset)


def test_policy_cost_counts_denoiser_steps():
    cfg, cost = load_config("main_job"), _cost()
    assert cost(dg.AssetKey("policy_naive")) == cfg.policy.num_steps
    assert cost(dg.AssetKey("policy_demodiff")) == 2 * cfg.policy.num_steps  # two denoisers
    assert cost(dg.AssetKey("classifier")) == 0


def test_one_slot_keeps_one_run_per_task():
    plan = {task: FAN_IN + POLICIES for task in TASKS}
    assert training_waves(plan, 1, _cost()) == [[(task, FAN_IN + POLICIES) for task in TASKS]]


def test_two_slots_train_every_policy_once_after_its_fan_in_and_shorten_the_schedule():
    cost = _cost()
    plan = {task: FAN_IN + POLICIES for task in TASKS}
    fan_in, groups = training_waves(plan, 2, cost)
    assert fan_in == [(task, FAN_IN) for task in TASKS]
    assert len(groups) == 2 * len(TASKS)
    for task in TASKS:
        mine = [assets for t, assets in groups if t == task]
        assert sorted(a for assets in mine for a in assets) == sorted(POLICIES)  # each policy once
        totals = sorted(sum(map(cost, assets)) for assets in mine)
        assert totals[1] - totals[0] <= max(map(cost, POLICIES))
    group_costs = [sum(map(cost, assets)) for _, assets in groups]
    assert group_costs == sorted(group_costs, reverse=True)  # the costliest runs are submitted first
    per_task = sum(map(cost, POLICIES))
    # The old schedule (one run per task, three on two slots) against the waves' policy runs.
    assert seconds_left([], [per_task] * 3, slots=2) == 2 * per_task
    assert seconds_left([], group_costs, slots=2) <= 1.6 * per_task


def test_a_policy_only_plan_is_one_wave_and_a_fan_in_only_plan_has_no_policy_runs():
    cost = _cost()
    waves = training_waves({"push_plate": [dg.AssetKey("policy_naive"), dg.AssetKey("policy_filtered")]}, 2, cost)
    assert waves == [[("push_plate", [dg.AssetKey("policy_filtered")]), ("push_plate", [dg.AssetKey("policy_naive")])]]
    assert training_waves({"push_plate": FAN_IN}, 2, cost) == [[("push_plate", FAN_IN)]]
