"""The closed-loop episode: one per-episode state machine (`Episode`) and the one loop that drives episodes
(`run_episodes`); every closed-loop caller runs through them.

Per re-plan: the observer renders the frame and builds the observation exactly as the training table was built
(`observer.PolicyObserver`; the frame before each re-plan is observed too, for the n_obs_steps = 2 history), the
planning hook gives the chunk's actions, and the episode executes them one frame at a time (`executor.ChunkExecutor`:
interpolation over the frame's 50 Hz control steps, ArmController, MuJoCo). After each chunk the task's predicate
decides success (with a settle, then confirmed). Only the frames the policy observes are rendered.

`run_episodes(episodes, plan, ...)` advances any number of episodes in lockstep, each with its own SimWorld and
perception state; at each frame every episode whose chunk is over is observed and all of them are planned by one
call of `plan`. Its hooks serve every caller:
- `plan(episodes) -> actions per episode`: the policy one episode at a time (`policy_planner`, `run_rollout`), one
  batched call for all (`run_rollouts_batched`, whose `planner` argument lets DemoDiffusion's SDEdit replace it,
  pipeline.eval.sdedit), the policy server (pipeline.serve.client) or fixed actions (pipeline.eval.expert_replay);
- `observe_plan_frame=False`: the loop does not observe the re-plan frame itself (the server's client sends that
  frame with its plan request; an open-loop replay observes nothing);
- `on_plan(episode, frames)` after each plan and `on_step(episode, frames or None)` after each executed frame (the
  Rerun rollout view records the rollout frame by frame, pipeline.interop.rerun_view).
Each episode keeps its own seeded noise stream (`sampling.noise_seed`) and the batched sampler is batch-invariant,
so one episode gives the same outcome alone or in a batch, bit for bit (tests/test_batched_rollouts.py).

Failure modes (first that applies, for failed rollouts; `FAILURE_MODES`): collision (a robot link into the
table by more than 2 mm), joint_limit (more than 5% of control steps could not reach the IK target with a
joint at its limit); then, for a graspable object lifted by more than 3 cm that ends back within 1 cm of its
start height (v4 called all three `dropped_object`), what happened, from the last time a two-finger grasp of it
ended (`GraspWatch`, checked after every frame): dropped_in_transport (the grasp ended with the object still
more than 1 cm above its start height: it fell, whether the fingers slipped or the policy opened them),
released_off_target (the grasp ended with the object back at the table: set down, beside the target or back
where it was), lifted_without_grasp (no lifted grasp ended: knocked or tipped up, or held by one finger only);
timeout (none of these: the predicate never held).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Callable, Optional, Sequence

import numpy as np
import torch

from pipeline.runtime.config import RolloutConfig
from pipeline.runtime.executor import ChunkExecutor
from pipeline.runtime.observer import PolicyObserver, make_renderer, make_segmenter_for
from pipeline.runtime.sampling import noise_seed, plan_actions, sample_actions_batched
from pipeline.sim.episodes import FRAME_RATE
from pipeline.sim.render import CameraRenderer
from pipeline.sim.robot_model import HOME_Q
from pipeline.sim.scene import SimWorld
from pipeline.sim.tasks import get_task

FAILURE_MODES = ("collision", "joint_limit", "dropped_in_transport", "released_off_target", "lifted_without_grasp",
                 "timeout")
DROP_MODES = ("dropped_in_transport", "released_off_target", "lifted_without_grasp")  # v4: "dropped_object"


@dataclass
class RolloutResult:
    rollout: int
    success: bool
    failure_mode: Optional[str]
    frames: int
    seconds_simulated: float
    collision: bool
    joint_limit_steps: int
    max_lift_m: float
    # The last time a lifted two-finger grasp ended (`GraspWatch`), for a failure in DROP_MODES: its frame, the
    # object's height above its start then, and whether the gripper was commanded closed (slipped) or open (let go).
    grasp_lost_frame: Optional[int] = None
    grasp_lost_lift_m: Optional[float] = None
    grasp_lost_closed: Optional[bool] = None
    video_frames: list = field(default_factory=list, repr=False)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("video_frames")
        return d


class GraspWatch:
    """Which graspable objects both fingers touch, checked after every frame, and the last time a grasp of each
    ended with the object lifted by more than lift_m during that grasp (what `Episode` names a drop by)."""

    def __init__(self, world: SimWorld, objects: Sequence[str], start_z: dict, lift_m: float) -> None:
        m = world.model
        body_of = {n: m.body(n).id for n in ("panda_leftfinger", "panda_rightfinger")}
        self.fingers = [frozenset(g for g in range(m.ngeom) if m.geom_bodyid[g] == b) for b in body_of.values()]
        self.object_geoms = {}
        for o in objects:
            root = m.body_rootid[m.body(o).id]
            self.object_geoms[o] = frozenset(g for g in range(m.ngeom) if m.body_rootid[m.geom_bodyid[g]] == root)
        self.start_z, self.lift_m = start_z, float(lift_m)
        self.held = {o: False for o in objects}
        self.peak = {o: 0.0 for o in objects}  # the object's highest lift during its current grasp
        self.lost: dict[str, tuple[int, float, bool]] = {}  # object -> (frame, lift, commanded closed)

    def touching(self, world: SimWorld) -> dict[str, bool]:
        """object -> both fingers in contact with it now."""
        d = world.data
        hits = {o: [False, False] for o in self.object_geoms}
        for i in range(d.ncon):
            pair = (int(d.contact[i].geom1), int(d.contact[i].geom2))
            for o, geoms in self.object_geoms.items():
                for a, b in (pair, pair[::-1]):
                    if a in geoms:
                        for k, finger in enumerate(self.fingers):
                            hits[o][k] = hits[o][k] or b in finger
        return {o: all(h) for o, h in hits.items()}

    def update(self, world: SimWorld, frame: int, closed: bool) -> None:
        now = self.touching(world)
        for o, held in now.items():
            lift = float(world.body_pose(o)[2, 3] - self.start_z[o])
            if held:
                self.peak[o] = max(self.peak[o], lift) if self.held[o] else lift
            elif self.held[o] and self.peak[o] > self.lift_m:
                self.lost[o] = (int(frame), lift, bool(closed))
            self.held[o] = held


def drop_mode(grasp_lost: Optional[tuple[int, float, bool]], set_down_m: float) -> str:
    """The failure mode of a lifted object that came back down, from the last lifted grasp of it that ended
    ((frame, lift then, commanded closed) or None): see the module docstring."""
    if grasp_lost is None:
        return "lifted_without_grasp"
    return "dropped_in_transport" if grasp_lost[1] > set_down_m else "released_off_target"


class Episode:
    """One episode's state, advanced one action (frame) at a time by `run_episodes`.

    Order of work per re-plan: observe, plan, then per action interpolate + control + physics (`ChunkExecutor`); the
    frame before the next re-plan is observed; after the chunk the predicate is checked (then settle and confirm).
    observer: renders frames (`render()`) and builds observations (`from_frames(frames, gripper_closed)` ->
    (observation, camera-0 RGB)); `rig` (optional) lifts track actions. policy: what the episode reads of it,
    `n_obs_steps` and `action_columns`.
    """

    def __init__(self, policy, world: SimWorld, observer, state: dict, *, rollout: int, seed: int,
                 cfg: RolloutConfig, record: bool) -> None:
        self.policy, self.world, self.observer, self.state, self.cfg = policy, world, observer, state, cfg
        self.rollout, self.seed, self.record = int(rollout), int(seed), bool(record)
        task = self.task = world.task
        observer.reset()
        world.reset(HOME_Q, 0.08)
        task.apply_state(world, state)
        world.step_control(HOME_Q, False)
        self.executor = ChunkExecutor(world, cfg, policy.action_columns, getattr(observer, "rig", None))
        self.start_z = {o: world.body_pose(o)[2, 3] for o in task.graspable_objects}
        self.max_lift = 0.0
        self.lift = {o: 0.0 for o in self.start_z}  # per object, the highest lift so far
        self.grasps = GraspWatch(world, tuple(self.start_z), self.start_z, cfg.lift_m) if self.start_z else None
        self.max_frames = int(round(cfg.timeout_factor * task.episode_seconds * FRAME_RATE))
        self.n_obs = policy.n_obs_steps
        self.history: list[np.ndarray] = []
        self.video: list[np.ndarray] = []
        self.frame, self.replan = 0, 0
        self.success = False
        self.queue: Optional[np.ndarray] = None  # actions of the current chunk
        self.targets: list[tuple[np.ndarray, bool]] = []  # their (TCP target, closed), ChunkExecutor.targets
        self.a_idx = 0
        self.done = self.frame >= self.max_frames
        self._result: Optional[RolloutResult] = None
        if self.done:
            self._finish()

    @property
    def target(self) -> np.ndarray:
        """The TCP target commanded now."""
        return self.executor.target

    @property
    def gripper_closed(self) -> bool:
        """The gripper command now."""
        return self.executor.gripper_closed

    @property
    def collision(self) -> bool:
        return self.executor.collision

    @property
    def needs_plan(self) -> bool:
        return not self.done and self.queue is None

    def observe(self) -> dict[str, np.ndarray]:
        """Render the frame, add its observation to the history; the rendered frames (camera -> RGB)."""
        frames = self.observer.render()
        self.add_observation(frames)
        return frames

    def add_observation(self, frames: dict[str, np.ndarray]) -> None:
        obs, img = self.observer.from_frames(frames, self.gripper_closed)
        self.history.append(obs)
        self.history = self.history[-self.n_obs:]
        if self.record and img is not None:
            self.video.append(img)

    def observation_history(self) -> np.ndarray:
        return np.stack(self.history)

    def next_noise_seed(self) -> int:
        return noise_seed(self.seed, self.replan)

    def set_plan(self, actions: np.ndarray) -> None:
        self.queue, self.a_idx = actions, 0
        self.targets = self.executor.targets(actions)
        self.replan += 1

    def step(self) -> bool:
        """Execute the next action of the chunk; True if the frame after it must be observed."""
        new_target, closed = self.targets[self.a_idx]
        world = self.world
        self.executor.execute(new_target, closed)
        self.frame += 1
        for o, z0 in self.start_z.items():
            self.lift[o] = max(self.lift[o], world.body_pose(o)[2, 3] - z0)
            self.max_lift = max(self.max_lift, world.body_pose(o)[2, 3] - z0)
        if self.grasps is not None:
            self.grasps.update(world, self.frame, closed)
        observe = self.n_obs > 1 and self.a_idx == len(self.queue) - 2
        self.a_idx += 1
        return observe

    @property
    def chunk_over(self) -> bool:
        return self.queue is not None and (self.a_idx >= len(self.queue) or self.frame >= self.max_frames)

    def end_chunk(self) -> None:
        """After the chunk: success check (settle with the last target held, then confirm)."""
        task, world = self.task, self.world
        self.queue = None
        if task.success(world, self.state):
            self.executor.hold(task.settle_seconds)
            self.success = bool(task.success(world, self.state))
            if self.success:
                self._finish()
                return
        if self.frame >= self.max_frames:
            self._finish()

    def _finish(self) -> None:
        task, world, cfg = self.task, self.world, self.cfg
        self.done = True
        success = self.success or bool(task.success(world, self.state))
        dropped = None  # the object that came back down (v4's test: any object lifted > lift_m, the highest ends low)
        if self.start_z:
            final = {o: world.body_pose(o)[2, 3] - z0 for o, z0 in self.start_z.items()}
            if self.max_lift > cfg.lift_m and max(final.values()) < 0.01:
                dropped = max((o for o in final if self.lift[o] > cfg.lift_m), key=lambda o: self.lift[o])
        s = self.executor.stats
        mode, lost = None, None
        if not success:
            if self.collision:
                mode = "collision"
            elif s.joint_limit_steps > cfg.joint_limit_fraction * max(s.steps, 1):
                mode = "joint_limit"
            elif dropped is not None:
                lost = self.grasps.lost.get(dropped)
                mode = drop_mode(lost, cfg.set_down_m)
            else:
                mode = "timeout"
        self._result = RolloutResult(rollout=self.rollout, success=success, failure_mode=mode, frames=self.frame,
                                     seconds_simulated=self.frame / FRAME_RATE, collision=bool(self.collision),
                                     joint_limit_steps=int(s.joint_limit_steps), max_lift_m=float(self.max_lift),
                                     grasp_lost_frame=None if lost is None else lost[0],
                                     grasp_lost_lift_m=None if lost is None else float(lost[1]),
                                     grasp_lost_closed=None if lost is None else lost[2],
                                     video_frames=self.video)

    def result(self) -> RolloutResult:
        assert self._result is not None, "episode not finished"
        return self._result


Planner = Callable[[list[Episode]], Sequence[np.ndarray]]  # episodes that re-plan now -> their actions, in order
PlanHook = Callable[[Episode, Optional[dict]], None]


def run_episodes(episodes: Sequence[Episode], plan: Planner, *, observe_plan_frame: bool = True,
                 on_plan: Optional[PlanHook] = None, on_step: Optional[PlanHook] = None) -> list[RolloutResult]:
    """The closed-loop episode loop: every episode to its end, in lockstep; their results in order.

    At each frame, every unfinished episode whose chunk is over re-plans: its frame is observed (unless
    observe_plan_frame is False: then `plan` observes what it needs) and `plan(those episodes)` gives each one's
    actions (`Episode.set_plan`); `on_plan(episode, frames)` follows with the frames observed (None when not). Then
    every unfinished episode executes its next action (`Episode.step`); the frame after it is observed when the
    policy's history needs it, and `on_step(episode, frames or None)` follows. An episode whose chunk is over is
    checked (`Episode.end_chunk`); finished episodes drop out."""
    active = [ep for ep in episodes if not ep.done]
    while active:
        planning = [ep for ep in active if ep.needs_plan]
        if planning:
            frames = [ep.observe() if observe_plan_frame else None for ep in planning]
            actions = plan(planning)
            if len(actions) != len(planning):
                raise ValueError(f"the planner gave {len(actions)} plans for {len(planning)} episodes")
            for ep, a, f in zip(planning, actions, frames):
                ep.set_plan(a)
                if on_plan is not None:
                    on_plan(ep, f)
        for ep in active:
            if not ep.chunk_over:
                frames = ep.observe() if ep.step() else None
                if on_step is not None:
                    on_step(ep, frames)
            if ep.chunk_over:
                ep.end_chunk()
        active = [ep for ep in active if not ep.done]
    return [ep.result() for ep in episodes]


def run_episode(episode: Episode, plan: Planner, **hooks) -> RolloutResult:
    """`run_episodes` for one episode."""
    return run_episodes([episode], plan, **hooks)[0]


def policy_planner(policy) -> Planner:
    """Plans each episode by its own policy call (`sampling.plan_actions`, noise seed `Episode.next_noise_seed`)."""
    def plan(episodes: list[Episode]) -> list[np.ndarray]:
        return [plan_actions(policy, ep.observation_history(), ep.next_noise_seed()) for ep in episodes]

    return plan


def run_rollout(policy, world: SimWorld, renderer: CameraRenderer, rig, state: dict, *, rollout: int = 0,
                seed: Optional[int] = None, state_kind: str = "lowdim", cfg: RolloutConfig = RolloutConfig(),
                record: bool = False, observer: Optional[PolicyObserver] = None) -> RolloutResult:
    """One closed-loop episode of `policy` from `state`. Deterministic given (policy, state, seed).

    seed: the noise seed of the rollout (default: `rollout`, as `run_rollouts_batched` and the bench
    seed rollout r)."""
    seed = rollout if seed is None else seed
    observer = observer or PolicyObserver(policy, world, renderer, rig, cfg, state_kind)
    ep = Episode(policy, world, observer, state, rollout=rollout, seed=seed, cfg=cfg, record=record)
    return run_episode(ep, policy_planner(policy))


def run_rollouts_batched(policy, task, rig, states: Sequence[dict], *, rollouts: Optional[Sequence[int]] = None,
                         seeds: Optional[Sequence[int]] = None, state_kind: str = "lowdim",
                         cfg: RolloutConfig = RolloutConfig(), record: Callable[[int], bool] = lambda r: False,
                         renderer: Optional[CameraRenderer] = None, planner: Optional[Callable] = None
                         ) -> list[RolloutResult]:
    """All episodes in lockstep in this process: results equal `run_rollout` per episode.

    task: a Task or task name. states[i] starts episode i, labelled rollouts[i] (default i) and
    seeded seeds[i] (default rollouts[i], as the bench seeds rollout r with r). Every episode has
    its own SimWorld and perception state; all share one renderer context and one segmenter.
    At each frame, every episode whose action queue is empty is observed and planned in one
    batched policy call (`sampling.sample_actions_batched`); finished episodes drop out.
    planner(episodes, histories, generators) -> (B, n_action_steps, D) replaces that call
    (DemoDiffusion's SDEdit form passes its own, pipeline.eval.sdedit).
    """
    task = get_task(task) if isinstance(task, str) else task
    rollouts = list(range(len(states))) if rollouts is None else [int(r) for r in rollouts]
    seeds = list(rollouts) if seeds is None else [int(s) for s in seeds]
    if not (len(states) == len(rollouts) == len(seeds)):
        raise ValueError("states, rollouts and seeds must have the same length")
    if not states:
        return []
    worlds = [SimWorld(task) for _ in states]
    own = renderer is None
    renderer = renderer or make_renderer(worlds[0], cfg)
    segmenter = make_segmenter_for(task.name, cfg)

    def plan(planning: list[Episode]) -> np.ndarray:
        gens = [torch.Generator().manual_seed(ep.next_noise_seed()) for ep in planning]
        histories = np.stack([ep.observation_history() for ep in planning])
        return (sample_actions_batched(policy, histories, gens) if planner is None
                else planner(planning, histories, gens))

    try:
        episodes = []
        for world, state, r, s in zip(worlds, states, rollouts, seeds):
            observer = PolicyObserver(policy, world, renderer, rig, cfg, state_kind, segmenter=segmenter)
            episodes.append(Episode(policy, world, observer, state, rollout=r, seed=s, cfg=cfg, record=record(r)))
        return run_episodes(episodes, plan)
    finally:
        if own:
            renderer.close()
