"""DemoDiffusion in the form of its own paper (Park et al.): one human demonstration of the test scene, noised and
denoised by the robot policy (SDEdit), re-planned every chunk.

For each evaluation start (task, rollout r):
1. the simulated human performs the task once from that start (`simulate_human_demo`): strategy, path and
   keypoint-detector noise from a seed derived from (starts seed, task, r) only -- never from the rollout's
   own noise stream or outcome; the bench's human (BenchConfig.human_version), run by the generator's own
   `record_human`: v4's, or bench v5's (rest pose and reach, human strategy draws, hand scale, HaMeR-scale
   keypoint errors);
2. that demo goes through the pipeline's per-demo path (pipeline.process: 2D keypoints -> 3D -> retarget)
   with the bench's calibrated rig (`retargeted_reference`), giving a TCP-pose trajectory in the policy's action
   columns (a_t = q_{t+1}, as training chunks);
3. at every re-plan at frame t the reference chunk starting at t (`reference_chunk`, the training chunks'
   window and padding) is normalized, noised with the scheduler's `add_noise` to the DDIM timestep
   s* - 1 (s* = 0.6 K noising steps; K = 100 and 10 trailing DDIM steps: timestep 59, on the grid), and the
   robot-only policy runs the remaining DDIM steps (59, 49, ..., 9) on it (`sdedit_chunk`); s* = 0 returns the
   reference chunk itself.

The bench reuses the robot_only policy of the same task and seed (see `evaluate_sdedit`).
"""

from __future__ import annotations

import tempfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from pipeline import process
from pipeline.errors import DataError
from pipeline.io import atomic
from pipeline.io.layout import FORMAT_VERSION, demo_dir, read_meta
from pipeline.learning.data import with_rot6d
from pipeline.learning.dataset import backfill
from pipeline.learning.points import action_kind
from pipeline.runtime.config import RolloutConfig
from pipeline.runtime.episode import Episode, run_episode, run_rollouts_batched
from pipeline.runtime.observer import PolicyObserver
from pipeline.runtime.sampling import denoise_batched, one_torch_thread, plan_actions, sample_actions_batched
from pipeline.sim.generate import GenerationError, _meta, _write_keypoints, record_human
from pipeline.sim.scene import SimWorld
from pipeline.sim.sensors import KeypointNoise
from pipeline.sim.tasks import TASK_NAMES, get_task

S_STAR_FRACTION = 0.6  # DemoDiffusion's s* / K
_HUMAN_STREAM = 0x5EDE  # separates the human-demo seed from every other stream derived from the starts seed


@dataclass
class HumanReference:
    """The retargeted human demo of one start: actions (T, D) in the policy's action columns, or why none.
    human_version: the simulated human that performed it; human_v5: its v5 draws (rest pose, reach, hand scale,
    keypoint errors; pipeline.sim.generate.record_human), None for v4."""
    actions: Optional[np.ndarray]
    strategy: Optional[str] = None
    error: Optional[str] = None
    attempts: int = 0
    human_version: int = 4
    human_v5: Optional[dict] = None


@dataclass
class HumanDemo:
    """`simulate_human_demo`'s demo: its id under raw_root, what the human did, and its ground truth (the 3D hand
    keypoints (T, 21, 3) and each camera's true joint visibility (T, 21)), which the retargeting never reads."""
    demo_id: str
    strategy: str
    attempts: int
    human_version: int
    human_v5: Optional[dict]
    keypoints3d: np.ndarray
    visible: dict


def human_demo_seed(starts_seed: int, task_name: str, rollout: int) -> list[int]:
    """The seed words of start `rollout`'s human demo: (starts seed, task, rollout) and a stream tag only."""
    return [int(starts_seed), TASK_NAMES.index(task_name), int(rollout), _HUMAN_STREAM]


# The demo's streams after its seed words (word 0: strategy and path; 2, camera index: the keypoint clocks); the
# generator's named streams (record_human's rng_of) map to these words, a camera name by its crc32 as the generator's.
_DEMO_STREAMS = {"human-sensors": 1, "human-style": 3, "human-sensors-v5": 4}


