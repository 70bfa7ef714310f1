"""Success predicates of every implemented task, as the bench uses them: false at the bench's seeded
wide-distribution starts, true after the robot expert's episode."""

import numpy as np
import pytest

from pipeline.eval.starts import initial_state
from pipeline.eval.bench import BENCH_SEED
from pipeline.sim.episodes import run_robot_expert
from pipeline.sim.robot_model import HOME_Q
from pipeline.sim.scene import SimWorld
from pipeline.sim.tasks import get_task, implemented_tasks

TASKS = implemented_tasks()


@pytest.fixture(scope="module")
def worlds():
    return {name: SimWorld(get_task(name)) for name in TASKS}


@pytest.mark.parametrize("name", TASKS)
def test_predicate_false_at_bench_starts(worlds, name):
    world = worlds[name]
    for r in range(3):
        state = initial_state(name, r, BENCH_SEED, world.task)
        world.reset(HOME_Q, 0.08)
        world.task.apply_state(world, state)
        for _ in range(10):
            world.step_control(HOME_Q, False)
        assert not world.task.success(world, state), f"{name} rollout {r} starts solved"


@pytest.mark.parametrize("name", TASKS)
def test_predicate_true_after_expert(worlds, name):
    world = worlds[name]
    rng = np.random.default_rng([11, TASKS.index(name)])
    state = world.task.sample_state(rng, "narrow")
    log = run_robot_expert(world, state, np.random.default_rng(0))
    assert log.success and world.task.success(world, state)


def test_initial_states_are_seeded_and_method_independent():
    a = initial_state("push_plate", 3, BENCH_SEED)
    b = initial_state("push_plate", 3, BENCH_SEED)
    c = initial_state("push_plate", 4, BENCH_SEED)
    assert repr(a) == repr(b) and repr(a) != repr(c)
