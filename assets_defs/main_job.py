"""The README's main job (`make demo`): generate the built-in sample data, materialize the whole asset
graph into the persistent instance under data/dagster_home (the one `make ui` shows), and end with a short
report per task.

    python -m assets_defs.main_job --data data [--verbose]

The console shows one progress bar per phase (runs done, what the runs in flight are doing, for training the
policy and its step, and an estimate of the time left; the sample data: one bar per task), one line per refused
raw folder, per failed run and per demo that a quality check kept out of training (with the reason in words),
then the summary. Dagster's event stream goes to
the instance (the UI) and to <data>/main_job.log; `--verbose` prints it on the console too.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import dagster as dg
import numpy as np
import pandas as pd

from assets_defs.progress import duration_words
from assets_defs.run import PhaseStatus, materialize_all
from pipeline.learning.methods import METHOD_TABLE
from pipeline.sim.sample import SAMPLE_HUMAN_DEMOS, SAMPLE_ROBOT_DEMOS, SAMPLE_SEED, SAMPLE_TASKS
from pipeline.sim.scene import silence_known_mujoco_warnings

# The run's config: the `main_job` preset of pipeline.config (sized so the whole job fits in 15 minutes on
# 2 cores; `paper` is the bench's validated budget).
PRESET = "main_job"


class PhaseBars:
    """One text progress bar per phase, with what the runs in flight are doing (a policy's training step) and the
    time left: redrawn in place on a terminal (cut to its width); elsewhere (a pipe, a log file) one line whenever
    what runs changes, at most every `every_s` seconds, and one line at the phase's end."""

    def __init__(self, stream=sys.stdout, width: int = 30, every_s: float = 10.0):
        self.stream, self.width, self.every_s = stream, width, every_s
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self.last_line: dict[str, tuple[float, str]] = {}  # phase -> (when, what ran) of the last line printed

    def line(self, status: PhaseStatus) -> str:
        filled = int(self.width * status.done / max(status.total, 1))
        parts = [f"  {status.phase:<12}[{'#' * filled}{'.' * (self.width - filled)}] {status.done}/{status.total} "
                 f"runs {status.elapsed:.0f} s"]
        if status.steps_total and status.done < status.total:
            parts.append(f"policy steps {status.steps_done}/{status.steps_total}")
        if status.done < status.total:
            if status.seconds_left is not None:
                parts.append(f"about {duration_words(status.seconds_left)} left")
            elif status.done or status.steps_done:
                parts.append("time left: estimating")
        if status.running and status.done < status.total:
            parts.append("now: " + ", ".join(status.running))
        return " · ".join(parts)

    def __call__(self, status: PhaseStatus) -> None:
        line, finished = self.line(status), status.done >= status.total
        if self.tty:
            columns = shutil.get_terminal_size((120, 24)).columns - 1
            self.stream.write("\r" + line[:columns].ljust(columns) + ("\n" if finished else ""))
        else:
            now = time.monotonic()
            # In training, a new policy (or task) in flight is news; elsewhere only the clock is.
            what = " ".join(r.rsplit(" step ", 1)[0] for r in status.running) if status.steps_total else ""
            when, before = self.last_line.get(status.phase, (None, None))
            news = when is None or now - when >= self.every_s or (what != before and now - when >= 1.0)
            if not (finished or news):
                return
            self.last_line[status.phase] = (now, what)
            self.stream.write(line + "\n")
        self.stream.flush()


def _parse_overrides(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise SystemExit(f"--set expects key=value, got {pair!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path("data"), help="data root (raw/, truth/, outputs/)")
    parser.add_argument("--workers", type=int, default=0, help="simulation worker processes (0 = CPU count)")
    parser.add_argument("--verbose", action="store_true", help="also print Dagster's event stream on the console")
    parser.add_argument("--no-sample", action="store_true", help="use the raw tree already under <data>/raw")
    parser.add_argument("--preset", default=PRESET, help=f"pipeline.config preset (default {PRESET})")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="config override, e.g. --set policy.num_steps=500 (repeatable)")
    # pool: CPU-count runs at once, each run's steps in its process (no per-step process start-up, and no step
    # subprocess printing Dagster events to the console); multiprocess: a process per step (the UI's default).
    parser.add_argument("--mode", default="pool", choices=("multiprocess", "pool", "in_process"))
    args = parser.parse_args(argv)
    data = args.data.resolve()

    silence_known_mujoco_warnings()
    start = time.perf_counter()
    sim_seconds = 0.0
    if not args.no_sample:
        print(f"[1/3] sample data: tasks={','.join(SAMPLE_TASKS)} robot={SAMPLE_ROBOT_DEMOS} "
              f"human={SAMPLE_HUMAN_DEMOS} seed={SAMPLE_SEED} -> {data}", flush=True)
        # In a process of its own: spawned simulation workers import their parent's main module, and this one
        # imports Dagster and the asset definitions (about 15 s of CPU per worker). `xdiff sim sample` prints
        # the set's per-task summary.
        generated = subprocess.run([sys.executable, "-m", "pipeline.sim.sample", "--out", str(data), "--workers",
                                    str(args.workers)])
        if generated.returncode:
            raise SystemExit(f"sample data generation failed (exit status {generated.returncode}; its output is "
                             f"above); nothing was materialized")
        sim_seconds = time.perf_counter() - start
        print(f"sample data ready in {sim_seconds:.1f} s", flush=True)

    log_file = data / "main_job.log"
    data.mkdir(parents=True, exist_ok=True)
    print(f"[2/3] materializing the asset graph into {data / 'dagster_home'} (events: {log_file})", flush=True)
    result = materialize_all(data / "raw", data / "outputs", data / "dagster_home", mode=args.mode,
                             preset=args.preset, overrides=_parse_overrides(args.overrides),
                             log=print if args.verbose else _quiet_log, progress=PhaseBars(),
                             console_log_level="DEBUG" if args.verbose else "CRITICAL", log_file=log_file,
                             evaluate=True)
    for line in result.problems:
        print(f"  refused raw folder: {line}")
    for run in result.failures:
        print(f"  FAILED {run.job}[{run.partition}]: {' | '.join(run.errors)[:400]}")
    if args.verbose:
        print(result.table())

    print("[3/3] results")
    print(task_report(data / "dagster_home", data / "outputs"))
    print(f"main job wall time: {time.perf_counter() - start:.1f} s (simulation {sim_seconds:.1f} s); "
          f"{len(result.runs)} run(s), {len(result.failures)} failed, {len(result.problems)} raw folder(s) refused")
    print(f"next: `make ui` (Dagster UI: lineage, per-demo plots, checks, runs, the report asset), the report page "
          f"{data / 'outputs' / 'artifacts' / 'report' / 'results.md'}, the event log {log_file}")
    # A demo whose data-quality check failed is the pipeline working as designed: its run is green, its verdict
    # row keeps it out of training, and the fan-in lists it under excluded_demos. Any failed run is a real failure.
    if result.failures:
        raise SystemExit(f"{len(result.failures)} run(s) failed (listed above); details in {log_file} and `make ui`")


def _quiet_log(line: str) -> None:
    """The console without --verbose: only what needs a reader (killed-run clean-up, what a config change stales,
    printed before it reruns); the rest is in the Summary."""
    if line.startswith(("after an earlier kill", "config change stales")):
        print("  " + line)


def _latest(instance, asset: str, partition: str):
    records = instance.fetch_materializations(
        dg.AssetRecordsFilter(asset_key=dg.AssetKey(asset), asset_partitions=[partition]), limit=1).records
    return {k: getattr(v, "value", v) for k, v in records[0].asset_materialization.metadata.items()} if records else None


def _kstar_medians(outputs: Path, task: str) -> dict[str, float]:
    """Median k* of the task's human chunks, split by the demo's feasibility verdict (feasible / infeasible)."""
    path = outputs / "kstar_annotations" / f"{task}.parquet"
    if not path.exists():
        return {}
    kstar = pd.read_parquet(path, columns=["demo", "kstar"])
    groups: dict[str, list] = {}
    for demo, part in kstar.groupby("demo"):
        verdict = outputs / "human_verdict" / f"{demo}.parquet"
        feasible = bool(pd.read_parquet(verdict, columns=["feasible"])["feasible"].iloc[0]) \
            if verdict.exists() else None
        label = {True: "feasible", False: "infeasible", None: "unknown"}[feasible]
        groups.setdefault(label, []).extend(part["kstar"].tolist())
    return {label: float(np.median(values)) for label, values in sorted(groups.items())}


def task_report(dagster_home: Path, outputs: Path) -> str:
    """Per task: demos kept and excluded (one line per excluded demo, with the reason), k* medians, policy losses."""
    lines = []
    with dg.DagsterInstance.from_config(str(dagster_home)) as instance:
        for task in sorted(instance.get_dynamic_partitions("tasks")):
            chunks = _latest(instance, "training_chunks", task)
            if chunks is None:
                lines.append(f"{task}: not trained yet")
                continue
            excluded = chunks.get("excluded_demos") or {}
            lines.append(f"{task}: kept {chunks.get('robot_demos', 0)} robot + {chunks.get('human_demos', 0)} human "
                         f"demos, excluded {len(excluded)}")
            for demo, reason in sorted(excluded.items()):
                lines.append(f"  excluded {demo}: {reason}")
            medians = _kstar_medians(outputs, task)
            if medians:
                lines.append("  k* median: " + ", ".join(f"{label} {value:.0f}" for label, value in medians.items()))
            losses = []
            for method in METHOD_TABLE:
                meta = _latest(instance, METHOD_TABLE[method].asset, task)
                if meta is None:
                    losses.append(f"{method} missing")
                elif meta.get("trained") is False:
                    losses.append(f"{method} not trained")
                elif "final_loss" in meta:
                    losses.append(f"{method} {meta['final_loss']:.3g}")
            lines.append("  policy final loss: " + ", ".join(losses))
            evaluation = _latest(instance, "evaluation", task)
            if evaluation:
                rates = evaluation.get("success_rate") or {}
                if isinstance(rates, dict) and rates:
                    lines.append(f"  success rate over {evaluation.get('rollouts')} simulated rollouts: "
                                 + ", ".join(f"{k} {v:.0%}" for k, v in sorted(rates.items())))
    return "\n".join(lines) if lines else "(no tasks registered)"


if __name__ == "__main__":
    main()
