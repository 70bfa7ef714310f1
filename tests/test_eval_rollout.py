"""Closed-loop rollouts: deterministic under a seed; observations built like the training table."""

import numpy as np
import pytest

from pipeline.eval.observe import q_to_pose, robot_q
from pipeline.eval.rollout import RolloutConfig, initial_state, run_rollout
from pipeline.eval.synthetic_policy import few_step_policy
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
    from pipeline.eval.rollout import action_to_pose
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
    assert not a.success and a.failure_mode in ("collision", "joint_limit", "dropped_object", "timeout")
