"""The k* options of bench v5, chosen on dev (docs/evaluation.md, "Bench v5", section 7; issue 31).

Per task: the v5 training data exactly as the claims run builds it (pipeline.eval.bench._task_data with
BenchConfig(bench_version=5), cached under data/bench/v5/<task>), then the classifier of each candidate A-D trained
and its k* annotated through the bench's own code (train_classifier, annotate_kstar, as bench._classifier calls
them), and the section's figures:
  1. the median k* of the feasible human chunks (target <= 5);
  2. the AUROC of chunk k* for infeasible against feasible chunks, each chunk labelled by its demo (>= 0.95);
  3. the share of held-out robot chunks with k* = 0, each scored only by a classifier that did not train on its
     demo (ClassifierResult.heldout_robot_kstar; for A the demo val_fraction holds out) (>= 0.95);
  4. bottle_upright only: the median of the feasible demos' mean k* split by the sign of the neck yaw at the demo's
     start (the generator's truth scene.json), the two medians within 3 steps of each other.
Labels are the replay truth (`feasible_true`, gen/truth/human/<demo>/feasibility.json), as in bench._classifier.

Results: docs/dev/kstar_v5/<task>.json (one entry per candidate and classifier seed; an entry that exists is
skipped, so the study resumes), plots docs/dev/kstar_v5/<task>_*.png, and docs/dev/kstar_v5/README.md (the table
and the adoption rule's outcome over the tasks done; text below a "<!-- notes -->" line is kept).

    # the data, one task after another (1 worker), then the study, which waits for each task's data line in the log
    MUJOCO_GL=egl OMP_NUM_THREADS=1 PYTHONPATH=$PWD .venv/bin/python bench/kstar_options_dev.py --stage data
    MUJOCO_GL=egl OMP_NUM_THREADS=1 PYTHONPATH=$PWD .venv/bin/python bench/kstar_options_dev.py --stage study \
        --wait-for-log /work/notes/kstar_dev.log --commit
    PYTHONPATH=$PWD .venv/bin/python bench/kstar_options_dev.py --stage readme
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Optional

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from pipeline.eval.bench import BenchConfig, _task_data  # noqa: E402
from pipeline.eval.report import git_revision  # noqa: E402
from pipeline.eval.statistics import auroc, auroc_interval  # noqa: E402
from pipeline.io import atomic  # noqa: E402
from pipeline.io.layout import truth_dir  # noqa: E402
from pipeline.learning import annotate_kstar, train_classifier  # noqa: E402
from pipeline.learning.symmetry import TASK_SYMMETRIES  # noqa: E402

TASK_ORDER = ("bottle_upright", "push_plate", "close_drawer", "mug_on_rack", "pan_on_plate")
CANDIDATES = ("A", "B", "C", "D")
CANDIDATE_TEXT = {
    "A": "paper: one classifier, val_fraction 0.2 demos held out, p >= 0.5",
    "B": "cross-fit: cross_fit_folds 5, a human chunk's p the folds' mean",
    "C": "cross-fit + Platt: B with calibrate 'platt', calibration_robot_coverage 0.98",
    "D": "C + mirror copies: C with symmetric_copies (only where a symmetry is registered; elsewhere D is C)",
}
TARGETS = {"fig1": 5.0, "fig2": 0.95, "fig3": 0.95, "fig4": 3.0}
OUT = Path("docs/dev/kstar_v5")
NOTES_MARK = "<!-- notes -->"


def bench_config(workers: int) -> BenchConfig:
    """The claims run's bench (v5, paper preset, 5 narrow robot + 100 human demos, data seed 0)."""
    return BenchConfig(bench_version=5, workers=int(workers), num_threads=1)


def log(msg: str) -> None:
    print(f"{time.strftime('%H:%M:%S', time.gmtime())} {msg}", flush=True)


def host() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        return next((ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.startswith("Model name")), "unknown")
    except Exception:  # lscpu missing: say so rather than fail the study
        return "unknown"


def load_average() -> list[float]:
    try:
        return [float(v) for v in Path("/proc/loadavg").read_text().split()[:3]]
    except OSError:
        return []


