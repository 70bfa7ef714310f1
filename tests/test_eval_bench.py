"""CI-sized smoke test of the paper bench, end to end: generate a tiny data set, run the geometry
chain and perception, train every method for a few steps, roll out, write the report, resume."""

import json

import numpy as np
import pytest

from pipeline.eval.bench import BenchConfig, auroc, run_paper_bench
from pipeline.eval.report import claims_check, summarize, target_check, wilson, write_report
from pipeline.learning import METHODS
from training_helpers import TrainingStopped, stopping_after_checkpoint


def test_spearman_permutation_p_is_exact():
    from pipeline.eval.report import spearman_permutation_p

    assert abs(spearman_permutation_p([1, 2, 3, 4, 5], [2, 4, 6, 8, 10]) - 1 / 120) < 1e-12
    assert spearman_permutation_p([1, 2, 3, 4, 5], [10, 8, 6, 4, 2]) == 1.0
    # rho 0.9 over 5: the identity and the 4 adjacent swaps reach >= 0.9
    assert abs(spearman_permutation_p([1, 2, 3, 4, 5], [2, 1, 3, 4, 5]) - 5 / 120) < 1e-12


def test_wilson_and_auroc():
    p, lo, hi = wilson(5, 10)
    assert p == 0.5 and 0.18 < lo < 0.25 and 0.75 < hi < 0.82
    assert wilson(0, 4)[1] == 0.0
    assert auroc([3, 4, 1, 2], [True, True, False, False]) == 1.0
    assert auroc([1, 1], [True, False]) == 0.5


def _entry(success: list, collision: list | None = None) -> dict:
    """One (method, seed) result over starts 0..n-1 with the given per-start success (and table contact)."""
    collision = collision or [False] * len(success)
    return {"successes": int(sum(success)), "rollouts": len(success),
            "outcomes": [{"rollout": r, "success": bool(s), "failure_mode": None if s else "timeout",
                          "collision": bool(c), "joint_limit_steps": 0, "frames": 100}
                         for r, (s, c) in enumerate(zip(success, collision))]}


def _first(n: int, k: int) -> list:
    return [True] * k + [False] * (n - k)


def test_target_check_needs_best_below_the_ceiling_and_a_paired_margin():
    # X-Diffusion succeeds on a superset of naive's starts: a paired margin of +25 points whose CI excludes 0.
    res = {"tasks": {t: {"methods": {"robot_only": {"0": _entry(_first(40, 8))}, "naive": {"0": _entry(_first(40, 12))},
                                     "xdiffusion": {"0": _entry(_first(40, x))}},
                         "calibration": {"expert": _entry(_first(40, 40))}}
                     for t, x in (("a", 24), ("b", 20))}}
    check = target_check(summarize(res), ["robot_only", "naive", "xdiffusion"], res)
    assert check["best_on_every_task"] and check["best_baseline"] == "naive"
    assert abs(check["margin_points"] - 25.0) < 1e-9 and check["ci_excludes_zero"] and check["met"]
    assert check["margin_ci_points"][0] > 10 and not any(check["at_ceiling"].values())
    # Task b at the ceiling (expert 50 %, X-Diffusion 50 %) no longer needs X-Diffusion to be best there.
    res["tasks"]["b"]["methods"]["naive"]["0"] = _entry(_first(40, 22))
    res["tasks"]["b"]["calibration"]["expert"] = _entry(_first(40, 20))
    check = target_check(summarize(res), ["robot_only", "naive", "xdiffusion"], res)
    assert check["at_ceiling"]["b"] and not check["best_on_every_task"] and check["best_below_ceiling"]


