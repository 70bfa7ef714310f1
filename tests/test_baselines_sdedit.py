"""demodiffusion_sdedit (pipeline.eval.sdedit): the retargeted human chunk of the test start, noised to s* and
denoised by the robot-only policy."""

import numpy as np
import pandas as pd
import pytest
import torch

from pipeline.eval.bench import BenchConfig
from pipeline.runtime.observer import robot_q
from pipeline.eval.starts import initial_state
from pipeline.runtime.episode import RolloutResult
from pipeline.eval import sdedit
from pipeline.geometry.rig import rig_from_json
from pipeline.learning import TrainConfig, UNetConfig, build_chunks, train_policy
from pipeline.learning.learning_config import DiffusionConfig, OptimConfig
from pipeline.learning.methods import DERIVED_METHODS, METHOD_TABLE
from pipeline.schema import Q_COLUMNS
from pipeline.sim.episodes import run_robot_expert
from pipeline.sim.generate import rig_truth
from pipeline.sim.robot_model import HOME_Q
from pipeline.sim.scene import SimWorld
from pipeline.sim.tasks import get_task

TASK = "push_plate"


@pytest.fixture(scope="module")
def setup():
    torch.set_num_threads(1)
    task = get_task(TASK)
    world = SimWorld(task)
    rng = np.random.default_rng([43, 0])
    log = run_robot_expert(world, task.sample_state(rng, "wide"), rng)
    rows = []
    for f in range(log.num_frames):
        row = {"demo": f"{TASK}-robot-0000", "embodiment": "robot", "task": TASK, "frame": f,
               **dict(zip(Q_COLUMNS, robot_q(log.ee_poses[f], bool(log.gripper_closed[f]))))}
        for o, pose in log.object_poses[f].items():
            row.update({f"obj_{o}_{a}": float(pose[k, 3]) for k, a in enumerate("xyz")})
        rows.append(row)
    table = pd.DataFrame(rows)
    cfg = TrainConfig(method="robot_only", num_steps=4, batch_size=8, progress=False,
                      unet=UNetConfig(down_dims=[16, 32]), optim=OptimConfig(warmup_steps=1, lr=1e-3),
                      diffusion=DiffusionConfig(num_inference_steps=10))
    chunks = build_chunks(table)
    policy = train_policy(chunks, cfg).policy
    world.reset(HOME_Q, 0.08)
    return policy, chunks, table, rig_from_json(rig_truth(world, "calib_000"))


def test_sstar_zero_returns_the_known_chunk(setup):
    policy, chunks, _, _ = setup
    obs, chunk = chunks.obs[7].numpy(), chunks.actions[7].numpy().astype(np.float64)
    out = sdedit.sdedit_chunk(policy, obs, chunk, 0, torch.Generator().manual_seed(3))
    assert np.array_equal(out, chunk)
    assert sdedit.sdedit_timesteps(policy, 0) == []


def test_sstar_picks_the_remaining_ddim_steps_and_full_noise_is_plain_sampling(setup):
    policy, chunks, _, _ = setup
    assert sdedit.s_star_of(policy) == 60
    assert [c[0] for c in sdedit.sdedit_timesteps(policy, 60)] == [59, 49, 39, 29, 19, 9]
    assert len(sdedit.sdedit_timesteps(policy, 100)) == 10
    obs, chunk = chunks.obs[20].numpy(), chunks.actions[20].numpy()
    a = sdedit.sdedit_chunk(policy, obs, chunk, 60, torch.Generator().manual_seed(5))
    b = sdedit.sdedit_chunk(policy, obs, chunk, 60, torch.Generator().manual_seed(5))
    assert np.array_equal(a, b) and not np.allclose(a, chunk, atol=1e-4)
    # s* = K: the reference's weight sqrt(abar_99) is ~0, so this is the policy's own DDIM sampling from the same noise.
    full = sdedit.sdedit_chunk(policy, obs, chunk, 100, torch.Generator().manual_seed(9))
    plain = policy.predict_chunk(obs, seed=9)
    assert float(policy.scheduler.alphas_cumprod[99]) < 1e-4
    assert np.allclose(full, plain, atol=2e-2)


def test_batched_sdedit_rows_equal_single_calls(setup):
    policy, chunks, _, _ = setup
    rows = [3, 20, 41]
    obs = np.stack([chunks.obs[i].numpy() for i in rows])
    refs = np.stack([chunks.actions[i].numpy() for i in rows])
    batched = sdedit.sdedit_chunks_batched(policy, obs, refs, 60, [torch.Generator().manual_seed(10 + i) for i in rows])
    for k, i in enumerate(rows):
        single = sdedit.sdedit_chunk(policy, obs[k], refs[k], 60, torch.Generator().manual_seed(10 + i))
        assert np.array_equal(batched[k], single)
    assert not np.allclose(batched[0], batched[1])


