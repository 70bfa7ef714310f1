"""Closed-loop rollouts of a trained policy in the simulator.

Per re-planning step: render both cameras, segment and triangulate with `pipeline.perception`, and
build the observation exactly as the training table was built (`pipeline.eval.observe.Perceiver`;
the frame before each re-planning step is observed too, for the n_obs_steps = 2 history), sample an action chunk with DDIM, execute its first
n_action_steps actions. Each action (a q_t target at the 10 Hz frame rate; Point Policy's gripper points
are Kabsch-fit and Motion Tracks' pixel tracks triangulated with the calibrated rig first, `action_to_pose`)
is interpolated over the frame's 50 Hz control steps; every control step goes through `ArmController` (Pinocchio IK with
joint position and velocity limits) and MuJoCo physics. The task's predicate decides success.
Only the frames the policy observes are rendered and segmented.

Failure modes (first that applies, for failed rollouts; `FAILURE_MODES`): collision (a robot link into the
table by more than 2 mm), joint_limit (more than 5% of control steps could not reach the IK target with a
joint at its limit); then, for a graspable object lifted by more than 3 cm that ends back within 1 cm of its
start height (v4 called all three `dropped_object`), what happened, from the last time a two-finger grasp of it
ended (`_GraspWatch`, checked after every frame): dropped_in_transport (the grasp ended with the object still
more than 1 cm above its start height: it fell, whether the fingers slipped or the policy opened them),
released_off_target (the grasp ended with the object back at the table: set down, beside the target or back
where it was), lifted_without_grasp (no lifted grasp ended: knocked or tipped up, or held by one finger only);
timeout (none of these: the predicate never held).

Gripper command: an action's gripper value becomes the binary command by `gripper_commands`, with hysteresis
when RolloutConfig.gripper_close_above > gripper_open_below (v5: 0.6 / 0.4, `V5_GRIPPER_HYSTERESIS`); the
default 0.5 / 0.5 is v4's stateless `value > 0.5`.

Two drivers share one per-episode state machine (`_Episode`), so they execute the same code:
`run_rollout` (one episode, `policy.predict_action` per re-plan) and `run_rollouts_batched` (all
episodes of a job in lockstep, each with its own SimWorld and perception state, one renderer
context, and one policy call per re-plan for every episode that needs one, through
`sample_actions_batched`). Each episode keeps its own seeded noise stream; the batched sampler's
arithmetic is batch-invariant, so both drivers give the same outcomes bit for bit (tested, at real
U-Net dims and at more than one torch thread).

Both drivers seed rollout r with r unless told otherwise (the bench's convention; `noise_seed`).
Every policy call here runs at one intra-op torch thread (`one_torch_thread`): a multi-threaded
GEMM of a batch-1 product splits its reduction across threads, so a B = 1 chunk at 2 threads differs
from the same chunk at 1 thread (~2e-6, enough to change an outcome), while a batched product is
split by sample. Other callers of the policy (the policy server, `xdiff view --rollout`) get the
same actions through `plan_actions`.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from typing import Callable, Iterator, Optional, Sequence

import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F
from scipy.spatial.transform import Rotation, Slerp
from torch.overrides import TorchFunctionMode

from pipeline.sim.control import ArmController
from pipeline.sim.episodes import FRAME_RATE, STEPS_PER_FRAME
from pipeline.sim.render import CameraRenderer
from pipeline.sim.robot_model import HOME_Q
from pipeline.sim.scene import SimWorld
from pipeline.sim.tasks import TASK_NAMES
from pipeline.eval.observe import (Perceiver, keypoint_state_writable, q_to_pose, quat_wxyz, rig_at_resolution,
                                   robot_q)
from pipeline.errors import DataError
from pipeline.geometry.retarget import matrix_from_rot6d, rot6d_from_matrix
from pipeline.learning.points import (action_kind, pose_from_keypoint_action, pose_from_track_action,
                                     poses_from_track_plan)
from pipeline.learning.policy import EXECUTION_KEY, STORED_IMAGE_SIZE_KEY
from pipeline.schema import EE_POS, EE_ROT6D, EE_ROTVEC, GRIPPER, GRIPPER_WIDTH, Q_COLUMNS

FAILURE_MODES = ("collision", "joint_limit", "dropped_in_transport", "released_off_target", "lifted_without_grasp",
                 "timeout")
DROP_MODES = ("dropped_in_transport", "released_off_target", "lifted_without_grasp")  # v4: "dropped_object"

# Bench v5's gripper command (docs/evaluation.md, "Gripper command"): close above 0.6, open at 0.4 or below.
V5_GRIPPER_HYSTERESIS = {"gripper_close_above": 0.6, "gripper_open_below": 0.4}
# The executor options a policy artifact may record (policy.record_execution; rollout_config_for reads them back).
EXECUTION_OPTIONS = ("gripper_close_above", "gripper_open_below")


# Bump when what an image-state policy is shown or how its actions are executed changes (bench result keys of the
# image-state method include it). 2: masked images drawn at the stored size, then resized, as in training.
IMAGE_ROLLOUT_REVISION = 2


@dataclass
class RolloutConfig:
    timeout_factor: float = 1.4  # rollout length = factor x task.episode_seconds
    collision_depth_m: float = 0.002
    joint_limit_fraction: float = 0.05
    lift_m: float = 0.03
    image_size: int = 48  # masked-image side (pixels), as in the training table
    # The side the per-demo perception stage stores masked images at (PerceptionConfig.stored_image_size, whose
    # default this is): the observer draws at this size and resizes to image_size, as the training fan-in does.
    stored_image_size: int = 96
    # Renderers made by `make_renderer` (batched rollouts): image scale against the cameras' own
    # 640x480, and MSAA samples (None: the model's, pipeline.sim.scene.RENDER_SAMPLES, as the demo videos were rendered).
    render_scale: float = 1.0
    render_samples: Optional[int] = None
    # The segmenter's chroma restoration (undoes MP4 4:2:0 colour bleed in the demo videos);
    # rendered rollout frames are not compressed. Used by `make_segmenter_for`.
    restore_chroma: bool = True
    # Motion Tracks: the triangulated gripper points of a plan's track actions smoothed over this many actions
    # (order-1 Savitzky-Golay) before the Kabsch fit (points.poses_from_track_plan); 1: each action lifted alone.
    # Chosen on the dev starts (docs/learning.md, "Why it failed, and the two fixes"); other actions ignore it.
    track_smooth_window: int = 5
    # The gripper command from an action's gripper value (`gripper_commands`): an open gripper closes when the value
    # is above gripper_close_above, a closed one opens when it is at or below gripper_open_below, and in between the
    # command keeps its state. Equal thresholds (the default, 0.5 / 0.5) are the stateless `value > 0.5` every v4
    # result was rolled out with; v5 uses V5_GRIPPER_HYSTERESIS (0.6 / 0.4).
    gripper_close_above: float = 0.5
    gripper_open_below: float = 0.5
    # A grasp that ends with the object at most this far above its start height set it down (released_off_target);
    # higher, it fell (dropped_in_transport). The same 1 cm as the "ends back near its start height" rule.
    set_down_m: float = 0.01

    def __post_init__(self) -> None:
        if not self.gripper_open_below <= self.gripper_close_above:
            raise ValueError(f"gripper_open_below {self.gripper_open_below} must be <= gripper_close_above "
                             f"{self.gripper_close_above}")


def gripper_commands(values: Sequence[float], was_closed: bool, close_above: float = 0.5,
                     open_below: float = 0.5) -> list[bool]:
    """The binary gripper command per action from its gripper values, starting from the command `was_closed`:
    open -> closed when a value is > close_above, closed -> open when a value is <= open_below, else unchanged.
    With close_above == open_below == t this is `value > t` for every action, whatever the state."""
    if not open_below <= close_above:
        raise ValueError(f"open_below {open_below} must be <= close_above {close_above}")
    out, closed = [], bool(was_closed)
    for v in np.asarray(values, dtype=float).reshape(-1):
        closed = bool(v > open_below) if closed else bool(v > close_above)
        out.append(closed)
    return out


def gripper_values(actions: np.ndarray, columns: Sequence[str]) -> np.ndarray:
    """The gripper value of every action of a plan (the GRIPPER column; q_t's 7th entry for column-less actions)."""
    actions = np.asarray(actions, dtype=float)
    return actions[:, list(columns).index(GRIPPER) if columns else 6]


def rollout_config_for(policy, state_kind: str, **fields) -> RolloutConfig:
    """A RolloutConfig that shows `policy` its observations as in training: an image policy's masked-image side
    from its obs_shape, and the stored side from its artifact (the default for artifacts saved without one); and
    that executes its actions as the bench did: the executor options its artifact records (`policy.EXECUTION_KEY`,
    bench v5's gripper hysteresis; none recorded: the v4 defaults)."""
    recorded = {**((getattr(policy, "artifact_config", None) or {}).get(EXECUTION_KEY) or {}),
                **((getattr(policy, "artifact_extra", None) or {}).get(EXECUTION_KEY) or {})}
    unknown = sorted(set(recorded) - set(EXECUTION_OPTIONS))
    if unknown:
        raise DataError(f"unknown executor option(s) {unknown} (known: {list(EXECUTION_OPTIONS)})",
                        field=f"{EXECUTION_KEY}.{unknown[0]}")
    for key, value in recorded.items():
        fields.setdefault(key, float(value))
    if state_kind == "image":
        fields.setdefault("image_size", int(policy.obs_shape[-1]))
        stored = (getattr(policy, "artifact_config", None) or {}).get(STORED_IMAGE_SIZE_KEY)
        if stored is not None:
            fields.setdefault("stored_image_size", int(stored))
    return RolloutConfig(**fields)


def make_renderer(world: SimWorld, cfg: RolloutConfig) -> CameraRenderer:
    cam = world.cameras[0]
    w, h = int(round(cam.width * cfg.render_scale)), int(round(cam.height * cfg.render_scale))
    return CameraRenderer(world, w, h, samples=cfg.render_samples)


def make_segmenter_for(task_name: str, cfg: RolloutConfig):
    from pipeline.perception import ColorSegmenterConfig, make_segmenter

    return make_segmenter(task_name) if cfg.restore_chroma else \
        make_segmenter(task_name, config=ColorSegmenterConfig(chroma_radius=0))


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
    # The last time a lifted two-finger grasp ended (`_GraspWatch`), for a failure in DROP_MODES: its frame, the
    # object's height above its start then, and whether the gripper was commanded closed (slipped) or open (let go).
    grasp_lost_frame: Optional[int] = None
    grasp_lost_lift_m: Optional[float] = None
    grasp_lost_closed: Optional[bool] = None
    video_frames: list = field(default_factory=list, repr=False)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("video_frames")
        return d


def initial_state(task_name: str, rollout: int, bench_seed: int, task=None, distribution: str = "wide") -> dict:
    """The seeded start of rollout `rollout` (wide: the evaluation distribution): identical for every method."""
    from pipeline.sim.tasks import get_task

    task = task or get_task(task_name)
    rng = np.random.default_rng([int(bench_seed), TASK_NAMES.index(task_name), int(rollout)])
    return task.sample_state(rng, distribution)


def noise_seed(seed: int, replan: int) -> int:
    """The policy's sampling seed at re-plan `replan` of the rollout seeded `seed`."""
    return int(seed) * 100003 + int(replan)


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """Run the block at one intra-op torch thread (restored after): policy sampling is then the
    same computation whatever torch.get_num_threads() is (see the module docstring)."""
    n = torch.get_num_threads()
    if n == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def plan_actions(policy, history: np.ndarray, seed: int) -> np.ndarray:
    """The n_action_steps actions for one observation history, sampled with noise seed `seed`:
    `policy.predict_action` at one torch thread, so equal bit for bit to row i of
    `sample_actions_batched` (the bench's path) at any torch thread count."""
    with one_torch_thread():
        return policy.predict_action(history, seed=seed)


class PolicyObserver:
    """Builds the policy's observation from rendered frames (lowdim, keypoints or image state).

    The renderer may be shared with other worlds (it renders `world.data`); the rig is rescaled
    to the renderer's image size. segmenter: shared across observers of one task (optional).
    """

    def __init__(self, policy, world: SimWorld, renderer: CameraRenderer, rig, cfg: RolloutConfig,
                 state_kind: str, *, segmenter=None) -> None:
        self.policy, self.world, self.renderer, self.cfg = policy, world, renderer, cfg
        self.state_kind = state_kind
        # The calibrated rig at its own resolution: track actions and 2D-point proprioception are in its pixels.
        self.rig = rig
        from pipeline.perception.image_chunks import PROPRIO_TRACKS

        self.track_proprio = state_kind == "image" and PROPRIO_TRACKS in getattr(policy, "state_columns", [])
        rig = rig_at_resolution(rig, renderer.width, renderer.height)
        if segmenter is None and not cfg.restore_chroma:
            segmenter = make_segmenter_for(world.task.name, cfg)
        self.perceiver = Perceiver(world.task.name, rig, tuple(world.task.objects), int(cfg.image_size),
                                   segmenter=segmenter, stored_image_size=int(cfg.stored_image_size))

    def reset(self) -> None:
        self.perceiver.reset()

    def render(self) -> dict[str, np.ndarray]:
        return {c: self.renderer.rgb(c, self.world.data) for c in self.perceiver.cameras}

    def observe(self, gripper_closed: bool) -> tuple[np.ndarray, np.ndarray]:
        """(observation, camera-0 RGB frame)."""
        return self.from_frames(self.render(), gripper_closed)

    def from_frames(self, frames: dict[str, np.ndarray], gripper_closed: bool) -> tuple[np.ndarray, np.ndarray]:
        tcp = self.world.tcp_pose()
        est, image = self.perceiver.step(frames, tcp[:3, 3], quat_wxyz(tcp[:3, :3]), self.world.gripper_width(),
                                         want_image=self.state_kind == "image")
        first = frames[self.perceiver.cameras[0]]
        if self.state_kind == "image":
            obs = image.astype(np.float32) / 255.0
            if self.track_proprio:  # Motion Tracks: proprioception as the gripper points' 2D positions
                from pipeline.perception.image_chunks import track_proprio, with_proprio_plane

                obs = with_proprio_plane(obs, track_proprio(tcp[None], [1.0 if gripper_closed else 0.0], self.rig)[0])
            return obs, first
        q = robot_q(tcp, gripper_closed)
        row = dict(zip(Q_COLUMNS, (float(v) for v in q)))
        row.update(zip(EE_ROT6D, (float(v) for v in rot6d_from_matrix(tcp[:3, :3]))))
        # The measured finger width (observe.MEASURED_WIDTH_COLUMN), for a policy trained with it in its state.
        row[GRIPPER_WIDTH] = float(self.world.gripper_width())
        for name, xyz in est.items():  # objects and their parts (the training tables' obj_ columns)
            for k, a in enumerate("xyz"):
                v = float(xyz[k])
                row[f"obj_{name}_{a}"] = v if np.isfinite(v) else 0.0
        if self.state_kind == "keypoints":
            values, _ = keypoint_state_writable(pd.DataFrame([row]))
            return values[0].astype(np.float32), first
        return np.array([row[c] for c in self.policy.state_columns], dtype=np.float32), first


def action_to_pose(action: np.ndarray, columns: list[str], rig=None) -> tuple[np.ndarray, bool]:
    """A policy action (named by the policy's action columns) -> (TCP target, closed).

    Pose actions (rotvec or 6D rotation) directly; Point Policy's gripper keypoints (kp_*) by the Kabsch fit;
    Motion Tracks' pixel tracks (trk_*) triangulated with `rig` (the calibrated rig, native resolution), then
    the Kabsch fit (pipeline.learning.points)."""
    if not columns:
        return q_to_pose(action)
    kind = action_kind(columns)
    if kind == "keypoints":
        return pose_from_keypoint_action(action, columns)
    if kind == "tracks":
        return pose_from_track_action(action, columns, rig)
    idx = {c: i for i, c in enumerate(columns)}
    T = np.eye(4)
    T[:3, 3] = action[[idx[c] for c in EE_POS]]
    if all(c in idx for c in EE_ROT6D):
        T[:3, :3] = matrix_from_rot6d(action[[idx[c] for c in EE_ROT6D]])
    else:
        T[:3, :3] = Rotation.from_rotvec(action[[idx[c] for c in EE_ROTVEC]]).as_matrix()
    return T, bool(action[idx[GRIPPER]] > 0.5)


def plan_targets(actions: np.ndarray, columns: list[str], rig=None, track_smooth_window: int = 1
                 ) -> list[tuple[np.ndarray, bool]]:
    """A plan's actions -> (TCP target, closed) per action, as `action_to_pose` gives them one at a time, except
    that Motion Tracks' track actions are lifted together (points.poses_from_track_plan with the window)."""
    actions = np.asarray(actions, dtype=float)
    if action_kind(columns) == "tracks":
        return poses_from_track_plan(actions, columns, rig, track_smooth_window)
    return [action_to_pose(a, columns, rig) for a in actions]


def _interpolate(T0: np.ndarray, T1: np.ndarray, n: int) -> list[np.ndarray]:
    """n poses from T0 (exclusive) to T1 (inclusive): linear position, slerped rotation.

    One Slerp evaluation for all n fractions; equal bit for bit to evaluating them one at a time.
    """
    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]])))
    fractions = [i / n for i in range(1, n + 1)]
    rotations = slerp(fractions).as_matrix()
    out = []
    for s, R in zip(fractions, rotations):
        T = np.eye(4)
        T[:3, 3] = (1 - s) * T0[:3, 3] + s * T1[:3, 3]
        T[:3, :3] = R
        out.append(T)
    return out


