"""What a training step of each point/track baseline costs, as a ratio to the low-dim Diffusion Policy step.

    .venv/bin/python bench/baseline_budget.py --steps 20 --threads 1
    .venv/bin/python bench/baseline_budget.py --steps 20 --threads 1 --precision fp32,bf16   # AMX bf16 autocast

Synthetic chunks with the paper bench's shapes (horizon 16, 2 observation steps, 2 cameras): robot_only's low-dim
state + pose actions (the baseline), pointpolicy's point state + 10-D point actions, and motiontracks' 7 x 48 x 48
images (6 masked-image planes + the 2D-point proprio plane) + 13-D track actions with the masked_image_proprio_cnn
encoder. Each runs train_policy with the paper recipe (U-Net [32, 64, 128], batch 64; motiontracks: the
image_policy batch and encoder widths); the median step time after warm-up and the cost of a given step budget.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from pipeline.config import load_config  # noqa: E402
from pipeline.learning import ChunkSet, train_policy  # noqa: E402
from pipeline.learning.image_chunks import track_proprio_dim  # noqa: E402
from pipeline.learning.learning_config import EncoderConfig  # noqa: E402


def synthetic(n: int, obs_shape: tuple, action_dim: int, seed: int = 0) -> ChunkSet:
    g = torch.Generator().manual_seed(seed)
    is_robot = torch.arange(n) % 2 == 0
    return ChunkSet(torch.rand((n, 2, *obs_shape), generator=g), torch.rand((n, 16, action_dim), generator=g),
                    is_robot, np.array([f"d{i % 8}" for i in range(n)], dtype=object), np.arange(n))


def median_step_s(method: str, chunks: ChunkSet, steps: int, warmup: int, threads: int,
                  precision: str = "fp32") -> float:
    run = load_config("paper")
    cfg = run.train_config(method, 0)
    cfg.num_steps, cfg.progress, cfg.num_threads, cfg.precision = warmup + steps, False, threads, precision
    if method == "motiontracks":
        cfg.encoder = EncoderConfig(name="masked_image_proprio_cnn", output_dim=64,
                                    kwargs={"widths": list(run.image_policy.encoder_widths),
                                            "proprio_dim": track_proprio_dim(2)})
    result = train_policy(chunks, cfg)
    return statistics.median(result.step_seconds[warmup:])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--budget", type=int, nargs="*", default=[6000, 12000])
    ap.add_argument("--precision", default="fp32", help="comma list, e.g. fp32,bf16: each method in each")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = {
        "robot_only (baseline)": ("robot_only", synthetic(512, (16,), 10)),
        "pointpolicy": ("pointpolicy", synthetic(512, (16,), 10)),
        "motiontracks": ("motiontracks", synthetic(256, (7, 48, 48), 13)),
    }
    rows["pointpolicy"][1].state_columns = ["kp_tip_a_x"]
    base = None
    for label, (method, chunks) in rows.items():
        for precision in args.precision.split(","):
            s = median_step_s(method, chunks, args.steps, args.warmup, args.threads, precision)
            base = base or s
            cost = ", ".join(f"{b} steps {b * s / 60:.1f} min" for b in args.budget)
            print(f"{label:24s} {precision:5s} {s * 1e3:8.1f} ms/step  ratio {s / base:5.2f}  ({cost})", flush=True)


if __name__ == "__main__":
    main()
