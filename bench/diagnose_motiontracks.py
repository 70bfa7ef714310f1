"""Where a trained Motion Tracks policy goes wrong: fit, lifting, or the rollout's observations.

    MUJOCO_GL=egl .venv/bin/python bench/diagnose_motiontracks.py --task push_plate [--chunks 64] [--rollouts 10]

Reads the bench cache (`data/bench`, dev split) and the saved motiontracks seed-0 checkpoint; trains nothing.
Prints, per embodiment of the training chunks:
  1. lifting: the stored track actions triangulated and Kabsch-fit, against the TCP pose they were projected
     from (the low-dim chunk's pose action): the error of the action representation alone;
  2. fit: the policy's sampled chunk from the stored observation against the stored track actions (pixels) and,
     lifted, against the true TCP pose (cm, degrees): how well the model fits its own training data;
  3. the same policy rolled out from the robot demos' own (narrow) start distribution and the wide dev starts,
     with the bench's success and failure modes: whether the closed loop fails where the open loop fits.
"""

from __future__ import annotations

import argparse
import os
from collections import Counter

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import torch


def _pose_errors(T_pred: np.ndarray, T_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position error cm, rotation error degrees) per pose."""
    from scipy.spatial.transform import Rotation

    pos = np.linalg.norm(T_pred[:, :3, 3] - T_true[:, :3, 3], axis=1) * 100.0
    rel = np.einsum("nji,njk->nik", T_pred[:, :3, :3], T_true[:, :3, :3])
    rot = np.degrees(Rotation.from_matrix(rel).magnitude())
    return pos, rot


def _lift(actions: np.ndarray, columns: list[str], rig) -> np.ndarray:
    from pipeline.learning.points import pose_from_track_action

    return np.stack([pose_from_track_action(a, columns, rig)[0] for a in actions.reshape(-1, actions.shape[-1])])


def _summary(name: str, values: np.ndarray, unit: str) -> str:
    return f"{name}: median {np.median(values):.2f} {unit}, p90 {np.percentile(values, 90):.2f} {unit}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="push_plate")
    ap.add_argument("--chunks", type=int, default=64, help="training chunks per embodiment for the fit check")
    ap.add_argument("--rollouts", type=int, default=10, help="rollouts per start distribution (0: skip)")
    ap.add_argument("--cache", default="data/bench")
    args = ap.parse_args()

    from pipeline.eval.bench import BenchConfig, _task_data, evaluate_policy, policy_folder
    from pipeline.learning.points import poses_from_columns
    from pipeline.learning.policy import DiffusionPolicy

    torch.set_num_threads(1)
    cfg = BenchConfig(cache_dir=args.cache, ledger_dir="", split="dev", rollouts=args.rollouts, videos=0)
    data = _task_data(cfg, args.task, log=lambda m: None)
    folder = policy_folder(cfg, data, "motiontracks", 0)
    policy = DiffusionPolicy.load(folder)
    print(f"policy {folder.name}: final loss {policy.artifact_config['metrics'].get('final_loss')}")

    images = data.chunks("image", int(cfg.image_size))
    low = data.task_chunks("lowdim").chunks
    columns = list(images.action_columns)
    rng = np.random.default_rng(0)
    key = {(d, int(f)): i for i, (d, f) in enumerate(zip(low.demo.tolist(), low.frame.tolist()))}
    for embodiment in ("robot", "human"):
        want = images.is_robot.numpy() == (embodiment == "robot")
        index = rng.choice(np.flatnonzero(want), size=min(args.chunks, int(want.sum())), replace=False)
        sub = images.subset(index)
        low_index = [key[(d, int(f))] for d, f in zip(sub.demo.tolist(), sub.frame.tolist())]
        stored = sub.actions.numpy()
        true_T = poses_from_columns(low.actions[low_index].numpy().reshape(-1, low.action_dim), low.action_columns)
        lifted = _lift(stored, columns, data.rig)
        pos, rot = _pose_errors(lifted, true_T)
        print(f"[{embodiment}] 1. lifting the stored tracks: {_summary('position', pos, 'cm')}; "
              f"{_summary('rotation', rot, 'deg')}")
        generator = torch.Generator().manual_seed(0)
        pred = policy.predict_chunk(sub.obs, generator=generator)
        track_cols = [i for i, c in enumerate(columns) if c.startswith("trk_")]
        px = np.abs(pred[..., track_cols] - stored[..., track_cols]).reshape(-1)
        gripper_agree = float(np.mean((pred[..., -1] > 0.5) == (stored[..., -1] > 0.5)))
        pos, rot = _pose_errors(_lift(pred, columns, data.rig), true_T)
        print(f"[{embodiment}] 2. fit (sampled chunk vs stored): {_summary('pixel error', px, 'px')}; "
              f"lifted {_summary('position', pos, 'cm')}; {_summary('rotation', rot, 'deg')}; "
              f"gripper agrees {gripper_agree:.2f}")
        first = np.arange(len(sub)) * sub.horizon  # the chunk's first action (the current step)
        pos0, _ = _pose_errors(_lift(pred[:, :1], columns, data.rig), true_T[first])
        print(f"[{embodiment}]    first action only: {_summary('position', pos0, 'cm')}")

    if args.rollouts:
        for distribution in ("narrow", "wide"):
            ev = evaluate_policy(policy, args.task, data.rig, data.folder, cfg, "motiontracks", 0,
                                 distribution=distribution, log=lambda m: None)
            modes = Counter(o["failure_mode"] for o in ev["outcomes"] if not o["success"])
            ok = sum(o["success"] for o in ev["outcomes"])
            print(f"3. rollouts from the {distribution} starts: {ok}/{len(ev['outcomes'])} successes; "
                  f"failures {dict(modes)}")


if __name__ == "__main__":
    main()