class _GraspWatch:
    """Which graspable objects both fingers touch, checked after every frame, and the last time a grasp of each
    ended with the object lifted by more than lift_m during that grasp (what `_finish` names a drop by)."""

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


class _Episode:
    """One rollout's state, advanced one action (frame) at a time by either driver.

    Order of work per re-plan, as the original single-episode loop: observe, plan, then per action
    interpolate + control + physics; the frame before the next re-plan is observed; after the chunk
    the predicate is checked (then settle and confirm).
    """

    def __init__(self, policy, world: SimWorld, observer: PolicyObserver, state: dict, *, rollout: int, seed: int,
                 cfg: RolloutConfig, record: bool) -> None:
        self.policy, self.world, self.observer, self.state, self.cfg = policy, world, observer, state, cfg
        self.rollout, self.seed, self.record = int(rollout), int(seed), bool(record)
        task = self.task = world.task
        observer.reset()
        world.reset(HOME_Q, 0.08)
        task.apply_state(world, state)
        world.step_control(HOME_Q, False)
        self.controller = ArmController(world)
        self.start_z = {o: world.body_pose(o)[2, 3] for o in task.graspable_objects}
        self.max_lift = 0.0
        self.lift = {o: 0.0 for o in self.start_z}  # per object, the highest lift so far
        self.grasps = _GraspWatch(world, tuple(self.start_z), self.start_z, cfg.lift_m) if self.start_z else None
        self.max_frames = int(round(cfg.timeout_factor * task.episode_seconds * FRAME_RATE))
        self.n_obs = policy.n_obs_steps
        self.history: list[np.ndarray] = []
        self.video: list[np.ndarray] = []
        self.gripper_closed = False
        self.target = world.tcp_pose()
        self.collision = False
        self.frame, self.replan = 0, 0
        self.success = False
        self.queue: Optional[np.ndarray] = None  # actions of the current chunk
        self.targets: list[tuple[np.ndarray, bool]] = []  # their (TCP target, closed), plan_targets
        self.a_idx = 0
        self.done = self.frame >= self.max_frames
        self._result: Optional[RolloutResult] = None
        if self.done:
            self._finish()

    @property
    def needs_plan(self) -> bool:
        return not self.done and self.queue is None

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
        columns, cfg = self.policy.action_columns, self.cfg
        targets = plan_targets(actions, columns, getattr(self.observer, "rig", None), cfg.track_smooth_window)
        closed = gripper_commands(gripper_values(actions, columns), self.gripper_closed, cfg.gripper_close_above,
                                  cfg.gripper_open_below)
        self.targets = [(T, c) for (T, _), c in zip(targets, closed)]
        self.replan += 1

    def step(self) -> bool:
        """Execute the next action of the chunk; True if the frame after it must be observed."""
        new_target, closed = self.targets[self.a_idx]
        world, cfg = self.world, self.cfg
        for T in _interpolate(self.target, new_target, STEPS_PER_FRAME):
            self.controller.step(T, closed)
            self.collision = self.collision or world.robot_table_contact(min_depth=cfg.collision_depth_m)
        self.target, self.gripper_closed = new_target, closed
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
            for _ in range(int(task.settle_seconds * FRAME_RATE) * STEPS_PER_FRAME):
                self.controller.step(self.target, self.gripper_closed)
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
        s = self.controller.stats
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