def test_claims_check_judges_each_claim_on_paired_outcomes():
    n = 40
    coll_naive = _first(n, 16)  # naive hits the table on 16 of 40 starts, X-Diffusion on 2 of them
    res = {"tasks": {}}
    for t, (ro, nv, fi, xd, used) in {"a": (4, 8, 20, 24, 0.6), "b": (6, 8, 8, 10, 0.3), "c": (2, 4, 5, 12, 0.5)}.items():
        res["tasks"][t] = {
            "methods": {"robot_only": {"0": _entry(_first(n, ro))}, "naive": {"0": _entry(_first(n, nv), coll_naive)},
                        "filtered": {"0": _entry(_first(n, fi))},
                        "xdiffusion": {"0": _entry(_first(n, xd), _first(n, 2))}},
            "classifier": {"0": {"usable_fraction": [used] * 100, "auroc_kstar_chunk": 0.8, "auroc_kstar_demo": 0.9,
                                 "auroc_kstar_demo_lo": 0.7 if t != "b" else 0.45, "auroc_kstar_demo_hi": 0.97}}}
    # b: X-Diffusion succeeds on starts 4..13, robot-only on 0..5 (10 vs 6, discordant 8 vs 4): not resolved.
    res["tasks"]["b"]["methods"]["xdiffusion"]["0"] = _entry([4 <= r < 14 for r in range(n)], _first(n, 2))
    summary = summarize(res)
    claims = claims_check(res, summary, ["robot_only", "naive", "filtered", "xdiffusion"])
    c2 = claims["naive_executes_infeasible_motion"]
    assert c2["holds"] and abs(c2["average_diff_points"] - 35.0) < 1e-9 and c2["average_ci_points"][0] > 0
    assert abs(c2["rates"]["a"]["naive"] - 0.4) < 1e-9
    fvn = claims["filtered_beats_naive"]
    assert fvn["per_task"]["a"]["separated"] and not fvn["per_task"]["b"]["separated"]
    assert abs(fvn["average_diff_points"] - 100 * (12 + 0 + 1) / 3 / n) < 1e-9
    pos = claims["positive_transfer_every_task"]
    assert not pos["holds"] and pos["per_task"]["a"]["separated"] and not pos["per_task"]["b"]["separated"]
    use = claims["gain_tracks_usage"]  # gains 50, 10, 25 points against usage 0.6, 0.3, 0.5: rho = 1
    assert abs(use["spearman_rho"] - 1.0) < 1e-9 and abs(use["spread"] - 0.3) < 1e-9
    # ...but with 3 tasks one pairing in 3! = 6 reaches rho = 1 by chance: p = 1/6, not significant.
    assert abs(use["permutation_p"] - 1 / 6) < 1e-12 and not use["holds"]
    assert not claims["feasible_chunks_get_lower_kstar"]["holds"]  # b's CI reaches below 0.5
    res["tasks"]["b"]["classifier"]["0"]["auroc_kstar_demo_lo"] = 0.6
    assert claims_check(res, summary, ["robot_only", "naive", "filtered", "xdiffusion"])[
        "feasible_chunks_get_lower_kstar"]["holds"]


def test_expert_replay_succeeds_and_a_constant_pose_fails():
    """The bench test with a known outcome: the expert's logged actions, replayed through the rollout executor from
    the bench's dev starts, close the drawer every time; a policy that holds its start pose never does."""
    from pipeline.eval.bench import BENCH_SEED
    from pipeline.eval.expert_replay import constant_pose_actions, expert_replay, run_open_loop
    from pipeline.eval.starts import initial_state
    from pipeline.runtime.config import RolloutConfig
    from pipeline.sim.scene import SimWorld
    from pipeline.sim.tasks import get_task

    point = expert_replay("close_drawer", BENCH_SEED, 3)
    assert point["expert_successes"] == 3 and point["successes"] == 3
    assert all(o["failure_mode"] is None and o["frames"] < 112 for o in point["outcomes"])  # before the time-out
    world, cfg = SimWorld(get_task("close_drawer")), RolloutConfig()
    for r in range(3):
        state = initial_state("close_drawer", r, BENCH_SEED)
        res = run_open_loop(world, state, constant_pose_actions("close_drawer", state), cfg=cfg, rollout=r)
        assert not res.success and res.failure_mode == "timeout" and res.frames == 112  # 1.4 x 8 s at 10 Hz
        assert not res.collision and res.joint_limit_steps == 0


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    cfg = BenchConfig(tasks=["push_plate"], methods=list(METHODS), seeds=1, rollouts=2, robot_demos=1,
                      human_demos=2, workers=1, videos=1, timeout_factor=0.1, cache_dir=str(root / "cache"),
                      ledger_dir=str(root / "ledger"),
                      progress=False, preset="ci", oracle_demos=1,
                      overrides={"policy.num_steps": 3, "classifier.num_steps": 3, "policy.batch_size": 8,
                                 "policy.optim.warmup_steps": 1, "policy.diffusion.num_inference_steps": 2,
                                 "image_policy.num_steps": 2,
                                 # the two scoop demos of this tiny set lose the hand in 39 % of frames (issue 13)
                                 "quality.max_non_finite": 0.5})
    results = run_paper_bench(cfg, command="pytest smoke", log=lambda m: None)
    return cfg, results, root


