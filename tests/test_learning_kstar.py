"""Embodiment classifier, k* annotation and the X-Diffusion objective on a two-strategy set.

Robot chunks follow strategy A; human chunks are half A-like (jitter, speed changes, wider starts)
and half strategy B (descend first, roll the wrist). B must get clearly higher k* than A-like
chunks, and the xdiffusion mask must keep sampled actions closer to A than naive co-training.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from pipeline.errors import DataError
from pipeline.learning import (ChunkConfig, ChunkSet, ClassifierConfig, KStarConfig, TrainConfig, UNetConfig,
                               annotate_kstar, ema_along_k, kstar_from_curves, plot_accuracy_per_k, plot_loss_curves,
                               plot_usable_fraction, probability_curves, split_demos, train_classifier,
                               usable_fraction)
from builders.strategy_studies import kstar_summary, make_study_data, objective_study
from pipeline.learning.classifier import grid_logit_blocks as _grid_logits
from pipeline.learning.noise import make_train_scheduler, noise_chunks
from builders.synthetic_strategies import SyntheticSpec

torch.set_num_threads(1)
SPEC = SyntheticSpec(n_robot=6, n_human=24, frames=32)
CHUNK = ChunkConfig(horizon=16, n_obs_steps=2, n_action_steps=8, rotation="rotvec")  # synthetic q: no flip


@pytest.fixture(scope="module")
def study():
    chunks, strategy_of = make_study_data(SPEC, seed=0, chunk_cfg=CHUNK)
    clf = train_classifier(chunks, ClassifierConfig(num_steps=600, hidden_dims=[128, 128], progress=False, seed=0))
    ks = annotate_kstar(clf, chunks, KStarConfig(num_draws=2))
    return chunks, strategy_of, clf, ks


def test_b_chunks_get_clearly_higher_kstar_than_a_like(study):
    chunks, strategy_of, clf, ks = study
    assert clf.config.variant == "action_only"  # the evidence-based default (docs/learning.md)
    summary = kstar_summary(ks, strategy_of)
    assert summary["auroc"] >= 0.9, summary
    assert summary["median_kstar_b"] > summary["median_kstar_a_like"] + 30


def test_classifier_split_is_by_demo_and_accuracy_falls_toward_chance(study):
    chunks, _, clf, _ = study
    assert not set(clf.train_demos) & set(clf.val_demos)
    assert {d.split("-")[0] for d in clf.val_demos} == {"robot", "human"}
    acc = clf.val_accuracy["balanced"]
    assert acc.shape == (100,)
    assert abs(acc[-5:].mean() - 0.5) < 0.1  # pure noise: nothing to tell apart
    assert acc[20:60].mean() > acc[-5:].mean() + 0.15  # B is recognisable at moderate noise
    train, val = split_demos(chunks, 0.2, seed=1)
    assert sorted(train + val) == chunks.demos()


def test_kstar_result_covers_every_human_chunk_with_full_curves(study, tmp_path):
    chunks, _, _, ks = study
    human = chunks.human()
    assert ks.curves.shape == (len(human), 100) and ks.raw_curves.shape == ks.curves.shape
    assert np.array_equal(ks.kstar, kstar_from_curves(ks.curves))  # the paper rule on the curves it stores
    aligned = ks.kstar_for(chunks)
    assert np.all(aligned[chunks.is_robot.numpy()] == 0)
    assert np.array_equal(aligned[~chunks.is_robot.numpy()], ks.kstar)
    # Half the human chunks are A-like (usable by mid k), half B (usable only near pure noise): 0.5 at k = 50.
    assert abs(ks.usable_fraction[50] - 0.5) < 0.1 and ks.usable_fraction[-1] > 0.9
    saved = pd.read_parquet(ks.save(tmp_path / "kstar.parquet"))
    assert list(saved.columns[:3]) == ["demo", "frame", "kstar"] and saved.shape[1] == 103
    with pytest.raises(DataError, match="no k"):
        ks.kstar_for(ChunkSet(chunks.obs[:1], chunks.actions[:1], torch.tensor([False]),
                              np.array(["ghost"], dtype=object), np.array([0])))
    for name, path in [("acc", plot_accuracy_per_k({"action_only": study[2].val_accuracy}, tmp_path / "a.png")),
                       ("use", plot_usable_fraction({"x": ks.usable_fraction}, tmp_path / "u.png")),
                       ("loss", plot_loss_curves({"clf": study[2].losses}, tmp_path / "l.png"))]:
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name


def test_batched_grid_equals_per_k_forward(study):
    chunks, _, clf, _ = study
    human = chunks.human().subset(np.arange(5))
    # Re-create the grid's noise: same generator, same draw order.
    (sl, logits, _), = list(_grid_logits(clf, human, num_draws=3, seed=7, chunks_per_batch=8))
    gen = torch.Generator().manual_seed(7)
    clean = clf.normalizer.action.normalize(human.actions)
    obs = clf.normalizer.normalize_obs(human.obs)
    noise = torch.randn((5 * 100 * 3, 16, 7), generator=gen).view(5, 100, 3, 16, 7)
    sched = make_train_scheduler()
    with torch.no_grad():
        for k in (0, 37, 99):  # the slow way: one forward per k
            ks = torch.full((5 * 3,), k)
            rows = clean[:, None].expand(5, 3, 16, 7).reshape(-1, 16, 7)
            noisy = noise_chunks(sched, rows, ks, noise[:, k].reshape(-1, 16, 7))
            slow = clf.model(ks, noisy, obs[:, None].expand(5, 3, 2, obs.shape[-1]).reshape(-1, 2, obs.shape[-1]))
            assert torch.allclose(slow.view(5, 3), logits[:, k], atol=1e-4)
    decision, raw = probability_curves(clf, human, num_draws=3, seed=7)
    assert np.allclose(decision, raw)  # action_only: no prior to remove
    assert np.allclose(raw, torch.sigmoid(logits).mean(-1).numpy(), atol=1e-6)


def test_kstar_rules_on_hand_made_curves():
    curves = np.array([[0.1, 0.6, 0.3, 0.7, 0.8],  # paper: first >= 0.5 at k=1; monotone: stays from 3
                       [0.1, 0.2, 0.3, 0.4, 0.45],  # never reaches 0.5: k* = K
                       [0.5, 0.5, 0.5, 0.5, 0.5]])
    assert kstar_from_curves(curves).tolist() == [1, 5, 0]
    assert kstar_from_curves(curves, rule="monotone", monotone_eps=0.05).tolist() == [3, 4, 0]
    assert kstar_from_curves(curves, rule="monotone", monotone_eps=0.0).tolist() == [3, 5, 0]
    assert usable_fraction(np.array([0, 2, 5]), 5).tolist() == pytest.approx([1 / 3, 1 / 3, 2 / 3, 2 / 3, 2 / 3])
    smooth = ema_along_k(curves, 0.5)
    expected = curves.copy()
    for k in range(1, 5):
        expected[:, k] = 0.5 * expected[:, k - 1] + 0.5 * curves[:, k]
    assert np.allclose(smooth, expected)
    with pytest.raises(ValueError):
        kstar_from_curves(curves, rule="other")


def test_state_conditioned_classifier_hits_the_state_prior_pitfall():
    """Human starts are wider than the robot's: the paper's classifier rejects A-like humans there."""
    chunks, strategy_of = make_study_data(SPEC, seed=1, chunk_cfg=CHUNK)
    cfg = dict(num_steps=1200, hidden_dims=[128, 128], progress=False, seed=0)
    found = {}
    for variant in ("state_conditioned", "action_only"):
        clf = train_classifier(chunks, ClassifierConfig(variant=variant, **cfg), evaluate=False)
        found[variant] = kstar_summary(annotate_kstar(clf, chunks, KStarConfig(num_draws=1)), strategy_of)
    assert found["state_conditioned"]["never_used_a_like"] > 0.4, found
    assert found["action_only"]["never_used_a_like"] < 0.1


def test_xdiffusion_keeps_sampled_actions_closer_to_a_than_naive(study):
    chunks, _, _, ks = study
    cfg = TrainConfig(num_steps=300, batch_size=64, progress=False, chunk=CHUNK,
                      unet=UNetConfig(down_dims=[32, 64], n_groups=8, diffusion_step_embed_dim=32))
    cfg.optim.lr, cfg.optim.warmup_steps, cfg.optim.ema_power = 2e-3, 30, 0.5
    result = objective_study(chunks, SPEC, cfg, kstar=ks.kstar_for(chunks), methods=("naive", "xdiffusion"))
    naive, xdiff = result["naive"], result["xdiffusion"]
    assert xdiff["dist_to_a"] < naive["dist_to_a"] - 0.05, result
    assert xdiff["fraction_b_like"] < naive["fraction_b_like"] - 0.3, result


def test_chunk_relative_classifier_ignores_where_a_chunk_lies(study, tmp_path):
    """action_frame="chunk_relative": shifting a chunk's TCP positions leaves the logit unchanged (absolute does
    not), orientation still counts, and the frame survives save/load."""
    from pipeline.learning.classifier import ClassifierResult, EmbodimentClassifier, position_dims

    chunks, _, clf, _ = study
    dims = position_dims(chunks.action_columns)
    assert len(dims) == 3
    torch.manual_seed(0)
    noisy = torch.randn(8, chunks.horizon, chunks.action_dim)
    shifted = noisy.clone()
    shifted[..., dims] += torch.tensor([0.7, -0.4, 0.2])
    turned = noisy.clone()
    turned[..., [d for d in range(chunks.action_dim) if d not in dims][0]] += 0.5
    obs, k = chunks.obs[:8], torch.full((8,), 10)
    cfg = ClassifierConfig(hidden_dims=[32, 32], action_frame="chunk_relative", progress=False)
    relative = EmbodimentClassifier(chunks.horizon, chunks.action_dim, chunks.obs_shape, chunks.obs.shape[1], cfg,
                                    100, dims).eval()
    with torch.no_grad():
        assert torch.allclose(relative(k, noisy, obs), relative(k, shifted, obs), atol=1e-5)
        assert not torch.allclose(relative(k, noisy, obs), relative(k, turned, obs), atol=1e-3)
        assert not torch.allclose(clf.model(k, noisy, obs), clf.model(k, shifted, obs), atol=1e-3)
    with pytest.raises(DataError, match="position"):
        EmbodimentClassifier(chunks.horizon, chunks.action_dim, chunks.obs_shape, chunks.obs.shape[1], cfg, 100, ())
    trained = train_classifier(chunks, ClassifierConfig(num_steps=50, hidden_dims=[32, 32], progress=False,
                                                        action_frame="chunk_relative"), evaluate=False)
    trained.save(tmp_path / "clf")
    loaded = ClassifierResult.load(tmp_path / "clf")
    assert loaded.model.action_frame == "chunk_relative" and loaded.model.position_dims == dims
    with torch.no_grad():
        assert torch.allclose(loaded.model(k, shifted, obs), trained.model(k, noisy, obs), atol=1e-5)


def _turning_rot6d_chunk(H: int = 16):
    """(columns, H, t, positions (H, 3), rotations (H, 3, 3), chunk(positions, rotations) -> (H, 10) rot6d rows):
    a tool moving and turning smoothly along a chunk, for the classifier's action-frame tests."""
    from scipy.spatial.transform import Rotation

    from pipeline.learning.data import q_columns

    t = np.linspace(0, 1, H)
    pos = np.stack([0.5 + 0.1 * t, 0.05 * t ** 2, 0.2 - 0.1 * t], axis=1)
    rots = Rotation.from_euler("xyz", np.stack([np.pi + 0.2 * t, 0.1 * t, 0.3 + 0.4 * t], axis=1)).as_matrix()

    def chunk(positions, rotations):
        return np.concatenate([positions, rotations[:, :, 0], rotations[:, :, 1], np.ones((H, 1))], axis=1)

    return q_columns("rot6d"), H, t, pos, rots, chunk


