"""Bench v5 as a BenchConfig version (docs/evaluation.md, "Bench v5"): v4 keys unchanged, v5 keys its own; v5 human
demos, the gripper hysteresis and the measured finger width reach generation, rollouts and training; the test seed's
starts are new; the executor options travel with the policy artifact to the server and the viewer."""

from __future__ import annotations

import dataclasses
import json
import zlib

from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import DataError
from pipeline.eval import bench, bench_data
from pipeline.eval.bench import (BENCH_SEED, TEST_SEED, TEST_SEED_V5, BenchConfig, calibration_summary,
                                 evaluate_policy)
from pipeline.runtime.observer import measured_width_state_columns
from pipeline.eval.starts import initial_state
from pipeline.runtime.config import V5_GRIPPER_HYSTERESIS, rollout_config_for
from pipeline.runtime.executor import gripper_commands
from pipeline.learning import METHODS
from pipeline.learning.data import build_chunks, resolve_state_columns
from pipeline.learning.learning_config import ChunkConfig
from pipeline.learning.methods import DERIVED_METHODS
from pipeline.sim.tasks import TASK_NAMES, get_task

ALL_METHODS = [*METHODS, *DERIVED_METHODS]


def _keys(cfg: BenchConfig) -> dict:
    keys = {"data": cfg.fingerprint(what="data"), "classifier": cfg.fingerprint(what="classifier"),
            "calibration": bench._calibration_key(cfg)}
    for m in ALL_METHODS:
        keys[f"policy-{m}"] = cfg.fingerprint(what="policy", method=m)
        if m not in DERIVED_METHODS:
            keys[f"training-{m}"] = cfg.fingerprint(what="training", method=m)
    return keys


@pytest.mark.parametrize("preset", ["paper", "ci"])
def test_version_4_keys_are_a_config_without_the_field_and_version_5_moves_every_key(preset):
    # Built without naming the field (as every v4 caller does), and naming version 4: the same keys and paths.
    unset = BenchConfig(preset=preset, tasks=["push_plate"])
    v4 = BenchConfig(preset=preset, tasks=["push_plate"], bench_version=4)
    assert _keys(unset) == _keys(v4)
    assert v4.cache_root == unset.cache_root == Path(unset.cache_dir)
    assert unset.run_config() == v4.run_config() and not v4.run_config().chunk.measured_width
    v5 = BenchConfig(preset=preset, tasks=["push_plate"], bench_version=5)
    k4, k5 = _keys(v4), _keys(v5)
    assert set(k4) == set(k5)
    assert all(k4[k] != k5[k] for k in k4), [k for k in k4 if k4[k] == k5[k]]
    # On the test split too, and the dev/test rule holds within v5: one training, two evaluations.
    t4, t5 = (dataclasses.replace(c, split="test") for c in (v4, v5))
    assert t5.starts_seed == TEST_SEED_V5 and t4.starts_seed == TEST_SEED
    for m in ("robot_only", "xdiffusion"):
        assert t5.fingerprint(what="training", method=m) == v5.fingerprint(what="training", method=m)
        assert t5.fingerprint(what="policy", method=m) != v5.fingerprint(what="policy", method=m)
        assert t5.fingerprint(what="policy", method=m) != t4.fingerprint(what="policy", method=m)
    # Changing a v5 setting moves only v5 keys: the hysteresis thresholds are in the rollout key.
    assert v5.execution_options() == V5_GRIPPER_HYSTERESIS and v4.execution_options() == {}


def test_version_5_keeps_its_data_apart_and_refuses_the_seen_test_starts(tmp_path):
    v4 = BenchConfig(cache_dir=str(tmp_path), tasks=["push_plate"])
    v5 = BenchConfig(cache_dir=str(tmp_path), tasks=["push_plate"], bench_version=5, split="test")
    assert v5.cache_root == tmp_path / "v5" and v4.cache_root == tmp_path
    assert bench._result_path(v5, "push_plate", "naive", 0).is_relative_to(tmp_path / "v5")
    assert not bench._result_path(v4, "push_plate", "naive", 0).is_relative_to(tmp_path / "v5")
    assert bench._calibration_path(v5, "push_plate").is_relative_to(tmp_path / "v5")
    assert v4.test_seed == TEST_SEED and v5.test_seed == TEST_SEED_V5 == zlib.crc32(b"xdiff bench v5 test starts")
    assert v5.bench_seed == BENCH_SEED == 7  # the dev starts stay
    # A job process rebuilds its config from asdict: the same config, the same keys.
    again = BenchConfig(**dataclasses.asdict(v5))
    assert again == v5 and _keys(again) == _keys(v5)
    for seed in (TEST_SEED, BENCH_SEED):
        with pytest.raises(ValueError, match="test starts"):
            BenchConfig(bench_version=5, test_seed=seed)
    with pytest.raises(ValueError, match="bench_version"):
        BenchConfig(bench_version=6)


