"""The README's main job (`make demo`): generate the built-in sample data, materialize the whole asset
graph into the persistent instance under data/dagster_home (the one `make ui` shows), and print the
per-stage times and the results table.

    python -m assets_defs.main_job --data data
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


# Training budget sized so the whole main job fits in 15 minutes on 2 cores; the paper-scale
# budgets are the TrainingSettings defaults (UI / `xdiff bench paper`).
# Policies: 250 steps at lr 1e-4 (500-step warm-up) left losses near 1, so the short run uses lr 1e-3 with
# a 25-step warm-up. policy_motiontracks (image CNN) gets fewer steps and smaller batches.
MAIN_JOB_TRAINING = {"classifier_steps": 400, "policy_steps": 250, "batch_size": 64,
                     "policy_lr": 1e-3, "policy_warmup_steps": 25,
                     "unet_down_dims": [32, 64, 128], "classifier_hidden_dims": [128, 128],
                     "image_policy_steps": 60, "image_batch_size": 16, "image_encoder_widths": [16, 32, 64]}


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
    result = materialize_all(data / "raw", data / "outputs", data / "dagster_home", training=MAIN_JOB_TRAINING)
    print(result.table())

    print("[3/3] results (numeric metadata of each asset's latest materialization)")
    print(results_table(data / "dagster_home"))
    print(f"main job wall time: {time.perf_counter() - start:.1f} s (simulation {sim_seconds:.1f} s)")
    # A demo stopped by a blocking data-quality check (e.g. too many frames without a hand pose) is the
    # pipeline working as designed: it is reported, and training goes on without it. Anything else fails.
    blocked = [r for r in result.failures if r.errors and all("DagsterAssetCheckFailedError" in e for e in r.errors)]
    crashed = [r for r in result.failures if r not in blocked]
    if blocked:
        print(f"{len(blocked)} demo run(s) stopped by blocking data-quality checks (excluded from training): "
              + ", ".join(str(r.partition) for r in blocked))
    if crashed:
        raise SystemExit(f"{len(crashed)} run(s) failed; see the table above and the Dagster UI (make ui)")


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
