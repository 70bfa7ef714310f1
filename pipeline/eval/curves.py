"""Learning curves on the dev starts: how a method's success grows with its training budget.

One training run per (task, method, seed) keeps EMA snapshots along its schedule (train_policy's snapshot_steps);
each snapshot is rolled out on the same dev starts as the bench, so neighbouring points are paired. The last point
is the bench's own job (same data, config and seed), so it reproduces that job's outcomes.

    curves = run_learning_curves(BenchConfig(split="dev", ...), steps=[1500, 3000, 4500])
    write_curve_report(curves, "docs/dev")          # curves.md, curves.json, curves.png

Budgets are chosen here, on dev starts only: `learning_curve` refuses the test split. A curve stopped part-way (a
session's end) resumes from the partial checkpoint in its policy folder, the snapshots taken so far included.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np
import torch
from tqdm import tqdm

from pipeline.config import config_hash
from pipeline.eval.bench import (BenchConfig, _classifier, _task_data, _train_cfg, curve_resume_file, evaluate_policy,
                                  has_saved_policy, policy_folder, remove_partial_checkpoint, save_trained_policy,
                                  train_job)
from pipeline.eval.ledger import Ledger
from pipeline.eval.report import METHOD_LABELS, _plt, _save
from pipeline.eval.statistics import paired_bootstrap_diff, wilson
from pipeline.io import atomic
from pipeline.learning.methods import DERIVED_METHODS, METHOD_TABLE


def curve_steps(cfg: BenchConfig, method: str, steps: Sequence[int]) -> list[int]:
    """The snapshot steps of a curve: the requested ones below the method's budget, then the budget itself."""
    budget = _train_cfg(cfg, method, 0).num_steps
    return sorted({int(s) for s in steps if 0 < int(s) < budget} | {budget})


def curve_key(cfg: BenchConfig, method: str, seed: int, steps: Sequence[int]) -> str:
    fp = cfg.fingerprint(what="policy", method=method)
    return f"curve-{method}-seed{seed}-{fp}-{config_hash(list(steps), cfg.rollouts)}"


def learning_curve(cfg: BenchConfig, task: str, method: str, seed: int, steps: Sequence[int],
                   log: Callable[[str], None] = print) -> dict:
    """Train (task, method, seed) once with snapshots at `steps` (plus the full budget) and roll out each snapshot
    from the dev starts; cached under cache_dir/<task>/curves and in the ledger."""
    if cfg.split != "dev":
        raise ValueError("learning curves choose training budgets, so they run on the dev starts only "
                         f"(split={cfg.split!r})")
    if method in DERIVED_METHODS:
        raise ValueError(f"{method} trains no policy of its own (it reuses {DERIVED_METHODS[method].policy_of}'s)")
    torch.set_num_threads(max(1, int(cfg.num_threads)))
    steps = curve_steps(cfg, method, steps)
    key = curve_key(cfg, method, seed, steps)
    ledger = Ledger(cfg.ledger_dir)
    path = Path(cfg.cache_dir) / task / "curves" / f"{key}.json"
    if path.is_file():  # the local cache first, then the committed ledger (as the bench looks them up)

        cached = json.loads(path.read_text())
    else:
        cached = ledger.get(task, key)
    if cached is not None:
        return cached
    data = _task_data(cfg, task, log)
    folder = policy_folder(cfg, data, method, seed)
    # a stopped curve resumes from its partial checkpoint (snapshots included), kept until the entry is written
    run, train_s = train_job(cfg, data, method, seed, log, snapshot_steps=steps, resume_dir=folder)
    if not has_saved_policy(folder):  # the full-budget run is the bench's own training: keep it for the bench
        save_trained_policy(folder, run, train_s)
    no_videos = BenchConfig(**{**asdict(cfg), "videos": 0})
    points = []
    for step in steps:
        t1 = time.time()
        ev = evaluate_policy(run.snapshots[step], task, data.rig, data.folder, no_videos, method, seed, log=log)
        points.append({"step": step, "rollouts": len(ev["outcomes"]),
                       "successes": int(sum(o["success"] for o in ev["outcomes"])),
                       "outcomes": ev["outcomes"], "eval_seconds": time.time() - t1})
        log(f"[{task}] curve {method} seed {seed} @ {step}: {points[-1]['successes']}/{points[-1]['rollouts']}")
    window = 100
    losses = {name: [float(np.mean(v[i:i + window])) for i in range(0, len(v), window)]
              for name, v in run.losses.items()}
    entry = {"task": task, "method": method, "seed": seed, "steps": steps, "points": points,
             "train_seconds": train_s, "loss_window": window, "losses": losses,
             "fingerprint": cfg.fingerprint(what="policy", method=method), "split": cfg.split,
             "starts_seed": cfg.starts_seed}
    atomic.write_json(path, entry)
    ledger.put(task, key, entry)
    remove_partial_checkpoint(folder / curve_resume_file(steps))
    return entry


def _curve_job(args: tuple) -> dict:
    cfg_dict, task, method, seed, steps = args
    return learning_curve(BenchConfig(**cfg_dict), task, method, seed, steps, log=lambda m: print(m, flush=True))


