"""Bench v4's results are history files (docs/history/v4/): still readable, and their headline figure recomputes
from the rollouts they keep."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from pipeline.eval import statistics as st

ROOT = Path(__file__).resolve().parent.parent
HISTORY = ROOT / "docs" / "history" / "v4"
_spec = importlib.util.spec_from_file_location("paired_reports", ROOT / "bench" / "paired_reports.py")
paired_reports = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(paired_reports)  # the matrix reader the paired comparison of two reports uses


def test_the_v4_report_recomputes_its_headline_margin_from_its_rollouts():
    report = json.loads((HISTORY / "results.json").read_text())
    claim = report["claims"]["xdiffusion_best_by_16_points"]
    assert claim["best_baseline"] == "filtered"
    pairs = {}
    for task in report["tasks"]:
        seeds = sorted({o["seed"] for o in report["tasks"][task]["outcomes"] if o["method"] == "xdiffusion"})
        assert seeds == [0, 1], task  # two training seeds x 70 test starts per task
        a, b = paired_reports.outcome_matrix(report, task, "xdiffusion", seeds), paired_reports.outcome_matrix(report, task, "filtered", seeds)
        assert a.shape == b.shape == (70, 2), task
        pairs[task] = (a, b)
    assert len(pairs) == 5
    margin = st.average_margin(pairs).margin
    assert 100 * margin.estimate == pytest.approx(claim["margin_points"], abs=1e-9)  # -4.3 points
    assert 100 * margin.lo == pytest.approx(claim["margin_ci_points"][0], abs=0.5)
    assert 100 * margin.hi == pytest.approx(claim["margin_ci_points"][1], abs=0.5)


def test_the_v4_files_and_their_links_are_in_the_history_folder():
    report = (HISTORY / "results.md").read_text()
    for name in ("results_table.png", "results_success_bars.png", "results_usable_fraction.png"):
        assert f"]({name})" in report and (HISTORY / name).is_file(), name
    # Links to the dev reports point back up to docs/dev, and every one resolves.
    for text in (report, (HISTORY / "results_analysis.md").read_text()):
        links = [part.split(")", 1)[0] for part in text.split("](")[1:]]
        local = [link for link in links if not link.startswith(("http", "#"))]
        assert local and all((HISTORY / link).exists() for link in local), \
            [link for link in local if not (HISTORY / link).exists()]
    assert "/work/" not in report  # no machine paths in the record
    # The v4 ledger sits beside it, every entry in the ledger's format.
    entries = sorted((HISTORY / "bench").glob("*/*.json"))
    assert len(entries) > 100
    assert all(json.loads(p.read_text()).get("ledger_format") == 1 for p in entries)
