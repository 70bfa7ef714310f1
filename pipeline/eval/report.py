"""`docs/results.md`, `docs/results.json` and `docs/results_*.png` from `run_paper_bench`'s results."""

from __future__ import annotations

import base64
import io
import itertools
import json
import re
import subprocess
from collections import Counter
from pathlib import Path
from typing import Optional

import cv2
import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from scipy import stats

from pipeline.eval import statistics as st
from pipeline.runtime.episode import DROP_MODES, FAILURE_MODES
from pipeline.eval.statistics import auroc, auroc_interval, wilson
from pipeline.io import atomic
from pipeline.learning.kstar import usable_fraction as usable
from pipeline.learning.methods import method_descriptions
from pipeline.runtime.config import RolloutConfig
from pipeline.sim.episodes import STEPS_PER_FRAME

METHOD_LABELS = {"robot_only": "Robot only (DP)", "naive": "Naive", "filtered": "Filtered", "xdiffusion": "X-Diffusion",
                 "demodiffusion": "DemoDiffusion", "pointpolicy": "Point Policy", "motiontracks": "Motion Tracks",
                 "demodiffusion_sdedit": "DemoDiffusion (SDEdit)", "xdiffusion_replay": "X-Diffusion + replay"}
# The X-Diffusion rows: the paper's, and the one that also reads the pipeline's own feasibility replay. Every other
# method is a baseline of the target.
XDIFFUSION_ROWS = ("xdiffusion", "xdiffusion_replay")
TARGET_MARGIN = 16.0  # points above the best baseline, on average


def git_revision(root: Path | None = None) -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root or Path(__file__).resolve().parents[2],
                             capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=root or Path(__file__).resolve().parents[2],
                               capture_output=True, text=True).stdout.strip()
        return rev + ("+dirty" if dirty else "")
    except Exception:
        return "unknown"


def summarize(results: dict) -> dict:
    """task -> method -> {successes, rollouts, rate, lo, hi, per_seed, failures}."""
    out = {}
    for task, t in results["tasks"].items():
        out[task] = {}
        for method, seeds in t["methods"].items():
            s = sum(e["successes"] for e in seeds.values())
            n = sum(e["rollouts"] for e in seeds.values())
            rate, lo, hi = wilson(s, n)
            fails = Counter(o["failure_mode"] for e in seeds.values() for o in e["outcomes"] if not o["success"])
            out[task][method] = {"successes": s, "rollouts": n, "rate": rate, "lo": lo, "hi": hi,
                                 "per_seed": {k: e["successes"] / max(e["rollouts"], 1) for k, e in seeds.items()},
                                 "per_seed_successes": {k: int(e["successes"]) for k, e in seeds.items()},
                                 "failures": dict(fails)}
    return out


def _methods(results: dict) -> list[str]:
    seen = []
    for t in results["tasks"].values():
        for m in t["methods"]:
            if m not in seen:
                seen.append(m)
    order = ["robot_only", "naive", "filtered", "demodiffusion", "demodiffusion_sdedit", "pointpolicy",
             "motiontracks", "xdiffusion", "xdiffusion_replay"]
    return [m for m in order if m in seen] + [m for m in seen if m not in order]


def averages(summary: dict, methods: list[str]) -> dict[str, float]:
    return {m: float(np.mean([summary[t][m]["rate"] for t in summary if m in summary[t]])) for m in methods}


def target_check(summary: dict, methods: list[str], results: Optional[dict] = None, row: str = "xdiffusion"
                 ) -> dict:
    """The issue's target for one X-Diffusion row (`row`): it is the best method on every task that is not at the
    ceiling (within CEILING_MARGIN of the expert on the same starts), and its paired average margin over the best
    baseline (every method but the X-Diffusion rows) is >= TARGET_MARGIN points with a 95 % CI that excludes 0."""
    avg = averages(summary, methods)
    base = [m for m in methods if m not in XDIFFUSION_ROWS]
    if row not in methods or not base:
        return {"evaluated": False}
    best_base = max(base, key=lambda m: avg[m])
    per_task, at_ceiling = {}, {}
    for t, cells in summary.items():
        others = [cells[m]["rate"] for m in base if m in cells]
        calib = ((results or {}).get("tasks", {}).get(t, {}).get("calibration") or {}).get("expert")
        expert = calib["successes"] / max(len(calib["outcomes"]), 1) if calib else None
        at_ceiling[t] = bool(expert is not None and row in cells
                             and cells[row]["rate"] >= expert - CEILING_MARGIN)
        per_task[t] = bool(row in cells and others and cells[row]["rate"] > max(others))
    margin = 100 * (avg[row] - avg[best_base])
    ci = None
    if results is not None:
        paired = _paired_claim(results, row, best_base)
        ci = paired.get("average_ci_points")
    best_where_it_counts = all(v for t, v in per_task.items() if not at_ceiling[t])
    ci_ok = ci is not None and ci[0] > 0
    return {"evaluated": True, "row": row, "best_on_every_task": all(per_task.values()), "best_per_task": per_task,
            "at_ceiling": at_ceiling, "best_below_ceiling": best_where_it_counts,
            "best_baseline": best_base, "margin_points": margin, "margin_ci_points": ci,
            "margin_met": margin >= TARGET_MARGIN, "ci_excludes_zero": ci_ok,
            "met": best_where_it_counts and margin >= TARGET_MARGIN and ci_ok}


USAGE_SPREAD = 0.05  # "varies by task": mean usage differs by at least this much between two tasks
CLAIM_ALPHA = 0.05  # claim 4 holds only if its exact one-sided permutation p is below this
CEILING_MARGIN = 0.05  # a task is "at the ceiling" when X-Diffusion is within this of the expert


def infeasible_motion(outcome: dict) -> bool:
    """The executed motion left the robot's collision-free or joint-limit-free set (claim 2's measure): a
    robot-table contact, or the joint-limit clamp active on more than the rollout's joint-limit share of the
    controller steps (success or not)."""
    steps = max(int(outcome.get("frames", 0)) * STEPS_PER_FRAME, 1)
    return bool(outcome.get("collision")) or \
        int(outcome.get("joint_limit_steps", 0)) > RolloutConfig.joint_limit_fraction * steps


def _outcome_matrix(seeds: dict, value=lambda o: float(bool(o["success"]))) -> np.ndarray:
    """(starts, seeds) matrix of value(outcome) for one method on one task, starts in rollout order."""
    cols = []
    for _, entry in sorted(seeds.items()):
        by_start = {int(o["rollout"]): float(value(o)) for o in entry["outcomes"]}
        cols.append([by_start[r] for r in sorted(by_start)])
    n = min(len(c) for c in cols)
    return np.array([c[:n] for c in cols], dtype=float).T


