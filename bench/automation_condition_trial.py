"""Can Dagster's declarative automation (`AutomationCondition`) replace the main job's stale-status planner?

The planner (`assets_defs/run.py`: `stale_resolver` over `CachingStaleStatusResolver`, `inputs_unchanged`,
`unsynced_plan`, `config_staleness`) uses private Dagster APIs. This trial builds a CI-sized world (the sample
tiny raw tree: one calibration session, 2 human and 2 robot push_plate demos, the `ci` preset at the tests' TINY
budget), runs the main job once (phases calibration, demos, manifests, training; no evaluation), then compares,
case by case, the (asset, partition) pairs each side would run:

* plan: `unsynced_plan` over every partition of the calibration, human, robot and training jobs, with
  `config_staleness` for the run's config (what the main job would run *now*, before any phase runs);
* main job: what `materialize_all` then actually materializes (on a copy of the world), phase after phase;
* each condition: `dg.evaluate_automation_conditions(defs, instance, cursor=...)` with the condition set on every
  declared stage (pipeline.stages), the cursor of a tick taken right after the baseline (as a running daemon has);
  for the new demo also a daemon loop: run what a tick requests (one run per job and partition), tick again,
  until a tick requests nothing (at most 8 ticks).

Cases: (c) nothing changed; (a) a new human demo, registered as the sensor does (raw folders as runless
observations); (m) the same with every raw folder also recorded as a runless materialization of its raw asset;
(b) a config change made the main job's way, `--set policy.num_steps=3`; (b2) the same change made with
`XDIFF_OVERRIDES` (the definitions' code versions; the ticks run in a subprocess that imports the definitions
under it); (t) a second task beside push_plate, raw folders as materializations, a new push_plate demo, `eager`
only.

    MUJOCO_GL=egl OMP_NUM_THREADS=1 .venv/bin/python bench/automation_condition_trial.py [--work DIR] \
        [--cases c,a,m,b,b2] [--json FILE]

Prints one table per case and a JSON summary (`--json FILE` writes it). About 5-10 minutes on two busy cores.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the test data builders

import dagster as dg  # noqa: E402
from dagster._core.definitions.data_version import DATA_VERSION_TAG  # noqa: E402
from dagster._serdes import deserialize_value, serialize_value  # noqa: E402

from builders import sample, synthetic_rig as syn  # noqa: E402
from assets_defs.definitions import defs  # noqa: E402
from assets_defs.executors import per_demo_execution  # noqa: E402
from assets_defs.raw import register_raw, scan_raw  # noqa: E402
from assets_defs.resources import run_config_for  # noqa: E402
from assets_defs.run import config_staleness, live_state_storage, materialize_all, unsynced_plan  # noqa: E402
from pipeline.config import load_config  # noqa: E402
from pipeline.io import layout  # noqa: E402
from pipeline.stages import STAGES  # noqa: E402

PRESET = "ci"
TINY = {"classifier.num_steps": 40, "policy.num_steps": 2, "policy.optim.warmup_steps": 1,
        "quality.min_classifier_accuracy": 0.0, "torch_threads": 1}  # tests/instance_helpers.py
JOBS = ("calibration_job", "human_demo_job", "robot_demo_job", "training_job")
PARTITIONS = {"calibration_job": "calibration_sessions", "human_demo_job": "human_demos",
              "robot_demo_job": "robot_demos", "training_job": "tasks"}
AC = dg.AutomationCondition
CONDITIONS = {
    "eager": lambda: AC.eager(),
    "eager|code_version_changed": lambda: AC.eager() | AC.code_version_changed(),
    "on_missing|code_version_changed|any_deps_updated":
        lambda: AC.on_missing() | AC.code_version_changed() | AC.any_deps_updated(),
}


def job_of(key: dg.AssetKey, definitions=defs) -> str:
    for job in JOBS:
        if key in definitions.resolve_job_def(job).asset_layer.selected_asset_keys:
            return job
    raise KeyError(key)


def with_condition(name: str) -> dg.Definitions:
    """The project's definitions with one automation condition on every declared stage of the four jobs."""
    wanted = {k for job in JOBS for k in defs.resolve_job_def(job).asset_layer.selected_asset_keys}

    def attach(spec: dg.AssetSpec) -> dg.AssetSpec:
        if spec.key not in wanted or spec.key.to_user_string() not in STAGES:
            return spec
        return spec.replace_attributes(automation_condition=CONDITIONS[name]())

    return defs.map_resolved_asset_specs(func=attach)