def test_smoke_only_bench_runs_every_stage_end_to_end(smoke):
    """A smoke test: every stage runs and the report holds what it should. Its policies train for 3 steps and roll
    out for 0.9 s, so no success rate here says anything about a method (`test_expert_replay_succeeds_and_a_constant
    _pose_fails` is the bench test whose outcome is known)."""
    cfg, results, root = smoke
    task = results["tasks"]["push_plate"]
    assert set(task["methods"]) == set(METHODS)
    frames = int(round(cfg.timeout_factor * 9.0 * 10))  # push_plate: 9 s episodes at 10 Hz
    for method, seeds in task["methods"].items():
        entry = seeds["0"]
        outcomes = entry["outcomes"]
        assert entry["rollouts"] == 2 and [o["rollout"] for o in outcomes] == [0, 1]
        assert entry["successes"] == sum(o["success"] for o in outcomes) == 0, method  # 0.9 s: no push ends
        assert [o["frames"] for o in outcomes] == [frames, frames], method  # ...so each ran to its time-out
    assert "0" in task["classifier"] and len(task["classifier"]["0"]["usable_fraction"]) == 100
    calib = task["calibration"]
    assert {"expert", "robot_only_narrow", "oracle"} <= set(calib)
    assert calib["expert"]["rollouts"] == 2 and calib["expert"]["successes"] == 2  # the expert, on dev starts 0, 1
    assert calib["oracle"]["successes"] == 0 and [o["frames"] for o in calib["oracle"]["outcomes"]] == [frames] * 2
    assert "Calibration points" in write_report(results, root / "calib")["md"].read_text()
    paths = write_report(results, root / "docs")
    md = paths["md"].read_text()
    assert "| push_plate |" in md and "pytest smoke" in md and "git revision" in md and "paper's claims" in md
    assert "Paired comparisons" in md and "outcomes" in json.loads(paths["json"].read_text())["tasks"]["push_plate"]
    data = json.loads(paths["json"].read_text())
    assert data["tasks"]["push_plate"]["methods"]["xdiffusion"]["0"]["rollouts"] == 2
    assert set(data["claims"]) == {"xdiffusion_best_by_16_points", "xdiffusion_replay_best_by_16_points",
                                   "naive_executes_infeasible_motion", "filtered_beats_naive",
                                   "positive_transfer_every_task", "gain_tracks_usage",
                                   "feasible_chunks_get_lower_kstar"}
    # The replay row is judged against the baselines only, never against the paper's X-Diffusion.
    assert data["claims"]["xdiffusion_replay_best_by_16_points"]["best_baseline"] not in ("xdiffusion",
                                                                                           "xdiffusion_replay")
    # results.json carries the calibration points with every rollout.
    calibration = data["tasks"]["push_plate"]["calibration"]
    assert {"expert", "robot_only_narrow", "oracle"} <= set(calibration)
    assert all(len(p["outcomes"]) == p["rollouts"] == 2 for p in calibration.values())
    for key in ("table", "bars", "usable", "gain", "classifier"):
        assert paths[key].is_file() and paths[key].stat().st_size > 1000
    assert (root / "docs" / "results_rollouts_push_plate.png").is_file()


