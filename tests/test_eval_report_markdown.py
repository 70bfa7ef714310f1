"""The results report's Markdown (pipeline.eval.report.write_report) for what a run actually has: the main job's one
evaluated method, k* from the stored tables, figures inline for the Dagster UI, and no "None" / "n/a" anywhere."""

from __future__ import annotations

import base64
import re

import cv2
import numpy as np
import pandas as pd
import pytest

from pipeline.eval.report import classifier_summary, inline_images, stored_task_results, write_report
from pipeline.io.store import OutputStore

K = 20


def _outcomes(successes: list[bool]) -> list[dict]:
    return [{"rollout": i, "success": s, "failure_mode": None if s else "timeout", "collision": False,
             "joint_limit_steps": 0, "frames": 50} for i, s in enumerate(successes)]


def _entry(successes: list[bool]) -> dict:
    return {"0": {"successes": int(sum(successes)), "rollouts": len(successes), "outcomes": _outcomes(successes)}}


def _kstar_frame(demos: dict[str, int], rng) -> pd.DataFrame:
    """Three chunks per demo with k* near the given value, and monotone p(robot) curves crossing 0.5 there."""
    rows = []
    for demo, k in demos.items():
        for frame in range(3):
            kk = int(np.clip(k + rng.integers(-1, 2), 0, K))
            curve = 1 / (1 + np.exp(-(np.arange(K) - kk)))
            rows.append({"demo": demo, "frame": frame, "kstar": kk, **{f"p_{j:03d}": curve[j] for j in range(K)}})
    return pd.DataFrame(rows)


def _main_job_results(tasks=("push_plate", "pan_on_plate")) -> dict:
    rng = np.random.default_rng(0)
    out = {"command": "test", "revision": "abc", "title": "Main job results", "source": "a test",
           "labels": "pipeline replay", "config": {"rollouts": 3, "bench_seed": 7, "seeds": 1, "preset": "main_job",
                                                     "overrides": {}, "split": "dev"},
           "not_evaluated": {"naive": "not in the preset's evaluation.methods",
                             "robot_only": "not in the preset's evaluation.methods"},
           "tasks": {}}
    for i, task in enumerate(tasks):
        frame = _kstar_frame({f"{task}-human-{j:04d}": (2 if j % 2 else 15) for j in range(4)}, rng)
        feasible = {f"{task}-human-{j:04d}": bool(j % 2) for j in range(4)}
        if i == 1:  # every human demo feasible: the AUROCs are undefined
            feasible = {d: True for d in feasible}
        out["tasks"][task] = {"methods": {"xdiffusion": _entry([True, False, i == 0])},
                              "classifier": {"0": classifier_summary(frame, feasible,
                                                                     {"balanced": list(np.linspace(0.9, 0.5, K))})},
                              "data": {"robot_demos": 2, "human_demos": 4, "human_demos_trained": 4,
                                       "human_feasible_pred": int(sum(feasible.values())),
                                       "excluded": {} if i == 0 else {f"{task}-human-0009": "keypoints: coverage 10%"}}}
    return out


def _cells(markdown: str) -> list[str]:
    return [c.strip() for line in markdown.splitlines() if line.startswith("|") for c in line.strip("|").split("|")]


def test_main_job_report_has_no_none_or_na_and_says_what_was_not_run(tmp_path):
    paths = write_report(_main_job_results(), tmp_path)
    md = paths["md"].read_text()
    assert "None" not in md and "n/a" not in md.lower() and "nan" not in _cells(md)
    assert md.startswith("# Main job results")
    # Sections that need methods the run did not roll out say so, naming what is missing.
    assert "## 4. X-Diffusion's gain" in md
    gain_section = md.split("## 4.")[1].split("## 5.")[0]
    assert "Not run here: needs rollouts of Robot only (DP) beside X-Diffusion's" in gain_section
    target = md.split("## Target")[1].split("\n\n")[1]
    assert target.startswith("Not run here") and "X-Diffusion" in target
    claims = md.split("## The paper's claims")[1]
    for claim in ("| 1.", "| 2.", "| 3a.", "| 3b.", "| 4."):
        row = next(line for line in claims.splitlines() if line.startswith(claim))
        assert "| not run here | Not run here: needs " in row, row
    claim5 = next(line for line in claims.splitlines() if line.startswith("| 5."))
    assert "pipeline replay labels" in claim5 and "push_plate: " in claim5
    assert "undefined (one label only, not judged): pan_on_plate" in claim5
    assert "Not rolled out in this run: Naive and Robot only (DP) (not in the preset's evaluation.methods)." in md
    # Filled tables: k* per task, the data table from the stored counts (no truth columns, and it says why).
    k_rows = [line for line in md.split("## 5.")[1].split("## Data")[0].splitlines() if line.startswith("| push_plate")]
    assert k_rows and "| push_plate | 0 | 1.00 |" in k_rows[0], k_rows
    data = md.split("## Data and diagnostics")[1].split("## Target")[0]
    assert "| push_plate | 2 | 4 | 4 | 2 | none |" in data
    assert "pan_on_plate-human-0009: keypoints: coverage 10%" in data
    assert "feasible (sim truth)" not in data and "is not read by the pipeline" in data
    # The figures it can draw exist; the gain plot, which needs robot-only rollouts, is not drawn.
    assert "gain" not in paths and not (tmp_path / "results_gain_vs_usage.png").exists()
    for key in ("table", "bars", "usable", "classifier"):
        assert paths[key].is_file()