def candidate_config(base, candidate: str, seed: int):
    """The ClassifierConfig of a candidate (docs/evaluation.md section 7): all else as the paper preset."""
    cfg = dataclasses.replace(base, seed=int(seed), progress=False)
    if candidate == "A":
        return dataclasses.replace(cfg, cross_fit_folds=0, calibrate="", symmetric_copies=False)
    if candidate == "B":
        return dataclasses.replace(cfg, cross_fit_folds=5, calibrate="", symmetric_copies=False)
    if candidate == "C":
        return dataclasses.replace(cfg, cross_fit_folds=5, calibrate="platt", calibration_robot_coverage=0.98,
                                   symmetric_copies=False)
    if candidate == "D":
        return dataclasses.replace(cfg, cross_fit_folds=5, calibrate="platt", calibration_robot_coverage=0.98,
                                   symmetric_copies=True)
    raise ValueError(f"unknown candidate {candidate!r}; expected one of {CANDIDATES}")


# --- the data --------------------------------------------------------------------------------------------------

def build_data(tasks, workers: int) -> None:
    cfg = bench_config(workers)
    for task in tasks:
        t0 = time.time()
        log(f"[{task}] data: start (cache {cfg.cache_root / task}, data key {cfg.fingerprint(what='data')})")
        data = _task_data(cfg, task, log=log)
        log(f"[{task}] data: done in {time.time() - t0:.0f} s, {len(data.demos)} demos, "
            f"{len(data.excluded)} excluded")


def wait_for_data(task: str, log_path: Path, poll_s: float = 60.0) -> Optional[dict]:
    """Block until the data stage's "[task] data: done" line is in its log; that line's figures."""
    pattern = re.compile(rf"^(\S+) \[{re.escape(task)}\] data: done in (\d+) s, (\d+) demos, (\d+) excluded")
    start_pattern = re.compile(rf"^(\S+) \[{re.escape(task)}\] data: start \(cache (\S+), data key (\w+)\)")
    announced = False
    while True:
        text = log_path.read_text(errors="replace") if log_path.is_file() else ""
        info = {}
        for line in text.replace("\r", "\n").splitlines():
            s = start_pattern.match(line)
            if s:
                info.update(started_utc=s.group(1), data_key_at_build=s.group(3))
            m = pattern.match(line)
            if m:
                info.update(done_utc=m.group(1), build_seconds=int(m.group(2)), demos=int(m.group(3)),
                            excluded=int(m.group(4)))
                return info
        if not announced:
            log(f"[{task}] waiting for its data ({log_path})")
            announced = True
        time.sleep(poll_s)


# --- the figures -----------------------------------------------------------------------------------------------

def neck_yaws(data) -> dict[str, float]:
    """bottle_upright: each human demo's neck yaw at its start (the generator's truth scene.json)."""
    truth = data.folder / "gen" / "truth"
    out = {}
    for demo, info in data.demos.items():
        if info["embodiment"] != "human":
            continue
        scene = json.loads((truth_dir(truth, "human", demo) / "scene.json").read_text())
        out[demo] = float(scene["state"]["neck_yaw"])
    return out


def _median(values) -> Optional[float]:
    values = np.asarray(list(values), float)
    return float(np.median(values)) if len(values) else None


