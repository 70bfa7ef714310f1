"""The simulated world: scene, kinematics, expert, human strategies and their replay."""

import mujoco
import numpy as np
import pytest

from pipeline.sim import hand as hand_model
from pipeline.sim.episodes import human_path, run_human, run_robot_expert
from pipeline.sim.replay import replay_ee_path
from pipeline.sim.robot_model import PandaKinematics
from pipeline.sim.scene import SimWorld
from pipeline.sim.tasks import TASK_NAMES, get_task, implemented_tasks

IMPLEMENTED = ["push_plate", "pan_on_plate", "close_drawer"]
ALL_TASKS = implemented_tasks()  # the expert check runs on every task (extra tasks: test_sim_extra_tasks.py)


@pytest.fixture(scope="module")
def worlds():
    return {name: SimWorld(get_task(name)) for name in ALL_TASKS}


def test_registry_lists_all_five_tasks_and_rejects_unknown():
    assert set(TASK_NAMES) == {"close_drawer", "pan_on_plate", "push_plate", "mug_on_rack", "bottle_upright"}
    assert set(IMPLEMENTED) <= set(implemented_tasks())
    with pytest.raises(ValueError, match="unknown task"):
        get_task("fold_laundry")


@pytest.mark.parametrize("name", IMPLEMENTED)
def test_scene_compiles_with_task_objects_and_cameras(worlds, name):
    world = worlds[name]
    model = world.model
    assert model.ncam == 2 and model.nu == 8
    for obj in world.task.objects:
        assert model.body(obj).id > 0
    mujoco.mj_step(model, world.data)
    assert np.isfinite(world.data.qpos).all()


def test_pinocchio_fk_matches_mujoco_under_1mm(worlds):
    world = worlds["push_plate"]
    kin = PandaKinematics()
    rng = np.random.default_rng(0)
    worst_pos, worst_rot = 0.0, 0.0
    for _ in range(50):
        q = rng.uniform(kin.limits.lower, kin.limits.upper)
        world.set_robot(q, 0.04)
        mujoco.mj_forward(world.model, world.data)
        mj, pin_pose = world.tcp_pose(), kin.fk(q)
        worst_pos = max(worst_pos, np.linalg.norm(mj[:3, 3] - pin_pose[:3, 3]))
        worst_rot = max(worst_rot, np.linalg.norm(mj[:3, :3] - pin_pose[:3, :3]))
    assert worst_pos < 1e-3
    assert worst_rot < 1e-4


def test_ik_respects_joint_limits_and_reaches_target():
    kin = PandaKinematics()
    target = kin.fk(np.array([0.2, -0.1, 0.1, -2.0, 0.1, 1.9, 0.5]))
    q, pos_err, rot_err = kin.ik(target, np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785]), iterations=200)
    assert pos_err < 1e-3 and rot_err < 1e-2
    assert np.all(q >= kin.limits.lower) and np.all(q <= kin.limits.upper)


@pytest.mark.parametrize("name", ALL_TASKS)
def test_expert_succeeds_on_wide_distribution_seeds(worlds, name):
    world = worlds[name]
    for seed in range(3):
        rng = np.random.default_rng([seed, 99])
        state = world.task.sample_state(rng, "wide")
        log = run_robot_expert(world, state, rng)
        assert log.success, (name, seed, state)
        # Joint velocity limits hold frame to frame.
        q = np.stack(log.joint_pos)
        dq = np.abs(np.diff(q, axis=0)) / np.diff(log.timestamps)[:, None]
        assert np.all(dq <= world.kin.limits.velocity * 1.05)


def test_narrow_distribution_does_not_cover_the_wide_one():
    for name in IMPLEMENTED:
        task = get_task(name)
        rng = np.random.default_rng(0)
        key = next(iter(task.sample_state(rng, "narrow")))
        narrow = np.array([np.atleast_1d(task.sample_state(rng, "narrow")[key]) for _ in range(200)])
        wide = np.array([np.atleast_1d(task.sample_state(rng, "wide")[key]) for _ in range(200)])
        inside = np.all((wide >= narrow.min(0)) & (wide <= narrow.max(0)), axis=1)
        assert inside.mean() < 0.25, name


@pytest.mark.parametrize("name,strategy,feasible", [
    ("push_plate", "fingertip_push", True),
    ("push_plate", "scoop_and_carry", False),
    ("pan_on_plate", "top_down_handle", True),
    ("pan_on_plate", "side_grasp_low", False),
    ("close_drawer", "fingertip_push", True),
    ("close_drawer", "low_palm_push", False),
])
def test_human_strategy_succeeds_for_the_hand_and_replays_as_expected(worlds, name, strategy, feasible):
    world = worlds[name]
    strat = world.task.strategy(strategy)
    for attempt in range(6):
        rng = np.random.default_rng([attempt, 7])
        state = world.task.sample_state(rng, "wide")
        path = human_path(world, state, strategy, rng)
        log = run_human(world, state, path, hand_contacts=strat.hand_contacts)
        if log.success:
            break
    assert log.success, "the simulated human should complete its own demo"
    result = replay_ee_path(world, state, np.asarray(log.timestamps), np.stack(log.ee_poses),
                            np.asarray(log.gripper_closed))
    assert result.success is feasible, result
    if not feasible:
        assert result.failure_reason in {"unreachable", "joint_limit", "velocity_limit", "collision", "task_failed"}


def test_hand_model_grasp_point_and_offset_are_consistent():
    pose = np.eye(4)
    pose[:3, 3] = [0.5, 0.0, 0.2]
    kp = hand_model.keypoints_world(pose, 0.05)
    ee = hand_model.ee_pose_from_hand(pose)
    assert kp.shape == (21, 3)
    np.testing.assert_allclose((kp[4] + kp[8]) / 2, ee[:3, 3], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(kp[4] - kp[8]), 0.05, atol=1e-9)
    np.testing.assert_allclose(hand_model.hand_pose_from_ee(ee), pose, atol=1e-12)
    batch = hand_model.keypoints_local(np.array([0.02, 0.06]))
    assert batch.shape == (2, 21, 3)