def run_rollout(policy, world: SimWorld, renderer: CameraRenderer, rig, state: dict, *, rollout: int = 0,
                seed: Optional[int] = None, state_kind: str = "lowdim", cfg: RolloutConfig = RolloutConfig(),
                record: bool = False, observer: Optional[PolicyObserver] = None) -> RolloutResult:
    """One closed-loop episode from `state`. Deterministic given (policy, state, seed).

    seed: the noise seed of the rollout (default: `rollout`, as `run_rollouts_batched` and the bench
    seed rollout r)."""
    seed = rollout if seed is None else seed
    observer = observer or PolicyObserver(policy, world, renderer, rig, cfg, state_kind)
    ep = _Episode(policy, world, observer, state, rollout=rollout, seed=seed, cfg=cfg, record=record)
    while not ep.done:
        ep.add_observation(observer.render())
        ep.set_plan(plan_actions(policy, ep.observation_history(), ep.next_noise_seed()))
        while not ep.chunk_over:
            if ep.step():
                ep.add_observation(observer.render())
        ep.end_chunk()
    return ep.result()


# --- batched sampling ---------------------------------------------------------------------------------


class BatchInvariantMatmuls(TorchFunctionMode):
    """Inside: every matrix product of a batched forward is done per sample (torch.bmm slices with
    the shapes a batch-1 call has), so each row's result does not depend on the batch size.

    oneDNN/MKL pick different GEMM kernels (different summation orders) for different M: a
    linear layer at M = B differs from M = 1 by ~1e-5, and a convolution lowered to one GEMM over
    B*T rows differs from T rows. Here: F.linear and torch.matmul with one side batched become
    torch.bmm over per-sample slices; F.conv1d / F.conv_transpose1d (the U-Net's large-batch path)
    become the same unfold-GEMM as its small-batch path (pipeline.learning.unet.Conv1d), in bmm.
    Transcendental element-wise ops (Mish, sin, exp, ...) take SIMD lanes or a scalar tail by an
    element's position in the whole tensor, and the two differ in the last bit: they run per sample
    unless a sample's size is a multiple of _LANE_BLOCK (then every element is in a full vector
    either way). Exact ops (add, mul, GroupNorm's per-group sums) are per-sample already. Inference only.
    """

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in _TRANSCENDENTAL:
            x = args[0] if args else None
            if isinstance(x, torch.Tensor) and x.dim() >= 2 and x.shape[0] > 1 and x[0].numel() % _LANE_BLOCK:
                return torch.cat([func(x[i:i + 1], *args[1:], **kwargs) for i in range(x.shape[0])])
            return func(*args, **kwargs)
        if func is F.linear:
            return _linear(*args, **kwargs)
        if func is torch.matmul or func is torch.Tensor.matmul or func is torch.Tensor.__matmul__:
            out = _matmul(*args, **kwargs)
            if out is not None:
                return out
        if func is F.conv1d:
            out = _conv1d(*args, **kwargs)
            if out is not None:
                return out
        if func is F.conv_transpose1d:
            out = _conv_transpose1d(*args, **kwargs)
            if out is not None:
                return out
        return func(*args, **kwargs)


