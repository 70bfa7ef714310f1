"""Batched rollouts (one process, lockstep, one policy call per re-plan) equal sequential ones bit for bit."""

import numpy as np
import pandas as pd
import pytest
import torch

from pipeline.runtime.observer import rig_at_resolution
import pipeline.runtime.episode as rollout_module
from builders.synthetic_policy import expert_frames
from pipeline.eval.starts import initial_state
from pipeline.runtime.config import RolloutConfig
from pipeline.runtime.episode import run_rollout, run_rollouts_batched
from pipeline.runtime.observer import make_renderer
from pipeline.runtime.sampling import plan_actions, sample_actions_batched
from pipeline.geometry.rig import rig_from_json
from pipeline.learning import TrainConfig, UNetConfig, build_chunks, train_policy
from pipeline.learning.learning_config import DiffusionConfig, OptimConfig
from pipeline.sim.generate import rig_truth
from pipeline.sim.robot_model import HOME_Q
from pipeline.sim.scene import SimWorld
from pipeline.sim.tasks import get_task

TASK = "push_plate"


def _quick_success_task():
    """push_plate whose predicate holds once sim time passes the state's `succeed_after_s` (drop-out test)."""
    base = type(get_task(TASK))

    class QuickSuccess(base):
        def success(self, world, state):
            return world.data.time >= state.get("succeed_after_s", np.inf)

    return QuickSuccess()


@pytest.fixture(scope="module")
def setup():
    torch.set_num_threads(1)
    world = SimWorld(get_task(TASK))
    table = expert_frames(TASK, 2, seed=99)[0]  # expert episodes: the policy moves the arm over the objects
    cfg = TrainConfig(method="robot_only", num_steps=30, batch_size=16, progress=False,
                      unet=UNetConfig(down_dims=[16, 32]), optim=OptimConfig(warmup_steps=5, lr=1e-3),
                      diffusion=DiffusionConfig(num_inference_steps=4))
    policy = train_policy(build_chunks(table), cfg).policy
    world.reset(HOME_Q, 0.08)
    rig = rig_from_json(rig_truth(world, "calib_000"))
    return world, rig, policy, table


def _check_rows_equal(policy, n=11, batch_sizes=(1, 4, 11)):
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (n, 2, policy.obs_shape[0])).astype(np.float32)
    seeds = [int(s) for s in rng.integers(0, 10**6, n)]
    want = np.stack([policy.predict_action(obs[i], seed=seeds[i]) for i in range(n)])
    for bs in batch_sizes:  # below and above the U-Net's small-batch GEMM threshold (8)
        got = np.concatenate([sample_actions_batched(policy, obs[j:j + bs],
                                                     [torch.Generator().manual_seed(s) for s in seeds[j:j + bs]])
                              for j in range(0, n, bs)])
        assert got.shape == want.shape
        assert np.array_equal(got, want), f"batch {bs}: max diff {np.abs(got - want).max()}"


def test_batched_sampling_equals_per_row_predict_action(setup):
    policy = setup[2]
    _check_rows_equal(policy)
    with pytest.raises(ValueError):
        sample_actions_batched(policy, np.zeros((3, 2, policy.obs_shape[0]), np.float32), [torch.Generator()])


def test_batched_sampling_two_stage_policy_and_mlp_encoder(setup):
    """DemoDiffusion (human net, then robot net) and a learned observation encoder."""
    from pipeline.learning.learning_config import EncoderConfig

    table = setup[3]
    human = table.copy()
    human["embodiment"] = "human"
    human["demo"] = human["demo"].str.replace("robot", "human")
    cfg = TrainConfig(method="demodiffusion", num_steps=3, batch_size=8, progress=False,
                      unet=UNetConfig(down_dims=[16, 32]), optim=OptimConfig(warmup_steps=1),
                      diffusion=DiffusionConfig(num_inference_steps=5),
                      encoder=EncoderConfig(name="lowdim_mlp", hidden_dims=[40], output_dim=24))
    policy = train_policy(build_chunks(pd.concat([table, human], ignore_index=True)), cfg).policy
    assert set(policy.nets) == {"human", "robot"}
    _check_rows_equal(policy, n=10, batch_sizes=(3, 10))


@pytest.mark.parametrize("perception", [{}, {"render_scale": 0.5, "render_samples": 0, "restore_chroma": False}],
                         ids=["default", "cheap"])
def test_batched_rollouts_equal_sequential_with_drop_out(setup, perception):
    world, rig, policy, _ = setup
    task = _quick_success_task()
    cfg = RolloutConfig(timeout_factor=0.35, **perception)  # 32 frames: 4 re-plans
    states = [initial_state(TASK, r, 7) for r in range(4)]
    for state, t in zip(states, (1.0, 2.2, np.inf, 0.5)):  # succeed at different re-plans; one never does
        state["succeed_after_s"] = t
    seq_world = SimWorld(task)
    renderer = make_renderer(seq_world, cfg)
    try:
        seq = [run_rollout(policy, seq_world, renderer, rig, s, rollout=r, seed=r, cfg=cfg, record=True)
               for r, s in enumerate(states)]
    finally:
        renderer.close()
    bat = run_rollouts_batched(policy, task, rig, states, cfg=cfg, record=lambda r: True)
    assert [b.rollout for b in bat] == [0, 1, 2, 3]
    assert seq[0].video_frames[0].shape == (int(480 * cfg.render_scale), int(640 * cfg.render_scale), 3)
    for a, b in zip(seq, bat):
        assert a.to_dict() == b.to_dict()  # success, failure mode, frames, max lift (a float), joint-limit steps
        assert len(a.video_frames) == len(b.video_frames) > 0
        assert all(np.array_equal(x, y) for x, y in zip(a.video_frames, b.video_frames))
    assert [b.success for b in bat] == [True, True, False, True]
    frames = [b.frames for b in bat]
    assert frames[3] < frames[0] < frames[1] < frames[2] == 32  # finished episodes dropped out early