def _paired_claim(results: dict, a_method: str, b_method: str, value=None, need_all: bool = False) -> dict:
    """a - b per task (paired bootstrap CI, McNemar on seed 0) and averaged over tasks with its CI, in points.
    holds: the average CI lies above 0 (or, with need_all, every task's does)."""
    per_task, pairs = {}, {}
    for t, task in results["tasks"].items():
        if a_method not in task["methods"] or b_method not in task["methods"]:
            continue
        kw = {} if value is None else {"value": value}
        a, b = _outcome_matrix(task["methods"][a_method], **kw), _outcome_matrix(task["methods"][b_method], **kw)
        n, k = min(len(a), len(b)), min(a.shape[1], b.shape[1])
        a, b = a[:n, :k], b[:n, :k]
        diff = st.paired_bootstrap_diff(a, b)
        mc = st.mcnemar_exact(a[:, 0], b[:, 0])
        per_task[t] = {"diff_points": 100 * diff.estimate, "ci_points": [100 * diff.lo, 100 * diff.hi],
                       "mcnemar_p": mc.p_value, "separated": diff.lo > 0, "a_rate": float(a.mean()),
                       "b_rate": float(b.mean())}
        pairs[t] = (a, b)
    if not pairs:
        return {"evaluated": False, "per_task": {}, "holds": False, "average_diff_points": None}
    m = st.average_margin(pairs).margin
    holds = all(v["separated"] for v in per_task.values()) if need_all else m.lo > 0
    return {"evaluated": True, "per_task": per_task, "average_diff_points": 100 * m.estimate,
            "average_ci_points": [100 * m.lo, 100 * m.hi], "holds": bool(holds)}


def _spearman(x, y) -> Optional[float]:
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    return float(stats.spearmanr(x, y).statistic)


def spearman_permutation_p(x, y) -> Optional[float]:
    """One-sided exact p of Spearman's rho: the share of the n! pairings of x with y whose rho is at least the
    observed one (n <= 8; ties keep average ranks). With 5 tasks the smallest possible p is 1/120."""
    if len(x) < 3 or len(x) > 8 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    rx, ry = stats.rankdata(x), stats.rankdata(y)
    rx, ry = (rx - rx.mean()) / np.linalg.norm(rx - rx.mean()), ry - ry.mean()
    ry = ry / np.linalg.norm(ry)
    observed = float(rx @ ry)
    perms = np.array(list(itertools.permutations(ry)))
    return float(np.mean(perms @ rx >= observed - 1e-12))


def claims_check(results: dict, summary: dict, methods: list[str]) -> dict:
    """The paper's claims, each judged on this bench's paired numbers (pipeline.eval.statistics).

    1. X-Diffusion is best on every task below the ceiling and +16 points over the best baseline on average.
    2. Naive co-training executes infeasible motion: its rollouts leave the collision-free / joint-limit set more
       often than X-Diffusion's (`infeasible_motion`), paired by start.
    3. Filtered co-training beats naive; positive transfer (X-Diffusion > robot-only) on every task.
    4. The gain over robot-only grows with the share of human data used (Spearman's rho over tasks).
    5. Feasible human chunks get a lower k* (AUROC of k* against the simulator's replay truth, with its CI).
    """
    out = {"xdiffusion_best_by_16_points": target_check(summary, methods, results)}
    if "xdiffusion_replay" in methods:  # the project's own row, judged by the same target (issues 30, 31)
        out["xdiffusion_replay_best_by_16_points"] = target_check(summary, methods, results, row="xdiffusion_replay")
    if "naive" in methods and "xdiffusion" in methods:
        c2 = _paired_claim(results, "naive", "xdiffusion", value=infeasible_motion)
        c2["rates"] = {t: {m: float(np.mean([infeasible_motion(o) for e in results["tasks"][t]["methods"][m].values()
                                             for o in e["outcomes"]]))
                           for m in methods if m in results["tasks"][t]["methods"]} for t in results["tasks"]}
        out["naive_executes_infeasible_motion"] = c2
    out["filtered_beats_naive"] = _paired_claim(results, "filtered", "naive")
    out["positive_transfer_every_task"] = _paired_claim(results, "xdiffusion", "robot_only", need_all=True)
    usage, gain = {}, {}
    for task, t in results["tasks"].items():
        u = usage_fraction(t)
        row = summary[task]
        if u is not None and "xdiffusion" in row and "robot_only" in row:
            usage[task], gain[task] = u, 100 * (row["xdiffusion"]["rate"] - row["robot_only"]["rate"])
    tasks = sorted(usage)
    rho = _spearman([usage[t] for t in tasks], [gain[t] for t in tasks])
    p_rho = spearman_permutation_p([usage[t] for t in tasks], [gain[t] for t in tasks])
    spread = (max(usage.values()) - min(usage.values())) if usage else None
    out["gain_tracks_usage"] = {"usage": usage, "gain_points": gain, "spearman_rho": rho, "spread": spread,
                                "tasks": len(tasks), "permutation_p": p_rho,
                                "holds": bool(rho is not None and rho > 0 and spread >= USAGE_SPREAD
                                              and p_rho is not None and p_rho < CLAIM_ALPHA)}
    per_task = {}
    for task, t in results["tasks"].items():
        cs = _classifier_summaries(t)
        if cs:
            per_task[task] = {k: _nanmean([c.get(k) for c in cs])
                              for k in ("auroc_kstar_chunk", "auroc_kstar_demo", "auroc_kstar_demo_lo",
                                        "auroc_kstar_demo_hi")}
    # A task whose human demos all carry one label has no AUROC: judged on the tasks that have one.
    defined = [v for v in per_task.values() if np.isfinite(v["auroc_kstar_demo"])]
    out["feasible_chunks_get_lower_kstar"] = {
        "per_task": per_task,
        "holds": bool(defined) and all(np.isfinite(v["auroc_kstar_demo_lo"]) and v["auroc_kstar_demo_lo"] > 0.5
                                       for v in defined)}
    return out


def _nanmean(values) -> float:
    finite = [float(v) for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(finite)) if finite else float("nan")


def _plt():
    matplotlib.use("Agg")

    return plt


MIN_FIGURE_INCHES = 7.0  # with FIGURE_DPI: every report figure is at least 600 px wide after the tight crop
FIGURE_DPI = 100


def _figsize(width: float, height: float) -> tuple[float, float]:
    return max(float(width), MIN_FIGURE_INCHES), float(height)


def _save(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=FIGURE_DPI, bbox_inches="tight")
    atomic.write_bytes(path, buf.getvalue())
    _plt().close(fig)