def ac_tick(instance, definitions: dg.Definitions, cursor):
    """One evaluation: ({(asset, partition)} requested, the new cursor)."""
    selection = dg.AssetSelection.assets(*(k for job in JOBS
                                         for k in definitions.resolve_job_def(job).asset_layer.selected_asset_keys))
    with live_state_storage(instance):
        result = dg.evaluate_automation_conditions(definitions, instance, asset_selection=selection, cursor=cursor)
    pairs = set()
    for key in result._requested_partitions_by_asset_key:  # noqa: SLF001 (the tester's own result mapping)
        for partition in result.get_requested_partitions(key):
            pairs.add((key.to_user_string(), partition))
    return pairs, result.cursor


def planner(instance, overrides: dict) -> set:
    """What unsynced_plan (+ config_staleness for this config) says to run now, over the four jobs."""
    graph = defs.resolve_asset_graph()
    with live_state_storage(instance):
        stale = config_staleness(instance, graph, load_config(PRESET, overrides))
        pairs = set()
        for job in JOBS:
            keys = defs.resolve_job_def(job).asset_layer.selected_asset_keys
            parts = instance.get_dynamic_partitions(PARTITIONS[job])
            for partition, assets in unsynced_plan(instance, graph, keys, parts, stale).items():
                pairs |= {(a.to_user_string(), partition) for a in assets}
    return pairs


def materialized_since(instance, after_id: int) -> set:
    out = set()
    for key in defs.resolve_asset_graph().materializable_asset_keys:
        records = instance.fetch_materializations(dg.AssetRecordsFilter(asset_key=key, after_storage_id=after_id),
                                                  limit=1000).records
        out |= {(key.to_user_string(), r.partition_key) for r in records}
    return out


def last_id(instance) -> int:
    return instance.event_log_storage.get_maximum_record_id() or 0


def run_requests(instance, world: Path, pairs: set) -> None:
    """Execute what a tick requested: one run per (job, partition), in process, at the CI-sized config."""
    by_run: dict[tuple[str, str | None], list[dg.AssetKey]] = {}
    for asset, partition in pairs:
        key = dg.AssetKey(asset)
        by_run.setdefault((job_of(key), partition), []).append(key)
    config = run_config_for(world / "raw", world / "out", PRESET, TINY)
    order = {job: i for i, job in enumerate(JOBS)}
    for (job, partition), keys in sorted(by_run.items(), key=lambda kv: (order[kv[0][0]], kv[0][1] or "")):
        run_config = {**config, **(per_demo_execution(True) if job != "training_job" else {}),
                      "loggers": {"console": {"config": {"log_level": "CRITICAL"}}}}
        with live_state_storage(instance):
            result = defs.resolve_job_def(job).execute_in_process(
                run_config=run_config, instance=instance, partition_key=partition, asset_selection=keys,
                raise_on_error=False)
        if not result.success:
            print(f"  run {job}[{partition}] of {len(keys)} asset(s) failed")


def main_job(world: Path, overrides: dict) -> tuple[set, float]:
    before = 0
    if (world / "home").is_dir():
        with dg.DagsterInstance.from_config(str(world / "home")) as instance:
            before = last_id(instance)
    started = time.perf_counter()
    summary = materialize_all(world / "raw", world / "out", world / "home", mode="in_process", preset=PRESET,
                              overrides=overrides, log=lambda _: None, console_log_level="CRITICAL")
    seconds = time.perf_counter() - started
    if summary.failures:
        raise SystemExit(summary.table())
    with dg.DagsterInstance.from_config(str(world / "home")) as instance:
        return materialized_since(instance, before), seconds


OTHER, OTHER_SCENE = "pan_on_plate", {"pan_xy": [0.5, 0.0], "pan_yaw": 0.0}  # tests/test_dagster_flow.py


def add_other_task(raw: Path) -> None:
    """Two robot and two human demos of a second task (tests/test_dagster_flow.py's world)."""
    for i in range(2):
        sample.write_robot(raw, f"{OTHER}-robot-{i:04d}", seed=5 + i, task=OTHER)
        demo = f"{OTHER}-human-{i:04d}"
        sample.write_human(raw, demo, syn.two_camera_rig(), seed=6 + i)
        meta = layout.read_meta(raw, "human", demo).raw
        layout.write_meta(raw, {**{k: v for k, v in meta.items() if k != "format_version"}, "task": OTHER,
                                "scene": OTHER_SCENE})