_LANE_BLOCK = 64  # floats: a multiple of every SIMD loop step (AVX-512: 2 x 16)
_TRANSCENDENTAL = frozenset([
    F.mish, F.silu, F.gelu, F.softplus, F.elu, torch.tanh, torch.sigmoid, torch.exp, torch.log, torch.log1p,
    torch.sin, torch.cos, torch.Tensor.tanh, torch.Tensor.sigmoid, torch.Tensor.exp, torch.Tensor.log,
    torch.Tensor.log1p, torch.Tensor.sin, torch.Tensor.cos])


def _linear(x: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor] = None) -> torch.Tensor:
    b = x.shape[0]
    rows = x.reshape(b, -1, x.shape[-1])
    out = torch.bmm(rows, weight.t().expand(b, -1, -1))
    if bias is not None:
        out = out + bias
    return out.reshape(*x.shape[:-1], weight.shape[0])


def _matmul(a: torch.Tensor, b: torch.Tensor, **kwargs) -> Optional[torch.Tensor]:
    if kwargs:
        return None
    if a.dim() == 3 and b.dim() == 2:
        return torch.bmm(a, b.expand(a.shape[0], -1, -1))
    if a.dim() == 2 and b.dim() == 3:
        return torch.bmm(a.expand(b.shape[0], -1, -1), b)
    return None