def plot_bars(summary: dict, methods: list[str], path: Path) -> None:
    plt = _plt()
    tasks = list(summary)
    fig, ax = plt.subplots(figsize=_figsize(2.2 * len(tasks) + 2, 3.8))
    width = 0.8 / max(len(methods), 1)
    for j, m in enumerate(methods):
        x = np.arange(len(tasks)) + (j - (len(methods) - 1) / 2) * width
        r = np.array([summary[t].get(m, {}).get("rate", np.nan) for t in tasks])
        lo = np.array([summary[t].get(m, {}).get("lo", np.nan) for t in tasks])
        hi = np.array([summary[t].get(m, {}).get("hi", np.nan) for t in tasks])
        ax.bar(x, 100 * r, width, label=METHOD_LABELS.get(m, m),
               yerr=100 * np.stack([r - lo, hi - r]), capsize=2, error_kw={"lw": 0.8})
    ax.set_xticks(np.arange(len(tasks)), tasks)
    ax.set_xlabel("task")
    ax.set_ylabel("success (% of rollouts)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=7, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.12))
    ax.set_title("Success per task and method (95% Wilson CI over rollouts x seeds)")
    _save(fig, path)


def plot_table(summary: dict, methods: list[str], path: Path) -> None:
    plt = _plt()
    tasks = list(summary)
    avg = averages(summary, methods)
    M = np.array([[summary[t].get(m, {}).get("rate", np.nan) for m in methods] for t in tasks] +
                 [[avg[m] for m in methods]])
    fig, ax = plt.subplots(figsize=_figsize(1.3 * len(methods) + 1.5, 0.5 * (len(tasks) + 1) + 1.6))
    image = ax.imshow(M, vmin=0, vmax=1, cmap="Greens", aspect="auto")
    fig.colorbar(image, ax=ax, label="success rate (fraction of rollouts)", fraction=0.05)
    for i in range(M.shape[0]):
        for j in range(M.shape[1]):
            if i < len(tasks):
                e = summary[tasks[i]].get(methods[j])
                txt = f"{100 * e['rate']:.0f}\n[{100 * e['lo']:.0f},{100 * e['hi']:.0f}]" if e else "-"
            else:
                txt = f"{100 * M[i, j]:.1f}"
            ax.text(j, i, txt, ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(methods)), [METHOD_LABELS.get(m, m) for m in methods], rotation=30, ha="right", fontsize=8)
    ax.set_yticks(range(len(tasks) + 1), [*tasks, "average"], fontsize=8)
    ax.set_xlabel("method")
    ax.set_ylabel("task")
    ax.set_title("Success (% of rollouts) [95% Wilson CI]")
    _save(fig, path)


def _classifier_summaries(task_out: dict) -> list[dict]:
    return [v for _, v in sorted(task_out.get("classifier", {}).items())]


def plot_usable_fraction(results: dict, path: Path) -> bool:
    """The share of human chunks X-Diffusion uses at each k, per task; False (nothing drawn) without k*."""
    curves = {task: np.mean([np.asarray(s["usable_fraction"]) for s in _classifier_summaries(t)], axis=0)
              for task, t in results["tasks"].items() if _classifier_summaries(t)}
    if not curves:
        return False
    plt = _plt()
    fig, ax = plt.subplots(figsize=_figsize(6, 3.6))
    for task, c in curves.items():
        ax.plot(np.arange(len(c)), c, label=task)
    ax.set_xlabel("diffusion step k (of the noise schedule)")
    ax.set_ylabel("fraction of human chunks used (k* <= k)")
    ax.set_ylim(0, 1.02)
    ax.legend(fontsize=8, title="task")
    ax.set_title("Human data used by X-Diffusion vs noise level")
    _save(fig, path)
    return True


def usage_fraction(task_out: dict) -> Optional[float]:
    """Share of (human chunk, k) pairs that count in the X-Diffusion loss (mean of usable_fraction)."""
    curves = [np.asarray(s["usable_fraction"]) for s in _classifier_summaries(task_out)]
    return float(np.mean(curves)) if curves else None


def _gain_points(results: dict, summary: dict) -> dict[str, tuple[float, float]]:
    """task -> (human data used, X-Diffusion minus robot-only in points), for tasks that have all three."""
    out = {}
    for task, t in results["tasks"].items():
        row, u = summary[task], usage_fraction(t)
        if u is not None and "xdiffusion" in row and "robot_only" in row:
            out[task] = (u, 100 * (row["xdiffusion"]["rate"] - row["robot_only"]["rate"]))
    return out


def plot_gain(results: dict, summary: dict, path: Path) -> bool:
    """X-Diffusion's gain over robot-only against the human data it used; False (nothing drawn) when no task has
    both methods' rollouts and k*."""
    points = _gain_points(results, summary)
    if not points:
        return False
    plt = _plt()
    fig, ax = plt.subplots(figsize=_figsize(6, 3.6))
    for task, (u, gain) in points.items():
        ax.scatter([u], [gain], label=task)
        ax.annotate(task, (u, gain), fontsize=8, xytext=(3, 3), textcoords="offset points")
    ax.axhline(0, color="grey", lw=0.8)
    ax.set_xlabel("fraction of human data used (mean over k of k* <= k)")
    ax.set_ylabel("X-Diffusion - robot only (success points)")
    ax.set_title("Gain over robot-only vs human data used")
    if len(points) > 1:
        ax.legend(fontsize=8, title="task")
    _save(fig, path)
    return True