def test_a_report_from_the_ledger_keeps_the_rollout_figure_it_cannot_redraw(smoke, tmp_path):
    """Rollout frames live in the local cache only: a report regenerated where some method's frames are missing
    keeps the figure already there and says so; with every method's frames it draws the figure afresh."""
    import copy

    import cv2

    _, results, root = smoke
    drawn = cv2.imread(str(root / "docs" / "results_rollouts_push_plate.png"))
    partial = copy.deepcopy(results)
    partial["tasks"]["push_plate"]["methods"]["naive"]["0"].pop("videos")
    earlier = tmp_path / "results_rollouts_push_plate.png"
    cv2.imwrite(str(earlier), np.full((40, 60, 3), 7, np.uint8))
    before = earlier.read_bytes()
    md = write_report(partial, tmp_path)["md"].read_text()
    assert earlier.read_bytes() == before
    assert "Kept from the run that drew them" in md and "push_plate." in md
    assert "![results_rollouts_push_plate.png](results_rollouts_push_plate.png)" in md

    fresh = tmp_path / "fresh"
    md = write_report(partial, fresh)["md"].read_text()  # nothing to keep: the rows it has, one fewer
    assert "Kept from" not in md
    assert cv2.imread(str(fresh / "results_rollouts_push_plate.png")).shape[0] < drawn.shape[0]
    md = write_report(results, tmp_path)["md"].read_text()  # every method's frames: drawn afresh
    assert earlier.read_bytes() != before and "Kept from" not in md


def test_smoke_bench_resumes_from_cache(smoke):
    cfg, results, root = smoke
    again = run_paper_bench(cfg, command="pytest smoke", log=lambda m: None)
    for method, seeds in again["tasks"]["push_plate"]["methods"].items():
        assert seeds["0"].get("cached")
        assert seeds["0"]["successes"] == results["tasks"]["push_plate"]["methods"][method]["0"]["successes"]


def test_smoke_bench_resumes_from_the_committed_ledger_alone(smoke, monkeypatch):
    """A fresh clone has the ledger but no data cache: the report comes back without generating any data."""
    import dataclasses

    from pipeline.eval import bench

    cfg, results, root = smoke
    fresh = dataclasses.replace(cfg, cache_dir=str(root / "empty-cache"))
    monkeypatch.setattr(bench, "_task_data", lambda *a, **k: (_ for _ in ()).throw(AssertionError("data generated")))
    again = run_paper_bench(fresh, command="pytest smoke", log=lambda m: None)
    task, before = again["tasks"]["push_plate"], results["tasks"]["push_plate"]
    for method, seeds in task["methods"].items():
        assert [o["success"] for o in seeds["0"]["outcomes"]] == \
            [o["success"] for o in before["methods"][method]["0"]["outcomes"]]
    assert task["data"] == before["data"]
    assert task["calibration"]["expert"]["successes"] == before["calibration"]["expert"]["successes"]
    assert task["classifier"]["0"]["usable_fraction"] == before["classifier"]["0"]["usable_fraction"]
    assert not (root / "empty-cache").exists()


def test_bench_table_is_the_asset_graphs_table_on_the_same_raw_data(smoke, tmp_path):
    """One pipeline: the bench's training table for a task equals the one the asset graph builds from the same raw
    files (same demos kept, same rows, same columns, same values)."""
    import pyarrow.parquet as pq

    from assets_defs.run import materialize_all
    from pipeline.eval.bench_data import prepare_task_data

    cfg, _, root = smoke
    raw = root / "cache" / "push_plate" / "gen" / "raw"
    summary = materialize_all(raw, tmp_path / "out", tmp_path / "home", mode="in_process", preset=cfg.preset,
                              overrides={**cfg.overrides, "quality.min_classifier_accuracy": 0.0},
                              log=lambda _: None)
    assert "training_chunks" in {a for r in summary.runs for a in r.assets}
    graph = pq.read_table(tmp_path / "out" / "training_chunks" / "push_plate.parquet")
    bench = prepare_task_data("push_plate", root / "cache", cfg.run_config(), robot_demos=1, human_demos=2, workers=1,
                              progress=False, log=lambda _: None).task_chunks("lowdim").to_arrow()
    assert graph.schema.metadata == bench.schema.metadata  # shapes, state and action columns
    assert graph.column_names == bench.column_names
    assert sorted(set(graph.column("demo").to_pylist())) == sorted(set(bench.column("demo").to_pylist()))
    assert graph.num_rows == bench.num_rows > 0
    for name in graph.column_names:
        assert graph.column(name).to_pylist() == bench.column(name).to_pylist(), name