def _int1(v) -> Optional[int]:
    if isinstance(v, int):
        return v
    if isinstance(v, (tuple, list)) and len(v) == 1 and isinstance(v[0], int):
        return v[0]
    return None


def _conv1d(x, weight, bias=None, stride=1, padding=0, dilation=1, groups=1) -> Optional[torch.Tensor]:
    stride, padding, dilation = _int1(stride), _int1(padding), _int1(dilation)
    if x.dim() != 3 or groups != 1 or dilation != 1 or stride is None or padding is None:
        return None
    out_ch, k = weight.shape[0], weight.shape[2]
    w = weight.reshape(out_ch, -1)
    if k == 1 and stride == 1 and padding == 0:
        out = _matmul(w, x)
    else:
        cols = F.pad(x, (padding, padding)).unfold(2, k, stride)  # (B, C, T_out, k)
        cols = cols.permute(0, 2, 1, 3).flatten(2)  # (B, T_out, C*k)
        out = _matmul(cols, w.t()).transpose(1, 2)
    return out if bias is None else out + bias[:, None]


def _conv_transpose1d(x, weight, bias=None, stride=1, padding=0, output_padding=0, groups=1,
                      dilation=1) -> Optional[torch.Tensor]:
    stride, padding = _int1(stride), _int1(padding)
    if x.dim() != 3 or groups != 1 or _int1(dilation) != 1 or _int1(output_padding) != 0 or stride is None \
            or padding is None:
        return None
    in_ch, out_ch, k = weight.shape
    b, _, t = x.shape
    y = _matmul(x.transpose(1, 2), weight.reshape(in_ch, -1)).view(b, t, -1, k)
    full = x.new_zeros((b, out_ch, (t - 1) * stride + k))
    for j in range(k):
        full[:, :, j:j + (t - 1) * stride + 1:stride] += y[..., j].transpose(1, 2)
    out = full[:, :, padding:full.shape[-1] - padding]
    return out if bias is None else out + bias[:, None]


