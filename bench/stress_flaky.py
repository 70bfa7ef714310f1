"""Run tests again and again under an artificial CPU load, to find the interleavings behind flaky failures.

    python bench/stress_flaky.py --runs 20 --load 2 \\
        tests/test_deploy_postgres.py \\
        "tests/test_eval_bench.py::test_bench_table_is_the_asset_graphs_table_on_the_same_raw_data"

Each run is a fresh `pytest -x` process; while it runs, `--load` busy-loop processes keep the cores busy (each
stops by itself after `--max-load-seconds`, so a killed script leaves nothing spinning). Every failure's error
text is kept: the last lines of its output go to `--out` (JSON, one entry per run) and the summary is printed
with the host. docs/deploy.md ("Flaky tests under load") has the results.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TEARDOWN_SECONDS = 120.0  # after a timeout's SIGINT, for the fixtures' teardown


def busy_loop(deadline: float) -> None:
    """Spin until `deadline` (time.time()), then return: a bounded load on one core."""
    x = 0
    while time.time() < deadline:
        for _ in range(100_000):
            x = (x * 1_103_515_245 + 12_345) % 2_147_483_648


def host() -> str:
    model = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
        flags = Path("/proc/cpuinfo").read_text()
        isa = [f for f in ("avx512f", "amx_tile", "avx2") if f" {f}" in flags]
    except OSError:
        isa = []
    return f"{model}, {os.cpu_count()} cores, {'+'.join(isa) or 'no AVX2'}, Python {platform.python_version()}"


def run_once(test: str, load: int, max_load_seconds: float, timeout: float) -> dict:
    deadline = time.time() + max_load_seconds
    loaders = [multiprocessing.Process(target=busy_loop, args=(deadline,), daemon=True) for _ in range(load)]
    for p in loaders:
        p.start()
    started = time.perf_counter()
    # Own process group; on timeout pytest gets SIGINT first, so its fixtures stop the servers they started
    # (a plain kill leaves PostgreSQL and code servers behind), and its output so far is kept.
    proc = subprocess.Popen([sys.executable, "-m", "pytest", "-x", "-q", "-ra", "--tb=short", "-p",
                             "no:cacheprovider", test], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True,
                            env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
    try:
        output, _ = proc.communicate(timeout=timeout)
        code = proc.returncode
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            output, _ = proc.communicate(timeout=TEARDOWN_SECONDS)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            output, _ = proc.communicate()
        code = "timeout"
    finally:
        for p in loaders:
            p.terminate()
            p.join()
    load_average = os.getloadavg()[1]
    lines = output.strip().splitlines()
    return {"test": test, "returncode": code, "passed": code == 0, "seconds": round(time.perf_counter() - started, 1),
            "load_average_5min": round(load_average, 1),
            "summary": lines[-1] if lines else "", "tail": "\n".join(lines[-60:]) if code != 0 else ""}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("tests", nargs="+", help="pytest node ids or files")
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--load", type=int, default=os.cpu_count() or 2, help="busy-loop processes (0: none)")
    parser.add_argument("--max-load-seconds", type=float, default=900.0, help="a busy loop's own time limit")
    parser.add_argument("--timeout", type=float, default=900.0, help="per pytest run")
    parser.add_argument("--out", type=Path, default=Path("stress_flaky.json"))
    args = parser.parse_args(argv)
    results = []
    if args.out.exists():  # resume: a stopped stress run keeps what it found
        results = json.loads(args.out.read_text())["runs"]
    print(f"host: {host()}; load: {args.load} busy loop(s)", flush=True)
    for test in args.tests:
        done = sum(r["test"] == test for r in results)
        for i in range(done, args.runs):
            result = run_once(test, args.load, args.max_load_seconds, args.timeout)
            results.append(result)
            print(f"[{i + 1}/{args.runs}] {'pass' if result['passed'] else 'FAIL'} {result['seconds']:.0f} s "
                  f"(load avg {result['load_average_5min']}) "
                  f"{test}: {result['summary']}", flush=True)
            if not result["passed"]:
                print(result["tail"], flush=True)
            tmp = args.out.with_suffix(".tmp")
            tmp.write_text(json.dumps({"host": host(), "load": args.load, "runs": results}, indent=1))
            tmp.replace(args.out)
    failures = 0
    for test in args.tests:
        mine = [r for r in results if r["test"] == test]
        bad = [r for r in mine if not r["passed"]]
        failures += len(bad)
        print(f"{test}: {len(mine) - len(bad)}/{len(mine)} passed under load {args.load}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
