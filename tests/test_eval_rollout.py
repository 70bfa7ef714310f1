"""Closed-loop rollouts: deterministic under a seed; observations built like the training table."""

import numpy as np
import pytest

from pipeline.eval.starts import initial_state
from pipeline.runtime.config import V5_GRIPPER_HYSTERESIS, RolloutConfig
from pipeline.runtime.episode import DROP_MODES, FAILURE_MODES, drop_mode, run_rollout
from pipeline.runtime.executor import gripper_commands
from pipeline.runtime.observer import q_to_pose, robot_q
from builders.synthetic_policy import few_step_policy
from pipeline.geometry.rig import rig_from_json
from pipeline.sim.generate import rig_truth
from pipeline.sim.render import CameraRenderer
from pipeline.sim.robot_model import HOME_Q
from pipeline.sim.scene import SimWorld
from pipeline.sim.tasks import get_task

TASK = "push_plate"


@pytest.fixture(scope="module")
def setup():
    world = SimWorld(get_task(TASK))
    world.reset(HOME_Q, 0.08)
    rig = rig_from_json(rig_truth(world, "calib_000"))
    policy = few_step_policy(TASK, moving_objects=False)
    renderer = CameraRenderer(world)
    yield world, renderer, rig, policy
    renderer.close()


def test_q_pose_round_trip_rotvec_and_rot6d():
    from pipeline.learning.data import q_columns as action_columns
    from pipeline.runtime.executor import action_to_pose
    from pipeline.geometry.retarget import rot6d_from_matrix

    world = SimWorld(get_task(TASK))
    T = world.tcp_pose()
    T2, closed = q_to_pose(robot_q(T, True))
    assert closed and np.allclose(T, T2, atol=1e-9)
    a6 = np.concatenate([T[:3, 3], rot6d_from_matrix(T[:3, :3]), [0.0]])
    T3, closed = action_to_pose(a6, action_columns("rot6d"))
    assert not closed and np.allclose(T, T3, atol=1e-9)


def test_rollout_is_deterministic_under_a_seed(setup):
    world, renderer, rig, policy = setup
    state = initial_state(TASK, 0, 7)
    cfg = RolloutConfig(timeout_factor=0.12)
    a = run_rollout(policy, world, renderer, rig, state, seed=3, cfg=cfg)
    tcp_a = world.tcp_pose().copy()
    b = run_rollout(policy, world, renderer, rig, state, seed=3, cfg=cfg)
    tcp_b = world.tcp_pose().copy()
    assert a.to_dict() == b.to_dict()
    assert np.array_equal(tcp_a, tcp_b)
    assert a.frames == int(round(0.12 * world.task.episode_seconds * 10))
    # 1.1 s of a 2-step policy trained on straight lines 30 cm above the table: the arm moves a little, touches
    # nothing, so the rollout ends at its time-out with no contact, no clamp and nothing lifted.
    assert not a.success and a.failure_mode == "timeout"
    assert not a.collision and a.joint_limit_steps == 0 and a.max_lift_m < 1e-3 and a.grasp_lost_frame is None
    assert tcp_a[2, 3] > 0.2 and np.linalg.norm(tcp_a[:3, 3] - world.kin.fk(HOME_Q)[:3, 3]) < 0.1


def test_gripper_commands_hysteresis_and_the_v4_threshold():
    values = [0.55, 0.45, 0.65, 0.5, 0.41, 0.4, 0.59, 0.61, 0.3]
    # v4 (0.5 / 0.5): stateless value > 0.5, whatever the previous command.
    v4 = [v > 0.5 for v in values]
    assert gripper_commands(values, False) == v4 and gripper_commands(values, True) == v4
    # v5 (0.6 / 0.4): closes above 0.6, opens at 0.4 or below, keeps its state in between.
    v5 = V5_GRIPPER_HYSTERESIS
    hyst = gripper_commands(values, False, v5["gripper_close_above"], v5["gripper_open_below"])
    assert hyst == [False, False, True, True, True, False, False, True, False]
    assert gripper_commands([0.5, 0.45], True, 0.6, 0.4) == [True, True]  # a closed gripper stays closed
    with pytest.raises(ValueError):
        gripper_commands(values, False, 0.4, 0.6)
    with pytest.raises(ValueError):
        RolloutConfig(gripper_close_above=0.4, gripper_open_below=0.6)


def test_the_executor_keeps_the_gripper_state_across_chunks_under_hysteresis():
    """A plan that closes the gripper in its first chunk (0.7), then hovers at 0.5: v4 opens it again at the next
    chunk, the v5 hysteresis keeps it closed (the command carries over from chunk to chunk)."""
    from pipeline.eval.expert_replay import constant_pose_actions, run_open_loop

    world = SimWorld(get_task("close_drawer"))
    state = initial_state("close_drawer", 0, 7)
    hold = constant_pose_actions("close_drawer", state)
    plan = np.repeat(hold, 24, axis=0)
    plan[:8, -1], plan[8:, -1] = 0.7, 0.5
    widths = {}
    for name, cfg in (("v4", RolloutConfig(timeout_factor=0.3)),
                      ("v5", RolloutConfig(timeout_factor=0.3, **V5_GRIPPER_HYSTERESIS))):
        res = run_open_loop(world, state, plan, cfg=cfg)
        assert res.frames == 24 and not res.success
        widths[name] = world.gripper_width()
    assert widths["v4"] > 0.07 and widths["v5"] < 0.01
    plan[8:, -1] = 0.35  # at or below 0.4: open under both
    run_open_loop(world, state, plan, cfg=RolloutConfig(timeout_factor=0.3, **V5_GRIPPER_HYSTERESIS))
    assert world.gripper_width() > 0.07