@torch.inference_mode()
def sample_chunks_batched(policy, obs_batch, generators: Sequence[torch.Generator]) -> np.ndarray:
    """(B, H, action_dim) chunks: row i equals `policy.predict_chunk(obs_batch[i], generator=generators[i])`.

    The same DDIM loop as DiffusionPolicy.predict_chunk (its coefficients, update and stage
    choice), with each row's initial noise drawn from its own generator, the observation encoder
    run per row, and the U-Net run once per DDIM step on the whole batch under
    BatchInvariantMatmuls, at one torch thread (`one_torch_thread`).
    """
    with one_torch_thread():
        return _sample_chunks_batched(policy, obs_batch, generators)


def _sample_chunks_batched(policy, obs_batch, generators: Sequence[torch.Generator]) -> np.ndarray:
    obs_n = policy._prepare_obs(obs_batch)
    if len(generators) != obs_n.shape[0]:
        raise ValueError(f"{len(generators)} generators for a batch of {obs_n.shape[0]}")
    shape = (1, policy.cfg.chunk.horizon, policy._action_dim)
    x = torch.cat([torch.randn(shape, generator=g) for g in generators])
    return denoise_batched(policy, obs_n, x, first_step=0)


def denoise_batched(policy, obs_n: torch.Tensor, x: torch.Tensor, first_step: int) -> np.ndarray:
    """(B, H, action_dim) raw-unit chunks: the policy's DDIM steps first_step.. of its grid run on the normalized
    noisy chunks `x` for the normalized observations `obs_n` (per-row encoder, one batched U-Net call per step
    under BatchInvariantMatmuls). first_step = 0 is sampling from noise; SDEdit starts later (eval.sdedit)."""
    batch = obs_n.shape[0]
    features = {name: torch.cat([net.encoder(obs_n[i:i + 1]) for i in range(batch)])
                for name, net in policy.nets.items()}
    coefficients = policy._ddim_coefficients()
    fast = policy.scheduler.config.prediction_type == "epsilon"
    with BatchInvariantMatmuls():
        for i in range(first_step, len(coefficients)):
            coef = coefficients[i]
            name = policy._stage_for_step(i, len(coefficients))
            t = torch.full((batch,), coef[0], dtype=torch.long)
            eps = policy.nets[name].unet(x, t, features[name])
            x = policy._ddim_update(eps, x, coef) if fast else policy.scheduler.step(eps, coef[0], x).prev_sample
    return policy.normalizer.action.unnormalize(x).numpy()