def test_reference_chunk_is_the_training_chunk_window(setup):
    _, chunks, table, _ = setup
    q = build_chunks(table).actions  # the same table: a_t = q_{t+1} in the policy's action columns
    from pipeline.learning.data import with_rot6d

    frame = with_rot6d(table)
    rows = frame[chunks.action_columns].to_numpy(np.float64)
    actions = np.concatenate([rows[1:], rows[-1:]])
    for i in (0, 1, 15, len(chunks) - 1):
        ref = sdedit.reference_chunk(actions, int(chunks.frame[i]), 2, chunks.horizon)
        assert np.allclose(ref, q[i].numpy(), atol=1e-6)


def test_human_reference_is_seeded_by_the_start_only(setup):
    policy, _, _, rig = setup
    run_cfg = BenchConfig(preset="ci").run_config()
    state = initial_state(TASK, 0, 7)
    a = sdedit.human_reference(TASK, state, 0, 7, rig, run_cfg, policy.action_columns)
    b = sdedit.human_reference(TASK, state, 0, 7, rig, run_cfg, policy.action_columns)
    c = sdedit.human_reference(TASK, state, 1, 7, rig, run_cfg, policy.action_columns)
    assert a.error is None and a.actions.shape[1] == len(policy.action_columns)
    assert np.array_equal(a.actions, b.actions) and a.strategy == b.strategy
    assert c.actions is None or c.actions.shape != a.actions.shape or not np.array_equal(a.actions, c.actions)
    # The retargeted human starts where the simulated hand enters, above the start scene.
    assert 0.0 < a.actions[0, 2] < 0.6


def test_evaluate_sdedit_smoke_outcomes_in_the_bench_format(setup):
    policy, _, _, rig = setup
    cfg = BenchConfig(preset="ci", timeout_factor=0.12, rollouts=1)
    states = [initial_state(TASK, r, cfg.starts_seed) for r in range(1)]
    outcomes = sdedit.evaluate_sdedit(policy, TASK, rig, states, cfg, log=lambda m: None)
    assert len(outcomes) == 1
    o = outcomes[0]
    fields = set(RolloutResult.__dataclass_fields__) - {"video_frames"}
    assert fields <= set(o) and o["frames"] > 0 and (o["success"] or o["failure_mode"])
    assert o["reference_error"] is None and o["reference_frames"] > 0
    assert DERIVED_METHODS["demodiffusion_sdedit"].policy_of in METHOD_TABLE


def test_batched_sdedit_equals_the_sequential_rollout_per_start(setup):
    """evaluate_sdedit runs every start in lockstep (one batched U-Net call per DDIM step); each episode's
    outcome equals `run_sdedit_rollout` of that start alone, a start without a reference sampling from noise."""
    from pipeline.runtime.config import RolloutConfig
    from pipeline.runtime.observer import make_renderer
    from pipeline.sim.scene import SimWorld

    policy, _, _, rig = setup
    cfg = BenchConfig(preset="ci", timeout_factor=0.12, rollouts=3)
    states = [initial_state(TASK, r, cfg.starts_seed) for r in range(3)]
    references = {r: sdedit.human_reference(TASK, s, r, cfg.starts_seed, rig, cfg.run_config(), policy.action_columns)
                  for r, s in enumerate(states)}
    references[1] = sdedit.HumanReference(None, references[1].strategy, "dropped by the test")
    batched = sdedit.run_rollouts_batched(policy, TASK, rig, states, state_kind="lowdim",
                                          cfg=RolloutConfig(timeout_factor=0.12, image_size=int(cfg.image_size)),
                                          planner=sdedit.sdedit_planner(policy, references, 60))
    rcfg = RolloutConfig(timeout_factor=0.12, image_size=int(cfg.image_size))
    world = SimWorld(get_task(TASK))
    renderer = make_renderer(world, rcfg)
    try:
        sequential = [sdedit.run_sdedit_rollout(policy, world, renderer, rig, s, references[r].actions, rollout=r,
                                                seed=r, s_star=60, cfg=rcfg) for r, s in enumerate(states)]
    finally:
        renderer.close()
    for a, b in zip(batched, sequential):
        assert a.to_dict() == b.to_dict()
