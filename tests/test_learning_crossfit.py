"""Cross-fitted and calibrated embodiment classifiers, symmetric robot copies and the xdiffusion_replay row (issue 31)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pipeline.errors import DataError
from pipeline.learning import (ChunkConfig, ChunkSet, ClassifierConfig, KStarConfig, TrainConfig, UNetConfig,
                               annotate_kstar, probability_curves, train_classifier)
from pipeline.learning.calibration import fit_calibration, kstar_of, platt_fit, reliability
from pipeline.learning.classifier import ClassifierResult, heldout_logits, make_folds
from pipeline.learning.data import q_columns
from builders.strategy_studies import kstar_summary, make_study_data
from pipeline.learning.kstar import KStarResult, fold_probability_curves
from pipeline.learning.methods import METHOD_TABLE
from pipeline.learning.symmetry import TASK_SYMMETRIES, mirror_columns, symmetric_copy, task_of_demos
from builders.synthetic_strategies import SyntheticSpec
from pipeline.learning.training import build_stages, train_method

torch.set_num_threads(1)
SPEC = SyntheticSpec(n_robot=6, n_human=24, frames=32)
CHUNK = ChunkConfig(horizon=16, n_obs_steps=2, n_action_steps=8, rotation="rotvec")
SMALL = dict(hidden_dims=[64, 64], progress=False, seed=0)


@pytest.fixture(scope="module")
def study():
    chunks, strategy_of = make_study_data(SPEC, seed=0, chunk_cfg=CHUNK)
    clf = train_classifier(chunks, ClassifierConfig(num_steps=300, cross_fit_folds=3, calibrate="platt", **SMALL))
    return chunks, strategy_of, clf


def test_cross_fitting_never_scores_a_robot_chunk_with_a_classifier_that_trained_on_its_demo(study, tmp_path):
    chunks, _, clf = study
    folds = make_folds(chunks, clf.config)
    assert len(folds) == len(clf.models) == 3 and len(clf.folds) == 3
    robot = chunks.is_robot.numpy()
    held_by = np.full(len(chunks), -1)
    for j, fold in enumerate(folds):
        assert not (fold.heldout & fold.train).any()
        trained_on = set(chunks.demo[fold.train].tolist())
        assert not trained_on & set(chunks.demo[fold.heldout].tolist())  # whole demos: none trains the fold
        assert (held_by[fold.heldout] == -1).all()  # no chunk is held out twice
        held_by[fold.heldout] = j
    assert (held_by >= 0).all()  # every chunk is held out once
    for demo in chunks.demos("robot"):  # every robot demo trains some fold
        assert any(demo in set(chunks.demo[f.train].tolist()) for f in folds)
    index, fold_of, logits = heldout_logits(clf, chunks, folds, num_draws=1, seed=3)
    assert sorted(index.tolist()) == list(range(len(chunks)))
    for i, j in zip(index, fold_of):
        assert chunks.demo[i] not in set(chunks.demo[folds[j].train].tolist())
    assert clf.heldout_robot_kstar.shape == (int(robot.sum()),)
    assert set(np.unique(clf.heldout_robot_fold)) == {0, 1, 2}
    # The folds' classifiers differ (each trained on its own share), and a human chunk's p is their mean.
    human = chunks.human().subset(np.arange(6))
    per_fold, _ = fold_probability_curves(clf, human, num_draws=2, seed=5)
    mean, _ = probability_curves(clf, human, num_draws=2, seed=5)
    assert not np.allclose(per_fold[0], per_fold[1])
    assert np.allclose(mean, per_fold.mean(0), atol=1e-6)
    # Every fold and the calibration survive save/load.
    clf.save(tmp_path / "clf")
    loaded = ClassifierResult.load(tmp_path / "clf")
    assert len(loaded.models) == 3 and np.allclose(loaded.calibration["b"], clf.calibration["b"])
    again, _ = probability_curves(loaded, human, num_draws=2, seed=5)
    assert np.allclose(again, mean, atol=1e-6)
    assert np.array_equal(loaded.heldout_robot_kstar, clf.heldout_robot_kstar)


def test_calibrated_cross_fitted_kstar_keeps_heldout_robot_at_zero_and_ranks_strategies(study):
    chunks, strategy_of, clf = study
    summary = clf.heldout_summary()
    assert summary["heldout_robot_kstar0_share"] >= 0.95 and summary["folds"] == 3 and summary["calibrated"]
    assert 0.0 <= clf.calibration_check["kstar0_share"] <= 1.0 and len(clf.calibration_check["kstar0_share_per_fold"]) == 3
    ks = annotate_kstar(clf, chunks, KStarConfig(num_draws=2))
    found = kstar_summary(ks, strategy_of)
    assert found["auroc"] >= 0.9 and found["median_kstar_b"] > found["median_kstar_a_like"] + 30, found
    assert ks.fold_kstar_std.shape == ks.kstar.shape and ks.fold_usable_fraction.shape == (3, 100)
    back = KStarResult.from_frame(ks.to_frame())
    assert np.allclose(back.fold_kstar_std, ks.fold_kstar_std)
    groups = clf.reliability["groups"]
    assert {"uncalibrated, all k", "calibrated, all k", "calibrated, k 0-24"} <= set(groups)
    assert sum(groups["calibrated, all k"]["count"]) == len(chunks) * 100


def _identical_chunks(n_demos: int = 16, frames: int = 40, seed: int = 0) -> ChunkSet:
    """Demos drawn from one distribution; half of them (at random) labelled robot."""
    rng = np.random.default_rng(seed)
    H, obs, actions, demo, frame, robot = 8, [], [], [], [], []
    labels = rng.permutation(np.arange(n_demos) % 2 == 0)
    for d in range(n_demos):
        start, velocity = rng.normal(0, 0.3, 3), rng.normal(0, 0.02, 3)
        path = start + velocity * np.arange(frames + H)[:, None] + rng.normal(0, 0.01, (frames + H, 3))
        for t in range(frames):
            actions.append(path[t + 1:t + 1 + H])
            obs.append(path[max(t - 1, 0):t + 1] if t else np.stack([path[0], path[0]]))
            demo.append(f"{'robot' if labels[d] else 'human'}-{d:03d}")
            frame.append(t)
            robot.append(bool(labels[d]))
    return ChunkSet(torch.tensor(np.array(obs), dtype=torch.float32), torch.tensor(np.array(actions), dtype=torch.float32),
                    torch.tensor(robot), np.array(demo, dtype=object), np.array(frame),
                    ["x", "y", "z"], ["ee_pos_x", "ee_pos_y", "ee_pos_z"])


def test_calibration_on_identically_distributed_embodiments_gives_kstar_zero_to_both():
    chunks = _identical_chunks()
    cfg = ClassifierConfig(num_steps=200, cross_fit_folds=4, calibrate="platt", **SMALL)
    clf = train_classifier(chunks, cfg)
    assert clf.heldout_robot_kstar.size == int(chunks.is_robot.sum())
    assert np.mean(clf.heldout_robot_kstar == 0) >= 0.95
    ks = annotate_kstar(clf, chunks, KStarConfig(num_draws=2))
    assert np.mean(ks.kstar == 0) >= 0.95, np.bincount(ks.kstar)


def test_platt_fit_recovers_a_known_temperature_and_the_offset_reaches_the_robot_coverage():
    """z | robot ~ N(1, 1), z | human ~ N(-1, 1): the balanced log-odds is 2 z. A classifier reporting 6 z is
    over-confident by 3, so Platt gives a = 1/3, b = 0 (robot and human weigh equally, whatever their counts)."""
    rng = np.random.default_rng(0)
    n, K = 6000, 2
    is_robot = rng.random(n) < 0.3
    z = np.where(is_robot, 1.0, -1.0)[:, None] + rng.normal(0, 1.0, (n, K))
    a, b = platt_fit(6.0 * z[:, :, None], is_robot)
    assert a == pytest.approx([1 / 3, 1 / 3], abs=0.03) and np.abs(b).max() < 0.1
    # Robot logits mostly negative: the offset lifts just enough of them over p = 0.5.
    robot_logits = rng.normal(-2.0, 1.0, (200, 3, 2))
    human_logits = rng.normal(-3.0, 1.0, (200, 3, 2))
    labels = np.r_[np.ones(200, bool), np.zeros(200, bool)]
    cal = fit_calibration(np.concatenate([robot_logits, human_logits]), labels, 0.95)
    share = np.mean(kstar_of(robot_logits, cal) == 0)
    assert 0.95 <= share <= 0.97 and (cal["offset"] >= 0).all() and cal["offset"][0] > 0
    assert np.allclose(cal["b"], cal["platt_b"] + cal["offset"])
    rel = reliability(np.concatenate([robot_logits, human_logits]), labels, cal)
    assert len(rel["bin_edges"]) == 11 and set(rel["groups"]["calibrated, k 0-0"]) == {"predicted", "observed", "count"}
    with pytest.raises(DataError, match="both embodiments"):
        fit_calibration(robot_logits, np.ones(200, bool), 0.95)


def test_a_single_robot_demo_task_gets_kstar_from_held_out_time_blocks():
    """1 robot + 3 human demos (make demo's failing case): the robot demo's last time block is held out, so the
    held-out accuracy, the check's figure and k* exist; cross-fitting cuts it into one time block per fold."""
    chunks, _ = make_study_data(SPEC, seed=0, chunk_cfg=CHUNK)
    one = chunks.select_demos([chunks.demos("robot")[0]] + chunks.demos("human")[:3])
    clf = train_classifier(one, ClassifierConfig(num_steps=40, hidden_dims=[32, 32], progress=False))
    (fold,) = clf.folds
    robot_demo = one.demos("robot")[0]
    first, last = fold["heldout_blocks"][robot_demo]
    assert fold["heldout_robot_chunks"] > 0 and fold["train_robot_chunks"] > 0 and last == int(one.frame.max())
    assert np.isfinite(clf.val_accuracy["balanced"]).all()
    ks = annotate_kstar(clf, one, KStarConfig(num_draws=1))
    assert len(ks.kstar) == int((~one.is_robot).sum())
    crossed = train_classifier(one, ClassifierConfig(num_steps=40, hidden_dims=[32, 32], progress=False,
                                                     cross_fit_folds=2, calibrate="platt"))
    assert len(crossed.models) == 2
    spans = [f["heldout_blocks"][robot_demo] for f in crossed.folds]
    assert spans[0][1] < spans[1][0]  # two disjoint blocks of the one robot demo
    folds = make_folds(one, crossed.config)
    frames = np.asarray(one.frame)
    for f in folds:  # a fold trains on no robot chunk within the purge gap of its held-out block
        held, train = f.heldout & one.is_robot.numpy(), f.train & one.is_robot.numpy()
        gap = np.abs(frames[train][:, None] - frames[held][None, :]).min()
        assert gap > 0
    assert np.mean(crossed.heldout_robot_kstar == 0) >= 0.95
    robot = one.is_robot.numpy()
    tiny = one.subset(~robot | (np.asarray(one.frame) == 0))  # a robot "demo" of one chunk cannot be cut in two
    with pytest.raises(DataError, match="too short"):
        make_folds(tiny, ClassifierConfig(cross_fit_folds=2))


def _bottle_chunk(yaw: float, xy, along: float = 0.01) -> np.ndarray:
    """The bottle expert's waypoint poses for a start as (waypoints, 10) rows of q_columns("rot6d")."""
    from pipeline.sim.tasks.bottle_upright import _pinch_and_turn

    state = {"neck_yaw": yaw, "bottle_xy": list(xy)}
    rows = []
    for w in _pinch_and_turn(state, along=along):
        R = w.pose[:3, :3]
        rows.append([*w.pose[:3, 3], *R[:, 0], *R[:, 1], float(w.gripper_closed)])
    return np.array(rows)


def test_symmetric_copy_is_the_bottle_expert_of_the_mirrored_start():
    """Mirrored in the robot's x-z plane, the expert's pinch-and-turn from (x, y, yaw) is its pinch-and-turn from
    (x, -y, -yaw): the wrist turns the other way, and the copy says exactly that."""
    mirror = TASK_SYMMETRIES["bottle_upright"]
    columns = q_columns("rot6d")
    for yaw, xy in [(1.5, (0.5, 0.02)), (1.3, (0.55, -0.04))]:
        robot = _bottle_chunk(yaw, xy)
        mirrored_start = _bottle_chunk(-yaw, (xy[0], -xy[1]))
        assert np.abs(robot - mirrored_start).max() > 0.5  # a different motion...
        assert np.allclose(mirror_columns(robot, columns, mirror), mirrored_start, atol=1e-9)  # ...the symmetry's
    turn = _bottle_chunk(1.5, (0.5, 0.0))
    copy = mirror_columns(turn, columns, mirror)
    for row in copy:  # still rotations
        x, y = row[3:6], row[6:9]
        assert abs(np.linalg.norm(x) - 1) < 1e-9 and abs(x @ y) < 1e-9
    # On a ChunkSet: states and actions mirrored, demo ids tagged; an unknown column is refused by name.
    obs_cols = [*columns, "obj_bottle_x", "obj_bottle_y", "obj_bottle_z"]
    obs = np.concatenate([turn[:2], np.tile([[0.5, 0.03, 0.03]], (2, 1))], axis=1)[None]
    chunks = ChunkSet(torch.tensor(obs, dtype=torch.float32), torch.tensor(turn[None], dtype=torch.float32),
                      torch.tensor([True]), np.array(["bottle_upright-robot-0000"], dtype=object), np.array([0]),
                      obs_cols, columns)
    twin = symmetric_copy(chunks, mirror)
    assert twin.demo[0].endswith("~mirror") and twin.obs[0, 0, -2].item() == pytest.approx(-0.03)
    assert np.allclose(twin.actions[0].numpy(), copy, atol=1e-6)
    with pytest.raises(DataError, match="trk_cam0"):
        mirror_columns(np.zeros((2, 1)), ["trk_cam0_tip_u"], mirror)
    assert task_of_demos(["bottle_upright-robot-0000", "bottle_upright-human-0003"]) == "bottle_upright"
    assert task_of_demos(["robot-000"]) is None


def test_symmetric_copies_train_the_classifier_only_where_the_task_has_a_symmetry():
    chunks, _ = make_study_data(SyntheticSpec(n_robot=3, n_human=4, frames=24), seed=2,
                                chunk_cfg=ChunkConfig(horizon=8, n_obs_steps=2, n_action_steps=4))
    cfg = ClassifierConfig(num_steps=5, hidden_dims=[16, 16], progress=False, symmetric_copies=True)
    with_copies = train_classifier(chunks, cfg, task="bottle_upright", evaluate=False)
    assert with_copies.symmetry == TASK_SYMMETRIES["bottle_upright"].name
    plain = train_classifier(chunks, cfg, task="push_plate", evaluate=False)
    assert plain.symmetry == ""
    same = train_classifier(chunks, ClassifierConfig(num_steps=5, hidden_dims=[16, 16], progress=False),
                            evaluate=False)
    for a, b in zip(plain.model.state_dict().values(), same.model.state_dict().values()):
        assert torch.equal(a, b)  # no symmetry: the option changes nothing
    assert any(not torch.equal(a, b) for a, b in zip(with_copies.model.state_dict().values(),
                                                    same.model.state_dict().values()))


def test_xdiffusion_replay_gives_kstar_zero_exactly_to_replay_feasible_demos():
    spec = METHOD_TABLE["xdiffusion_replay"]
    assert spec.asset == "policy_xd_replay" and len(spec.asset) <= 18 and spec.needs_kstar and spec.needs_feasible
    assert "by hand" in spec.description and "replay" in spec.description
    assert METHOD_TABLE["xdiffusion"].kstar_prior == "" and not METHOD_TABLE["xdiffusion"].needs_feasible
    chunks, _ = make_study_data(SyntheticSpec(n_robot=2, n_human=4, frames=24), seed=4,
                                chunk_cfg=ChunkConfig(horizon=8, n_obs_steps=2, n_action_steps=4))
    human = chunks.human()
    rng = np.random.default_rng(0)
    classifier_k = rng.integers(1, 101, len(human))  # never 0, so a 0 can only come from the replay
    frame = KStarResult(human.demo.copy(), human.frame.copy(), classifier_k, np.zeros((len(human), 100)),
                        np.zeros((len(human), 100)), np.zeros(100), KStarConfig(), "action_only")
    feasible_demos = human.demos()[:2]
    feasible = {d: d in feasible_demos for d in human.demos()}
    cfg = TrainConfig(method="xdiffusion_replay", num_steps=1, batch_size=8, progress=False,
                      chunk=ChunkConfig(horizon=8, n_obs_steps=2, n_action_steps=4),
                      unet=UNetConfig(down_dims=[8, 16], n_groups=4, diffusion_step_embed_dim=8))
    aligned = frame.kstar_for(chunks)
    stages, _, _ = build_stages(chunks, cfg, aligned, feasible_demos)
    ks = stages[0].kstar.numpy()
    on_feasible = np.isin(chunks.demo, feasible_demos)
    robot = chunks.is_robot.numpy()
    assert (ks[on_feasible] == 0).all() and (ks[robot] == 0).all()
    assert np.array_equal(ks[~on_feasible & ~robot], aligned[~on_feasible & ~robot])
    assert (ks[~on_feasible & ~robot] > 0).all()
    paper, _, _ = build_stages(chunks, dataclasses.replace(cfg, method="xdiffusion"), aligned)
    assert np.array_equal(paper[0].kstar.numpy()[~robot], aligned[~robot])  # the paper's row is unchanged
    run = train_method(chunks, cfg, kstar=frame, feasible=feasible)
    assert run.steps == 1 and np.isfinite(run.losses["policy"]).all()
    with pytest.raises(ValueError, match="feasible_demos"):
        build_stages(chunks, cfg, aligned, None)
