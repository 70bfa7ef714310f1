"""Multi-process policy training (torchrun, gloo on CPU) against the single-process run with the same global batch
and seed: losses and weights agree to float32 summation order, and the artifact loads and predicts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import pandas as pd

from pipeline.io.store import OutputStore
from pipeline.learning import ChunkSet, TrainConfig, UNetConfig, build_chunks, load_policy, train_policy
from pipeline.learning.distributed import _shares, torchrun_command, train_policy_ddp
from pipeline.learning.kstar import KStarResult
from pipeline.learning.store_training import train_from_store
from pipeline.learning.training import method_training_inputs, train_method
from pipeline.learning.policy import DiffusionPolicy
from builders.synthetic_strategies import SyntheticSpec, make_two_strategy_frame

torch.set_num_threads(1)

# Same samples, noise and initial weights: the only difference is the order of float32 sums in the gradient
# all-reduce. Measured: max per-step loss difference 1.8e-7 over 400 steps (batch 32, xdiffusion).
LOSS_TOLERANCE = 1e-5
WEIGHT_TOLERANCE = 1e-5


def _cfg(method: str, steps: int) -> TrainConfig:
    return TrainConfig(method=method, num_steps=steps, batch_size=30, progress=False, checkpoint_every=20,
                       unet=UNetConfig(down_dims=[16, 32], n_groups=4, diffusion_step_embed_dim=16),
                       optim=TrainConfig().optim.__class__(warmup_steps=5))


@pytest.fixture(scope="module")
def chunks():
    return build_chunks(make_two_strategy_frame(SyntheticSpec(n_robot=3, n_human=4, frames=24), seed=3)[0])


def test_batch_shares_cover_the_global_batch():
    shares = _shares(30, 4)
    assert sorted(s.stop - s.start for s in shares) == [7, 7, 8, 8]
    assert shares[0].start == 0 and shares[-1].stop == 30
    assert all(a.stop == b.start for a, b in zip(shares, shares[1:]))
    cmd = torchrun_command("/tmp/job", 2)
    assert "--nproc-per-node=2" in cmd and "--master-addr=127.0.0.1" in cmd
    with pytest.raises(ValueError, match="rdzv_endpoint"):
        torchrun_command("/tmp/job", 2, nnodes=2)


@pytest.mark.parametrize("method", ["xdiffusion", "demodiffusion"])
def test_two_processes_match_single_process(chunks, method, tmp_path):
    cfg = _cfg(method, 40)
    K = cfg.diffusion.num_train_timesteps
    kstar = None
    if method == "xdiffusion":  # a spread of k*, so the mask removes part of every batch
        kstar = np.where(chunks.is_robot.numpy(), 0, np.random.default_rng(0).integers(0, K, len(chunks)))
    single = train_policy(chunks, cfg, kstar=kstar)
    ddp = train_policy_ddp(chunks, cfg, 2, kstar=kstar, checkpoint_path=tmp_path / "ddp.pt",
                           job_dir=tmp_path / "job", timeout=120)

    assert ddp.losses.keys() == single.losses.keys()
    for stage in single.losses:
        a, b = np.asarray(single.losses[stage]), np.asarray(ddp.losses[stage])
        assert a.shape == b.shape == (40,)
        assert np.abs(a - b).max() < LOSS_TOLERANCE, stage
        assert abs(a[-10:].mean() - b[-10:].mean()) < LOSS_TOLERANCE
        assert a[-10:].mean() < a[:5].mean()  # it did train
        mine, theirs = dict(single.policy.nets[stage].named_parameters()), dict(ddp.policy.nets[stage].named_parameters())
        assert max(float((mine[k] - theirs[k]).abs().max()) for k in mine) < WEIGHT_TOLERANCE
    assert ddp.counted_fraction == pytest.approx(single.counted_fraction)

    # The artifact is the single-process one: save/load and the checkpoint both predict like the trained policy.
    folder = ddp.policy.save(tmp_path / "policy")
    loaded = DiffusionPolicy.load(folder)
    obs = chunks.obs[:3]
    expected = single.policy.predict_chunk(obs, seed=5)
    assert loaded.predict_chunk(obs, seed=5).shape == expected.shape == (3, cfg.chunk.horizon, chunks.action_dim)
    own = ddp.policy.predict_chunk(obs, seed=5)
    # The artifact round-trips exactly; against the single-process policy, 10 DDIM steps amplify the ~4e-7 weight
    # difference (float32 sum order) by a few hundred times.
    assert np.allclose(loaded.predict_chunk(obs, seed=5), own, atol=1e-6)
    assert np.allclose(load_policy(tmp_path / "ddp.pt").predict_chunk(obs, seed=5), own, atol=1e-6)
    assert np.allclose(own, expected, atol=5e-4)
    assert (tmp_path / "job" / "result" / "result.json").is_file()


def test_more_processes_than_samples_is_refused(chunks):
    cfg = _cfg("naive", 2)
    cfg.batch_size = 1
    with pytest.raises(ValueError, match="at most one per sample"):
        train_policy_ddp(chunks, cfg, 2, timeout=120)


def test_cli_trains_from_the_store_on_two_processes(chunks, tmp_path):
    from click.testing import CliRunner

    from pipeline.cli import main
    from pipeline.cli.train_commands import register
    from pipeline.io.store import OutputStore

    if "train" not in main.commands:
        register(main)
    OutputStore(tmp_path / "out").write_table("training_chunks", "toy_task", chunks.to_arrow())
    args = ["train", "--method", "naive", "--task", "toy_task", "--nproc", "2", "--outputs", str(tmp_path / "out"),
            "--preset", "ci", "--set", "policy.num_steps=6", "--set", "policy.batch_size=8",
            "--set", "policy.unet.down_dims=[16,32]", "--set", "policy.unet.n_groups=4"]
    result = CliRunner().invoke(main, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    assert "nproc=2 steps=6" in result.output
    policy = DiffusionPolicy.load(tmp_path / "out" / "cli" / "policy_naive" / "toy_task")
    assert policy.predict_chunk(chunks.obs[:2], seed=1).shape[0] == 2
    missing = CliRunner().invoke(main, ["train", "--method", "xdiffusion", "--task", "toy_task", "--outputs",
                                        str(tmp_path / "out"), "--preset", "ci"])
    assert missing.exit_code != 0 and "kstar_annotations" in str(missing.exception)


def _kstar_result(chunks, K: int) -> KStarResult:
    """A spread of k* over the human chunks (the stored kstar_annotations frame's shape)."""
    human = ~chunks.is_robot.numpy()
    ks = np.random.default_rng(1).integers(0, K, int(human.sum()))
    curves = pd.DataFrame(np.zeros((len(ks), K)), columns=[f"p_{k:03d}" for k in range(K)])
    frame = pd.DataFrame({"demo": np.asarray(chunks.demo, dtype=object)[human].astype(str),
                          "frame": np.asarray(chunks.frame)[human], "kstar": ks})
    return KStarResult.from_frame(pd.concat([frame, curves], axis=1))


def _assert_same_artifact(single, ddp):
    assert ddp.losses.keys() == single.losses.keys()
    for stage in single.losses:
        assert np.abs(np.asarray(single.losses[stage]) - np.asarray(ddp.losses[stage])).max() < LOSS_TOLERANCE
        mine = dict(single.policy.nets[stage].named_parameters())
        theirs = dict(ddp.policy.nets[stage].named_parameters())
        assert mine.keys() == theirs.keys()
        assert max(float((mine[k] - theirs[k]).abs().max()) for k in mine) < WEIGHT_TOLERANCE
    assert ddp.counted_fraction == pytest.approx(single.counted_fraction)


@pytest.mark.parametrize("method, by_feasibility", [("xdiffusion_replay", "drop_infeasible"), ("filtered", "")])
def test_train_method_nproc_two_gives_the_single_process_artifact(chunks, method, by_feasibility, tmp_path):
    """train_method is the one entry: nproc=2 runs the same method-table selection (k*, the replay prior, feasible
    demos, kstar_by_feasibility) as nproc=1, then torchrun, and gives the same policy."""
    cfg = _cfg(method, 8)
    cfg.kstar_by_feasibility = by_feasibility
    human = chunks.demos("human")
    feasible = {d: i % 2 == 0 for i, d in enumerate(human)}  # half the human demos pass the replay
    kstar = _kstar_result(chunks, cfg.diffusion.num_train_timesteps) if method != "filtered" else None
    ks, demos = method_training_inputs(chunks, cfg, kstar=kstar, feasible=feasible)
    assert demos == sorted(d for d, ok in feasible.items() if ok)
    assert (ks is None) == (method == "filtered")

    single = train_method(chunks, cfg, kstar=kstar, feasible=feasible)
    ddp = train_method(chunks, cfg, kstar=kstar, feasible=feasible, nproc=2, job_dir=tmp_path / "job", timeout=180)
    _assert_same_artifact(single, ddp)
    if method == "xdiffusion_replay":
        # drop_infeasible and the replay prior moved the counted share: the selection reached the torchrun ranks
        plain = _cfg(method, 8)
        assert train_method(chunks, plain, kstar=kstar, feasible=feasible).counted_fraction \
            != pytest.approx(ddp.counted_fraction)
    with pytest.raises(ValueError, match="needs k"):
        train_method(chunks, _cfg("xdiffusion", 2), nproc=2)
    with pytest.raises(ValueError, match="snapshot_steps"):
        train_method(chunks, _cfg("naive", 2), nproc=2, snapshot_steps=[1])


def test_train_from_store_is_train_method_on_the_stored_fan_in(chunks, tmp_path):
    """The one store path (assets, bench, `xdiff train`): the stored chunk table, its feasible demos and the stored
    k* give the policy train_method gives on them; a missing k* table is named."""
    from pipeline.config import load_config

    store = OutputStore(tmp_path / "out")
    store.write_table("training_chunks", "toy_task", chunks.to_arrow())
    run_cfg = load_config("ci", {"policy.num_steps": 4, "policy.batch_size": 8, "policy.unet.down_dims": [16, 32],
                                 "policy.unet.n_groups": 4, "policy.progress": False})
    with pytest.raises(Exception, match="kstar_annotations"):
        train_from_store(store, run_cfg, "xdiffusion", "toy_task")
    kstar = _kstar_result(chunks, run_cfg.policy.diffusion.num_train_timesteps)
    store.write_table("kstar_annotations", "toy_task", kstar.to_frame())
    trained = train_from_store(store, run_cfg, "xdiffusion", "toy_task")
    stored = ChunkSet.from_arrow(store.read_table("training_chunks", "toy_task"))
    direct = train_method(stored, run_cfg.train_config("xdiffusion"), kstar=kstar)
    assert len(trained.chunks) == len(chunks) and trained.demos_without_images is None
    for name, net in direct.policy.nets.items():
        theirs = dict(trained.result.policy.nets[name].named_parameters())
        assert all(torch.equal(p, theirs[k]) for k, p in net.named_parameters())


def test_torchrun_resumes_a_checkpoint_like_one_process(chunks, tmp_path):
    """resume_from on the torchrun path: the ranks restore the checkpoint (weights, optimizer, EMA, random state)
    and continue as the single process does."""
    start = train_method(chunks, _cfg("naive", 4), checkpoint_path=tmp_path / "part.pt")
    assert start.checkpoint is not None
    cfg = _cfg("naive", 8)
    single = train_method(chunks, cfg, resume_from=tmp_path / "part.pt")
    ddp = train_method(chunks, cfg, resume_from=tmp_path / "part.pt", nproc=2, timeout=180)
    assert len(ddp.losses["policy"]) == 8
    _assert_same_artifact(single, ddp)