def test_paired_comparisons_pair_by_start_and_find_the_best_baseline():
    from pipeline.eval.report import paired_comparisons

    def entry(successes):
        return {"0": {"successes": sum(successes), "rollouts": len(successes),
                      "outcomes": [{"rollout": r, "success": bool(v), "failure_mode": None if v else "timeout"}
                                   for r, v in enumerate(successes)]}}

    x = [1] * 8 + [0] * 2
    res = {"tasks": {"a": {"methods": {"xdiffusion": entry(x), "naive": entry([1] * 2 + [0] * 8),
                                       "robot_only": entry([0] * 10)}},
                     "b": {"methods": {"xdiffusion": entry(x), "naive": entry(x), "robot_only": entry([0] * 10)}}}}
    out = paired_comparisons(res, ["robot_only", "naive", "xdiffusion"])
    naive = out["per_method"]["naive"]
    assert naive["per_task"]["a"]["diff_points"] == 60 and naive["per_task"]["b"]["diff_points"] == 0
    assert naive["per_task"]["a"]["reference_only"] == 6 and naive["per_task"]["a"]["other_only"] == 0
    assert abs(naive["per_task"]["a"]["mcnemar_p"] - 2 * 0.5 ** 6) < 1e-12
    assert naive["per_task"]["b"]["ci_points"] == [0.0, 0.0]  # identical outcomes: no spread
    assert out["best_baseline"] == "naive" and abs(out["margin_over_best"]["average_points"] - 30) < 1e-9
    lo, hi = out["margin_over_best"]["average_ci_points"]
    assert 0 < lo < 30 < hi
    # Power: task a has 6/10 X-Diffusion-only starts, b none; n = z^2 (Var_a + Var_b) / (T^2 h^2).
    power = out["power"]
    assert power["baseline"] == "naive" and power["discordance"]["a"] == (0.6, 0.0)
    var_a = 0.6 - 0.6 ** 2
    assert power["rollouts_here"] == int(np.ceil(1.959964 ** 2 * var_a / (4 * 0.06 ** 2) - 1e-6))
    assert power["rollouts_planned"] == int(np.ceil(1.959964 ** 2 * 5 * (0.3 - 0.09) / (25 * 0.06 ** 2) - 1e-6))


def test_lerobot_export_asset_writes_the_trained_on_demos(smoke, tmp_path):
    """The lerobot_dataset asset on a materialized graph: exactly the demos training_chunks kept."""
    import dagster as dg
    import pyarrow.parquet as pq

    from assets_defs.run import materialize_all
    from assets_defs.stages.export import lerobot_dataset
    from pipeline.interop.lerobot_dataset import LeRobotDatasetFiles

    cfg, _, root = smoke
    raw, out = root / "cache" / "push_plate" / "gen" / "raw", tmp_path / "out"
    materialize_all(raw, out, tmp_path / "home", mode="in_process", preset=cfg.preset,
                    overrides={**cfg.overrides, "quality.min_classifier_accuracy": 0.0}, log=lambda _: None)
    kept = set(pq.read_table(out / "training_chunks" / "push_plate.parquet", columns=["demo"]).column("demo").to_pylist())
    with dg.DagsterInstance.from_config(str(tmp_path / "home")) as instance:
        from assets_defs.definitions import ASSETS
        from assets_defs.raw import raw_source_specs

        from assets_defs.resources import resources

        result = dg.materialize([*raw_source_specs, *ASSETS], partition_key="push_plate", instance=instance,
                                resources=resources(str(raw), str(out)), selection=[lerobot_dataset])
    assert result.success
    meta = result.asset_materializations_for_node("lerobot_dataset")[0].metadata
    assert meta["episodes"].value == len(kept)
    dataset = LeRobotDatasetFiles(out / "lerobot_dataset" / "push_plate")
    assert len(dataset.episodes) == dataset.info["total_episodes"] == len(kept)