def test_reduced_resolution_rig_and_renderer(setup):
    world, rig = setup[:2]
    half = rig_at_resolution(rig, 320, 240)
    cam, cam2 = rig.cameras["cam0"], half.cameras["cam0"]
    assert (cam2.width, cam2.height) == (320, 240) and rig.cameras["cam0"].width == 640
    # A base-frame point lands on the same spot of the view: u' = (u + 0.5) / 2 - 0.5.
    p = np.array([[0.5, 0.05, 0.1]])
    assert np.allclose((cam.project(p) + 0.5) / 2 - 0.5, cam2.project(p), atol=1e-9)
    r = make_renderer(world, RolloutConfig(render_scale=0.5, render_samples=2))
    try:
        assert r.rgb("cam0").shape == (240, 320, 3) and r.samples == 2
        assert world.model.vis.quality.offsamples == 0 and world.model.vis.global_.offwidth == 640
    finally:
        r.close()


@pytest.fixture(scope="module")
def real_dims_policy(setup):
    """The bench's policy shape: U-Net 32-64-128, 10 DDIM steps, the real push_plate obs/action columns;
    trained briefly (its actions depend on the state, not only on the noise)."""
    cfg = TrainConfig(method="robot_only", num_steps=40, batch_size=16, progress=False,
                      unet=UNetConfig(down_dims=[32, 64, 128]), optim=OptimConfig(warmup_steps=5, lr=1e-3),
                      diffusion=DiffusionConfig(num_inference_steps=10))
    return train_policy(build_chunks(setup[3]), cfg).policy


class _Threads:
    def __init__(self, n):
        self.n = n

    def __enter__(self):
        self.saved = torch.get_num_threads()
        torch.set_num_threads(self.n)

    def __exit__(self, *exc):
        torch.set_num_threads(self.saved)


def test_policy_calls_do_not_depend_on_torch_threads(real_dims_policy):
    """A batch-1 GEMM split over 2 threads sums in another order: every policy call of a rollout runs at 1."""
    policy = real_dims_policy
    rng = np.random.default_rng(3)
    obs = rng.uniform(-1, 1, (3, 2, policy.obs_shape[0])).astype(np.float32)
    gens = lambda: [torch.Generator().manual_seed(s) for s in (5, 6, 7)]  # noqa: E731
    want = sample_actions_batched(policy, obs, gens())
    with _Threads(2):
        assert torch.get_num_threads() == 2
        for i in range(3):
            assert np.array_equal(plan_actions(policy, obs[i], 5 + i), want[i])
            assert np.array_equal(sample_actions_batched(policy, obs[i:i + 1], gens()[i:i + 1])[0], want[i])
        assert np.array_equal(sample_actions_batched(policy, obs, gens()), want)
        assert torch.get_num_threads() == 2  # restored
    # state-dependent: same noise, another observation, another chunk
    assert not np.allclose(plan_actions(policy, obs[0], 5), plan_actions(policy, obs[1], 5), atol=1e-3)


def test_batched_rollouts_equal_sequential_per_replan_real_dims(setup, real_dims_policy, monkeypatch):
    """Per rollout and re-plan: noise seed, observation history, chunk and executed targets; then outcomes.
    Default seeds on both drivers (rollout r is seeded r), torch at 2 threads."""
    world, rig, _, _ = setup
    policy = real_dims_policy
    trace: dict[int, list] = {}
    set_plan, step = rollout_module.Episode.set_plan, rollout_module.Episode.step

    def traced_set_plan(ep, actions):
        trace.setdefault(ep.rollout, []).append(
            ("plan", ep.replan, ep.next_noise_seed(), ep.observation_history().copy(), np.array(actions)))
        set_plan(ep, actions)

    def traced_step(ep):
        out = step(ep)
        trace[ep.rollout].append(("target", ep.frame, ep.target.copy(), ep.gripper_closed))
        return out

    monkeypatch.setattr(rollout_module.Episode, "set_plan", traced_set_plan)
    monkeypatch.setattr(rollout_module.Episode, "step", traced_step)
    task = get_task(TASK)
    cfg = RolloutConfig(timeout_factor=0.35, render_scale=0.5, render_samples=0, restore_chroma=False)  # 4 re-plans
    states = [initial_state(TASK, r, 7) for r in range(3)]
    with _Threads(2):
        renderer = make_renderer(world, cfg)
        try:
            seq = [run_rollout(policy, world, renderer, rig, s, rollout=r, cfg=cfg) for r, s in enumerate(states)]
        finally:
            renderer.close()
        seq_trace, trace = trace, {}
        bat = run_rollouts_batched(policy, task, rig, states, cfg=cfg)
    for r in range(3):
        a, b = seq_trace[r], trace[r]
        plans = [e for e in a if e[0] == "plan"]
        assert len(plans) == 4 and len(a) == len(b)
        for x, y in zip(a, b):
            assert x[:3] == y[:3] if x[0] == "plan" else x[1] == y[1], (r, x[:2], y[:2])
            for u, v in zip(x[2:], y[2:]):
                assert np.array_equal(u, v), f"rollout {r}, {x[0]} {x[1]}: {np.abs(np.asarray(u) - v).max()}"
        assert [p[2] for p in plans] == [rollout_module.noise_seed(r, k) for k in range(4)]
        assert len({p[3].tobytes() for p in plans}) == 4  # the arm moves: every re-plan sees a new state
    assert len({seq_trace[r][0][4].tobytes() for r in range(3)}) == 3
    for a, b in zip(seq, bat):
        assert a.to_dict() == b.to_dict()