def figures(data, clf, ks, yaws: Optional[dict]) -> dict:
    """Figures 1-4 (and what explains them) of one trained candidate."""
    K = clf.diffusion.num_train_timesteps
    truth = np.array([data.demos[d]["feasible_true"] for d in ks.demo])
    demo_ids = sorted(set(ks.demo.tolist()))
    demo_k = {d: float(ks.kstar[ks.demo == d].mean()) for d in demo_ids}
    demo_infeasible = np.array([not data.demos[d]["feasible_true"] for d in demo_ids])
    demo_scores = np.array([demo_k[d] for d in demo_ids])
    held = clf.heldout_robot_kstar
    summary = clf.heldout_summary()
    out = {
        "fig1_median_kstar_feasible": _median(ks.kstar[truth]),
        "fig2_auroc_kstar_chunk": auroc(ks.kstar, ~truth),
        "fig3_heldout_robot_kstar0_share": float(np.mean(held == 0)) if held is not None and len(held) else None,
        "median_kstar_infeasible": _median(ks.kstar[~truth]),
        "auroc_kstar_demo": auroc(demo_scores, demo_infeasible),
        "auroc_kstar_demo_ci": list(auroc_interval(demo_scores, demo_infeasible)),
        "kstar_feasible_p25_p75": [float(v) for v in np.percentile(ks.kstar[truth], [25, 75])] if truth.any() else None,
        "kstar_infeasible_p25_p75": ([float(v) for v in np.percentile(ks.kstar[~truth], [25, 75])]
                                     if (~truth).any() else None),
        "never_fraction": float(np.mean(ks.kstar >= K)),
        "kstar0_share_feasible": float(np.mean(ks.kstar[truth] == 0)) if truth.any() else None,
        "kstar0_share_infeasible": float(np.mean(ks.kstar[~truth] == 0)) if (~truth).any() else None,
        "human_chunks": int(len(ks.kstar)), "human_chunks_feasible": int(truth.sum()),
        "human_demos": len(demo_ids), "human_demos_feasible": int((~demo_infeasible).sum()),
        "heldout_robot_chunks": int(len(held)) if held is not None else 0,
        "heldout_robot_kstar_median": summary.get("heldout_robot_kstar_median"),
        "heldout_robot_kstar_p90": summary.get("heldout_robot_kstar_p90"),
        "heldout_robot_kstar0_share_per_fold": summary.get("heldout_robot_kstar0_share_per_fold"),
        # The calibration's out-of-sample check (C, D): each fold's held-out robot chunks under a calibration fitted
        # on the other folds' held-out chunks; figure 3 itself is in sample (>= the coverage by construction).
        "crosschecked_robot_kstar0_share": summary.get("crosschecked_robot_kstar0_share"),
        "calibration_check": clf.calibration_check,
        "heldout_robot_kstar_counts": ({str(int(k)): int(n) for k, n in zip(*np.unique(held, return_counts=True))}
                                       if held is not None and len(held) else {}),
        "folds": clf.folds, "val_demos": list(clf.val_demos) if len(clf.models) == 1 else None,
        "symmetry": clf.symmetry,
        "val_accuracy_balanced_low_k_quarter": (float(np.mean(clf.val_accuracy["balanced"][:K // 4]))
                                                if clf.val_accuracy else None),
        "val_accuracy_balanced": ([round(float(v), 4) for v in clf.val_accuracy["balanced"]]
                                  if clf.val_accuracy else None),
        "calibration": ({k: [round(float(v), 4) for v in np.asarray(a)] for k, a in clf.calibration.items()}
                        if clf.calibration else None),
        "reliability": clf.reliability,
        "usable_fraction": [round(float(v), 4) for v in ks.usable_fraction],
        "fold_kstar_std_median": (float(np.median(ks.fold_kstar_std)) if ks.fold_kstar_std is not None else None),
        "fold_kstar_std_p90": (float(np.percentile(ks.fold_kstar_std, 90)) if ks.fold_kstar_std is not None else None),
        "demo_mean_kstar": {d: round(v, 3) for d, v in demo_k.items()},
        "kstar_histogram": {kind: np.bincount(ks.kstar[sel], minlength=K + 1).tolist()
                            for kind, sel in (("feasible", truth), ("infeasible", ~truth))},
    }
    if yaws is not None:
        feasible = [d for d in demo_ids if data.demos[d]["feasible_true"]]
        pos = [demo_k[d] for d in feasible if yaws[d] >= 0]
        neg = [demo_k[d] for d in feasible if yaws[d] < 0]
        m_pos, m_neg = _median(pos), _median(neg)
        infeasible = [d for d in demo_ids if not data.demos[d]["feasible_true"]]
        out["fig4"] = {
            "median_feasible_demo_kstar_positive_yaw": m_pos, "median_feasible_demo_kstar_negative_yaw": m_neg,
            "difference": (abs(m_pos - m_neg) if m_pos is not None and m_neg is not None else None),
            "feasible_demos_positive_yaw": len(pos), "feasible_demos_negative_yaw": len(neg),
            "median_infeasible_demo_kstar_positive_yaw": _median(demo_k[d] for d in infeasible if yaws[d] >= 0),
            "median_infeasible_demo_kstar_negative_yaw": _median(demo_k[d] for d in infeasible if yaws[d] < 0),
        }
    return out


def meets(entry: dict, task: str) -> dict:
    """Which of targets 1-4 one candidate's figures meet (None where the figure does not exist)."""
    def ok(value, test):
        return None if value is None or (isinstance(value, float) and np.isnan(value)) else bool(test(value))

    out = {"fig1": ok(entry["fig1_median_kstar_feasible"], lambda v: v <= TARGETS["fig1"]),
           "fig2": ok(entry["fig2_auroc_kstar_chunk"], lambda v: v >= TARGETS["fig2"]),
           "fig3": ok(entry["fig3_heldout_robot_kstar0_share"], lambda v: v >= TARGETS["fig3"])}
    if task == "bottle_upright":
        out["fig4"] = ok((entry.get("fig4") or {}).get("difference"), lambda v: v <= TARGETS["fig4"])
    return out


# --- the study -------------------------------------------------------------------------------------------------

def result_path(task: str) -> Path:
    return OUT / f"{task}.json"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def claim(lock: Path) -> bool:
    """Take (task, candidate, seed) for this process: False while another live study process holds it, so two
    study processes can share a task's candidates (a lock of a process that ended is taken over)."""
    lock.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                owner = int(lock.read_text().strip() or 0)
            except (OSError, ValueError):
                owner = 0
            if owner == os.getpid():
                return True
            if owner and _alive(owner):
                return False
            lock.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as fh:
            fh.write(str(os.getpid()))
        return True
    return False


def release(lock: Path) -> None:
    try:
        if int(lock.read_text().strip() or 0) == os.getpid():
            lock.unlink()
    except (OSError, ValueError):
        pass


def _read(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def save_entry(path: Path, header: dict, candidate: str, seed: int, entry: dict) -> dict:
    """Merge one (candidate, seed) entry into the task's JSON as it is on disk now (another study process may have
    written other entries since this one read it)."""
    doc = _read(path)
    doc.update(header)
    doc.setdefault("candidates", {}).setdefault(candidate, {})[f"seed{seed}"] = entry
    atomic.write_json(path, doc)
    return doc


def run_task(task: str, seeds, candidates, workers: int, data_info: Optional[dict], command: str,
             committer=None) -> dict:
    path = result_path(task)
    doc = _read(path)
    todo = [(c, s) for s in seeds for c in candidates if f"seed{s}" not in doc.get("candidates", {}).get(c, {})]
    if not todo:
        log(f"[{task}] every (candidate, seed) is done: {path}")
        return doc
    cfg = bench_config(workers)
    run = cfg.run_config()
    t0 = time.time()
    data = _task_data(cfg, task, log=log)
    chunks = data.chunks("lowdim")
    log(f"[{task}] data loaded in {time.time() - t0:.0f} s: {len(chunks)} chunks "
        f"({int(chunks.is_robot.sum())} robot), {len(data.demos)} demos")
    yaws = neck_yaws(data) if task == "bottle_upright" else None
    can_validate = len(chunks.demos("robot")) >= 2 and len(chunks.demos("human")) >= 2
    header = {
        "task": task,
        "study": "docs/evaluation.md, Bench v5, section 7 (issue 31)",
        "command": command, "git_revision": git_revision(), "host": host(),
        "host_note": "2 CPU cores shared with other agents and a stress loop; one torch thread; timings are loaded",
        "data": {"cache": str(data.folder), "data_key": cfg.fingerprint(what="data"),
                 "classifier_key": cfg.fingerprint(what="classifier"), "bench_seed_data": cfg.data_seed,
                 "robot_demos": cfg.robot_demos, "human_demos": cfg.human_demos, "human_version": cfg.human_version,
                 "chunks": int(len(chunks)), "robot_chunks": int(chunks.is_robot.sum()),
                 "excluded": data.excluded, "build": data_info or _read(path).get("data", {}).get("build")},
        "classifier_base": dataclasses.asdict(run.classifier), "kstar_config": dataclasses.asdict(run.kstar),
        "targets": {"fig1": "median k* of feasible human chunks <= 5",
                    "fig2": "chunk k* AUROC infeasible vs feasible >= 0.95",
                    "fig3": "held-out robot chunks with k* = 0 >= 95 %",
                    **({"fig4": "feasible demos' median mean k*, positive vs negative neck yaw, within 3"}
                       if task == "bottle_upright" else {})},
        "demos": {d: {k: v.get(k) for k in ("embodiment", "feasible_true", "feasible_pred", "strategy")}
                  | ({"neck_yaw": round(yaws[d], 4)} if yaws and d in yaws else {})
                  for d, v in sorted(data.demos.items())},
    }
    tables = data.folder / "kstar_options_dev"
    tables.mkdir(parents=True, exist_ok=True)
    pending = list(todo)
    while pending:
        waiting = []
        for candidate, seed in pending:
            if f"seed{seed}" in _read(path).get("candidates", {}).get(candidate, {}):
                continue  # another study process finished it
            lock = tables / f"{candidate}-seed{seed}.lock"
            if candidate == "D" and task not in TASK_SYMMETRIES:
                c_entry = _read(path).get("candidates", {}).get("C", {}).get(f"seed{seed}")
                if c_entry is None:
                    waiting.append((candidate, seed))
                    continue
                doc = save_entry(path, header, candidate, seed,
                                 {"same_as": "C", "note": f"no symmetry registered for {task}: D is C",
                                  **{k: v for k, v in c_entry.items() if k != "config"}})
                continue
            if not claim(lock):
                waiting.append((candidate, seed))
                continue
            try:
                ccfg = candidate_config(run.classifier, candidate, seed)
                log(f"[{task}] {candidate} seed {seed}: train ({ccfg.num_steps} steps, folds {ccfg.cross_fit_folds}, "
                    f"calibrate {ccfg.calibrate!r}, copies {ccfg.symmetric_copies})")
                t1 = time.time()
                load0 = load_average()
                clf = train_classifier(chunks, ccfg, run.policy.diffusion, evaluate=can_validate)
                train_s = time.time() - t1
                log(f"[{task}] {candidate} seed {seed}: trained in {train_s:.0f} s; annotate")
                t2 = time.time()
                ks = annotate_kstar(clf, chunks, dataclasses.replace(run.kstar, seed=seed))
                annotate_s = time.time() - t2
                atomic.write_parquet(tables / f"kstar-{candidate}-seed{seed}.parquet", ks.to_frame())
                entry = {"config": dataclasses.asdict(ccfg), **figures(data, clf, ks, yaws),
                         "seconds_train": round(train_s, 1), "seconds_annotate": round(annotate_s, 1),
                         "load_average_start_end": [load0, load_average()],
                         "heldout_robot_kstar": (clf.heldout_robot_kstar.tolist()
                                                 if clf.heldout_robot_kstar is not None else None)}
                entry["meets"] = meets(entry, task)
                doc = save_entry(path, header, candidate, seed, entry)
            finally:
                release(lock)
            log(f"[{task}] {candidate} seed {seed}: fig1 {entry['fig1_median_kstar_feasible']} fig2 "
                f"{entry['fig2_auroc_kstar_chunk']:.3f} fig3 {entry['fig3_heldout_robot_kstar0_share']} "
                f"fig4 {entry.get('fig4', {}).get('difference')} ({train_s + annotate_s:.0f} s)")
            if committer:
                committer(task, f"candidate {candidate} seed {seed}")
        if waiting == pending:
            log(f"[{task}] waiting for {waiting} (held by another study process)")
            time.sleep(30)
        pending = waiting
    doc = _read(path)
    plots(task, doc)
    return doc


# --- plots -----------------------------------------------------------------------------------------------------

def _entries(doc: dict, seed: int = 0) -> list[tuple[str, dict]]:
    return [(c, doc["candidates"][c][f"seed{seed}"]) for c in CANDIDATES
            if f"seed{seed}" in doc.get("candidates", {}).get(c, {})]


def _save_figure(fig, title: str, path: Path) -> Path:
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plots(task: str, doc: dict) -> list[Path]:
    """k* histograms (feasible / infeasible human chunks, held-out robot chunks) and reliability curves, seed 0."""
    entries = [(c, e) for c, e in _entries(doc) if "same_as" not in e]
    if not entries:
        return []
    written = []
    fig, axes = plt.subplots(1, len(entries), figsize=(4.2 * len(entries), 3.8), dpi=110, squeeze=False)
    for ax, (c, e) in zip(axes[0], entries):
        K = len(e["kstar_histogram"]["feasible"]) - 1
        bins = np.arange(0, K + 2, 4)
        centres = np.arange(K + 1)
        for kind, colour in (("feasible", "tab:blue"), ("infeasible", "tab:red")):
            counts = np.asarray(e["kstar_histogram"][kind], float)
            ax.hist(centres, bins=bins, weights=counts / max(counts.sum(), 1), histtype="step", lw=1.6, color=colour,
                    label=f"human {kind} (n={int(counts.sum())})")
        held = np.asarray(e.get("heldout_robot_kstar") or [], float)
        if len(held):
            ax.hist(held, bins=bins, weights=np.full(len(held), 1.0 / len(held)), histtype="step", lw=1.6,
                    color="tab:green", ls="--", label=f"held-out robot (n={len(held)})")
        ax.set_title(f"{c}: fig1 {e['fig1_median_kstar_feasible']:.0f}, AUROC {e['fig2_auroc_kstar_chunk']:.2f}, "
                     f"robot k*=0 {e['fig3_heldout_robot_kstar0_share']:.2f}", fontsize=9)
        ax.set_xlabel("k* (K = never)")
        ax.set_ylabel("share of chunks")
        ax.legend(fontsize=7)
    written.append(_save_figure(fig, f"{task}, bench v5 dev data: chunk k* per candidate (classifier seed 0)",
                                OUT / f"{task}_kstar_hist.png"))

    fig, axes = plt.subplots(1, len(entries), figsize=(4.2 * len(entries), 3.8), dpi=110, squeeze=False)
    for ax, (c, e) in zip(axes[0], entries):
        rel = e.get("reliability") or {"groups": {}}
        ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls=":", label="diagonal")
        for name, group in rel["groups"].items():
            if "k " in name and "all k" not in name:
                continue
            pts = [(p_, o) for p_, o in zip(group["predicted"], group["observed"]) if p_ is not None]
            if pts:
                xs, ys = zip(*pts)
                ax.plot(xs, ys, marker="o", ms=3, label=name)
        ax.set_title(f"{c}: reliability of held-out chunks", fontsize=9)
        ax.set_xlabel("predicted p(robot) (draw mean, per chunk and k)")
        ax.set_ylabel("observed robot share (balanced)")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.legend(fontsize=7)
    written.append(_save_figure(fig, f"{task}, bench v5 dev data: reliability per candidate (classifier seed 0)",
                                OUT / f"{task}_reliability.png"))

    if task == "bottle_upright":
        fig, axes = plt.subplots(1, len(entries), figsize=(4.2 * len(entries), 3.8), dpi=110, squeeze=False)
        for ax, (c, e) in zip(axes[0], entries):
            for feasible, colour, label in ((True, "tab:blue", "feasible demos"),
                                            (False, "tab:red", "infeasible demos")):
                ds = [d for d, v in doc["demos"].items() if v["embodiment"] == "human"
                      and v["feasible_true"] == feasible and d in e["demo_mean_kstar"]]
                ax.scatter([np.degrees(doc["demos"][d]["neck_yaw"]) for d in ds],
                           [e["demo_mean_kstar"][d] for d in ds], s=12, color=colour, alpha=0.7, label=label)
            f4 = e.get("fig4") or {}
            ax.axvline(0, color="grey", lw=0.8)
            ax.set_title(f"{c}: feasible demos' median, yaw > 0: "
                         f"{_fmt(f4.get('median_feasible_demo_kstar_positive_yaw'), '.1f')}, yaw < 0: "
                         f"{_fmt(f4.get('median_feasible_demo_kstar_negative_yaw'), '.1f')}", fontsize=9)
            ax.set_xlabel("neck yaw at the demo's start (deg)")
            ax.set_ylabel("demo's mean k*")
            ax.legend(fontsize=7)
        written.append(_save_figure(
            fig, "bottle_upright, bench v5 dev data: demo mean k* against the neck yaw (classifier seed 0)",
            OUT / f"{task}_neck_yaw.png"))
    return written


# --- the README ------------------------------------------------------------------------------------------------

def _fmt(v, spec: str) -> str:
    return "–" if v is None or (isinstance(v, float) and np.isnan(v)) else format(v, spec)


def readme(seed: int = 0) -> str:
    docs = {t: json.loads(result_path(t).read_text()) for t in TASK_ORDER if result_path(t).is_file()}
    done = [t for t in TASK_ORDER if t in docs and all(f"seed{seed}" in docs[t]["candidates"].get(c, {})
                                                        for c in CANDIDATES)]
    partial = [t for t in docs if t not in done]
    missing = [t for t in TASK_ORDER if t not in docs]
    lines = ["# The k* options of bench v5 on dev (issue 31)", "",
             "The study `docs/evaluation.md` \"Bench v5\" section 7 fixed before any v5 classifier result: candidates "
             "A–D, figures 1–4, targets and the adoption rule. Written by `bench/kstar_options_dev.py` "
             "(`--stage readme`) from the per-task JSON files here; classifier seed "
             f"{seed}.", "",
             "Candidates: " + "; ".join(f"**{c}** {t}" for c, t in CANDIDATE_TEXT.items()) + ".", "",
             "Figures: (1) median k* of the feasible human chunks, target ≤ 5; (2) AUROC of chunk k*, infeasible "
             "against feasible (replay truth), target ≥ 0.95; (3) share of held-out robot chunks with k* = 0, each "
             "scored only by a classifier that did not train on its demo, target ≥ 95 % (for C and D this share is "
             "in sample for the calibration, ≥ 0.98 by construction; the out-of-sample cross-check is shown beside "
             "it); (4) bottle_upright: median of the feasible demos' mean k*, positive against negative neck yaw at "
             "the start, target: within 3 steps. ✓ = target met.", "",
             f"Tasks done: {', '.join(done) or 'none'}."
             + (f" Partial: {', '.join(partial)}." if partial else "")
             + (f" **Not run: {', '.join(missing)}** (the adoption outcome below counts only the tasks done)."
                if missing else ""), "",
             "| task | cand. | fig1 median k* feasible | fig2 AUROC chunk | fig3 robot k*=0 (cross-checked) | "
             "fig4 median +yaw / −yaw (diff) | median k* infeasible | AUROC demo [95 % CI] | s (train + k*) |",
             "|---|---|---|---|---|---|---|---|---|"]
    score = {c: 0 for c in CANDIDATES}
    score_cross = {c: 0 for c in CANDIDATES}  # figure 3 of C and D read out of sample (the calibration's cross-check)
    possible = 0
    for t in TASK_ORDER:
        if t not in docs:
            continue
        for c, e in _entries(docs[t], seed):
            m = e.get("meets") or meets(e, t)
            tick = {k: (" ✓" if v else "") for k, v in m.items()}
            f4 = e.get("fig4")
            f4s = (f"{_fmt(f4['median_feasible_demo_kstar_positive_yaw'], '.1f')} / "
                   f"{_fmt(f4['median_feasible_demo_kstar_negative_yaw'], '.1f')} "
                   f"({_fmt(f4['difference'], '.1f')}){tick.get('fig4', '')}") if f4 else "–"
            cc = e.get("crosschecked_robot_kstar0_share")
            ci = e.get("auroc_kstar_demo_ci") or [None, None]
            same = " (= C)" if "same_as" in e else ""
            secs = "–" if same else f"{e['seconds_train']:.0f} + {e['seconds_annotate']:.0f}"
            lines.append(
                f"| {t} | {c}{same} | {_fmt(e['fig1_median_kstar_feasible'], '.0f')}{tick['fig1']} | "
                f"{_fmt(e['fig2_auroc_kstar_chunk'], '.3f')}{tick['fig2']} | "
                f"{_fmt(e['fig3_heldout_robot_kstar0_share'], '.3f')}{tick['fig3']}"
                f"{f' ({cc:.3f})' if cc is not None else ''} | {f4s} | "
                f"{_fmt(e['median_kstar_infeasible'], '.0f')} | {_fmt(e['auroc_kstar_demo'], '.3f')} "
                f"[{_fmt(ci[0], '.2f')}, {_fmt(ci[1], '.2f')}] | {secs} |")
            if t in done:
                score[c] += sum(bool(v) for v in m.values())
                crossed = dict(m)
                if cc is not None:
                    crossed["fig3"] = cc >= TARGETS["fig3"]
                score_cross[c] += sum(bool(v) for v in crossed.values())
        if t in done:
            possible += 3 + (t == "bottle_upright")
    best = max(CANDIDATES, key=lambda c: (score[c], -CANDIDATES.index(c)))
    lines += ["", "## The adoption rule over the tasks done", "",
              f"(task, target) pairs met, of {possible} possible over {len(done)} task(s) ({', '.join(done) or '–'}): "
              + ", ".join(f"{c} {score[c]}" for c in CANDIDATES) + ".", ""]
    if done:
        lines.append(f"By the rule (most pairs; ties to the earlier, simpler candidate) the candidate adopted on the "
                     f"tasks done is **{best}**" + (f"; this is not the rule's outcome over five tasks, since "
                                                      f"{', '.join(t for t in TASK_ORDER if t not in done)} did not run."
                                                      if len(done) < len(TASK_ORDER) else "."))
        best_cross = max(CANDIDATES, key=lambda c: (score_cross[c], -CANDIDATES.index(c)))
        lines += ["", "Sensitivity (not the rule): with figure 3 of C and D read out of sample (each fold's held-out "
                  "robot chunks under a calibration fitted on the other folds), the pairs met are "
                  + ", ".join(f"{c} {score_cross[c]}" for c in CANDIDATES) + f", and the rule would pick "
                  f"**{best_cross}**."]
    lines.append("")
    for t in TASK_ORDER:
        if t in docs:
            d = docs[t]
            build = (d["data"].get("build") or {})
            lines.append(f"- {t}: {d['data']['chunks']} chunks ({d['data']['robot_chunks']} robot), data key "
                         f"{d['data']['data_key']}, data built in {build.get('build_seconds', '–')} s; revision "
                         f"{d['git_revision']}; host {d['host']} (shared, loaded). Plots: `{t}_kstar_hist.png`, "
                         f"`{t}_reliability.png`" + (", `bottle_upright_neck_yaw.png`" if t == "bottle_upright" else ""))
    lines += ["", f"Command: `{docs[next(iter(docs))]['command']}`" if docs else "", ""]
    old = (OUT / "README.md").read_text() if (OUT / "README.md").is_file() else ""
    notes = old.split(NOTES_MARK, 1)[1] if NOTES_MARK in old else "\n"
    return "\n".join(lines) + NOTES_MARK + notes


def write_readme(seed: int = 0) -> Path:
    path = OUT / "README.md"
    atomic.write_bytes(path, readme(seed).encode())
    return path


def commit(paths: list[Path], message: str) -> None:
    """Commit only these paths (other agents share the working tree); retried while the index is locked."""
    names = [str(p) for p in paths if p.exists()]
    for attempt in range(30):
        if Path(".git/index.lock").exists():
            time.sleep(2)
            continue
        add = subprocess.run(["git", "add", *names], capture_output=True, text=True)
        if add.returncode == 0:
            done = subprocess.run(["git", "commit", "-m", message, "--", *names], capture_output=True, text=True)
            if done.returncode == 0 or "nothing to commit" in done.stdout + done.stderr:
                log(f"committed {len(names)} file(s): {message}")
                return
            log(f"commit failed (try {attempt + 1}): {done.stderr.strip()[:200]}")
        time.sleep(2)
    log("commit gave up after 30 tries")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stage", choices=("data", "study", "readme"), default="study")
    parser.add_argument("--tasks", nargs="*", default=list(TASK_ORDER))
    parser.add_argument("--candidates", nargs="*", default=list(CANDIDATES))
    parser.add_argument("--seeds", nargs="*", type=int, default=[0])
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--wait-for-log", default="", help="the data stage's log: wait for each task's data there")
    parser.add_argument("--commit", action="store_true", help="commit each task's results as soon as it is done")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.stage == "data":
        build_data(args.tasks, args.workers)
        return
    if args.stage == "readme":  # and the plots again, from the JSON files
        for task in TASK_ORDER:
            if result_path(task).is_file():
                plots(task, _read(result_path(task)))
        log(f"wrote {write_readme()}")
        return
    OUT.mkdir(parents=True, exist_ok=True)
    command = "MUJOCO_GL=egl OMP_NUM_THREADS=1 PYTHONPATH=$PWD .venv/bin/python " + " ".join(
        shlex.quote(a) for a in sys.argv)

    def committer(task: str, what: str) -> None:
        plots(task, _read(result_path(task)))
        readme_path = write_readme(min(args.seeds))
        commit([result_path(task), readme_path, *sorted(OUT.glob(f"{task}_*.png"))],
               f"k* options on bench v5 dev data: {task}, {what} (issue 31, docs/evaluation.md Bench v5 section 7)")

    for task in args.tasks:
        info = wait_for_data(task, Path(args.wait_for_log)) if args.wait_for_log else None
        run_task(task, args.seeds, args.candidates, args.workers, info, command,
                 committer if args.commit else None)
        readme_path = write_readme(min(args.seeds))
        if args.commit:
            committer(task, "candidates " + ", ".join(args.candidates))


if __name__ == "__main__":
    main()