def test_learning_curve_ends_at_the_bench_job_and_refuses_test_starts(smoke, tmp_path):
    """The curve's last snapshot is the bench's own job (same data, config, seed and starts): same outcomes."""
    import dataclasses

    from pipeline.eval.curves import learning_curve, run_learning_curves, write_curve_report

    cfg, results, root = smoke
    curves = run_learning_curves(dataclasses.replace(cfg, methods=["naive", "xdiffusion"]), steps=[1, 2],
                                 log=lambda m: None)
    for entry in curves["curves"]:
        assert entry["steps"] == [1, 2, 3] and [p["step"] for p in entry["points"]] == [1, 2, 3]
        bench = results["tasks"]["push_plate"]["methods"][entry["method"]]["0"]["outcomes"]
        assert [o["success"] for o in entry["points"][-1]["outcomes"]] == [o["success"] for o in bench]
        assert [o["frames"] for o in entry["points"][-1]["outcomes"]] == [o["frames"] for o in bench]
    again = learning_curve(cfg, "push_plate", "naive", 0, [1, 2], log=lambda m: None)  # from the ledger
    assert again["points"] == curves["curves"][0]["points"]
    paths = write_curve_report(curves, tmp_path)
    assert "| Naive | 0 |" in paths["md"].read_text() and paths["png"].stat().st_size > 1000
    with pytest.raises(ValueError, match="dev starts only"):
        learning_curve(dataclasses.replace(cfg, split="test"), "push_plate", "naive", 0, [1], log=lambda m: None)


def _forbid_training(monkeypatch):
    """Fail on any policy training: the bench's own call (the oracle) and the one training path (store_training)."""
    from pipeline.eval import bench
    from pipeline.learning import store_training

    def retrained(*args, **kwargs):
        raise AssertionError("retrained")

    monkeypatch.setattr(bench, "train_method", retrained)
    monkeypatch.setattr(store_training, "train_method", retrained)


def test_a_learning_curve_leaves_the_bench_its_full_budget_checkpoint(smoke, monkeypatch):
    """The curve's full-budget run is the bench's training (same data, config, seed): the bench then rolls it out
    instead of training the method again (Motion Tracks' encoder costs most of an hour per task)."""
    import dataclasses

    from pipeline.eval import bench
    from pipeline.eval.curves import learning_curve

    cfg, _, root = smoke
    cfg = dataclasses.replace(cfg, seeds=2)  # seed 1 of robot_only: trained by no other test
    data = bench._task_data(cfg, "push_plate", lambda m: None)
    folder = bench.policy_folder(cfg, data, "robot_only", 1)
    assert not (folder / "model.pt").exists()
    entry = learning_curve(cfg, "push_plate", "robot_only", 1, [1], log=lambda m: None)
    _forbid_training(monkeypatch)
    policy, metrics = bench.trained_policy(cfg, data, "robot_only", 1, log=lambda m: None)
    assert metrics["reused"] is True and metrics["train_seconds"] == entry["train_seconds"]
    ev = bench.evaluate_policy(policy, "push_plate", data.rig, data.folder, dataclasses.replace(cfg, videos=0),
                               "robot_only", 1, log=lambda m: None)
    assert [o["success"] for o in ev["outcomes"]] == [o["success"] for o in entry["points"][-1]["outcomes"]]
    assert [o["frames"] for o in ev["outcomes"]] == [o["frames"] for o in entry["points"][-1]["outcomes"]]


def test_the_test_split_evaluates_the_dev_runs_checkpoints_without_retraining(smoke, monkeypatch):
    """Training reads no start: the held-out split rolls out the very policies the dev run trained (and saved)."""
    import dataclasses

    from pipeline.eval import bench
    from pipeline.learning.methods import DERIVED_METHODS

    cfg, results, root = smoke
    test_cfg = dataclasses.replace(cfg, split="test", ledger_dir=str(root / "ledger-test"))
    assert repr(bench.bench_starts(cfg, "push_plate")) != repr(bench.bench_starts(test_cfg, "push_plate"))
    assert test_cfg.fingerprint(what="training", method="naive") == cfg.fingerprint(what="training", method="naive")
    assert test_cfg.fingerprint(what="policy", method="naive") != cfg.fingerprint(what="policy", method="naive")
    _forbid_training(monkeypatch)
    again = run_paper_bench(test_cfg, command="pytest smoke test split", log=lambda m: None)
    task, dev = again["tasks"]["push_plate"], results["tasks"]["push_plate"]
    for method, seeds in task["methods"].items():
        entry = seeds["0"]
        assert not entry.get("cached") and entry["rollouts"] == 2
        if method not in DERIVED_METHODS:
            assert entry["policy_reused"] is True
            assert entry["train_seconds"] == dev["methods"][method]["0"]["train_seconds"]
            assert entry["final_loss"] == dev["methods"][method]["0"]["final_loss"]
    assert task["calibration"]["oracle"]["train_seconds"] == dev["calibration"]["oracle"]["train_seconds"]