def _stream_rng(seed_words: Sequence[int], stream: str, *parts) -> np.random.Generator:
    return np.random.default_rng([*seed_words, _DEMO_STREAMS[stream], *(zlib.crc32(str(p).encode()) for p in parts)])


def simulate_human_demo(task_name: str, state: dict, raw_root: Path, seed_words: Sequence[int], *,
                        demo_id: str = "sdedit-human-0000", max_attempts: int = 6,
                        human_version: int = 4) -> HumanDemo:
    """The simulated human of `human_version` (the bench's: BenchConfig.human_version) performs `task_name` from
    `state`; its HaMeR-style 2D keypoints and meta.json are written under raw_root/human/<demo_id> in the user
    format (no video).

    The human is the generator's (pipeline.sim.generate.record_human: v4 or v5 strategy draws, path, hand and
    keypoint errors), with the demo's streams from `seed_words`: the strategy is drawn once, and a failed execution
    is redrawn up to max_attempts times with the scene kept (it is the test start), as the generator retries; v5
    keeps that rule (its success is the human's own run, as the generator's). Raises GenerationError when the
    human fails max_attempts times (or a v5 path cannot be planned from this start)."""
    task = get_task(task_name)
    world = SimWorld(task)
    try:
        run = record_human(world, demo_id, np.random.default_rng([*seed_words, 0]), lambda: state,
                           lambda stream, *parts: _stream_rng(seed_words, stream, *parts),
                           human_version=human_version, render_video=False, truth_masks=False,
                           max_attempts=max_attempts)
    except GenerationError as exc:
        raise GenerationError(f"{exc} from this start") from exc
    recorder, log = run.recorder, run.log
    ddir = demo_dir(raw_root, "human", demo_id)
    noise = KeypointNoise()
    for ci, cam in enumerate(world.cameras):
        _write_keypoints(ddir / cam.name, ci, np.asarray(log.timestamps), recorder.detections[cam.name],
                         np.random.default_rng([*seed_words, 2, ci]), noise, use_parquet=False)
    atomic.write_json(ddir / "meta.json", {"format_version": FORMAT_VERSION,
                                           **_meta(demo_id, "human", task_name, world, log.num_frames, state)})
    return HumanDemo(demo_id, run.strategy.name, run.attempts, int(human_version), run.v5_info,
                     np.stack(recorder.keypoints3d), {c: np.stack(v) for c, v in recorder.visible.items()})


def retargeted_reference(raw_root: Path, demo_id: str, rig, run_cfg, action_columns: Sequence[str]) -> np.ndarray:
    """pipeline.process's per-demo path (ingest 2D keypoints -> triangulate -> retarget) -> (T, D) actions
    a_t = q_{t+1} in `action_columns` (the last frame holds); frames without a hand pose hold the last one."""
    meta = read_meta(raw_root, "human", demo_id)
    keypoints, _ = process.ingest_keypoints(raw_root, meta, rig, run_cfg)
    points = process.triangulate_keypoints(keypoints, meta, rig, run_cfg)
    trajectory, _ = process.retarget(points, meta, run_cfg)
    trajectory = with_rot6d(trajectory.sort_values("frame"))
    q = backfill(np.array(trajectory[list(action_columns)].to_numpy(np.float64)))
    return np.concatenate([q[1:], q[-1:]], axis=0)


def human_reference(task_name: str, state: dict, rollout: int, starts_seed: int, rig, run_cfg,
                    action_columns: Sequence[str], human_version: int = 4) -> HumanReference:
    """Steps 1-2 of the module docstring for one start, by the simulated human of `human_version`; a start whose
    human demo fails is reported, not raised."""
    with tempfile.TemporaryDirectory(prefix="sdedit-") as tmp:
        try:
            demo = simulate_human_demo(task_name, state, Path(tmp), human_demo_seed(starts_seed, task_name, rollout),
                                       human_version=human_version)
        except GenerationError as exc:
            return HumanReference(None, error=str(exc), human_version=human_version)
        found = dict(strategy=demo.strategy, attempts=demo.attempts, human_version=demo.human_version,
                     human_v5=demo.human_v5)
        try:
            actions = retargeted_reference(Path(tmp), demo.demo_id, rig, run_cfg, action_columns)
        except DataError as exc:
            return HumanReference(None, error=str(exc), **found)
    if not np.isfinite(actions).all():
        return HumanReference(None, error="the retargeted demo has no finite pose", **found)
    return HumanReference(actions, **found)


