"""The closed-loop runtime (pipeline/runtime): one episode loop for every caller, sitting below pipeline.eval."""

import ast
from pathlib import Path

import numpy as np
import pytest

from pipeline.eval.expert_replay import constant_pose_actions, run_open_loop
from pipeline.eval.starts import initial_state
from pipeline.learning.data import q_columns
from pipeline.runtime.config import RolloutConfig
from pipeline.runtime.episode import Episode, run_episodes
from pipeline.schema import EE_POS, GRIPPER
from pipeline.sim.scene import SimWorld
from pipeline.sim.tasks import get_task

ROOT = Path(__file__).resolve().parent.parent
TASK = "push_plate"
N = 8  # actions per chunk


class _FixedPolicy:
    """What an Episode reads of a policy: one observation (none is rendered), pose + gripper actions."""

    n_obs_steps = 1
    action_columns = q_columns("rot6d")


class _Blind:
    rig = None

    def reset(self) -> None:
        pass


def _drifting_actions(state: dict, dx: float, close_at: int, frames: int = 40) -> np.ndarray:
    """The start pose moved by dx metres along x per frame, the gripper closing from frame close_at on."""
    cols = q_columns("rot6d")
    actions = np.repeat(constant_pose_actions(TASK, state, cols), frames, axis=0)
    actions[:, cols.index(EE_POS[0])] += dx * np.arange(1, frames + 1)
    actions[close_at:, cols.index(GRIPPER)] = 1.0
    return actions


def test_episodes_in_lockstep_equal_each_alone_and_the_hooks_see_every_frame():
    """Two open-loop episodes with their own actions, driven together by run_episodes, give what each gives alone
    (expert_replay.run_open_loop); on_plan runs once per chunk, on_step once per executed frame (nothing observed)."""
    task, cfg = get_task(TASK), RolloutConfig(timeout_factor=0.25)
    states = [initial_state(TASK, r, 7) for r in range(2)]
    actions = {0: _drifting_actions(states[0], 0.002, 5), 1: _drifting_actions(states[1], -0.003, 12, frames=15)}
    alone = [run_open_loop(SimWorld(task), s, actions[r], n_action_steps=N, cfg=cfg, rollout=r)
             for r, s in enumerate(states)]
    plans, steps = {0: 0, 1: 0}, {0: [], 1: []}

    def plan(episodes):
        return [actions[e.rollout][np.minimum(np.arange(e.replan * N, (e.replan + 1) * N), len(actions[e.rollout]) - 1)]
                for e in episodes]

    def on_plan(ep, frames):
        assert frames is None
        plans[ep.rollout] += 1

    episodes = [Episode(_FixedPolicy(), SimWorld(task), _Blind(), s, rollout=r, seed=r, cfg=cfg, record=False)
                for r, s in enumerate(states)]
    together = run_episodes(episodes, plan, observe_plan_frame=False, on_plan=on_plan,
                            on_step=lambda ep, frames: steps[ep.rollout].append((ep.frame, frames)))
    assert [r.to_dict() for r in together] == [r.to_dict() for r in alone]
    assert alone[0].to_dict() != alone[1].to_dict()  # the two episodes did different things
    for r, res in enumerate(together):
        assert [f for f, _ in steps[r]] == list(range(1, res.frames + 1))
        assert all(frames is None for _, frames in steps[r])
        assert plans[r] == -(-res.frames // N)


def test_a_planner_must_plan_every_episode_it_is_given():
    task, cfg = get_task(TASK), RolloutConfig(timeout_factor=0.1)
    ep = Episode(_FixedPolicy(), SimWorld(task), _Blind(), initial_state(TASK, 0, 7), rollout=0, seed=0, cfg=cfg,
                 record=False)
    with pytest.raises(ValueError, match="0 plans for 1 episodes"):
        run_episodes([ep], lambda episodes: [], observe_plan_frame=False)


def _imports(path: Path) -> set[str]:
    """Every module a file imports, function bodies included."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
    return out


def test_the_runtime_sits_below_eval_and_is_the_only_episode_loop():
    """runtime imports no higher layer (eval, interop, serve, cli, Dagster wiring), and no module outside
    runtime/episode.py drives an episode's chunks itself."""
    higher = ("pipeline.eval", "pipeline.interop", "pipeline.serve", "pipeline.cli", "assets_defs", "dagster")
    for path in sorted((ROOT / "pipeline" / "runtime").glob("*.py")):
        bad = sorted(m for m in _imports(path) if m.startswith(higher))
        assert not bad, f"{path.name} imports {bad}"
    loop = ROOT / "pipeline" / "runtime" / "episode.py"
    for path in sorted((ROOT / "pipeline").rglob("*.py")):
        if path == loop:
            continue
        tree = ast.parse(path.read_text())
        driving = [n.lineno for n in ast.walk(tree) if isinstance(n, ast.Attribute) and n.attr in
                   ("chunk_over", "end_chunk", "needs_plan")]
        assert not driving, f"{path.relative_to(ROOT)} drives episode steps itself (lines {driving})"