def add_demo(world: Path) -> None:
    sample.write_human(world / "raw", sample.human_id(2), syn.two_camera_rig(), seed=1002)


def register(instance, world: Path, *, as_materializations: bool = False) -> None:
    """What raw_data_sensor does before it requests runs: partitions and observed content hashes. With
    `as_materializations`, each new or changed raw folder is also recorded as a runless materialization of its
    raw asset (same data version): the variant under which the conditions can see a raw folder at all."""
    with live_state_storage(instance):
        changed = register_raw(instance, scan_raw(world / "raw").folders)
        if as_materializations:
            record_raw(instance, changed)


def record_raw(instance, folders) -> None:
    for f in folders:
        instance.report_runless_asset_event(dg.AssetMaterialization(
            asset_key=f.kind.source_key, partition=f.key, tags={DATA_VERSION_TAG: f.content_hash}))


def fmt(pairs: set) -> str:
    by_asset: dict[str, list] = {}
    for asset, partition in sorted(pairs, key=lambda p: (p[0], p[1] or "")):
        by_asset.setdefault(asset, []).append(partition)
    return "; ".join(f"{a}[{', '.join(str(p) for p in ps)}]" for a, ps in by_asset.items()) or "(nothing)"


def subprocess_tick(world: Path, name: str, cursor_file: Path, overrides_env: dict) -> set:
    """One tick in a fresh interpreter whose definitions were built under XDIFF_OVERRIDES."""
    env = {**os.environ, "XDIFF_PRESET": os.environ.get("XDIFF_PRESET", "main_job"),
           "XDIFF_OVERRIDES": json.dumps(overrides_env)}
    out = subprocess.run([sys.executable, __file__, "--tick", str(world), "--condition", name,
                          "--cursor", str(cursor_file)], env=env, capture_output=True, text=True, check=True)
    return {tuple(p) for p in json.loads(out.stdout.strip().splitlines()[-1])}


def tick_main(world: Path, name: str, cursor_file: Path) -> None:
    cursor = deserialize_value(cursor_file.read_text()) if cursor_file.is_file() else None
    with dg.DagsterInstance.from_config(str(world / "home")) as instance:
        pairs, _ = ac_tick(instance, with_condition(name), cursor)
    print(json.dumps(sorted(pairs, key=lambda p: (p[0], p[1] or ""))))


CASES = ("c", "a", "m", "b", "b2", "t")