@pytest.fixture(scope="module")
def pan_expert():
    """The expert's logged actions of pan_on_plate from dev start 0, and where in them it grasps and lifts."""
    from pipeline.eval.expert_replay import logged_actions
    from pipeline.sim.episodes import run_robot_expert

    world = SimWorld(get_task("pan_on_plate"))
    state = initial_state("pan_on_plate", 0, 7)
    log = run_robot_expert(world, state, np.random.default_rng([7, 0]))
    assert log.success
    lift = np.array([p["pan"][2, 3] for p in log.object_poses]) - log.object_poses[0]["pan"][2, 3]
    grasp = int(np.argmax(log.gripper_closed))
    lifted = int(np.argmax(lift > 0.05))  # first frame with the pan 5 cm up
    assert grasp < lifted
    return world, state, logged_actions(log), grasp, lifted


def test_failure_modes_say_how_a_lifted_object_came_down(pan_expert):
    """Constructed from the expert's own actions: replayed as logged, the pan reaches the plate; opened 5 cm up in
    transport, it falls (dropped_in_transport, let go); carried back down the same path and released where it was,
    it is set down off the target (released_off_target). v4 called both of these dropped_object."""
    from pipeline.eval.expert_replay import run_open_loop

    world, state, actions, grasp, lifted = pan_expert
    assert run_open_loop(world, state, actions).success
    early = actions.copy()
    early[lifted:, -1] = 0.0
    fell = run_open_loop(world, state, early)
    assert not fell.success and fell.failure_mode == "dropped_in_transport" and fell.max_lift_m > 0.05
    assert fell.grasp_lost_closed is False and fell.grasp_lost_lift_m > 0.01 and fell.grasp_lost_frame >= lifted
    back = actions[grasp:lifted][::-1].copy()
    back[:, -1] = 1.0  # down the way it came, still closed
    release = np.repeat(actions[grasp - 1:grasp], 5, axis=0)
    release[:, -1] = 0.0
    away = actions[:grasp][::-1].copy()
    away[:, -1] = 0.0
    placed = run_open_loop(world, state, np.concatenate([actions[:lifted], back, release, away]))
    assert not placed.success and placed.failure_mode == "released_off_target"
    assert placed.grasp_lost_lift_m < 0.01 and placed.grasp_lost_frame > fell.grasp_lost_frame
    assert fell.to_dict()["failure_mode"] in FAILURE_MODES and placed.failure_mode in DROP_MODES


def test_drop_mode_and_the_failure_mode_order():
    assert drop_mode(None, 0.01) == "lifted_without_grasp"
    assert drop_mode((40, 0.05, True), 0.01) == "dropped_in_transport"  # slipped out while closed, 5 cm up
    assert drop_mode((40, 0.05, False), 0.01) == "dropped_in_transport"  # opened 5 cm up
    assert drop_mode((50, 0.004, False), 0.01) == "released_off_target"
    assert drop_mode((50, 0.004, True), 0.01) == "released_off_target"  # set down, then pulled out of the fingers


def test_the_observer_shows_the_measured_finger_width_to_a_policy_trained_with_it(setup):
    from types import SimpleNamespace

    from pipeline.runtime.observer import MEASURED_WIDTH_COLUMN, PolicyObserver, measured_width_state_columns
    from pipeline.learning.data import q_columns

    world, renderer, rig, policy = setup
    cols = measured_width_state_columns(policy.state_columns)
    assert cols[cols.index("gripper") + 1] == MEASURED_WIDTH_COLUMN and len(cols) == len(policy.state_columns) + 1
    assert measured_width_state_columns(cols, False) == list(policy.state_columns)
    assert measured_width_state_columns(cols) == cols  # added once
    with_width = SimpleNamespace(state_columns=cols, n_obs_steps=2, action_columns=q_columns("rot6d"))
    world.reset(HOME_Q, 0.08)
    frames = {c: renderer.rgb(c, world.data) for c in sorted(rig.cameras)}
    for width in (0.08, 0.03):
        world.set_robot(HOME_Q, width)
        obs, _ = PolicyObserver(with_width, world, renderer, rig, RolloutConfig(), "lowdim").from_frames(frames, True)
        assert obs[cols.index(MEASURED_WIDTH_COLUMN)] == pytest.approx(width, abs=1e-6)
        assert obs[cols.index("gripper")] == 1.0  # the binary command stays beside it
        plain, _ = PolicyObserver(policy, world, renderer, rig, RolloutConfig(), "lowdim").from_frames(frames, True)
        assert len(plain) == len(policy.state_columns)  # v4 policies: unchanged
    q = robot_q(world.tcp_pose(), False, gripper_width=0.03)
    assert q.shape == (8,) and q[-1] == 0.03 and np.array_equal(q[:7], robot_q(world.tcp_pose(), False))
