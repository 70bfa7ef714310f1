"""The README's main job (`make demo`): generate the built-in sample data, materialize the whole asset
graph into the persistent instance under data/dagster_home (the one `make ui` shows), and print the
per-stage times and the results table.

    python -m assets_defs.main_job --data data
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


# The run's config: the `main_job` preset of pipeline.config (sized so the whole job fits in 15 minutes on
# 2 cores; `paper` is the bench's validated budget).
PRESET = "main_job"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path("data"), help="data root (raw/, truth/, outputs/)")
    parser.add_argument("--workers", type=int, default=0, help="simulation worker processes (0 = CPU count)")
    args = parser.parse_args()
    data = args.data.resolve()

    from pipeline.cli.sim_commands import print_summary
    from pipeline.sim.sample import SAMPLE_HUMAN_DEMOS, SAMPLE_ROBOT_DEMOS, SAMPLE_SEED, SAMPLE_TASKS, generate_sample

    start = time.perf_counter()
    print(f"[1/3] sample data: tasks={','.join(SAMPLE_TASKS)} robot={SAMPLE_ROBOT_DEMOS} "
          f"human={SAMPLE_HUMAN_DEMOS} seed={SAMPLE_SEED} -> {data}", flush=True)
    summary = generate_sample(data, workers=args.workers)
    for task, part in (summary.groupby("task") if not summary.empty else []):
        print(f"--- {task}")
        print_summary(part)
    sim_seconds = time.perf_counter() - start
    print(f"sample data ready in {sim_seconds:.1f} s", flush=True)

    from assets_defs.run import materialize_all

    print("[2/3] materializing the asset graph into", data / "dagster_home", flush=True)
    result = materialize_all(data / "raw", data / "outputs", data / "dagster_home", preset=PRESET)
    print(result.table())

    print("[3/3] results (numeric metadata of each asset's latest materialization)")
    print(results_table(data / "dagster_home"))
    print(f"main job wall time: {time.perf_counter() - start:.1f} s (simulation {sim_seconds:.1f} s)")
    # A demo whose data-quality check failed is the pipeline working as designed: its run is green, its verdict
    # row keeps it out of training, and the fan-in lists it under excluded_demos. Any failed run is a real failure.
    if result.failures:
        raise SystemExit(f"{len(result.failures)} run(s) failed; see the table above and the Dagster UI (make ui)")


def results_table(dagster_home: Path) -> str:
    """One line per asset (partitions summarized): the numbers its latest materializations recorded."""
    import dagster as dg

    from assets_defs.definitions import defs

    lines = []
    with dg.DagsterInstance.from_config(str(dagster_home)) as instance:
        for key in sorted(defs.resolve_asset_graph().get_all_asset_keys(), key=lambda k: k.to_user_string()):
            records = instance.fetch_materializations(key, limit=200).records
            latest: dict[str, dict] = {}
            for rec in records:  # newest first; keep the latest per partition
                mat = rec.asset_materialization
                latest.setdefault(mat.partition or "", mat.metadata)
            if not latest:
                continue
            numbers: dict[str, list[float]] = {}
            for metadata in latest.values():
                for name, value in metadata.items():
                    raw = getattr(value, "value", None)
                    if isinstance(raw, (int, float)) and not isinstance(raw, bool) and not name.startswith("dagster/"):
                        numbers.setdefault(name, []).append(float(raw))
            shown = ", ".join(f"{name}={_summarize(vals)}" for name, vals in sorted(numbers.items())[:8])
            lines.append(f"{key.to_user_string():<32} partitions={len(latest):<4} {shown}")
    return "\n".join(lines) if lines else "(no materializations recorded)"


def _summarize(values: list[float]) -> str:
    if len(values) == 1:
        return f"{values[0]:.4g}"
    return f"mean {sum(values) / len(values):.4g} [{min(values):.4g}..{max(values):.4g}]"


if __name__ == "__main__":
    main()
