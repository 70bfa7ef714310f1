"""Incremental reruns of the Dagster asset graph: full run on N demos vs the rerun after adding one.

    MUJOCO_GL=egl .venv/bin/python bench/incremental.py --demos 20 [--source sim|synthetic] [--mode pool]

Generates N demos (half human, half robot) plus one calibration session in a temporary folder,
materializes everything into a fresh instance there (`assets_defs.run.materialize_all`, the
main job's entry point), adds one human demo, and materializes again ("unsynced" only). Prints
both wall times, their ratio, and the per-phase split: the per-demo phases shrink to one demo,
the fan-in training phase runs again in full by design.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the test data builders
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def _generate(raw_root: Path, source: str, human: int, robot: int, seed: int) -> callable:
    """Write the data set; return a function that adds one more human demo."""
    if source == "sim":
        from pipeline.sim.generate import GenerateConfig, generate, generate_human_demo
        from pipeline.sim.scene import SimWorld
        from pipeline.sim.tasks import get_task

        out = raw_root.parent
        generate(GenerateConfig(task="push_plate", robot_demos=robot, human_demos=human, seed=seed, out=out,
                                render_video=False), progress=False)

        def add_one():
            generate_human_demo(SimWorld(get_task("push_plate")), out / "raw", out / "truth", "push_plate",
                                human, seed, render_video=False)
        return add_one

    from builders import sample
    from builders import synthetic_rig as syn

    sample.write_tiny_raw(raw_root, human=human, robot=robot, seed=seed)
    return lambda: sample.write_human(raw_root, sample.human_id(human), syn.two_camera_rig(), seed=seed * 1000 + 999)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--demos", type=int, default=20, help="demos in the full run (half human, half robot)")
    parser.add_argument("--source", choices=("synthetic", "sim"), default="synthetic")
    parser.add_argument("--mode", choices=("multiprocess", "pool", "in_process"), default="multiprocess",
                        help="see assets_defs.run.materialize_all")
    parser.add_argument("--classifier-steps", type=int, default=100)
    parser.add_argument("--policy-steps", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    from assets_defs.run import materialize_all

    training = dict(classifier_steps=args.classifier_steps, policy_steps=args.policy_steps, batch_size=64,
                    kstar_draws=1, unet_down_dims=[32, 64], classifier_hidden_dims=[64, 64])
    with tempfile.TemporaryDirectory(prefix="xdiff-bench-") as tmp:
        root = Path(tmp)
        human = args.demos // 2
        t0 = time.perf_counter()
        add_one = _generate(root / "raw", args.source, human, args.demos - human, args.seed)
        print(f"generated {args.demos} demos ({args.source}) in {time.perf_counter() - t0:.1f} s")

        def run(label):
            summary = materialize_all(root / "raw", root / "out", root / "home", mode=args.mode,
                                      training=training, log=lambda _: None)
            print(f"\n== {label} ==\n{summary.table()}")
            return summary

        full = run(f"full run, {args.demos} demos")
        add_one()
        rerun = run("rerun after adding one human demo")
    per_demo = lambda s: sum(v for k, v in s.phase_seconds.items() if k not in ("manifests", "training"))  # noqa: E731
    print("\nresult")
    print(f"  full run:       {full.total_seconds:8.1f} s  ({len(full.runs)} runs, per-demo phases "
          f"{per_demo(full):.1f} s, training {full.phase_seconds.get('training', 0):.1f} s)")
    print(f"  rerun (+1 demo): {rerun.total_seconds:7.1f} s  ({len(rerun.runs)} runs, per-demo phases "
          f"{per_demo(rerun):.1f} s, training {rerun.phase_seconds.get('training', 0):.1f} s)")
    print(f"  ratio rerun/full: {rerun.total_seconds / full.total_seconds:.3f}   "
          f"per-demo phases only: {per_demo(rerun) / max(per_demo(full), 1e-9):.3f}")


if __name__ == "__main__":
    main()