STARTS = 200


def _start_values(task: str, seed: int) -> np.ndarray:
    """(STARTS, F): every field of starts 0..STARTS-1 of `seed`, each field in its own columns (sorted names)."""
    t = get_task(task)
    rows = []
    for r in range(STARTS):
        s = initial_state(task, r, seed, t)
        rows.append(np.concatenate([np.ravel(np.asarray(s[k], dtype=float)) for k in sorted(s)]))
    return np.stack(rows)


@pytest.mark.parametrize("task", TASK_NAMES)
def test_the_v5_test_starts_share_no_field_value_with_the_dev_or_v4_test_starts(task):
    new = _start_values(task, BenchConfig(bench_version=5, split="test").starts_seed)
    for seed in (BENCH_SEED, TEST_SEED):
        old = _start_values(task, seed)
        same = new[:, None, :] == old[None, :, :]  # field k of a new start against field k of every old one
        assert not same.any(), (seed, np.argwhere(same)[:3])
    # The comparison can fail: a seed's starts against themselves share every value.
    dev = _start_values(task, BENCH_SEED)
    assert (dev[:, None, :] == dev[None, :, :]).all(axis=2).sum() == STARTS


def _stop(*args, **kwargs):
    raise _Captured(args, kwargs)


class _Captured(Exception):
    def __init__(self, args, kwargs):
        super().__init__("captured")
        self.args_, self.kwargs = args, kwargs


@pytest.mark.parametrize("version,human", [(4, 4), (5, 5)])
def test_a_tiny_bench_generates_the_versions_human_demos(monkeypatch, tmp_path, version, human):
    """The bench's data path hands the simulator GenerateConfig.human_version of its bench version, into the
    version's own folder (the generator itself is tested in tests/test_sim_human_v5.py)."""
    monkeypatch.setattr(bench_data, "generate", _stop)  # the name the bench's data path calls
    cfg = BenchConfig(tasks=["push_plate"], robot_demos=1, human_demos=2, workers=1, preset="ci",
                      cache_dir=str(tmp_path), progress=False, bench_version=version)
    with pytest.raises(_Captured) as got:
        bench._task_data(cfg, "push_plate", log=lambda m: None)
    gen = got.value.args_[0]
    assert gen.human_version == human and gen.task == "push_plate" and (gen.robot_demos, gen.human_demos) == (1, 2)
    assert gen.out == cfg.cache_root / "push_plate" / "gen"
    monkeypatch.setattr(bench, "_task_data", lambda *a, **k: None)  # the oracle's own wide robot demos
    with pytest.raises(_Captured) as got:
        bench.oracle_point(cfg, "push_plate", log=lambda m: None)
    gen = got.value.args_[0]
    assert gen.human_version == human and gen.robot_distribution == "wide" and gen.human_demos == 0
    assert gen.out == cfg.cache_root / "oracle" / "push_plate" / "gen"
    # The generated folder's marker names the human version and the robot distribution, v4's included.
    monkeypatch.setattr(bench_data, "generate", lambda *a, **k: None)
    folder = tmp_path / "marker"
    bench_data._generate("push_plate", folder, 1, 2, 0, 1, False, human_version=human)
    marker = json.loads((folder / "gen" / "DONE.json").read_text())
    assert marker["human_version"] == human and marker["robot_distribution"] == "narrow"


class _NoPolicy:
    action_columns: list = []


@pytest.mark.parametrize("version", [4, 5])
def test_a_tiny_bench_rolls_out_with_the_versions_gripper_command(monkeypatch, version):
    """evaluate_policy (every method's rollouts, the oracle and robot-only narrow) runs the executor with the
    version's thresholds: v5's hysteresis, v4's stateless 0.5."""
    monkeypatch.setattr(bench, "run_rollouts_batched", _stop)  # the name evaluate_policy calls
    cfg = BenchConfig(tasks=["push_plate"], rollouts=2, preset="ci", bench_version=version)
    with pytest.raises(_Captured) as got:
        evaluate_policy(_NoPolicy(), "push_plate", None, ".", cfg, "naive", 0)
    rcfg = got.value.kwargs["cfg"]
    want = (0.6, 0.4) if version == 5 else (0.5, 0.5)
    assert (rcfg.gripper_close_above, rcfg.gripper_open_below) == want
    assert rcfg.timeout_factor == cfg.timeout_factor and rcfg.image_size == cfg.image_size
    assert len(got.value.args_[3]) == 2  # the bench's starts
    # The command differs between the two on values inside the band, starting closed.
    values = [0.45, 0.55, 0.35, 0.5, 0.65]
    closed = gripper_commands(values, True, rcfg.gripper_close_above, rcfg.gripper_open_below)
    assert closed == ([True, True, False, False, True] if version == 5 else [False, True, False, False, True])