def sample_actions_batched(policy, obs_batch, generators: Sequence[torch.Generator]) -> np.ndarray:
    """(B, n_action_steps, action_dim): row i equals `policy.predict_action(obs_batch[i], generator=generators[i])`."""
    chunk = sample_chunks_batched(policy, obs_batch, generators)
    start = policy.n_obs_steps - 1
    return chunk[:, start:start + policy.cfg.chunk.n_action_steps, :]


# --- batched driver ------------------------------------------------------------------------------------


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
    batched policy call; finished episodes drop out.
    planner(episodes, histories, generators) -> (B, n_action_steps, D) replaces that call
    (default `sample_actions_batched`; DemoDiffusion's SDEdit form passes its own, eval.sdedit).
    """
    from pipeline.sim.tasks import get_task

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
    try:
        episodes = []
        for world, state, r, s in zip(worlds, states, rollouts, seeds):
            observer = PolicyObserver(policy, world, renderer, rig, cfg, state_kind, segmenter=segmenter)
            episodes.append(_Episode(policy, world, observer, state, rollout=r, seed=s, cfg=cfg, record=record(r)))
        active = [ep for ep in episodes if not ep.done]
        while active:
            planning = [ep for ep in active if ep.needs_plan]
            if planning:
                for ep in planning:
                    ep.add_observation(ep.observer.render())
                gens = [torch.Generator().manual_seed(ep.next_noise_seed()) for ep in planning]
                histories = np.stack([ep.observation_history() for ep in planning])
                actions = (sample_actions_batched(policy, histories, gens) if planner is None
                           else planner(planning, histories, gens))
                for ep, a in zip(planning, actions):
                    ep.set_plan(a)
            for ep in active:
                if ep.step():
                    ep.add_observation(ep.observer.render())
                if ep.chunk_over:
                    ep.end_chunk()
            active = [ep for ep in active if not ep.done]
        return [ep.result() for ep in episodes]
    finally:
        if own:
            renderer.close()