def test_yaw_aligned_classifier_ignores_heading_and_place_but_sees_tilt():
    """action_frame="yaw_aligned": a chunk turned about the vertical and moved reads the same; tilted, it does not."""
    from scipy.spatial.transform import Rotation

    from pipeline.learning.classifier import EmbodimentClassifier, position_dims, rotation_dims
    from pipeline.learning.normalizer import LimitsNormalizer

    columns, H, t, pos, rots, chunk = _turning_rot6d_chunk()

    turn = Rotation.from_euler("z", 1.1).as_matrix()
    tilt = Rotation.from_euler("x", 0.4).as_matrix()
    base = chunk(pos, rots)
    turned = chunk(pos @ turn.T + [0.1, -0.2, 0.05], turn @ rots)
    tilted = chunk(pos, tilt @ rots)
    limits = LimitsNormalizer.fit(torch.tensor(np.stack([base, turned, tilted]), dtype=torch.float32))
    cfg = ClassifierConfig(hidden_dims=[32, 32], action_frame="yaw_aligned", progress=False)
    model = EmbodimentClassifier(H, len(columns), (4,), 2, cfg, 100, position_dims(columns),
                                 rotation_dims(columns)).eval()
    model.set_action_limits(limits.scale, limits.offset)
    rows = limits.normalize(torch.tensor(np.stack([base, turned, tilted]), dtype=torch.float32))
    with torch.no_grad():
        logits = model(torch.zeros(3, dtype=torch.long), rows, torch.zeros(3, 2, 4))
    assert torch.allclose(logits[0], logits[1], atol=1e-4)
    assert not torch.allclose(logits[0], logits[2], atol=1e-3)
    with pytest.raises(DataError, match="6D rotation"):
        EmbodimentClassifier(H, len(columns), (4,), 2, cfg, 100, position_dims(columns), ())