def test_version_5_trains_and_observes_the_measured_finger_width():
    from builders.synthetic_policy import straight_line_frames

    run4, run5 = BenchConfig(preset="ci").run_config(), BenchConfig(preset="ci", bench_version=5).run_config()
    assert run5.chunk.measured_width and not run4.chunk.measured_width
    frame = straight_line_frames("push_plate", demos=2, frames=12, close_gripper_after=5)
    frame["gripper_width"] = np.where(frame["gripper"] > 0.5, 0.031, 0.08) + 0.001 * frame["frame"]
    cols4, cols5 = resolve_state_columns(frame.columns, run4.chunk), resolve_state_columns(frame.columns, run5.chunk)
    assert cols5 == measured_width_state_columns(cols4)  # the order the rollout observer fills
    assert cols5[cols5.index("gripper") + 1] == "gripper_width" and len(cols5) == len(cols4) + 1
    chunks = build_chunks(frame, run5.chunk)
    assert chunks.state_columns == cols5
    k = cols5.index("gripper_width")
    width = frame.set_index(["demo", "frame"])["gripper_width"]
    want = np.array([width[(d, f)] for d, f in zip(chunks.demo, chunks.frame)])  # each chunk's current frame
    assert np.allclose(chunks.obs[:, -1, k].numpy(), want, atol=1e-6) and len(set(want.round(4))) > 2
    assert build_chunks(frame, run4.chunk).state_columns == cols4
    with pytest.raises(DataError, match="gripper_width"):  # v5 state needs the column
        build_chunks(frame.drop(columns=["gripper_width"]), run5.chunk)
    # An explicit column list gets the width once, right after the gripper.
    explicit = dataclasses.replace(ChunkConfig(measured_width=True), state_columns=["gripper", "ee_x"])
    assert resolve_state_columns([], explicit) == ["gripper", "gripper_width", "ee_x"]


def test_calibration_summary_keeps_every_rollout_of_every_point():
    calib = {"expert": {"successes": 2, "rollouts": 2, "outcomes": [
                 {"rollout": 0, "success": True, "failure_mode": None},
                 {"rollout": 1, "success": True, "failure_mode": None}]},
             "robot_only_narrow": {"successes": 1, "videos": ["a.mp4"], "outcomes": [
                 {"rollout": 0, "success": False, "failure_mode": "timeout", "frames": 9, "collision": False,
                  "joint_limit_steps": 0, "max_lift_m": 0.0},
                 {"rollout": 1, "success": True, "failure_mode": None, "frames": 7, "collision": False,
                  "joint_limit_steps": 0, "max_lift_m": 0.0}]},
             "oracle": {"successes": 0, "videos": [], "train_seconds": 3.0, "outcomes": [
                 {"rollout": 0, "success": False, "failure_mode": "collision", "frames": 4, "collision": True,
                  "joint_limit_steps": 0}]},
             "expert_replay": {"successes": 1, "rollouts": 1, "expert_successes": 1, "outcomes": [
                 {"rollout": 0, "success": True, "failure_mode": None, "frames": 30, "expert_success": True}]}}
    out = calibration_summary(calib)
    assert list(out) == ["expert", "expert_replay", "robot_only_narrow", "oracle"]
    assert {k: (v["successes"], v["rollouts"]) for k, v in out.items()} == \
        {"expert": (2, 2), "expert_replay": (1, 1), "robot_only_narrow": (1, 2), "oracle": (0, 1)}
    assert out["robot_only_narrow"]["outcomes"][0] == {"start": 0, "success": False, "failure_mode": "timeout",
                                                       "frames": 9, "collision": False, "joint_limit_steps": 0}
    assert out["expert_replay"]["outcomes"][0]["expert_success"] is True
    assert "videos" not in out["oracle"] and "train_seconds" not in out["oracle"]
    assert calibration_summary({"expert": calib["expert"]}).keys() == {"expert"}  # a v4 calibration: what it has