def test_a_stamped_demo_whose_stored_output_is_gone_is_processed_again(smoke):
    """The bench's stamp says "these raw bytes, these stage versions"; an output stored under an asset name that
    has since changed (or deleted) must not pass as fresh, or the task trains without that demo."""
    import pyarrow.parquet as pq

    from pipeline.eval.bench_data import prepare_task_data
    from pipeline.io.store import OutputStore
    from pipeline.sim.generate import demo_name

    cfg, _, root = smoke
    store = OutputStore(root / "cache" / "push_plate" / "outputs")
    demo = demo_name("push_plate", "human", 0)
    path = store.asset_path("human_trajectory", demo)
    before = pq.read_table(path)
    moved = path.parent.parent / "retargeted_trajectory_old" / path.name
    moved.parent.mkdir(parents=True, exist_ok=True)
    path.rename(moved)
    data = prepare_task_data("push_plate", root / "cache", cfg.run_config(), robot_demos=1, human_demos=2, workers=1,
                             progress=False, log=lambda _: None)
    assert path.exists() and pq.read_table(path).equals(before)
    assert demo in set(data.task_chunks("lowdim").to_arrow().column("demo").to_pylist())


def test_a_stamped_demo_missing_its_object_state_is_processed_again(smoke):
    """The optional tables (object state, observations: written only for demos with objects) count too: a demo
    whose stamp lists them but whose object state is gone must not pass as fresh."""
    import json

    from pipeline.eval.bench_data import prepare_task_data
    from pipeline.io.store import OutputStore
    from pipeline.learning.dataset import OBJECT_STATE_ASSET
    from pipeline.sim.generate import demo_name

    cfg, _, root = smoke
    store = OutputStore(root / "cache" / "push_plate" / "outputs")
    demo = demo_name("push_plate", "human", 1)
    assert OBJECT_STATE_ASSET["human"] in json.loads(store.asset_path("bench_stamps", demo, ".json").read_text())["assets"]
    path = store.asset_path(OBJECT_STATE_ASSET["human"], demo)
    path.unlink()
    prepare_task_data("push_plate", root / "cache", cfg.run_config(), robot_demos=1, human_demos=2, workers=1,
                      progress=False, log=lambda _: None)
    assert path.exists()


def test_a_method_can_run_fewer_training_seeds_and_is_compared_on_the_seeds_both_have(smoke, tmp_path):
    """method_seeds: the secondary baselines at one seed beside core methods at two (issue 13 item 11)."""
    import dataclasses

    from pipeline.eval.report import paired_comparisons

    cfg, results, _ = smoke
    two = dataclasses.replace(cfg, methods=["robot_only", "naive", "xdiffusion"], seeds=2,
                              method_seeds={"naive": 1}, calibration=False)
    out = run_paper_bench(two, command="pytest smoke method seeds", log=lambda m: None)
    task = out["tasks"]["push_plate"]
    assert set(task["methods"]["naive"]) == {"0"} and set(task["methods"]["robot_only"]) == {"0", "1"}
    assert set(task["methods"]["xdiffusion"]) == {"0", "1"} and set(task["classifier"]) == {"0", "1"}
    assert task["methods"]["naive"]["0"]["outcomes"] == results["tasks"]["push_plate"]["methods"]["naive"]["0"]["outcomes"]
    seed0 = [o["success"] for o in task["methods"]["xdiffusion"]["0"]["outcomes"]]
    naive0 = [o["success"] for o in task["methods"]["naive"]["0"]["outcomes"]]
    diff = paired_comparisons(out, ["naive", "xdiffusion"])["per_method"]["naive"]["per_task"]["push_plate"]
    assert abs(diff["diff_points"] - 100 * (np.mean(seed0) - np.mean(naive0))) < 1e-9  # seed 0 only
    md = write_report(out, tmp_path)["md"].read_text()
    assert "naive: 1" in md and "Per training seed" in md
    ro = task["methods"]["robot_only"]
    assert f"| {ro['0']['successes']} / {ro['1']['successes']} |" in md.split("Per training seed")[1].split("\n")[4]