def test_motion_only_classifier_ignores_how_the_tool_is_held_but_sees_how_it_turns():
    """action_frame="motion_only": the whole chunk's tool tilted (about the horizontal axis across its first heading)
    or held turned about its first x axis reads the same, yaw_aligned does not; a chunk that turns differently does."""
    from scipy.spatial.transform import Rotation

    from pipeline.learning.classifier import EmbodimentClassifier, position_dims, rotation_dims
    from pipeline.learning.normalizer import LimitsNormalizer

    columns, H, t, pos, rots, chunk = _turning_rot6d_chunk()

    first_x = rots[0, :, 0]
    across = np.array([-first_x[1], first_x[0], 0.0])
    tilt = Rotation.from_rotvec(0.5 * across / np.linalg.norm(across)).as_matrix()  # keeps the first heading
    about_x = Rotation.from_rotvec(0.7 * first_x).as_matrix()
    faster = Rotation.from_euler("xyz", np.stack([np.pi + 0.6 * t, 0.1 * t, 0.3 + 0.4 * t], axis=1)).as_matrix()
    rows_np = np.stack([chunk(pos, rots), chunk(pos, tilt @ rots), chunk(pos, about_x @ rots), chunk(pos, faster)])
    limits = LimitsNormalizer.fit(torch.tensor(rows_np, dtype=torch.float32))
    rows = limits.normalize(torch.tensor(rows_np, dtype=torch.float32))

    def features(frame):
        cfg = ClassifierConfig(hidden_dims=[32, 32], action_frame=frame, progress=False)
        model = EmbodimentClassifier(H, len(columns), (4,), 2, cfg, 100, position_dims(columns),
                                     rotation_dims(columns)).eval()
        model.set_action_limits(limits.scale, limits.offset)
        with torch.no_grad():
            return model.action_features(rows)

    motion, yaw = features("motion_only"), features("yaw_aligned")
    assert torch.allclose(motion[0], motion[1], atol=1e-5) and torch.allclose(motion[0], motion[2], atol=1e-5)
    assert (motion[0] - motion[3]).abs().max() > 0.1
    assert (yaw[0] - yaw[1]).abs().max() > 0.1 and (yaw[0] - yaw[2]).abs().max() > 0.1
    with pytest.raises(DataError, match="6D rotation"):
        EmbodimentClassifier(H, len(columns), (4,), 2, ClassifierConfig(action_frame="motion_only"), 100,
                             position_dims(columns), ())