def reference_chunk(actions: np.ndarray, t: int, n_obs_steps: int, horizon: int) -> np.ndarray:
    """The (H, D) chunk of reference actions whose current step is frame t: rows t - n_obs + 1 .. t - n_obs + H,
    clamped to the demo (build_chunks' window and padding)."""
    index = np.clip(int(t) - (n_obs_steps - 1) + np.arange(horizon), 0, len(actions) - 1)
    return np.asarray(actions, np.float64)[index]


def sdedit_timesteps(policy, s_star: int) -> list[tuple]:
    """The policy's DDIM steps (its `_ddim_coefficients` rows) that denoise a chunk noised by s* forward steps:
    every grid timestep <= s* - 1 (diffusers' timestep t is t + 1 noising steps). Empty for s* = 0."""
    return [c for c in policy._ddim_coefficients() if c[0] <= int(s_star) - 1]


@torch.inference_mode()
def sdedit_chunks_batched(policy, histories, references, s_star: int,
                          generators: Sequence[torch.Generator]) -> np.ndarray:
    """(B, H, D) chunks: row i is `references[i]` (raw units) normalized, noised with generators[i]'s draw by the
    scheduler's add_noise to the first of `sdedit_timesteps`, then denoised by the policy's DDIM update over them
    for observation history histories[i] (runtime.sampling.denoise_batched: one batched U-Net call per step). s* = 0
    (or below the grid's last step) returns the references unchanged."""
    refs = np.asarray(references, dtype=np.float64)
    steps = sdedit_timesteps(policy, s_star)
    if not steps:
        return refs.copy()
    with one_torch_thread():
        obs_n = policy._prepare_obs(np.asarray(histories))
        x0 = policy.normalizer.action.normalize(torch.as_tensor(refs, dtype=torch.float32))
        noise = torch.cat([torch.randn((1, *x0.shape[1:]), generator=g) for g in generators])
        t0 = torch.full((len(generators),), steps[0][0], dtype=torch.long)
        x = policy.scheduler.add_noise(x0, noise, t0)
        return denoise_batched(policy, obs_n, x, first_step=policy._ddim_coefficients().index(steps[0]))


def sdedit_chunk(policy, obs_history, reference: np.ndarray, s_star: int, generator: torch.Generator) -> np.ndarray:
    """(H, D): `sdedit_chunks_batched` for one observation history and reference."""
    return sdedit_chunks_batched(policy, np.asarray(obs_history)[None], np.asarray(reference)[None], s_star,
                                 [generator])[0]


def s_star_of(policy, fraction: float = S_STAR_FRACTION) -> int:
    return int(round(float(fraction) * policy.cfg.diffusion.num_train_timesteps))


def run_sdedit_rollout(policy, world, renderer, rig, state: dict, reference: Optional[np.ndarray], *, rollout: int,
                       seed: int, s_star: int, cfg: RolloutConfig = RolloutConfig(), record: bool = False):
    """One closed-loop episode (pipeline.runtime.episode's loop, as run_rollout) whose every plan is `sdedit_chunk`
    of the reference chunk at the current frame; without a reference the policy samples from noise as usual. Noise
    seeds as run_rollout's (rollout seed, re-plan)."""
    observer = PolicyObserver(policy, world, renderer, rig, cfg, "lowdim")
    ep = Episode(policy, world, observer, state, rollout=rollout, seed=seed, cfg=cfg, record=record)
    start, n_exec = policy.n_obs_steps - 1, policy.cfg.chunk.n_action_steps

    def plan(episodes) -> list[np.ndarray]:
        plans = []
        for e in episodes:
            if reference is None:
                plans.append(plan_actions(policy, e.observation_history(), e.next_noise_seed()))
                continue
            chunk = sdedit_chunk(policy, e.observation_history(),
                                 reference_chunk(reference, e.frame, policy.n_obs_steps, policy.cfg.chunk.horizon),
                                 s_star, torch.Generator().manual_seed(e.next_noise_seed()))
            plans.append(chunk[start:start + n_exec])
        return plans

    return run_episode(ep, plan)


