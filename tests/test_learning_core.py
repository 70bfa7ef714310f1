"""Learning core: chunks, normalizer, noising, U-Net, masks, checkpoints, resume, determinism."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch
from torch import nn

from pipeline.errors import DataError
from pipeline.learning import (ChunkConfig, ChunkSet, DiffusionConfig, EncoderConfig, TrainConfig, UNetConfig,
                               build_chunks, chunks_from_parquet, load_checkpoint, load_policy,
                               make_inference_scheduler, make_train_scheduler, masked_denoising_loss, noise_chunks,
                               train_policy)
from pipeline.learning.normalizer import ChunkNormalizer, LimitsNormalizer
from builders.synthetic_strategies import SyntheticSpec, make_two_strategy_frame
from pipeline.learning.training import lr_at
from pipeline.learning.unet import Conv1d, ConvTranspose1d
from pipeline.schema import Q_COLUMNS

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def frame() -> pd.DataFrame:
    return make_two_strategy_frame(SyntheticSpec(n_robot=3, n_human=4, frames=24), seed=3)[0]


def tiny_cfg(method: str = "naive", steps: int = 4, **kw) -> TrainConfig:
    return TrainConfig(method=method, num_steps=steps, batch_size=16, progress=False,
                       unet=UNetConfig(down_dims=[16, 32], n_groups=4, diffusion_step_embed_dim=16),
                       optim=TrainConfig().optim.__class__(warmup_steps=2), **kw)


def test_chunks_pad_like_diffusion_policy():
    q = np.arange(10, dtype=float)[:, None] * np.ones((1, 7))
    table = pd.DataFrame(q, columns=Q_COLUMNS).assign(demo="d0", embodiment="robot", frame=np.arange(10))
    cfg = ChunkConfig(horizon=4, n_obs_steps=2, n_action_steps=2, rotation="rotvec")
    ch = build_chunks(table, cfg)
    # windows start at -(n_obs-1) .. T - H + (n_action-1): T - H + pad_before + pad_after + 1
    assert len(ch) == 10 - 4 + 1 + 1 + 1
    first, last = ch.actions[0, :, 0].tolist(), ch.actions[-1, :, 0].tolist()
    assert ch.obs[0, :, 0].tolist() == [0.0, 0.0]  # first state repeated before the episode
    assert first == [1.0, 1.0, 2.0, 3.0]  # a_t = q_{t+1}, padded with a_0
    assert last == [8.0, 9.0, 9.0, 9.0]  # last action holds q_T-1
    assert ch.frame.tolist() == list(range(len(ch)))
    assert ch.is_robot.all() and ch.state_columns == Q_COLUMNS


def test_default_actions_use_a_continuous_rotation_near_pi():
    from scipy.spatial.transform import Rotation

    # A downward TCP wobbling about x: axis-angle jumps between antipodal vectors, 6D does not.
    angles = np.pi + np.array([-0.02, 0.02, -0.02, 0.02, -0.02, 0.02])[:, None]
    rotvec = Rotation.from_euler("x", angles).as_rotvec()
    table = pd.DataFrame(np.zeros((6, 7)), columns=Q_COLUMNS).assign(demo="d0", embodiment="robot", frame=np.arange(6))
    table[["ee_rotvec_x", "ee_rotvec_y", "ee_rotvec_z"]] = rotvec
    ch = build_chunks(table, ChunkConfig(horizon=4, n_obs_steps=1, n_action_steps=1))
    assert ch.action_columns[3:9] == [f"ee_rot6d_{i}" for i in range(6)]
    six = ch.obs[:, 0, 3:9].numpy()
    assert np.abs(np.diff(six, axis=0)).max() < 0.1  # 0.04 rad steps stay small
    assert np.abs(np.diff(rotvec, axis=0)).max() > 6.0  # while the rotvec flips sign
    R = Rotation.from_rotvec(rotvec).as_matrix()
    assert np.allclose(six, np.concatenate([R[:, :, 0], R[:, :, 1]], axis=1)[:len(six)], atol=1e-6)
    with pytest.raises(ValueError):
        ChunkConfig(rotation="euler").validate()


def test_chunks_pick_object_columns_and_flag_bad_input(frame):
    ch = build_chunks(frame)
    assert ch.state_columns[-3:] == ["obj_target_x", "obj_target_y", "obj_target_z"]
    assert ch.obs.shape[1:] == (2, 13) and ch.actions.shape[1:] == (16, 10)  # 6D rotation by default
    assert set(ch.demos("robot")) == {"robot-000", "robot-001", "robot-002"}
    bad = frame.copy()
    bad.loc[bad.index[30], "ee_pos_y"] = np.nan
    demo = bad.loc[bad.index[30], "demo"]
    with pytest.raises(DataError) as err:
        build_chunks(bad, source="x.parquet")
    assert err.value.demo == demo and err.value.field == "ee_pos_y" and err.value.path == "x.parquet"
    with pytest.raises(DataError, match="column is missing") as err:
        build_chunks(frame.drop(columns=["gripper"]))
    assert err.value.field == "gripper"
    mixed = frame.copy()
    mixed.loc[mixed.index[0], "embodiment"] = "human"
    with pytest.raises(DataError, match="embodiment changes"):
        build_chunks(mixed)
    alien = frame.assign(embodiment="alien")
    with pytest.raises(DataError, match="unknown embodiment"):
        build_chunks(alien)


def test_parquet_entry_point_matches_frame(frame, tmp_path):
    paths = []
    for demo, part in frame.groupby("demo"):
        paths.append(tmp_path / f"{demo}.parquet")
        part.to_parquet(paths[-1], index=False)
    direct = build_chunks(frame)
    via_files = chunks_from_parquet(paths)
    assert torch.equal(direct.actions, via_files.actions) and torch.equal(direct.obs, via_files.obs)
    only = chunks_from_parquet(tmp_path, demos=["robot-001"])
    assert set(only.demo.tolist()) == {"robot-001"}
    with pytest.raises(DataError, match="missing") as err:
        chunks_from_parquet([tmp_path / "nope.parquet"])
    assert "nope.parquet" in str(err.value)


def test_keypoint_state_has_fingertips_one_width_apart(frame):
    ch = build_chunks(frame, ChunkConfig(state_kind="keypoints"))
    cols = ch.state_columns
    tip_a = ch.obs[..., [cols.index(f"kp_tip_a_{a}") for a in "xyz"]]
    tip_b = ch.obs[..., [cols.index(f"kp_tip_b_{a}") for a in "xyz"]]
    grip = ch.obs[..., cols.index("gripper")]
    width = (tip_a - tip_b).norm(dim=-1)
    assert torch.allclose(width, 0.08 * (1 - grip), atol=1e-5)


def test_normalizer_round_trip_and_limits():
    data = torch.randn(50, 16, 4) * torch.tensor([1.0, 5.0, 0.1, 0.0]) + torch.tensor([0.0, 2.0, -1.0, 3.0])
    norm = LimitsNormalizer.fit(data)
    y = norm.normalize(data)
    assert y[..., :3].min() >= -1 - 1e-5 and y[..., :3].max() <= 1 + 1e-5
    assert torch.allclose(y[..., :3].amin(dim=(0, 1)), torch.full((3,), -1.0), atol=1e-5)
    assert torch.allclose(y[..., 3], torch.zeros(()), atol=1e-6)  # constant dim centred, not blown up
    assert torch.allclose(norm.unnormalize(y), data, atol=1e-4)
    back = ChunkNormalizer.from_state_dict(ChunkNormalizer(norm, norm).state_dict())
    assert torch.allclose(back.action.normalize(data), y)
    with pytest.raises(DataError):
        LimitsNormalizer.fit(torch.tensor([[float("nan")]]))


def test_min_span_keeps_sensor_noise_on_a_fixed_object_small():
    # A fixed fork seen through perception: 3.0 m +- 1 mm. Without a span floor its noise fills [-1, 1].
    gen = torch.Generator().manual_seed(0)
    fork = 3.0 + 0.001 * torch.randn(200, 1, generator=gen)
    moving = torch.linspace(0.0, 0.5, 200)[:, None]
    data = torch.cat([fork, moving], dim=1)
    plain = LimitsNormalizer.fit(data).normalize(data)
    floored = LimitsNormalizer.fit(data, min_span=0.1).normalize(data)
    assert plain[:, 0].abs().max() > 0.99  # noise stretched to the full range
    assert floored[:, 0].abs().max() < 0.1  # 1 mm noise stays ~1/20 of the range
    assert torch.allclose(floored[:, 1], plain[:, 1])  # wide features are unchanged
    chunk_norm = ChunkNormalizer.fit(data[:, None], data[:, None])
    assert torch.allclose(chunk_norm.obs.scale, LimitsNormalizer.fit(data, min_span=0.1).scale)


def test_noise_chunks_is_the_ddpm_forward_process():
    sched = make_train_scheduler()
    assert sched.config.num_train_timesteps == 100 and sched.config.beta_schedule == "squaredcos_cap_v2"
    clean, noise = torch.randn(3, 16, 7), torch.randn(3, 16, 7)
    k = torch.tensor([0, 50, 99])
    abar = sched.alphas_cumprod[k][:, None, None]
    expected = abar.sqrt() * clean + (1 - abar).sqrt() * noise
    assert torch.allclose(noise_chunks(sched, clean, k, noise), expected, atol=1e-6)
    with pytest.raises(ValueError):
        noise_chunks(sched, clean, k[:2], noise)


def test_masked_loss_counts_robot_always_and_human_only_past_kstar():
    pred, target = torch.zeros(4, 2, 1), torch.ones(4, 2, 1) * torch.tensor([1.0, 2.0, 3.0, 4.0])[:, None, None]
    k = torch.tensor([10, 10, 60, 99])
    kstar = torch.tensor([0, 50, 50, 100])  # robot (0), human too early, human counted, human never usable
    loss, counted = masked_denoising_loss(pred, target, k, kstar)
    assert counted.tolist() == [True, False, True, False]
    assert loss.item() == pytest.approx((1.0 + 9.0) / 2)  # mean over counted samples only
    none, counted = masked_denoising_loss(pred, target, k, torch.full((4,), 100))
    assert none.item() == 0.0 and not counted.any()
    plain, _ = masked_denoising_loss(pred, target, k, None)
    assert plain.item() == pytest.approx((1 + 4 + 9 + 16) / 4)


def test_lr_warmup_then_cosine():
    cfg = TrainConfig(num_steps=100)
    cfg.optim.warmup_steps, cfg.optim.lr = 10, 1.0
    assert lr_at(0, cfg) == pytest.approx(0.1) and lr_at(9, cfg) == pytest.approx(1.0)
    assert lr_at(55, cfg) == pytest.approx(0.5) and lr_at(100, cfg) == pytest.approx(0.0, abs=1e-9)


def test_gemm_conv_matches_torch_conv():
    torch.manual_seed(0)
    for c_in, c_out, k, stride, pad in [(7, 16, 5, 1, 2), (16, 16, 3, 2, 1), (16, 8, 1, 1, 0)]:
        conv = Conv1d(c_in, c_out, k, stride, pad)
        x = torch.randn(2, c_in, 16)
        with torch.no_grad():
            fast = conv(x)
        assert torch.allclose(fast, nn.functional.conv1d(x, conv.weight, conv.bias, stride, pad), atol=1e-5)
    up = ConvTranspose1d(16, 8, 4, 2, 1)
    x = torch.randn(2, 16, 4)
    with torch.no_grad():
        assert torch.allclose(up(x), nn.functional.conv_transpose1d(x, up.weight, up.bias, 2, 1), atol=1e-5)


def test_fast_ddim_update_equals_ddim_scheduler(frame):
    result = train_policy(build_chunks(frame), tiny_cfg(steps=3))
    obs = build_chunks(frame).obs[:3]
    fast = result.policy.predict_chunk(obs, seed=5)
    reference = result.policy.predict_chunk(obs, seed=5, use_scheduler_step=True)
    assert np.allclose(fast, reference, atol=1e-5)
    assert fast.shape == (3, 16, 10)
    assert result.policy.predict_action(obs[0], seed=5).shape == (8, 10)
    short = result.policy.predict_chunk(obs[0, -1:], seed=5)  # one state: front-padded like training
    assert np.allclose(short, result.policy.predict_chunk(obs[0, -1:].repeat(2, 1), seed=5))


def test_checkpoint_round_trip_and_resume_equal_uninterrupted(frame, tmp_path):
    chunks = build_chunks(frame)
    full = train_policy(chunks, tiny_cfg(steps=6), checkpoint_path=tmp_path / "full.pt")
    first = train_policy(chunks, tiny_cfg(steps=3), checkpoint_path=tmp_path / "half.pt")
    resumed = train_policy(chunks, tiny_cfg(steps=6), resume_from=tmp_path / "half.pt",
                           checkpoint_path=tmp_path / "resumed.pt")
    assert resumed.losses["policy"][:3] == first.losses["policy"]
    assert resumed.losses["policy"] == pytest.approx(full.losses["policy"], abs=1e-6)
    a, b = load_checkpoint(tmp_path / "full.pt"), load_checkpoint(tmp_path / "resumed.pt")
    for name, tensor in a["models"]["policy"].items():
        assert torch.allclose(tensor, b["models"]["policy"][name], atol=1e-6), name
    loaded = load_policy(tmp_path / "full.pt")  # torch.load(weights_only=True) inside
    obs = chunks.obs[:2]
    assert np.allclose(loaded.predict_chunk(obs, seed=1), full.policy.predict_chunk(obs, seed=1), atol=1e-6)
    assert torch.allclose(loaded.normalizer.action.scale, full.policy.normalizer.action.scale)
    assert (tmp_path / "full.pt.json").is_file()
    with pytest.raises(DataError, match="differs"):
        train_policy(chunks, tiny_cfg(steps=6, seed=9), resume_from=tmp_path / "half.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(DataError) as err:
        load_policy(tmp_path / "junk.pt")
    assert "junk.pt" in str(err.value)


def test_same_seed_same_outputs_other_seed_differs(frame):
    chunks = build_chunks(frame)
    a, b = train_policy(chunks, tiny_cfg(steps=4)), train_policy(chunks, tiny_cfg(steps=4))
    c = train_policy(chunks, tiny_cfg(steps=4, seed=1))
    assert a.losses == b.losses and a.losses != c.losses
    obs = chunks.obs[:2]
    assert np.array_equal(a.policy.predict_chunk(obs, seed=3), b.policy.predict_chunk(obs, seed=3))
    assert not np.allclose(a.policy.predict_chunk(obs, seed=3), a.policy.predict_chunk(obs, seed=4))


def test_method_inputs_are_checked(frame):
    chunks = build_chunks(frame)
    with pytest.raises(ValueError, match="feasible_demos"):
        train_policy(chunks, tiny_cfg("filtered"))
    with pytest.raises(DataError) as err:
        train_policy(chunks, tiny_cfg("filtered"), feasible_demos=["robot-000"])
    assert err.value.demo == "robot-000"
    filtered = train_policy(chunks, tiny_cfg("filtered", steps=1), feasible_demos=["human-001"])
    assert filtered.steps == 1
    with pytest.raises(DataError, match="kstar has"):
        train_policy(chunks, tiny_cfg("xdiffusion"), kstar=np.zeros(3))
    with pytest.raises(DataError, match="keypoint"):
        train_policy(chunks, tiny_cfg("pointpolicy"))
    with pytest.raises(ValueError, match="image encoder"):
        train_policy(chunks, tiny_cfg("motiontracks"))
    with pytest.raises(DataError, match="robot"):
        train_policy(chunks.human(), tiny_cfg("naive"))
    kp = build_chunks(frame, ChunkConfig(state_kind="keypoints"))
    assert train_policy(kp, tiny_cfg("pointpolicy", steps=1)).policy.obs_shape == (len(kp.state_columns),)


def test_xdiffusion_counts_fewer_samples_than_naive(frame):
    chunks = build_chunks(frame)
    share_robot = chunks.is_robot.float().mean().item()
    naive = train_policy(chunks, tiny_cfg("naive", steps=4))
    assert naive.counted_fraction["policy"] == 1.0  # naive: every drawn sample is in the loss
    kstar = np.where(chunks.is_robot.numpy(), 0, 50)  # every human chunk usable from k = 50 on
    pairs = train_policy(chunks, tiny_cfg("xdiffusion", steps=4), kstar=kstar)
    # Valid-pair sampling: the share of (chunk, k) pairs with k >= k*: all of the robot's, half of the humans'.
    assert pairs.counted_fraction["policy"] == pytest.approx(share_robot + 0.5 * (1 - share_robot), abs=1e-6)
    masked = train_policy(chunks, tiny_cfg("xdiffusion", steps=20, kstar_sampling="masked"), kstar=kstar)
    # Masked draws: half of each batch robot (always counted), half human with k uniform (counted when k >= 50).
    assert abs(masked.counted_fraction["policy"] - 0.75) < 0.08
    assert masked.counted_fraction["policy"] < naive.counted_fraction["policy"]


def test_valid_pair_sampling_draws_the_masked_objectives_pairs_and_only_those():
    from pipeline.learning.training import _draw_samples, _Stage

    K, n = 100, 4
    kstar = torch.tensor([0, 50, 90, 100])  # robot-like, half usable, late, never usable
    # One embodiment only: the batch is drawn from the pooled samples.
    stage = _Stage("policy", torch.zeros(n, 3), torch.zeros(n, 2, 2), kstar, torch.zeros(n, dtype=torch.bool),
                   None, None, None)
    cfg = tiny_cfg("xdiffusion")
    cfg.batch_size = 200_000
    idx, k = _draw_samples(stage, cfg, K, torch.Generator().manual_seed(0))
    assert (k >= kstar[idx]).all() and (k < K).all() and not (idx == 3).any()
    # Uniform over the 100 + 50 + 10 valid pairs: chunk shares 100:50:10, k uniform within each.
    share = torch.bincount(idx, minlength=n).double() / len(idx)
    assert torch.allclose(share[:3], torch.tensor([100, 50, 10], dtype=torch.float64) / 160, atol=0.01)
    assert abs(k[idx == 1].double().mean().item() - 74.5) < 0.5
    # The masked draws, kept where k >= k*, have the same distribution.
    cfg.kstar_sampling = "masked"
    midx, mk = _draw_samples(stage, cfg, K, torch.Generator().manual_seed(1))
    kept = mk >= kstar[midx]
    mshare = torch.bincount(midx[kept], minlength=n).double() / int(kept.sum())
    assert torch.allclose(share, mshare, atol=0.01)
    assert 0.35 < kept.double().mean().item() < 0.45  # 160 of 400 pairs: the masked draws waste ~60 %
    stage.kstar = torch.full((n,), K)
    cfg.kstar_sampling = "valid_pairs"
    with pytest.raises(DataError, match="k\\* = K"):
        _draw_samples(stage, cfg, K, torch.Generator().manual_seed(0))


def test_batches_hold_the_robot_fraction_and_humans_draw_valid_pairs():
    from pipeline.learning.training import _draw_samples, _Stage

    K = 100
    is_robot = torch.tensor([True, False, False, False, False, False, False, False, False, False])
    kstar = torch.tensor([0, 0, 50, 50, 90, 90, 100, 100, 100, 100])
    stage = _Stage("policy", torch.zeros(10, 3), torch.zeros(10, 2, 2), kstar, is_robot, None, None, None)
    cfg = tiny_cfg("xdiffusion")
    cfg.batch_size = 10_000
    idx, k = _draw_samples(stage, cfg, K, torch.Generator().manual_seed(0))
    assert int(is_robot[idx].sum()) == 5_000  # robot_fraction = 0.5, though robot is 10 % of the chunks
    assert (k >= kstar[idx]).all() and not (kstar[idx] == 100).any()
    cfg.robot_fraction = None  # pooled: the robot share follows the data (valid pairs: 100 of 320)
    idx, _ = _draw_samples(stage, cfg, K, torch.Generator().manual_seed(0))
    assert abs(is_robot[idx].double().mean().item() - 100 / 320) < 0.02
    stage.kstar = torch.where(is_robot, 0, K)  # no human pair usable: robot only
    cfg.robot_fraction = 0.5
    idx, _ = _draw_samples(stage, cfg, K, torch.Generator().manual_seed(0))
    assert is_robot[idx].all()


def test_xdiffusion_sampling_modes_train_and_report_the_counted_share(frame):
    chunks = build_chunks(frame)
    kstar = np.where(chunks.is_robot.numpy(), 0, 50)
    pairs = train_policy(chunks, tiny_cfg("xdiffusion", steps=2), kstar=kstar)
    expected = (chunks.is_robot.float() + 0.5 * (~chunks.is_robot).float()).mean().item()
    assert abs(pairs.counted_fraction["policy"] - expected) < 1e-6
    masked = train_policy(chunks, tiny_cfg("xdiffusion", steps=2, kstar_sampling="masked"), kstar=kstar)
    assert masked.counted_fraction["policy"] < 1
    with pytest.raises(ValueError, match="kstar_sampling"):
        train_policy(chunks, tiny_cfg("xdiffusion", kstar_sampling="sometimes"), kstar=kstar)


def test_demodiffusion_runs_human_net_first_then_robot(frame):
    chunks = build_chunks(frame)
    run = train_policy(chunks, tiny_cfg("demodiffusion", steps=2))
    policy = run.policy
    assert set(policy.nets) == {"human", "robot"} and set(run.losses) == {"human", "robot"}
    stages = [policy._stage_for_step(i, 10) for i in range(10)]
    assert stages == ["human"] * 6 + ["robot"] * 4
    policy.cfg.demodiffusion_human_fraction = 0.3
    assert [policy._stage_for_step(i, 10) for i in range(10)].count("human") == 3
    assert policy.predict_chunk(chunks.obs[0]).shape == (16, 10)


class TinyImageEncoder(nn.Module):
    """Stand-in for the segmentation stage's GroupNorm CNN: proves the encoder hook end to end."""

    def __init__(self, obs_shape, n_obs_steps, cfg):
        super().__init__()
        self.conv = nn.Sequential(nn.Conv2d(obs_shape[0], 4, 3, 2, 1), nn.GroupNorm(2, 4), nn.Mish(),
                                  nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.output_dim = 4 * n_obs_steps

    def forward(self, obs):
        b, t = obs.shape[:2]
        return self.conv(obs.flatten(0, 1)).view(b, t * 4)


def test_image_encoder_plugs_into_motiontracks_and_classifier(frame, monkeypatch):
    from pipeline.learning import ClassifierConfig, train_classifier
    from pipeline.learning import encoders

    monkeypatch.setitem(encoders.ENCODERS, "test_tiny_image", lambda shape, n, cfg: TinyImageEncoder(shape, n, cfg))
    monkeypatch.setattr(encoders, "IMAGE_ENCODERS", encoders.IMAGE_ENCODERS | {"test_tiny_image"})
    low = build_chunks(frame)
    images = torch.rand(len(low), 2, 3, 8, 8)
    chunks = ChunkSet(images, low.actions, low.is_robot, low.demo, low.frame, [], low.action_columns)
    cfg = tiny_cfg("motiontracks", steps=2, encoder=EncoderConfig(name="test_tiny_image"))
    run = train_policy(chunks, cfg)
    assert run.policy.normalizer.obs is None  # images pass through un-normalized
    assert run.policy.predict_chunk(images[0]).shape == (16, 10)
    clf = train_classifier(chunks, ClassifierConfig(variant="state_conditioned", num_steps=2, progress=False,
                                                    encoder=EncoderConfig(name="test_tiny_image")),
                           evaluate=False)
    assert clf.model(torch.zeros(2, dtype=torch.long), torch.zeros(2, 16, 10), images[:2]).shape == (2,)


def test_inference_scheduler_is_ddim_with_configured_steps():
    sched = make_inference_scheduler(DiffusionConfig(num_inference_steps=10))
    assert type(sched).__name__ == "DDIMScheduler" and len(sched.timesteps) == 10
    # trailing spacing: the reverse process starts at the high-noise end K-1, where human chunks train
    assert sched.timesteps.tolist() == list(range(99, 0, -10))
