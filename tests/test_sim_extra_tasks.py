"""Mug On Rack and Bottle Upright: scene, human strategies and their replay, distributions, success (their expert
check is the shared one in test_sim_world.py)."""

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.sim.episodes import human_path, run_human
from pipeline.sim.replay import replay_ee_path
from pipeline.sim.scene import SimWorld
from pipeline.sim.tasks import get_task, implemented_tasks
from pipeline.sim.tasks import bottle_upright, mug_on_rack
from pipeline.sim.tasks.base import set_free_body, yaw_quat

TASKS = ["mug_on_rack", "bottle_upright"]


@pytest.fixture(scope="module")
def worlds():
    return {name: SimWorld(get_task(name)) for name in TASKS}


@pytest.mark.parametrize("name", TASKS)
def test_scene_compiles_with_task_objects(worlds, name):
    assert name in implemented_tasks()
    world = worlds[name]
    for obj in world.task.objects:
        assert world.model.body(obj).id > 0
    for obj in world.task.graspable_objects:
        assert obj in world.grip_eq
    world.reset()
    world.task.apply_state(world, world.task.sample_state(np.random.default_rng(0), "wide"))
    for _ in range(20):
        world.step_control(None, None)
    assert np.isfinite(world.data.qpos).all()
    assert not world.task.success(world, {}), "the initial state must not already be a success"


@pytest.mark.parametrize("name,strategy,feasible", [
    ("mug_on_rack", "pinch_body", True),
    ("mug_on_rack", "handle_pinch_low", False),
    ("bottle_upright", "pinch_and_turn", True),
    ("bottle_upright", "palm_cradle", False),
])
def test_human_strategy_succeeds_for_the_hand_and_replays_as_expected(worlds, name, strategy, feasible):
    world = worlds[name]
    strat = world.task.strategy(strategy)
    assert strat.intended_feasible is feasible
    rng = np.random.default_rng([0, 7])
    state = world.task.sample_state(rng, "wide")
    log = run_human(world, state, human_path(world, state, strategy, rng), hand_contacts=strat.hand_contacts)
    assert log.success, "the simulated human should complete its own demo"
    result = replay_ee_path(world, state, np.asarray(log.timestamps), np.stack(log.ee_poses),
                            np.asarray(log.gripper_closed))
    assert result.success is feasible, result
    if not feasible:
        assert result.failure_reason in {"unreachable", "joint_limit", "velocity_limit", "collision", "task_failed"}


@pytest.mark.parametrize("name", TASKS)
def test_narrow_distribution_does_not_cover_the_wide_one(name):
    task = get_task(name)
    rng = np.random.default_rng(0)

    def flat(state):
        return np.concatenate([np.atleast_1d(np.asarray(v, dtype=float)) for v in state.values()])

    narrow = np.stack([flat(task.sample_state(rng, "narrow")) for _ in range(200)])
    wide = np.stack([flat(task.sample_state(rng, "wide")) for _ in range(200)])
    inside = np.all((wide >= narrow.min(0)) & (wide <= narrow.max(0)), axis=1)
    assert inside.mean() < 0.1


def _settle(world, steps: int = 25) -> None:
    for _ in range(steps):
        world.step_control(None, None)


def test_mug_success_needs_the_peg_through_the_handle(worlds):
    world = worlds["mug_on_rack"]
    task = world.task
    yaw = 0.7
    state = {"mug_xy": [0.5, -0.1], "mug_yaw": yaw}
    threaded = mug_on_rack._place_xy(state)
    across = np.array([-np.sin(yaw), np.cos(yaw)])
    cases = [
        (threaded, yaw, True),  # peg in the middle of the opening
        (threaded + 0.04 * across, yaw, False),  # beside the peg: the handle misses it
        (threaded, yaw + np.pi / 2, False),  # turned 90 deg: the peg lies beside the handle
    ]
    for xy, mug_yaw, expected in cases:
        world.reset()
        set_free_body(world, "mug", [*xy, mug_on_rack.MUG_HALF + 1e-4], yaw_quat(mug_yaw))
        mujoco.mj_forward(world.model, world.data)
        assert task.peg_in_handle(world) is expected
        if expected:
            _settle(world)
            assert task.success(world, state)
    # Threaded but lifted off the table (still held): not a success.
    world.reset()
    set_free_body(world, "mug", [*threaded, mug_on_rack.MUG_HALF + 0.05], yaw_quat(yaw))
    mujoco.mj_forward(world.model, world.data)
    assert task.peg_in_handle(world) and not task.success(world, state)


def test_bottle_success_means_standing_on_its_base(worlds):
    world = worlds["bottle_upright"]
    task = world.task
    state = {"bottle_xy": [0.5, 0.0], "neck_yaw": 1.5}
    world.reset()
    set_free_body(world, "bottle", [0.5, 0.0, bottle_upright.BODY_HALF + 1e-4])
    mujoco.mj_forward(world.model, world.data)
    _settle(world)
    assert task.success(world, state)
    # Lying (the sampled state) and upside down (standing on its cap) are failures.
    world.reset()
    task.apply_state(world, state)
    _settle(world)
    assert not task.success(world, state)
    world.reset()
    x, y, z, w = Rotation.from_rotvec([np.pi, 0.0, 0.0]).as_quat()
    cap_height = bottle_upright.BODY_HALF + 2 * bottle_upright.NECK_HALF + 2 * bottle_upright.CAP_HALF
    set_free_body(world, "bottle", [0.5, 0.0, cap_height + 1e-4], [w, x, y, z])
    mujoco.mj_forward(world.model, world.data)
    assert not task.success(world, state)