def plot_classifier(results: dict, path: Path) -> bool:
    """Per task, p(robot) over k of the feasible and infeasible human chunks; False when no task has k*."""
    plt = _plt()
    tasks = [t for t, v in results["tasks"].items() if _classifier_summaries(v)]
    if not tasks:
        return False
    labels = _label_source(results)
    fig, axes = plt.subplots(1, len(tasks), figsize=_figsize(4 * len(tasks), 3.4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        s = _classifier_summaries(results["tasks"][task])[0]
        for key, label, color in (("feasible", f"feasible ({labels})", "tab:green"),
                                  ("infeasible", f"infeasible ({labels})", "tab:red")):
            mean = s.get(f"curve_{key}_mean")
            if mean is None:
                continue
            k = np.arange(len(mean))
            ax.plot(k, mean, color=color, label=label)
            q = s.get(f"curve_{key}_q")
            if q is not None:
                ax.fill_between(k, q[0], q[1], color=color, alpha=0.2)
        ax.axhline(0.5, color="grey", lw=0.8, ls="--")
        ax.set_title(f"{task}: AUROC(k*) demo {_fmt(s.get('auroc_kstar_demo'))}, "
                     f"chunk {_fmt(s.get('auroc_kstar_chunk'))}", fontsize=8)
        ax.set_xlabel("diffusion step k")
        ax.set_ylabel("classifier p(robot) (probability)")
        ax.set_ylim(0, 1)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    _save(fig, path)
    return True


def _strips(results: dict, out_dir: Path) -> tuple[list[str], list[str]]:
    """One PNG per task stacking the first recorded rollout of each method (seed 0): (figures, kept tasks).

    The frames live in the local cache only (the ledger keeps no videos). A task whose every method has them is
    drawn afresh; one missing some (a report regenerated on a fresh clone from the ledger) keeps the figure an
    earlier run drew in out_dir, if there is one, rather than overwrite it with fewer rows; else draws what it has."""
    written, kept = [], []
    for task, t in results["tasks"].items():
        rows, missing = [], 0
        name = f"results_rollouts_{task}.png"
        for method, seeds in t["methods"].items():
            e = seeds.get("0")
            if not e:
                continue
            sp = (Path(e["videos"][0]).with_name(Path(e["videos"][0]).stem + "-strip.npz")
                  if e.get("videos") else None)
            if sp is None or not sp.is_file():
                missing += 1
                continue
            strip = np.load(sp)["strip"].copy()
            ok = e["outcomes"][0]["success"]
            cv2.putText(strip, f"{method}: {'success' if ok else e['outcomes'][0]['failure_mode']}", (8, 22),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
            rows.append(strip)
        if missing and (out_dir / name).is_file():
            written.append(name)
            kept.append(task)
        elif rows:
            w = max(r.shape[1] for r in rows)
            rows = [np.pad(r, ((0, 0), (0, w - r.shape[1]), (0, 0))) for r in rows]
            img = np.concatenate(rows, axis=0)
            ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            atomic.write_bytes(out_dir / name, buf.tobytes())
            written.append(name)
    return written, kept


CALIBRATION_POINTS = ("expert", "expert_replay", "robot_only_narrow", "oracle")  # the bench's calibration points


def calibration_summary(calibration: dict | None) -> dict:
    """A task's calibration points as results.json carries them: per point present (CALIBRATION_POINTS) its
    successes, rollouts and every rollout's outcome (start, success, failure mode, frames, collision, joint-limit
    steps; the expert replay's also the expert's own success), nothing else (no videos, no timings)."""
    keep = ("success", "failure_mode", "frames", "collision", "joint_limit_steps", "expert_success")
    out = {}
    for name in CALIBRATION_POINTS:
        point = (calibration or {}).get(name)
        if not point:
            continue
        outcomes = [{"start": int(o.get("rollout", o.get("start", i))), **{k: o[k] for k in keep if k in o}}
                    for i, o in enumerate(point["outcomes"])]
        out[name] = {"successes": int(sum(bool(o["success"]) for o in outcomes)), "rollouts": len(outcomes),
                     "outcomes": outcomes}
    return out


def results_json(results: dict, claims: dict) -> dict:
    out = {"command": results.get("command"), "revision": results.get("revision"),
           "wall_seconds": results.get("wall_seconds"), "started": results.get("started"),
           "config": results.get("config"), "claims": claims, "tasks": {}}
    for task, t in results["tasks"].items():
        out["tasks"][task] = {"data": t.get("data"), "methods": {},
                              "calibration": calibration_summary(t.get("calibration"))}
        for method, seeds in t["methods"].items():
            out["tasks"][task]["methods"][method] = {
                s: {"rollouts": e["rollouts"], "successes": e["successes"],
                    "failure_modes": dict(Counter(o["failure_mode"] for o in e["outcomes"] if not o["success"])),
                    "train_seconds": e.get("train_seconds"), "eval_seconds": e.get("eval_seconds")}
                for s, e in seeds.items()}
        # Every rollout's outcome, so the statistics can be recomputed from this file alone.
        out["tasks"][task]["outcomes"] = [
            {"start": int(o["rollout"]), "method": method, "seed": int(s), "success": bool(o["success"]),
             "failure_mode": o.get("failure_mode"), "collision": bool(o.get("collision")),
             "joint_limit_steps": int(o.get("joint_limit_steps", 0)), "frames": int(o.get("frames", 0)),
             "infeasible_motion": infeasible_motion(o)}
            for method, seeds in t["methods"].items() for s, e in seeds.items() for o in e["outcomes"]]
        out["tasks"][task]["classifier"] = {
            s: {k: v.get(k) for k in ("auroc_kstar_demo", "auroc_kstar_demo_lo", "auroc_kstar_demo_hi",
                                       "auroc_kstar_chunk", "median_kstar_feasible",
                                   "median_kstar_infeasible", "never_fraction", "human_chunks",
                                   "human_chunks_feasible", "usable_fraction")}
            for s, v in t.get("classifier", {}).items()}
    return out


def paired_comparisons(results: dict, methods: list[str], reference: str = "xdiffusion") -> dict:
    """`reference` against every other method, paired by start (pipeline.eval.statistics): per task McNemar's
    exact test (seed 0) and a paired bootstrap 95 % CI of the difference; over tasks, the average margin over
    the best baseline with its CI."""
    if reference not in methods:
        return {}
    out: dict = {"reference": reference, "per_method": {}}
    rates: dict = {}
    for t, task in results["tasks"].items():
        rates[t] = {m: float(_outcome_matrix(task["methods"][m]).mean()) for m in methods if m in task["methods"]}
    for m in (m for m in methods if m != reference):
        per_task = {}
        pairs = {}
        for t, task in results["tasks"].items():
            if m not in task["methods"] or reference not in task["methods"]:
                continue
            a, b = _outcome_matrix(task["methods"][reference]), _outcome_matrix(task["methods"][m])
            n, k = min(len(a), len(b)), min(a.shape[1], b.shape[1])
            a, b = a[:n, :k], b[:n, :k]
            mc = st.mcnemar_exact(a[:, 0], b[:, 0])
            diff = st.paired_bootstrap_diff(a, b)
            per_task[t] = {"diff_points": 100 * diff.estimate, "ci_points": [100 * diff.lo, 100 * diff.hi],
                           "mcnemar_p": mc.p_value, "reference_only": mc.a_only, "other_only": mc.b_only}
            pairs[t] = (a, b)
        if pairs:
            margin = st.average_margin(pairs).margin
            out["per_method"][m] = {"per_task": per_task, "average_points": 100 * margin.estimate,
                                    "average_ci_points": [100 * margin.lo, 100 * margin.hi]}
    baselines = [m for m in methods if m != reference and all(m in r for r in rates.values())]
    if baselines:
        best = st.best_baseline(rates, baselines)
        out["best_baseline"] = best
        out["margin_over_best"] = out["per_method"].get(best)
        out["power"] = rollout_power(results, reference, best)
    return out


POWER_HALF_WIDTH = 0.06  # the target: the average margin's 95 % CI half-width <= 6 points


def rollout_power(results: dict, reference: str, baseline: str, tasks_planned: int = 5) -> dict:
    """How many paired rollouts per task the average margin reference - baseline needs for a CI half-width of
    POWER_HALF_WIDTH, from the discordance rates observed here (statistics.rollouts_for_margin); also for
    `tasks_planned` tasks, assuming each has the mean of the observed tasks' discordance."""
    rates = {}
    for t, task in results["tasks"].items():
        if reference in task["methods"] and baseline in task["methods"]:
            a, b = _outcome_matrix(task["methods"][reference]), _outcome_matrix(task["methods"][baseline])
            n, k = min(len(a), len(b)), min(a.shape[1], b.shape[1])
            rates[t] = st.discordance_rates(a[:n, :k].mean(1), b[:n, :k].mean(1))
    if not rates:
        return {}
    mean = (float(np.mean([p for p, _ in rates.values()])), float(np.mean([q for _, q in rates.values()])))
    if sum(mean) == 0:
        mean = (0.5 / max(len(rates), 1), 0.0)  # no discordant start seen: a floor, not an estimate
    return {"baseline": baseline, "half_width": POWER_HALF_WIDTH, "discordance": rates,
            "rollouts_here": st.rollouts_for_margin(POWER_HALF_WIDTH, list(rates.values())),
            "tasks_planned": tasks_planned,
            "rollouts_planned": st.rollouts_for_margin(POWER_HALF_WIDTH, [mean] * tasks_planned)}


def git_revision_of_this_checkout() -> str:

    return git_revision()


def _method_lines(methods: list[str]) -> list[str]:
    """One line per method: what it is, and what still differs from its paper (pipeline.learning.methods)."""
    described = method_descriptions()
    return [f"- **{METHOD_LABELS.get(m, m)}** (`{m}`): {described.get(m, 'no description')}" for m in methods]


MISSING = "—"  # a table cell with no value (the text around the table says why)


def _fmt(x, nd=2) -> str:
    return MISSING if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{nd}f}"


def _label_source(results: dict) -> str:
    """Where the feasible / infeasible labels of the human demos come from (the bench: the simulator's truth)."""
    return results.get("labels", "sim truth")


def _job_seconds(results: dict) -> float:
    return float(sum(e.get("train_seconds", 0.0) + e.get("eval_seconds", 0.0)
                     for t in results.get("tasks", {}).values() for seeds in t.get("methods", {}).values()
                     for e in seeds.values()))


def _method_names(methods) -> str:
    names = [METHOD_LABELS.get(m, m) for m in methods]
    return ", ".join(names[:-1]) + (" and " if len(names) > 1 else "") + names[-1] if names else "none"


def _needs(methods: list[str], *needed: str) -> Optional[str]:
    """None when every needed method was evaluated, else the one sentence saying what is missing."""
    missing = [m for m in needed if m not in methods]
    if not missing:
        return None
    present = [m for m in needed if m in methods]
    return (f"Not run here: needs rollouts of {_method_names(missing)}"
            + (f" beside {_method_names(present)}'s" if present else "")
            + f"; this run evaluated {_method_names(methods)} (`xdiff bench paper` evaluates every method).")


# The data table's columns: (key in results["tasks"][t]["data"], header, format); a column no task has is left out.
DATA_COLUMNS = (("robot_demos", "robot demos", "int"), ("human_demos", "human demos", "int"),
                ("human_demos_trained", "human demos trained on", "int"),
                ("human_feasible_true", "feasible (sim truth)", "int"),
                ("human_feasible_pred", "feasible (pipeline replay)", "int"),
                ("replay_agreement", "replay agreement", "float"), ("excluded", "left out (reason)", "excluded"))


def _data_cell(value, kind: str) -> str:
    if value is None:
        return MISSING
    if kind == "excluded":
        return "; ".join(f"{d}: {r}" for d, r in sorted(value.items())).replace("|", "/") or "none"
    return _fmt(value) if kind == "float" else str(value)


def inline_images(markdown: str, folder) -> str:
    """The Markdown with every relative `![alt](file.png)` replaced by the file as a base64 data URI (what a
    viewer without the folder, the Dagster UI's metadata, can show); a missing file becomes one sentence."""
    folder = Path(folder)

    def embed(match) -> str:
        alt, target = match.group(1), match.group(2)
        if re.match(r"^[a-z]+:", target):
            return match.group(0)
        path = folder / target
        if not path.is_file():
            return f"*(Figure `{target}` was not drawn in this run.)*"
        return f"![{alt}](data:image/png;base64,{base64.b64encode(path.read_bytes()).decode()})"

    return re.sub(r"!\[([^\]]*)\]\(([^)\s]+)\)", embed, markdown)


def results_from_json(data: dict) -> dict:
    """The `results` a report was written from, as far as its results.json keeps them (every rollout's outcome, the
    classifier summaries without their curves, the data summaries): enough to redraw the success table and bars and
    the usable-fraction and gain figures without the bench's cache (`redraw_figures`)."""
    tasks = {}
    for task, t in data["tasks"].items():
        methods: dict = {}
        for o in t.get("outcomes", []):
            entry = methods.setdefault(o["method"], {}).setdefault(str(o["seed"]), {"outcomes": []})
            entry["outcomes"].append({**o, "rollout": o["start"]})
        for seeds in methods.values():
            for e in seeds.values():
                e["rollouts"], e["successes"] = len(e["outcomes"]), int(sum(o["success"] for o in e["outcomes"]))
        tasks[task] = {"methods": methods, "classifier": t.get("classifier") or {}, "data": t.get("data") or {},
                       "calibration": t.get("calibration") or {}}
    return {"command": data.get("command"), "revision": data.get("revision"), "config": data.get("config") or {},
            "tasks": tasks}


def redraw_figures(results_json, out_dir=None) -> dict[str, Path]:
    """Redraw results_table, _success_bars, _usable_fraction and _gain_vs_usage from a results.json (into its
    folder by default) at the current figure settings; the classifier curves and rollout frames need the bench."""
    results_json = Path(results_json)
    out_dir = Path(out_dir) if out_dir is not None else results_json.parent
    results = results_from_json(json.loads(results_json.read_text()))
    summary, methods = summarize(results), _methods(results)
    paths = {"table": out_dir / "results_table.png", "bars": out_dir / "results_success_bars.png",
             "usable": out_dir / "results_usable_fraction.png", "gain": out_dir / "results_gain_vs_usage.png"}
    plot_table(summary, methods, paths["table"])
    plot_bars(summary, methods, paths["bars"])
    if not plot_usable_fraction(results, paths["usable"]):
        paths.pop("usable")
    if not plot_gain(results, summary, paths["gain"]):
        paths.pop("gain")
    return paths


def classifier_summary(kstar_frame, feasible: dict, val_accuracy: Optional[dict] = None) -> dict:
    """The report's classifier summary (the keys the bench's classifier summary has) from a stored k* table
    (KStarResult.to_frame: demo, frame, kstar, p_000...) and each human demo's feasible label (True / False; a
    demo without one counts toward k* and the usable fraction but not toward the AUROCs)."""
    curve_cols = sorted(c for c in kstar_frame.columns if c.startswith("p_"))
    K = len(curve_cols)
    kstar = kstar_frame["kstar"].to_numpy(np.int64)
    curves = kstar_frame[curve_cols].to_numpy(float)
    demos = kstar_frame["demo"].astype(str).to_numpy()
    label = np.array([feasible.get(d) for d in demos], dtype=object)
    known = np.array([v is not None for v in label], dtype=bool)
    truth = np.array([bool(v) for v in label], dtype=bool) & known
    false = ~truth & known
    demo_ids = sorted({d for d, k in zip(demos, known) if k})
    demo_k = np.array([kstar[demos == d].mean() for d in demo_ids])
    demo_infeasible = np.array([not feasible[d] for d in demo_ids], dtype=bool)

    def median(mask) -> Optional[float]:
        return float(np.median(kstar[mask])) if mask.any() else None

    lo, hi = auroc_interval(demo_k, demo_infeasible) if len(demo_ids) else (float("nan"), float("nan"))
    balanced = (val_accuracy or {}).get("balanced")
    return {"usable_fraction": usable(kstar, K).tolist(),
            "curve_feasible_mean": curves[truth].mean(0).tolist() if truth.any() else None,
            "curve_infeasible_mean": curves[false].mean(0).tolist() if false.any() else None,
            "curve_feasible_q": np.percentile(curves[truth], [25, 75], axis=0).tolist() if truth.any() else None,
            "curve_infeasible_q": np.percentile(curves[false], [25, 75], axis=0).tolist() if false.any() else None,
            "auroc_kstar_chunk": auroc(kstar[known], false[known]) if known.any() else float("nan"),
            "auroc_kstar_demo": auroc(demo_k, demo_infeasible) if len(demo_ids) else float("nan"),
            "auroc_kstar_demo_lo": lo, "auroc_kstar_demo_hi": hi,
            "median_kstar_feasible": median(truth), "median_kstar_infeasible": median(false),
            "never_fraction": float(np.mean(kstar >= K)) if len(kstar) else None,
            "val_accuracy_balanced": list(map(float, balanced)) if balanced is not None and len(balanced) else None,
            "human_chunks": int(len(kstar)), "human_chunks_feasible": int(truth.sum())}


def stored_task_results(store, task: str) -> dict:
    """A task's "classifier" and "data" entries of the report's results from what the asset graph stored (the main
    job's report): k* of its human chunks (kstar_annotations) with the pipeline's own feasibility labels (the
    feasible column of training_chunks, from the replay), the classifier's held-out accuracy per k
    (kstar_classifier's config.json) and the demo counts of its manifest (task_demos) and chunks (training_chunks).
    What is not stored is left out (the report then says the section was not run)."""
    out: dict = {"classifier": {}, "data": {}}
    feasible: dict = {}
    if store.exists("training_chunks", task):
        chunks = store.read_frame("training_chunks", task, columns=["demo", "embodiment", "feasible"])
        human = chunks[chunks["embodiment"] == "human"]
        feasible = {str(d): bool(f) for d, f in human.groupby("demo")["feasible"].first().items() if f is not None}
        out["data"]["human_demos_trained"] = int(human["demo"].nunique())
        out["data"]["human_feasible_pred"] = int(sum(feasible.values()))
    if store.exists("task_demos", task):
        manifest = store.read_frame("task_demos", task)
        out["data"]["robot_demos"] = int((manifest["embodiment"] == "robot").sum())
        out["data"]["human_demos"] = int((manifest["embodiment"] == "human").sum())
        out["data"]["excluded"] = {str(r.demo): str(r.reason) for r in manifest.itertuples() if not r.usable}
    if store.exists("kstar_annotations", task):
        config = store.folder("kstar_classifier", task) / "config.json"
        accuracy = json.loads(config.read_text()).get("val_accuracy") if config.exists() else None
        out["classifier"]["0"] = classifier_summary(store.read_frame("kstar_annotations", task), feasible, accuracy)
    return out


def write_report(results: dict, out_dir="docs", *, notes: str = "") -> dict[str, Path]:
    """Write results.md, results.json and results_*.png into out_dir; returns the paths of what it wrote (a figure
    it could not draw from these results, e.g. the gain plot without robot-only rollouts, is not in the dict).

    Optional keys of `results` beside the bench's: "title", "source" (what produced the results), "labels" (where
    the human demos' feasible labels come from, default "sim truth") and "not_evaluated" (method -> why it has no
    rollouts here)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summarize(results)
    methods = _methods(results)
    tasks = list(summary)
    labels = _label_source(results)
    paths = {"md": out_dir / "results.md", "json": out_dir / "results.json",
             "table": out_dir / "results_table.png", "bars": out_dir / "results_success_bars.png",
             "usable": out_dir / "results_usable_fraction.png", "gain": out_dir / "results_gain_vs_usage.png",
             "classifier": out_dir / "results_classifier.png"}
    plot_table(summary, methods, paths["table"])
    plot_bars(summary, methods, paths["bars"])
    drawn = {"usable": plot_usable_fraction(results, paths["usable"]),
             "gain": plot_gain(results, summary, paths["gain"]),
             "classifier": plot_classifier(results, paths["classifier"])}
    for key, ok in drawn.items():
        if not ok:
            paths.pop(key)
    strips, kept_strips = _strips(results, out_dir)
    claims = claims_check(results, summary, methods)
    paired = paired_comparisons(results, methods)
    atomic.write_json(paths["json"], {**results_json(results, claims), "paired": paired})

    cfg = results.get("config", {})
    avg = averages(summary, methods)
    check = claims["xdiffusion_best_by_16_points"]
    job_seconds = _job_seconds(results)
    has_classifier = any(_classifier_summaries(results["tasks"][t]) for t in tasks)
    # Failure-mode columns in the rollout's order (pipeline.runtime.episode.FAILURE_MODES), a drop mode only where
    # one happened; v4 records keep their one "dropped_object" before v5's drops, which split it by what happened.
    seen_modes = {k for t in tasks for m in methods if m in summary[t] for k in summary[t][m].get("failures", {})}
    failure_columns = [k for k in FAILURE_MODES if k not in DROP_MODES or k in seen_modes]
    if "dropped_object" in seen_modes:
        failure_columns.insert(failure_columns.index("joint_limit") + 1, "dropped_object")
    failure_columns += sorted(seen_modes - set(failure_columns))
    no_kstar = ("Not run here: no task has k* annotations (the kstar_annotations of a task, or the bench's "
                "classifier).")
    L = [f"# {results.get('title', 'Paper bench results')}", "",
         f"Generated by `pipeline.eval.report.write_report` from "
         f"{results.get('source', '`xdiff bench paper` (docs/evaluation.md)')}.", "",
         f"- command: `{results.get('command')}`",
         f"- git revision: `{results.get('revision') or git_revision_of_this_checkout()}`",
         *([f"- wall time: {results['wall_seconds'] / 60:.1f} min (started {results.get('started')},"
            " includes cached steps at their cache-read cost)"] if results.get("wall_seconds") else []),
         *([f"- job time: {job_seconds / 60:.1f} min of training + rollouts summed over the "
            f"(task, method, seed) jobs as they were computed (cached ones count at their original cost; "
            f"`--jobs {cfg.get('jobs', 1)}` ran that many at once)"] if job_seconds > 0 else []),
         "- setting: " + ", ".join(x for x in (
             f"{cfg['robot_demos']} robot demos (narrow)" if cfg.get("robot_demos") is not None else "",
             f"{cfg['human_demos']} human demos (wide)" if cfg.get("human_demos") is not None else "",
             f"{cfg.get('seeds', 1)} training seed(s)" + (
                 " (" + ", ".join(f"{m}: {n}" for m, n in cfg["method_seeds"].items()) + "; a paired comparison "
                 "uses the seeds both methods have)" if cfg.get("method_seeds") else ""),
             f"{cfg.get('rollouts')} rollouts per task/method/seed from the wide distribution "
             f"({cfg.get('split', 'dev')} starts)",
             f"config preset `{cfg['preset']}` with overrides `{cfg.get('overrides', {})}` (pipeline.config)"
             if cfg.get("preset") else "") if x), "",
         "## Methods", "", *_method_lines(methods)]
    not_evaluated = results.get("not_evaluated") or {}
    if not_evaluated:
        by_reason: dict[str, list[str]] = {}
        for m, why in not_evaluated.items():
            by_reason.setdefault(why, []).append(m)
        L += ["", "Not rolled out in this run: " + "; ".join(
            f"{_method_names(ms)} ({why})" for why, ms in by_reason.items()) + "."]
    L += ["", "## 1. Success rate (%), mean [95% Wilson CI] over rollouts and seeds", "",
          "| task | " + " | ".join(METHOD_LABELS.get(m, m) for m in methods) + " |",
          "|---|" + "---|" * len(methods)]
    for t in tasks:
        cells = []
        for m in methods:
            e = summary[t].get(m)
            cells.append(f"{100 * e['rate']:.0f} [{100 * e['lo']:.0f}, {100 * e['hi']:.0f}] ({e['successes']}/"
                         f"{e['rollouts']})" if e else MISSING)
        L.append(f"| {t} | " + " | ".join(cells) + " |")
    L.append("| **average** | " + " | ".join(f"**{100 * avg[m]:.1f}**" for m in methods) + " |")
    if any(e is None for t in tasks for e in (summary[t].get(m) for m in methods)):
        L += ["", f"{MISSING}: the method has no rollouts of that task in this run."]
    if any(len(summary[t][m]["per_seed"]) > 1 for t in tasks for m in methods if m in summary[t]):
        L += ["", "Per training seed (successes of each seed's rollouts, seed 0 / seed 1 / ...): how much of the "
              "spread is the seed's.", "", "| task | " + " | ".join(METHOD_LABELS.get(m, m) for m in methods) + " |",
              "|---|" + "---|" * len(methods)]
        for t in tasks:
            def per_seed(m: str) -> str:
                counts = summary[t][m]["per_seed_successes"]
                return " / ".join(str(counts[k]) for k in sorted(counts, key=int))
            L.append(f"| {t} | " + " | ".join(per_seed(m) if m in summary[t] else MISSING for m in methods) + " |")
    L += ["", "![table](results_table.png)", "", "## 2. Success per task and method", "",
          "![bars](results_success_bars.png)", "", "Failure modes of failed rollouts (all seeds):", "",
          "| task | method | " + " | ".join(failure_columns) + " |",
          "|---|---|" + "---|" * len(failure_columns)]
    for t in tasks:
        for m in methods:
            if m not in summary[t]:
                continue
            f = summary[t][m].get("failures", {})
            L.append(f"| {t} | {m} | " + " | ".join(str(f.get(k, 0)) for k in failure_columns) + " |")
    L += ["", "## 3. Fraction of human chunks used vs diffusion step", ""]
    L += ["![usable](results_usable_fraction.png)"] if "usable" in paths else [no_kstar]
    L += ["", "## 4. X-Diffusion's gain over robot-only vs human data used", ""]
    gains = _gain_points(results, summary)
    if "gain" in paths:
        L += ["![gain](results_gain_vs_usage.png)", "", "| task | human data used | gain (points) |", "|---|---|---|"]
        L += [f"| {t} | {_fmt(u)} | {_fmt(g, 1)} |" for t, (u, g) in gains.items()]
    else:
        L.append(_needs(methods, "robot_only", "xdiffusion") or no_kstar)
    L += ["", f"## 5. Classifier p(robot) vs k, feasible vs infeasible human demos ({labels} labels)", ""]
    if has_classifier:
        L += ["![classifier](results_classifier.png)", "",
              "| task | seed | AUROC k* (per demo) | AUROC k* (per chunk) | median k* feasible | median k* infeasible "
              "| share k*=K | val. acc. at k = 0 / K/2 / K-1 |", "|---|---|---|---|---|---|---|---|"]
        undefined = False
        for t in tasks:
            for s, c in sorted(results["tasks"][t].get("classifier", {}).items()):
                acc = c.get("val_accuracy_balanced")
                acc_s = "/".join(f"{acc[k]:.2f}" for k in (0, len(acc) // 2, len(acc) - 1)) if acc else MISSING
                row = [_fmt(c.get("auroc_kstar_demo")), _fmt(c.get("auroc_kstar_chunk")),
                       _fmt(c.get("median_kstar_feasible"), 0), _fmt(c.get("median_kstar_infeasible"), 0),
                       _fmt(c.get("never_fraction")), acc_s]
                undefined |= MISSING in row
                L.append(f"| {t} | {s} | " + " | ".join(row) + " |")
        if undefined:
            L += ["", f"{MISSING}: undefined here: an AUROC or median needs human chunks of both labels (feasible and "
                  f"infeasible by the {labels}), and the validation accuracy needs two demos of each embodiment "
                  "held out."]
    else:
        L.append(no_kstar)
    L += ["", "## Data and diagnostics", ""]
    data = {t: results["tasks"][t].get("data") or {} for t in tasks}
    columns = [c for c in DATA_COLUMNS if any(d.get(c[0]) is not None for d in data.values())]
    if columns:
        L += ["| task | " + " | ".join(h for _, h, _ in columns) + " |", "|---|" + "---|" * len(columns)]
        L += [f"| {t} | " + " | ".join(_data_cell(d.get(k), kind) for k, _, kind in columns) + " |"
              for t, d in data.items()]
        if not any(c[0] == "human_feasible_true" for c in columns):
            L += ["", "The simulator's truth (feasible by a replay of the true hand path) is not read by the pipeline; "
                  "`xdiff bench paper` reports it and the replay's agreement with it."]
        if any(d.get(k) is None for d in data.values() for k, _, _ in columns):
            L += ["", f"{MISSING}: not recorded for that task."]
    else:
        L.append("Not run here: no task's data summary was recorded.")
    L += ["", "## Target", ""]
    if check.get("evaluated"):
        L.append(f"Target: X-Diffusion best on every task and >= {TARGET_MARGIN:.0f} points above the best "
                 f"baseline on average. Best baseline on average: {check['best_baseline']} "
                 f"({100 * avg[check['best_baseline']]:.1f}%); X-Diffusion {100 * avg['xdiffusion']:.1f}%, margin "
                 f"{check['margin_points']:+.1f} points; best on every task: {check['best_on_every_task']} "
                 f"({', '.join(f'{t}: {v}' for t, v in check['best_per_task'].items())}). "
                 f"**Target {'met' if check['met'] else 'not met'}.**")
    else:
        L.append(f"Not run here: the target compares X-Diffusion with the baselines; this run evaluated "
                 f"{_method_names(methods)} (`xdiff bench paper` evaluates every method).")
    calibrated = {t: results["tasks"][t]["calibration"] for t in tasks if results["tasks"][t].get("calibration")}
    if calibrated:
        L += ["", "## Calibration points (success %, [95% Wilson CI])", "",
              "Expert: the scripted robot expert from the exact evaluation starts (the ceiling). Robot-only narrow: "
              "the robot-only policy (seed 0) on starts from its own narrow training distribution. Oracle: Diffusion "
              f"Policy trained on {cfg.get('oracle_demos')} wide-distribution robot demos, on the evaluation starts.",
              "", "| task | expert | robot-only (narrow starts) | oracle |", "|---|---|---|---|"]
        for t, c in calibrated.items():
            cells = []
            for key in ("expert", "robot_only_narrow", "oracle"):
                p, lo, hi = wilson(c[key]["successes"], len(c[key]["outcomes"]))
                cells.append(f"{100 * p:.0f} [{100 * lo:.0f}, {100 * hi:.0f}]")
            L.append(f"| {t} | " + " | ".join(cells) + " |")
    else:
        L += ["", "Calibration points (the expert's ceiling, robot-only on its own starts, the oracle): not run here; "
              "`xdiff bench paper` runs them."]
    seeds_known = [f"{name} seed {cfg[key]}" for name, key in (("dev", "bench_seed"), ("test", "test_seed"))
                   if cfg.get(key) is not None]
    L += ["", f"Evaluation starts: split `{cfg.get('split', 'dev')}`" + (f" ({', '.join(seeds_known)})" if seeds_known
                                                                          else "")
          + ". Budgets, samplers and thresholds are chosen on the dev starts only; no choice was made on the test "
          "starts."]
    if paired.get("per_method"):
        L += ["", f"## Paired comparisons: {paired['reference']} minus each method", "",
              "Same starts and sampling noise for every method. Per task: difference in success points with a "
              "paired bootstrap 95% CI (starts resampled), and McNemar's exact p (seed 0). Last column: the "
              "average over tasks with its CI.", "",
              "| method | " + " | ".join(tasks) + " | average |", "|---|" + "---|" * (len(tasks) + 1)]
        for m, c in paired["per_method"].items():
            cells = [(f"{v['diff_points']:+.0f} [{v['ci_points'][0]:+.0f}, {v['ci_points'][1]:+.0f}] "
                      f"p={v['mcnemar_p']:.2g}") if (v := c["per_task"].get(t)) else MISSING for t in tasks]
            L.append(f"| {m} | " + " | ".join(cells) + f" | {c['average_points']:+.1f} "
                     f"[{c['average_ci_points'][0]:+.1f}, {c['average_ci_points'][1]:+.1f}] |")
        if paired.get("margin_over_best"):
            mb = paired["margin_over_best"]
            L += ["", f"Margin over the best baseline ({paired['best_baseline']}): {mb['average_points']:+.1f} points, "
                  f"95% CI [{mb['average_ci_points'][0]:+.1f}, {mb['average_ci_points'][1]:+.1f}] "
                  f"({'excludes' if mb['average_ci_points'][0] > 0 or mb['average_ci_points'][1] < 0 else 'includes'} 0)."]
        pw = paired.get("power") or {}
        if pw:
            rates = ", ".join(f"{t}: {p:.2f} / {q:.2f}" for t, (p, q) in pw["discordance"].items())
            L += ["", f"Rollouts for a ±{100 * pw['half_width']:.0f}-point CI of that margin "
                  f"(`statistics.rollouts_for_margin`, normal approximation, from the discordance observed here: "
                  f"P({paired['reference']} only) / P({pw['baseline']} only) = {rates}): {pw['rollouts_here']} per task "
                  f"for these {len(pw['discordance'])} task(s); {pw['rollouts_planned']} per task for "
                  f"{pw['tasks_planned']} tasks with the mean discordance. More training seeds do not replace "
                  "rollouts: a seed effect is not reduced by more rollouts, so this is a lower bound."]
    else:
        L += ["", "Paired comparisons (X-Diffusion minus each other method, by start): not run here; they need "
              f"X-Diffusion and at least one other method, and this run evaluated {_method_names(methods)}."]
    L += ["", "## The paper's claims on this bench", "",
          "Each claim is judged on paired numbers (same starts and sampling noise): a difference in points with "
          "its paired-bootstrap 95% CI; \"holds\" needs the CI to exclude 0 in the paper's direction.", "",
          "| claim | verdict | per task |", "|---|---|---|"]
    not_run = "not run here"
    ci = check.get("margin_ci_points")
    ceiling = [t for t, v in check.get("at_ceiling", {}).items() if v]
    claim1 = (f"1. X-Diffusion best on every task below the ceiling, +{TARGET_MARGIN:.0f} points on average "
              "(CI excludes 0)")
    if check.get("evaluated"):
        L.append(f"| {claim1} | {'holds' if check.get('met') else 'does not hold'} | "
                 f"margin {_fmt(check.get('margin_points'), 1)} points over {check.get('best_baseline')}"
                 + (f", CI [{ci[0]:+.1f}, {ci[1]:+.1f}]" if ci else "")
                 + f"; at the ceiling: {', '.join(ceiling) or 'none'} |")
    else:
        why = _needs(methods, "xdiffusion") or (f"Not run here: needs a baseline's rollouts beside X-Diffusion's; this "
                                                 f"run evaluated {_method_names(methods)} (`xdiff bench paper` "
                                                 "evaluates every method).")
        L.append(f"| {claim1} | {not_run} | {why} |")

    def paired_row(label: str, c: dict, needed: tuple[str, str], what: str = "points") -> str:
        if not c or not c.get("evaluated"):
            return f"| {label} | {not_run} | {_needs(methods, *needed) or 'No task has rollouts of both.'} |"
        cells = "; ".join(f"{t}: {v['diff_points']:+.0f} [{v['ci_points'][0]:+.0f}, {v['ci_points'][1]:+.0f}]"
                          for t, v in c["per_task"].items())
        a = c["average_ci_points"]
        return (f"| {label} | {'holds' if c['holds'] else 'does not hold'} (average {c['average_diff_points']:+.1f} "
                f"{what} [{a[0]:+.1f}, {a[1]:+.1f}]) | {cells} |")

    L.append(paired_row("2. Naive co-training executes infeasible motion (share of rollouts with a table contact or "
                        "joint-limit saturation, naive minus X-Diffusion)",
                        claims.get("naive_executes_infeasible_motion", {}), ("naive", "xdiffusion"),
                        "points of rollouts"))
    L.append(paired_row("3a. Filtered beats naive co-training", claims["filtered_beats_naive"], ("filtered", "naive")))
    L.append(paired_row("3b. Positive transfer (X-Diffusion > robot only) on every task",
                        claims["positive_transfer_every_task"], ("xdiffusion", "robot_only")))
    g = claims["gain_tracks_usage"]
    claim4 = "4. Tasks that use more human data gain more over robot-only (Spearman rho over tasks)"
    if g["spearman_rho"] is not None:
        cells = "; ".join(f"{t}: used {g['usage'][t]:.2f}, gain {g['gain_points'][t]:+.0f}" for t in sorted(g["usage"]))
        L.append(f"| {claim4} | {'holds' if g['holds'] else 'does not hold'} (rho {_fmt(g['spearman_rho'])}, exact "
                 f"one-sided permutation p {_fmt(g.get('permutation_p'))}, spread of usage {_fmt(g['spread'])}; holds "
                 f"needs rho > 0, p < {CLAIM_ALPHA} and a spread >= {USAGE_SPREAD}) | {cells} |")
    else:
        why = _needs(methods, "robot_only", "xdiffusion") or (
            f"Not run here: a rank correlation needs at least 3 tasks whose human data use and gain differ; this run "
            f"has {g['tasks']}.")
        L.append(f"| {claim4} | {not_run} | {why} |")
    k = claims["feasible_chunks_get_lower_kstar"]
    claim5 = (f"5. Feasible human demos get a lower k* (AUROC of the demo's mean k* for infeasible vs feasible, "
              f"{labels} labels, bootstrap CI over demos; holds if every CI is above 0.5)")
    defined = {t: v for t, v in k["per_task"].items() if np.isfinite(v["auroc_kstar_demo"])}
    if defined:
        cells = "; ".join(f"{t}: {v['auroc_kstar_demo']:.2f} [{_fmt(v['auroc_kstar_demo_lo'])}, "
                          f"{_fmt(v['auroc_kstar_demo_hi'])}]" for t, v in defined.items())
        undefined = sorted(set(k["per_task"]) - set(defined))
        cells += f"; undefined (one label only, not judged): {', '.join(undefined)}" if undefined else ""
        L.append(f"| {claim5} | {'holds' if k['holds'] else 'does not hold'} | {cells} |")
    else:
        why = (f"Not run here: no task has human demos of both labels by the {labels}." if has_classifier
               else no_kstar)
        L.append(f"| {claim5} | {not_run} | {why} |")
    if strips:
        L += ["", "## Rollout frames (seed 0, rollout 0, camera 0)", ""]
        if kept_strips:
            L += [f"Kept from the run that drew them (this run's cache lacks some methods' frames; the ledger holds no "
                  f"videos), so a row can show a policy trained before its method's current budget: "
                  f"{', '.join(kept_strips)}.", ""]
        L += [f"![{s}]({s})" for s in strips]
    if notes:
        L += ["", "## Analysis", "", notes.strip()]
    atomic.write_bytes(paths["md"], ("\n".join(L) + "\n").encode())
    return paths