def test_every_report_figure_is_at_least_600_px_wide(tmp_path):
    results = _main_job_results(("push_plate",))
    results["tasks"]["push_plate"]["methods"]["robot_only"] = _entry([False, False, True])
    paths = write_report(results, tmp_path)
    assert "gain" in paths
    for key in ("table", "bars", "usable", "gain", "classifier"):
        width = cv2.imread(str(paths[key])).shape[1]
        assert width >= 600, (key, width)


def test_inline_images_embeds_each_relative_png_and_names_a_missing_one(tmp_path):
    ok, png = cv2.imencode(".png", np.full((8, 12, 3), 200, np.uint8))
    (tmp_path / "a.png").write_bytes(png.tobytes())
    md = "text\n\n![a](a.png)\n\n![b](b.png)\n\n![c](data:image/png;base64,AAAA)\n"
    out = inline_images(md, tmp_path)
    uris = re.findall(r"!\[a\]\(data:image/png;base64,([A-Za-z0-9+/=]+)\)", out)
    assert uris and base64.b64decode(uris[0]) == png.tobytes()
    assert "](b.png)" not in out and "Figure `b.png` was not drawn in this run." in out
    assert "![c](data:image/png;base64,AAAA)" in out


def test_the_written_report_inlined_has_no_relative_image_left(tmp_path):
    paths = write_report(_main_job_results(), tmp_path)
    out = inline_images(paths["md"].read_text(), tmp_path)
    targets = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", out)
    assert targets and all(t.startswith("data:image/png;base64,") for t in targets)


def test_stored_task_results_reads_the_asset_graphs_tables(tmp_path):
    store = OutputStore(tmp_path)
    task = "push_plate"
    rng = np.random.default_rng(1)
    demos = {f"{task}-human-{j:04d}": (1 if j < 2 else 18) for j in range(4)}
    store.write_table("kstar_annotations", task, _kstar_frame(demos, rng))
    chunks = pd.DataFrame({"demo": [*demos, f"{task}-robot-0000"], "embodiment": ["human"] * 4 + ["robot"],
                           "feasible": [True, True, False, False, True]})
    store.write_table("training_chunks", task, chunks)
    store.write_table("task_demos", task, pd.DataFrame({
        "demo": [*demos, f"{task}-human-0009", f"{task}-robot-0000"],
        "embodiment": ["human"] * 5 + ["robot"], "usable": [True] * 4 + [False, True],
        "reason": [""] * 4 + ["keypoints_2d:keypoint_coverage: cam0 sees the hand in 10% of frames", ""],
        "outputs_sha256": ["x"] * 6}))
    out = stored_task_results(store, task)
    assert out["data"] == {"human_demos_trained": 4, "human_feasible_pred": 2, "robot_demos": 1, "human_demos": 5,
                           "excluded": {f"{task}-human-0009": "keypoints_2d:keypoint_coverage: cam0 sees the hand "
                                                              "in 10% of frames"}}
    c = out["classifier"]["0"]
    assert c["auroc_kstar_demo"] == pytest.approx(1.0) and c["median_kstar_feasible"] < c["median_kstar_infeasible"]
    assert len(c["usable_fraction"]) == K and c["val_accuracy_balanced"] is None
    assert stored_task_results(store, "close_drawer") == {"classifier": {}, "data": {}}


def test_figures_redrawn_from_results_json_match_the_report_figures(tmp_path):
    from pipeline.eval.report import redraw_figures

    results = _main_job_results(("push_plate",))
    results["tasks"]["push_plate"]["methods"]["robot_only"] = _entry([False, False, True])
    paths = write_report(results, tmp_path / "report")
    redrawn = redraw_figures(paths["json"], tmp_path / "again")
    assert set(redrawn) == {"table", "bars", "usable", "gain"}
    for key, path in redrawn.items():
        assert path.read_bytes() == paths[key].read_bytes(), key