def run_learning_curves(cfg: BenchConfig, steps: Sequence[int], *, log: Callable[[str], None] = print) -> dict:
    """Every (task, method, seed) curve, cfg.jobs at a time in parallel processes (each is seeded, so the result is
    the same as sequentially). Classifiers are trained first, in this process, so parallel jobs share them."""
    t0 = time.time()
    jobs = [(t, m, s) for t in cfg.tasks for m in cfg.methods for s in range(cfg.seeds)]
    for task in cfg.tasks:
        if any(METHOD_TABLE[m].needs_kstar for m in cfg.methods):
            data = _task_data(cfg, task, log)
            for seed in range(cfg.seeds):
                _classifier(data, data.chunks("lowdim"), cfg, seed, log)
    curves = {}
    bar = tqdm(total=len(jobs), desc="curves", disable=not cfg.progress)
    if int(cfg.jobs) > 1 and len(jobs) > 1:
        cfg_dict = {**asdict(cfg), "progress": False}
        with mp.get_context("spawn").Pool(min(int(cfg.jobs), len(jobs))) as pool:
            for entry in pool.imap_unordered(_curve_job, [(cfg_dict, *j, list(steps)) for j in jobs]):
                curves[(entry["task"], entry["method"], entry["seed"])] = entry
                bar.update()
    else:
        for task, method, seed in jobs:
            curves[(task, method, seed)] = learning_curve(cfg, task, method, seed, steps, log)
            bar.update()
    bar.close()
    return {"config": asdict(cfg), "wall_seconds": time.time() - t0,
            "curves": [curves[j] for j in jobs]}


def plateau(entry: dict) -> Optional[dict]:
    """The last point minus the one before it, paired over the same starts: a plateau when the CI holds 0."""
    points = entry["points"]
    if len(points) < 2:
        return None
    last, prev = points[-1], points[-2]
    a = [float(o["success"]) for o in last["outcomes"]]
    b = [float(o["success"]) for o in prev["outcomes"]]
    iv = paired_bootstrap_diff(a, b)
    return {"from": prev["step"], "to": last["step"], "diff": iv.estimate, "lo": iv.lo, "hi": iv.hi,
            "plateau": iv.lo <= 0.0 <= iv.hi}


def write_curve_report(results: dict, out_dir, *, command: str = "") -> dict[str, Path]:
    """curves.md (a table per task: success at each snapshot with Wilson CIs, and the paired last-step gain),
    curves.json (every rollout's outcome) and curves.png."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    curves = results["curves"]
    lines = ["# Learning curves (dev starts)", "",
             "Each row is one training run whose EMA weights were snapshotted along its schedule (cosine learning rate "
             "to 0 at the full budget) and rolled out from the same dev starts as the bench. The last column "
             "compares the last two snapshots on the same starts (paired bootstrap 95 % CI): a CI that holds 0 "
             "means no measurable gain from the last stretch of training.", ""]
    if command:
        lines += [f"Command: `{command}`", ""]
    for task in sorted({c["task"] for c in curves}):
        rows = [c for c in curves if c["task"] == task]
        steps = sorted({p["step"] for c in rows for p in c["points"]})
        lines += [f"## {task}", "", "| method | seed | " + " | ".join(f"{s} steps" for s in steps)
                  + " | last − previous |", "|---|---|" + "---|" * len(steps) + "---|"]
        for c in rows:
            at = {p["step"]: p for p in c["points"]}
            cells = []
            for s in steps:
                p = at.get(s)
                if p is None:
                    cells.append("")
                    continue
                iv = wilson(p["successes"], p["rollouts"])
                cells.append(f"{p['successes']}/{p['rollouts']} [{100 * iv.lo:.0f}, {100 * iv.hi:.0f}]")
            pl = plateau(c)
            gain = "" if pl is None else (f"{100 * pl['diff']:+.0f} [{100 * pl['lo']:+.0f}, {100 * pl['hi']:+.0f}]"
                                          + (" plateau" if pl["plateau"] else ""))
            lines.append(f"| {METHOD_LABELS.get(c['method'], c['method'])} | {c['seed']} | " + " | ".join(cells)
                         + f" | {gain} |")
        lines.append("")
    lines += [f"Training {sum(c['train_seconds'] for c in curves) / 60:.1f} min and rollouts "
              f"{sum(p['eval_seconds'] for c in curves for p in c['points']) / 60:.1f} min of job time "
              f"(what this invocation did not reuse from the cache or ledger counts; wall "
              f"{results['wall_seconds'] / 60:.1f} min).", ""]
    plt = _plt()
    tasks = sorted({c["task"] for c in curves})
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.4), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for c in (c for c in curves if c["task"] == task):
            x = [p["step"] for p in c["points"]]
            y = [100 * p["successes"] / max(p["rollouts"], 1) for p in c["points"]]
            ax.plot(x, y, marker="o", label=f"{METHOD_LABELS.get(c['method'], c['method'])} s{c['seed']}")
        ax.set_title(task), ax.set_xlabel("training steps"), ax.set_ylabel("dev success (%)"), ax.set_ylim(0, 100)
        ax.legend(fontsize=7)
    png = out / "curves.png"
    _save(fig, png)
    lines += ["![learning curves](curves.png)", ""]
    md = out / "curves.md"
    atomic.write_bytes(md, "\n".join(lines).encode())
    js = out / "curves.json"
    atomic.write_json(js, {"config": results["config"], "wall_seconds": results["wall_seconds"],
                           "curves": curves})
    return {"md": md, "json": js, "png": png}
