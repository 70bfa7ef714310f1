"""Per-request latency of the websocket policy server against in-process calls, in the same run.

    .venv/bin/python bench/server_latency.py [--dims 32,64,128 --steps 10 --repeats 50 --threads 1]

A low-dim push_plate policy (the paper preset's U-Net size, trained a few steps: latency does not
depend on the weights) is saved as an artifact and served by `xdiff serve` in a subprocess on a
free port. Requests carry both simulator cameras (640x480 RGB) and the TCP pose. Measured, median
and p90 over --repeats calls after 5 warm-up calls, the four
calls interleaved per repeat (a load change on the shared machine hits all alike):

- in-process `policy.predict_action` on a 2-step history (the simple baseline),
- in-process observation + plan (`PolicyObserver.from_frames`: segmentation, triangulation, state row;
  then `predict_action`): the same work the server does, without the transport,
- `PolicyClient.infer` with plan=true (client-side round trip) and with plan=false (observe only),
- the server's own per-phase timing (decode, validate, perception, policy, total) from the replies.
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the test data builders

import numpy as np  # noqa: E402
import torch  # noqa: E402

TASK = "push_plate"


def stats(times_s: list[float]) -> tuple[float, float]:
    return statistics.median(times_s) * 1e3, float(np.percentile(times_s, 90)) * 1e3


def make_policy(folder: Path, dims: list[int], steps: int):
    from builders.synthetic_policy import few_step_policy

    few_step_policy(TASK, frames=24, down_dims=dims, inference_steps=steps).save(folder / "policy")


def start_server(folder: Path, threads: int) -> tuple[subprocess.Popen, int]:
    cmd = [sys.executable, str(ROOT / "pipeline" / "cli" / "serve_commands.py"), "--policy", str(folder / "policy"),
           "--rig", str(folder / "rig.json"), "--port", "0", "--threads", str(threads)]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            env={**__import__("os").environ, "PYTHONPATH": str(ROOT)})
    deadline = time.monotonic() + 120
    for line in proc.stderr:
        m = re.search(r"on ws://[^:]+:(\d+)", line)
        if m:
            return proc, int(m.group(1))
        if time.monotonic() > deadline:
            break
    proc.kill()
    raise RuntimeError("the server did not start")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dims", default="32,64,128")
    parser.add_argument("--steps", type=int, default=10, help="DDIM steps")
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    from pipeline.runtime.config import RolloutConfig
    from pipeline.runtime.observer import PolicyObserver
    from pipeline.geometry.rig import rig_from_json, write_rig
    from pipeline.learning.policy import DiffusionPolicy
    from pipeline.serve import PolicyClient
    from pipeline.serve.client import robot_state
    from pipeline.sim.generate import rig_truth
    from pipeline.eval.starts import initial_state
    from pipeline.sim.render import CameraRenderer
    from pipeline.sim.robot_model import HOME_Q
    from pipeline.sim.scene import SimWorld
    from pipeline.sim.tasks import get_task

    folder = Path(tempfile.mkdtemp(prefix="server_latency_"))
    make_policy(folder, [int(d) for d in args.dims.split(",")], args.steps)
    world = SimWorld(get_task(TASK))
    world.reset(HOME_Q, 0.08)
    rig = rig_from_json(rig_truth(world, "calib_000"))
    write_rig(folder / "rig.json", rig)
    world.task.apply_state(world, initial_state(TASK, 0, 7))
    world.step_control(HOME_Q, False)
    renderer = CameraRenderer(world)
    frames = {c: renderer.rgb(c, world.data) for c in sorted(rig.cameras)}
    policy = DiffusionPolicy.load(folder / "policy")
    observer = PolicyObserver(policy, world, renderer, rig, RolloutConfig(), "lowdim")
    obs, _ = observer.from_frames(frames, False)
    history = np.stack([obs, obs])

    def observe_and_plan(i):
        o, _ = observer.from_frames(frames, False)
        policy.predict_action(np.stack([o, o]), seed=i)

    proc, port = start_server(folder, args.threads)
    try:
        with PolicyClient("127.0.0.1", port) as client:
            request = {"images": frames, "state": robot_state(world, False), "episode": "bench"}
            calls = {  # interleaved per repeat, so a load change on the machine hits all of them alike
                "predict": lambda i: policy.predict_action(history, seed=i),
                "in_process": observe_and_plan,
                "served": lambda i: client.infer({**request, "seed": i, "replan": 0}),
                "observe_only": lambda i: client.infer({**request, "plan": False}),
            }
            times = {k: [] for k in calls}
            phases = []
            for i in range(5 + args.repeats):
                for name, fn in calls.items():
                    tic = time.perf_counter()
                    out = fn(i)
                    if i >= 5:
                        times[name].append(time.perf_counter() - tic)
                        if name == "served":
                            phases.append(out["timing_ms"])
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        renderer.close()
    predict, in_process, served, observe_only = (times[k] for k in calls)

    mb = sum(f.nbytes for f in frames.values()) / 1e6
    print(f"policy U-Net {args.dims}, {args.steps} DDIM steps, {args.threads} torch thread(s); "
          f"request: {len(frames)} cameras {next(iter(frames.values())).shape} ({mb:.2f} MB of pixels)")
    rows = [("in-process predict_action (baseline)", predict), ("in-process observe + predict_action", in_process),
            ("server request, plan (client round trip)", served), ("server request, observe only", observe_only)]
    for name, t in rows:
        med, p90 = stats(t)
        print(f"{name:44s} median {med:8.2f} ms   p90 {p90:8.2f} ms")
    for key in ("decode", "validate", "perception", "policy", "total"):
        vals = [p[key] for p in phases]
        print(f"  server-side {key:10s} median {statistics.median(vals):8.2f} ms   p90 "
              f"{float(np.percentile(vals, 90)):8.2f} ms")
    server_total = statistics.median(p["total"] for p in phases)
    print(f"transport + encode overhead (median round trip - median server total): "
          f"{stats(served)[0] - server_total:.2f} ms")
    print(f"ratio server request / in-process predict_action: {stats(served)[0] / stats(predict)[0]:.2f}")
    print(f"ratio server request / in-process observe + predict_action: {stats(served)[0] / stats(in_process)[0]:.2f}")


if __name__ == "__main__":
    main()