def trial(work: Path, cases=CASES) -> dict:
    base = work / "base"
    sample.write_tiny_raw(base / "raw", human=2, robot=2, seed=1)
    done, seconds = main_job(base, TINY)
    print(f"baseline main job: {len(done)} partition(s) materialized in {seconds:.0f} s")
    # Tick 0 right after the baseline, per condition: the cursor a daemon running all along would hold.
    cursors, tick0 = {}, {}
    with dg.DagsterInstance.from_config(str(base / "home")) as instance:
        for name in CONDITIONS:
            tick0[name], cursors[name] = ac_tick(instance, with_condition(name), None)
            (work / f"cursor-{len(cursors)}.json").write_text(serialize_value(cursors[name]))
    summary: dict = {"baseline_partitions": len(done), "tick0_after_baseline": {n: len(p) for n, p in tick0.items()}}
    for name, pairs in tick0.items():
        print(f"tick 0 after the baseline, {name}: {len(pairs)} requested: {fmt(pairs)}")

    def case(label: str, world: Path, overrides: dict, *, loop: bool = False, env_overrides: dict | None = None,
             raw_materialized: bool = False, tick_cursors: dict | None = None):
        cursors_here = tick_cursors or cursors
        names = list(cursors_here)
        print(f"\n== {label}")
        with dg.DagsterInstance.from_config(str(world / "home")) as instance:
            register(instance, world, as_materializations=raw_materialized)
            plan = planner(instance, overrides)
            result = {"planner_now": sorted(map(list, plan))}
            print(f"  planner now ({len(plan)}): {fmt(plan)}")
            for i, name in enumerate(names, 1):
                if env_overrides is not None:
                    pairs = subprocess_tick(world, name, work / f"cursor-{i}.json", env_overrides)
                else:
                    pairs, _ = ac_tick(instance, with_condition(name), cursors_here[name])
                result[name] = sorted(map(list, pairs))
                print(f"  {name} ({len(pairs)}): {fmt(pairs)}")
        if loop:
            for i, name in enumerate(names, 1):
                copy = work / f"{label.split()[0]}-loop-{i}"
                shutil.copytree(world, copy)
                with dg.DagsterInstance.from_config(str(copy / "home")) as instance:
                    before, cursor, ticks, started = last_id(instance), cursors_here[name], 0, time.perf_counter()
                    while ticks < 8:
                        pairs, cursor = ac_tick(instance, with_condition(name), cursor)
                        ticks += 1
                        if not pairs:
                            break
                        run_requests(instance, copy, pairs)
                    ran = materialized_since(instance, before)
                result[f"{name} daemon loop"] = {"ticks": ticks, "seconds": round(time.perf_counter() - started),
                                                 "materialized": sorted(map(list, ran))}
                print(f"  {name}, daemon loop ({ticks} ticks, {time.perf_counter() - started:.0f} s, "
                      f"{len(ran)}): {fmt(ran)}")
        copy = work / f"{label.split()[0]}-main"
        shutil.copytree(world, copy)
        ran, seconds = main_job(copy, overrides)
        result["main_job"] = sorted(map(list, ran))
        print(f"  main job ({seconds:.0f} s, {len(ran)}): {fmt(ran)}")
        summary[label] = result

    if "c" in cases:
        nothing = work / "c"
        shutil.copytree(base, nothing)
        case("c nothing changed", nothing, TINY)
    if "a" in cases:
        new_demo = work / "a"
        shutil.copytree(base, new_demo)
        add_demo(new_demo)
        case("a new human demo", new_demo, TINY, loop=True)
    if "m" in cases:
        # The same new demo with every raw folder recorded as a runless materialization too (tick 0 after
        # recording the baseline's folders so, then the new demo's).
        raw_mat = work / "m"
        shutil.copytree(base, raw_mat)
        mat_cursors = {}
        with dg.DagsterInstance.from_config(str(raw_mat / "home")) as instance:
            with live_state_storage(instance):
                record_raw(instance, scan_raw(raw_mat / "raw").folders)
            for name in CONDITIONS:
                pairs, mat_cursors[name] = ac_tick(instance, with_condition(name), None)
                print(f"tick 0, raw folders recorded as materializations, {name}: {len(pairs)} requested")
        add_demo(raw_mat)
        case("m new human demo, raw folders as materializations", raw_mat, TINY, loop=True, raw_materialized=True,
             tick_cursors=mat_cursors)
    if "b" in cases:
        config = work / "b"
        shutil.copytree(base, config)
        case("b --set policy.num_steps=3", config, {**TINY, "policy.num_steps": 3})
    if "t" in cases:
        # Two tasks, raw folders as materializations, eager only: does a new push_plate demo leave the other task's
        # fan-in alone, as the main job does (docs/pipeline.md, "A new demo stales only its own task")?
        two = work / "t"
        sample.write_tiny_raw(two / "raw", human=2, robot=2, seed=1)
        add_other_task(two / "raw")
        done, seconds = main_job(two, TINY)
        print(f"\ntwo-task baseline main job: {len(done)} partition(s) materialized in {seconds:.0f} s")
        two_cursors = {}
        with dg.DagsterInstance.from_config(str(two / "home")) as instance:
            with live_state_storage(instance):
                record_raw(instance, scan_raw(two / "raw").folders)
            pairs, two_cursors["eager"] = ac_tick(instance, with_condition("eager"), None)
            print(f"tick 0, two tasks, raw folders as materializations, eager: {len(pairs)} requested")
        add_demo(two)
        case("t two tasks, new push_plate demo, raw folders as materializations", two, TINY, loop=True,
             raw_materialized=True, tick_cursors=two_cursors)
    if "b2" in cases:
        config_env = work / "b2"
        shutil.copytree(base, config_env)
        case("b2 XDIFF_OVERRIDES policy.num_steps=3", config_env, {**TINY, "policy.num_steps": 3},
             env_overrides={"policy.num_steps": 3})
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", help="folder for the worlds (default: a temporary folder, removed)")
    parser.add_argument("--json", help="write the summary here")
    parser.add_argument("--cases", default=",".join(CASES), help=f"which of {','.join(CASES)} (default: all)")
    parser.add_argument("--tick", help=argparse.SUPPRESS)
    parser.add_argument("--condition", help=argparse.SUPPRESS)
    parser.add_argument("--cursor", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.tick:
        tick_main(Path(args.tick), args.condition, Path(args.cursor))
        return
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="ac-trial-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        summary = trial(work, args.cases.split(","))
    finally:
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
