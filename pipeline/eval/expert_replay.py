"""Zero-training calibration point: the expert's logged actions replayed through the rollout executor.

Per start r of a bench split: the scripted robot expert runs from `starts.initial_state(task, r, starts_seed)` with
the plan seed the bench's expert ceiling uses (`[starts_seed, r]`, `bench.expert_ceiling`); its 10 Hz log becomes
the actions a robot demo's training chunks hold (`logged_actions`: a_t = q_{t+1}, the logged TCP pose and gripper
command of the next frame, in the policy's action columns; the last frame holds), and those actions are executed
open loop by the closed-loop runtime (`pipeline.runtime.episode`: its one episode loop with a planner that hands out
chunks of n_action_steps actions, each interpolated over the frame's control steps through ArmController and MuJoCo,
the gripper command by `runtime.executor.gripper_commands`, the predicate checked after every chunk with the
settle, the time-out of RolloutConfig), exactly as a policy's actions are. No frame is rendered: the replay measures
execution alone (what a perfect policy of the training actions would get), not perception. The expert's own success
on the start is kept beside it (`expert_success`).

`constant_pose_actions` is the other known outcome: a "policy" that holds the start TCP pose with the gripper open
never succeeds (tests/test_eval_bench.py).

Command line: `bench/expert_replay.py` (`--tasks`, `--starts`, `--split dev|test`, `--json`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.eval.starts import initial_state
from pipeline.geometry.retarget import rot6d_from_matrix
from pipeline.learning.data import q_columns
from pipeline.runtime.config import RolloutConfig
from pipeline.runtime.episode import Episode, RolloutResult, run_episode
from pipeline.schema import EE_POS, EE_ROT6D, EE_ROTVEC, GRIPPER
from pipeline.sim.episodes import EpisodeLog, run_robot_expert
from pipeline.sim.robot_model import HOME_Q
from pipeline.sim.scene import SimWorld
from pipeline.sim.tasks import get_task

N_ACTION_STEPS = 8  # actions executed per chunk, as every bench policy (ChunkConfig.n_action_steps)


def pose_rows(poses: np.ndarray, closed: Sequence[float], columns: Sequence[str]) -> np.ndarray:
    """(T, len(columns)) rows of TCP poses (T, 4, 4) and gripper values, named by pose + gripper `columns`
    (position, rot6d or rotvec, gripper), as the unified trajectory holds them."""
    poses = np.asarray(poses, dtype=float)
    values = {}
    for k, c in enumerate(EE_POS):
        values[c] = poses[:, k, 3]
    for c, v in zip(EE_ROT6D, rot6d_from_matrix(poses[:, :3, :3]).T):
        values[c] = v
    for c, v in zip(EE_ROTVEC, Rotation.from_matrix(poses[:, :3, :3]).as_rotvec().T):
        values[c] = v
    values[GRIPPER] = np.asarray(closed, dtype=float)
    missing = [c for c in columns if c not in values]
    if missing:
        raise ValueError(f"pose rows cannot fill columns {missing}")
    return np.stack([values[c] for c in columns], axis=1)


def logged_actions(log: EpisodeLog, columns: Optional[Sequence[str]] = None) -> np.ndarray:
    """(T, D) actions of an expert log, as the robot demo's training chunks hold them: a_t = q_{t+1} (logged TCP
    pose and gripper command of the next frame), the last frame's own q for the last action."""
    columns = list(columns or q_columns("rot6d"))
    q = pose_rows(np.stack(log.ee_poses), [1.0 if c else 0.0 for c in log.gripper_closed], columns)
    return np.concatenate([q[1:], q[-1:]], axis=0)


def constant_pose_actions(task_name: str, state: dict, columns: Optional[Sequence[str]] = None) -> np.ndarray:
    """(1, D): the TCP pose the arm starts each rollout in, gripper open: a policy that never moves."""
    task = get_task(task_name)
    world = SimWorld(task)
    world.reset(HOME_Q, 0.08)  # the episode's own start (runtime.episode.Episode): home, the state, one control step
    task.apply_state(world, state)
    world.step_control(HOME_Q, False)
    return pose_rows(world.tcp_pose()[None], [0.0], list(columns or q_columns("rot6d")))


@dataclass
class _OpenLoopPolicy:
    """What `Episode` reads of a policy: its action columns and observation history length (1: nothing observed)."""

    action_columns: list
    n_obs_steps: int = 1


class _NoObserver:
    """An observer that renders nothing: the open-loop replay never asks for an observation."""

    rig = None

    def reset(self) -> None:
        pass


def run_open_loop(world: SimWorld, state: dict, actions: np.ndarray, *, columns: Optional[Sequence[str]] = None,
                  n_action_steps: int = N_ACTION_STEPS, cfg: RolloutConfig = RolloutConfig(),
                  rollout: int = 0) -> RolloutResult:
    """Execute a fixed action sequence (T, D) from `state` through the rollout executor, n_action_steps actions per
    chunk (a chunk past the end repeats the last action: the arm holds), until success or the time-out."""
    actions = np.asarray(actions, dtype=float)
    if actions.ndim != 2 or len(actions) == 0:
        raise ValueError(f"actions must be a non-empty (T, D) array, got shape {actions.shape}")
    n = int(n_action_steps)
    if n < 1:
        raise ValueError("n_action_steps must be >= 1")
    policy = _OpenLoopPolicy(list(columns or q_columns("rot6d")))
    if actions.shape[1] != len(policy.action_columns):
        raise ValueError(f"{actions.shape[1]} action values for {len(policy.action_columns)} columns")
    ep = Episode(policy, world, _NoObserver(), state, rollout=rollout, seed=rollout, cfg=cfg, record=False)

    def plan(episodes) -> list[np.ndarray]:  # chunk k: actions k*n .. k*n + n - 1, the last one held past the end
        return [actions[np.minimum(np.arange(e.replan * n, (e.replan + 1) * n), len(actions) - 1)] for e in episodes]

    return run_episode(ep, plan, observe_plan_frame=False)


def expert_replay(task_name: str, starts_seed: int, rollouts: int, *, cfg: RolloutConfig = RolloutConfig(),
                  columns: Optional[Sequence[str]] = None, n_action_steps: int = N_ACTION_STEPS,
                  first: int = 0) -> dict:
    """The replay calibration point on starts first..first+rollouts-1 of `starts_seed` (bench dev: BENCH_SEED):
    {"successes", "rollouts", "expert_successes", "outcomes": [RolloutResult.to_dict() + expert_success]}."""
    task = get_task(task_name)
    world = SimWorld(task)
    outcomes = []
    for r in range(int(first), int(first) + int(rollouts)):
        state = initial_state(task_name, r, starts_seed, task)
        log = run_robot_expert(world, state, np.random.default_rng([int(starts_seed), r]))
        res = run_open_loop(world, state, logged_actions(log, columns), columns=columns,
                            n_action_steps=n_action_steps, cfg=cfg, rollout=r)
        outcomes.append({**res.to_dict(), "expert_success": bool(log.success), "expert_frames": log.num_frames})
    return {"successes": int(sum(o["success"] for o in outcomes)), "rollouts": len(outcomes),
            "expert_successes": int(sum(o["expert_success"] for o in outcomes)), "outcomes": outcomes}