def test_the_v5_calibration_replays_the_expert_through_the_v5_executor():
    """The expert-replay point as calibration_points computes it for bench v5 (hysteresis, the chunk's
    n_action_steps), on two dev starts of close_drawer: the expert's actions succeed through the v5 executor."""
    cfg = BenchConfig(preset="ci", bench_version=5, rollouts=2)
    point = bench.expert_replay_point(cfg, "close_drawer")
    assert point["rollouts"] == 2 and point["successes"] == point["expert_successes"] == 2
    assert [o["rollout"] for o in point["outcomes"]] == [0, 1]
    assert point["gripper_close_above"] == 0.6 and point["gripper_open_below"] == 0.4


def test_the_executor_options_travel_with_the_policy_artifact(tmp_path):
    """A policy the v5 bench trains records its executor options; loaded, rollout_config_for (the server's and the
    viewer's executor) gives the same thresholds; a v4 artifact gives the v4 default; an unknown option is refused."""
    from builders.synthetic_policy import few_step_policy
    from pipeline.learning.policy import EXECUTION_KEY, DiffusionPolicy, record_execution

    policy = few_step_policy("push_plate")
    policy.save(tmp_path / "v4")
    record_execution(policy, BenchConfig(bench_version=5).execution_options())
    policy.save(tmp_path / "v5")
    v4, v5 = DiffusionPolicy.load(tmp_path / "v4"), DiffusionPolicy.load(tmp_path / "v5")
    assert EXECUTION_KEY not in v4.artifact_config
    c4, c5 = rollout_config_for(v4, "lowdim"), rollout_config_for(v5, "lowdim")
    assert (c4.gripper_close_above, c4.gripper_open_below) == (0.5, 0.5)
    assert (c5.gripper_close_above, c5.gripper_open_below) == (0.6, 0.4)
    assert rollout_config_for(policy, "lowdim").gripper_open_below == 0.4  # fresh from training, before a save
    v5.save(tmp_path / "again")  # kept on a re-save
    assert DiffusionPolicy.load(tmp_path / "again").artifact_config[EXECUTION_KEY] == V5_GRIPPER_HYSTERESIS
    v5.artifact_extra = {EXECUTION_KEY: {"gripper_close_above": 0.6, "chunk_steps": 4}}
    with pytest.raises(DataError, match="chunk_steps"):
        rollout_config_for(v5, "lowdim")


def test_the_server_gives_the_gripper_command_the_artifact_records(tmp_path):
    """The policy server's gripper_closed reply follows the recorded hysteresis from the request's last command, as
    the bench's executor does; a v4 artifact's is value > 0.5."""
    from builders.synthetic_policy import few_step_policy
    from pipeline.geometry.retarget import rot6d_from_matrix
    from pipeline.geometry.rig import rig_from_json
    from pipeline.schema import EE_POS, EE_ROT6D
    from pipeline.learning.policy import record_execution
    from pipeline.serve import pack
    from pipeline.serve.client import robot_state
    from pipeline.serve.server import PolicyService
    from pipeline.sim.generate import rig_truth
    from pipeline.sim.render import CameraRenderer
    from pipeline.sim.robot_model import HOME_Q
    from pipeline.sim.scene import SimWorld

    world = SimWorld(get_task("push_plate"))
    world.reset(HOME_Q, 0.08)
    rig = rig_from_json(rig_truth(world, "calib_000"))
    renderer = CameraRenderer(world)
    try:
        frames = {c.name: renderer.rgb(c.name, world.data) for c in world.cameras}
    finally:
        renderer.close()
    values = np.array([0.45, 0.55, 0.35, 0.5, 0.65, 0.7, 0.42, 0.3], dtype=np.float32)
    replies = {}
    for version in (4, 5):
        policy = few_step_policy("push_plate")
        record_execution(policy, BenchConfig(bench_version=version).execution_options())
        service = PolicyService(policy, rig)
        plan = np.zeros((8, len(policy.action_columns)), dtype=np.float32)
        cols = list(policy.action_columns)
        plan[:, [cols.index(c) for c in EE_POS]] = world.tcp_pose()[:3, 3]
        plan[:, [cols.index(c) for c in EE_ROT6D]] = rot6d_from_matrix(world.tcp_pose()[None, :3, :3])[0]
        plan[:, policy.action_columns.index("gripper")] = values
        policy.predict_action = lambda obs, seed=0, **kw: plan  # noqa: E731 (the plan the test knows)
        reply = service.session().handle(pack({"images": frames, "state": robot_state(world, True), "seed": 0}))
        assert "error" not in reply, reply
        replies[version] = reply["gripper_closed"].tolist()
    assert replies[4] == (values > 0.5).tolist()
    assert replies[5] == gripper_commands(values, True, 0.6, 0.4) == [True, True, False, False, True, True, True,
                                                                     False]