def evaluate_sdedit(robot_policy, task_name: str, rig, states: Sequence[dict], cfg, *,
                    rollouts: Optional[Sequence[int]] = None, s_star_fraction: float = S_STAR_FRACTION,
                    log=print) -> list[dict]:
    """demodiffusion_sdedit's outcomes for one (task, seed): one dict per start, evaluate_policy's outcome format
    (RolloutResult.to_dict()) plus `reference_strategy`, `reference_frames` and `reference_error` (a start whose
    human demo failed is rolled out from noise with the same policy, and says why).

    robot_policy: the robot_only policy of the same task and seed (lowdim state, pose actions).
    cfg: the BenchConfig (starts_seed, timeout_factor, image_size, run_config(), human_version: the simulated human
    of each start's demo, as the bench's generated demos); states[i] is start rollouts[i]
    (default i), seeded as evaluate_policy seeds it. All starts roll out in lockstep (run_rollouts_batched)."""
    rollouts = list(range(len(states))) if rollouts is None else [int(r) for r in rollouts]
    if len(rollouts) != len(states):
        raise ValueError("states and rollouts must have the same length")
    if action_kind(robot_policy.action_columns) != "pose":
        raise ValueError("SDEdit needs a pose-action (robot_only) policy")
    run_cfg = cfg.run_config()
    rcfg = RolloutConfig(timeout_factor=cfg.timeout_factor, image_size=int(cfg.image_size),
                         **cfg.execution_options())  # bench v5: the gripper hysteresis, as every method's rollouts
    s_star = s_star_of(robot_policy, s_star_fraction)
    human_version = cfg.human_version  # the bench's human (v5: rest pose and reach, human strategies, HaMeR errors)
    references = {}
    for r, state in zip(rollouts, states):
        references[r] = human_reference(task_name, state, r, cfg.starts_seed, rig, run_cfg,
                                        robot_policy.action_columns, human_version)
        if references[r].error:
            log(f"[{task_name}] sdedit rollout {r}: no human reference ({references[r].error}); sampling from noise")
    results = run_rollouts_batched(robot_policy, task_name, rig, states, rollouts=rollouts, state_kind="lowdim",
                                   cfg=rcfg, planner=sdedit_planner(robot_policy, references, s_star))
    return [{**res.to_dict(), "reference_strategy": references[r].strategy,
             "reference_frames": None if references[r].actions is None else int(len(references[r].actions)),
             "reference_error": references[r].error} for r, res in zip(rollouts, results)]


def sdedit_planner(policy, references: dict, s_star: int):
    """The batched driver's planner (runtime.episode.run_rollouts_batched): episodes with a reference get
    `sdedit_chunks_batched` of the reference chunk at their frame, the others sample from noise; the same noise
    seeds as `run_sdedit_rollout`, so outcomes equal it per episode."""
    start, n_exec = policy.n_obs_steps - 1, policy.cfg.chunk.n_action_steps

    def plan(episodes, histories, generators) -> np.ndarray:
        out = np.empty((len(episodes), n_exec, len(policy.action_columns)), dtype=np.float32)
        edited = [i for i, ep in enumerate(episodes) if references[ep.rollout].actions is not None]
        sampled = [i for i in range(len(episodes)) if i not in edited]
        if edited:
            chunks = [reference_chunk(references[episodes[i].rollout].actions, episodes[i].frame,
                                      policy.n_obs_steps, policy.cfg.chunk.horizon) for i in edited]
            out[edited] = sdedit_chunks_batched(policy, histories[edited], chunks, s_star,
                                                [generators[i] for i in edited])[:, start:start + n_exec]
        if sampled:
            out[sampled] = sample_actions_batched(policy, histories[sampled], [generators[i] for i in sampled])
        return out

    return plan