def test_smoothed_classifier_reads_a_jittered_chunk_as_its_smooth_one():
    """smooth_window: zero-mean jitter that alternates every step (the retargeted hand's tell) averages out, the
    chunk's slow motion stays, and the grid path reads what forward reads."""
    from pipeline.learning.classifier import EmbodimentClassifier

    H, A = 16, 4
    cfg = ClassifierConfig(hidden_dims=[32, 32], smooth_window=2, progress=False)
    model = EmbodimentClassifier(H, A, (4,), 2, cfg, 100).eval()
    t = torch.linspace(-1, 1, H)
    slow = torch.stack([t, t ** 2, 0.5 * t, torch.ones(H)], dim=1)
    jitter = 0.2 * torch.tensor([(-1) ** i for i in range(H)], dtype=torch.float32)[:, None].expand(H, A)
    features = model.action_features(torch.stack([slow, slow + jitter]))
    assert torch.allclose(features[0, :-1], features[1, :-1], atol=1e-6)  # every full window cancels the jitter
    assert torch.allclose(features[0, :-1], 0.5 * (slow[:-1] + slow[1:]), atol=1e-6)
    plain = EmbodimentClassifier(H, A, (4,), 2, ClassifierConfig(hidden_dims=[32, 32], progress=False), 100)
    assert not torch.allclose(plain.action_features(slow + jitter), plain.action_features(slow))
    noisy = torch.randn(3, 2, 5, H, A)
    with torch.no_grad():
        grid = model.grid_logits(noisy, torch.tensor([0, 50]), torch.zeros(3, 2, 4))
        one = model(torch.full((5,), 50), noisy[1, 1], torch.zeros(5, 2, 4))
    assert torch.allclose(grid[1, 1], one, atol=1e-5)
    with pytest.raises(ValueError, match="smooth_window"):
        ClassifierConfig(smooth_window=-1).validate()
