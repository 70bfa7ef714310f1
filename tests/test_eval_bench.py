"""CI-sized smoke test of the paper bench, end to end: generate a tiny data set, run the geometry
chain and perception, train every method for a few steps, roll out, write the report, resume."""

import json

import numpy as np
import pytest

from pipeline.eval.bench import BenchConfig, auroc, run_paper_bench
from pipeline.eval.report import claims_check, summarize, target_check, wilson, write_report
from pipeline.learning import METHODS


def test_wilson_and_auroc():
    p, lo, hi = wilson(5, 10)
    assert p == 0.5 and 0.18 < lo < 0.25 and 0.75 < hi < 0.82
    assert wilson(0, 4)[1] == 0.0
    assert auroc([3, 4, 1, 2], [True, True, False, False]) == 1.0
    assert auroc([1, 1], [True, False]) == 0.5


def test_target_check_needs_best_on_every_task_and_margin():
    res = {"tasks": {t: {"methods": {m: {"0": {"successes": s, "rollouts": 10, "outcomes": []}}
                                     for m, s in (("robot_only", 2), ("naive", 3), ("xdiffusion", x))}}
                     for t, x in (("a", 6), ("b", 5))}}
    check = target_check(summarize(res), ["robot_only", "naive", "xdiffusion"])
    assert check["best_on_every_task"] and check["best_baseline"] == "naive"
    assert abs(check["margin_points"] - 25.0) < 1e-9 and check["met"]


def test_claims_check_judges_each_claim_and_whether_the_bench_resolves_it():
    rates = {"a": {"robot_only": 2, "naive": 3, "filtered": 14, "xdiffusion": 6},
             "b": {"robot_only": 5, "naive": 4, "filtered": 4, "xdiffusion": 3}}
    usable = {"a": np.linspace(0.2, 1.0, 100), "b": np.linspace(0.1, 0.4, 100)}
    res = {"tasks": {t: {"methods": {m: {"0": {"successes": s, "rollouts": 20, "outcomes": []}} for m, s in r.items()},
                         "classifier": {"0": {"usable_fraction": usable[t].tolist()}}} for t, r in rates.items()}}
    summary = summarize(res)
    claims = claims_check(res, summary, list(rates["a"]))
    fvn = claims["filtered_beats_naive"]
    assert fvn["holds"] and fvn["per_task"]["a"]["separated"] and not fvn["per_task"]["b"]["holds"]
    assert abs(fvn["average_diff_points"] - 27.5) < 1e-9
    pos = claims["positive_transfer_every_task"]
    assert not pos["holds"] and pos["per_task"]["a"]["holds"] and not pos["per_task"]["b"]["holds"]
    use = claims["usage_rises_with_k_and_varies_by_task"]
    assert use["holds"] and abs(use["spread"] - 0.35) < 1e-6
    assert not claims["xdiffusion_best_by_16_points"]["met"]
    usable["b"] = usable["b"][::-1]  # falling with k: the claim no longer holds
    res["tasks"]["b"]["classifier"]["0"]["usable_fraction"] = usable["b"].tolist()
    assert not claims_check(res, summary, list(rates["a"]))["usage_rises_with_k_and_varies_by_task"]["holds"]


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    cfg = BenchConfig(tasks=["push_plate"], methods=list(METHODS), seeds=1, rollouts=2, robot_demos=1,
                      human_demos=2, workers=1, videos=1, timeout_factor=0.1, cache_dir=str(root / "cache"),
                      progress=False, preset="ci", oracle_demos=1,
                      overrides={"policy.num_steps": 3, "classifier.num_steps": 3, "policy.batch_size": 8,
                                 "policy.optim.warmup_steps": 1, "policy.diffusion.num_inference_steps": 2,
                                 "image_policy.num_steps": 2,
                                 # the two scoop demos of this tiny set lose the hand in 39 % of frames (issue 13)
                                 "quality.max_non_finite": 0.5})
    results = run_paper_bench(cfg, command="pytest smoke", log=lambda m: None)
    return cfg, results, root


def test_smoke_bench_end_to_end(smoke):
    cfg, results, root = smoke
    task = results["tasks"]["push_plate"]
    assert set(task["methods"]) == set(METHODS)
    for method, seeds in task["methods"].items():
        entry = seeds["0"]
        assert entry["rollouts"] == 2 and 0 <= entry["successes"] <= 2
        assert all(o["success"] or o["failure_mode"] for o in entry["outcomes"])
    assert "0" in task["classifier"] and len(task["classifier"]["0"]["usable_fraction"]) == 100
    calib = task["calibration"]
    assert {"expert", "robot_only_narrow", "oracle"} <= set(calib)
    assert calib["expert"]["rollouts"] == 2 and 0 <= calib["oracle"]["successes"] <= 2
    assert "Calibration points" in write_report(results, root / "calib")["md"].read_text()
    paths = write_report(results, root / "docs")
    md = paths["md"].read_text()
    assert "| push_plate |" in md and "pytest smoke" in md and "git revision" in md and "paper's claims" in md
    assert "Paired comparisons" in md and "outcomes" in json.loads(paths["json"].read_text())["tasks"]["push_plate"]
    data = json.loads(paths["json"].read_text())
    assert data["tasks"]["push_plate"]["methods"]["xdiffusion"]["0"]["rollouts"] == 2
    assert set(data["claims"]) == {"xdiffusion_best_by_16_points", "filtered_beats_naive",
                                   "positive_transfer_every_task", "usage_rises_with_k_and_varies_by_task"}
    for key in ("table", "bars", "usable", "gain", "classifier"):
        assert paths[key].is_file() and paths[key].stat().st_size > 1000
    assert (root / "docs" / "results_rollouts_push_plate.png").is_file()


def test_smoke_bench_resumes_from_cache(smoke):
    cfg, results, root = smoke
    again = run_paper_bench(cfg, command="pytest smoke", log=lambda m: None)
    for method, seeds in again["tasks"]["push_plate"]["methods"].items():
        assert seeds["0"].get("cached")
        assert seeds["0"]["successes"] == results["tasks"]["push_plate"]["methods"][method]["0"]["successes"]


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