def test_a_bench_training_stopped_part_way_resumes_from_its_partial_checkpoint(smoke, monkeypatch):
    """A job killed part-way (a session's end) leaves resume.pt in its policy folder; the rerun continues from it
    and ends with the weights and losses of an uninterrupted run. An unreadable partial checkpoint is dropped."""
    import dataclasses

    import torch

    from pipeline.eval import bench
    from pipeline.learning import training

    cfg, _, root = smoke
    cfg = dataclasses.replace(cfg, checkpoint_every=2, overrides={**cfg.overrides, "policy.num_steps": 6})
    data = bench._task_data(cfg, "push_plate", lambda m: None)
    reference, _ = bench.train_job(dataclasses.replace(cfg, checkpoint_every=0), data, "robot_only", 0,
                                   log=lambda m: None)
    folder = bench.policy_folder(cfg, data, "robot_only", 0)
    assert not bench.has_saved_policy(folder)

    with pytest.raises(TrainingStopped), stopping_after_checkpoint(monkeypatch, 4):
        bench.trained_policy(cfg, data, "robot_only", 0, log=lambda m: None)
    assert not bench.has_saved_policy(folder)
    assert training.load_checkpoint(folder / bench.RESUME_FILE)["step"] == 4

    logs: list[str] = []
    policy, metrics = bench.trained_policy(cfg, data, "robot_only", 0, log=logs.append)
    assert any("resuming from the partial checkpoint at step 4" in m for m in logs)
    for name, tensor in reference.policy.nets["policy"].state_dict().items():
        assert torch.equal(tensor, policy.nets["policy"].state_dict()[name]), name
    assert metrics["final_loss"]["policy"] == pytest.approx(float(np.mean(reference.losses["policy"][-50:])),
                                                            abs=1e-7)
    assert not (folder / bench.RESUME_FILE).exists() and bench.has_saved_policy(folder)

    seed1 = bench.policy_folder(cfg, data, "robot_only", 1)
    seed1.mkdir(parents=True, exist_ok=True)
    (seed1 / bench.RESUME_FILE).write_bytes(b"not a checkpoint")
    logs.clear()
    bench.trained_policy(cfg, data, "robot_only", 1, log=logs.append)
    assert any("unusable" in m for m in logs) and bench.has_saved_policy(seed1)
    assert not (seed1 / bench.RESUME_FILE).exists()


def test_a_learning_curve_stopped_part_way_resumes_from_its_partial_checkpoint(smoke, monkeypatch):
    """A curve killed part-way keeps its snapshots in its own partial checkpoint; the rerun continues from it, ends
    with the weights of an uninterrupted run, and removes the partial checkpoint once the curve is written."""
    import dataclasses

    import torch

    from pipeline.eval import bench
    from pipeline.eval.curves import learning_curve
    from pipeline.learning import training

    cfg, _, root = smoke
    cfg = dataclasses.replace(cfg, seeds=3, checkpoint_every=2, overrides={**cfg.overrides, "policy.num_steps": 6})
    data = bench._task_data(cfg, "push_plate", lambda m: None)
    reference, _ = bench.train_job(dataclasses.replace(cfg, checkpoint_every=0), data, "robot_only", 2,
                                   log=lambda m: None)
    folder = bench.policy_folder(cfg, data, "robot_only", 2)
    partial = folder / bench.curve_resume_file([2, 4, 6])
    with pytest.raises(TrainingStopped), stopping_after_checkpoint(monkeypatch, 4):
        learning_curve(cfg, "push_plate", "robot_only", 2, [2, 4], log=lambda m: None)
    assert sorted(training.load_checkpoint(partial)["snapshots"]) == [2, 4]
    assert not (folder / bench.RESUME_FILE).exists()  # the bench's own partial checkpoint is another file

    logs: list[str] = []
    entry = learning_curve(cfg, "push_plate", "robot_only", 2, [2, 4], log=logs.append)
    assert any("resuming from the partial checkpoint at step 4" in m for m in logs)
    assert [p["step"] for p in entry["points"]] == [2, 4, 6] and not partial.exists()
    policy, metrics = bench.trained_policy(cfg, data, "robot_only", 2, log=lambda m: None)
    assert metrics["reused"] is True
    for name, tensor in reference.policy.nets["policy"].state_dict().items():
        assert torch.equal(tensor, policy.nets["policy"].state_dict()[name]), name
