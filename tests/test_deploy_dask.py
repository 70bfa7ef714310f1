"""Per-demo steps on Dask distributed (assets_defs.executors.step_dask_executor): a `dask scheduler` and two
`dask worker` processes on 127.0.0.1, started and stopped by the test. The steps run in the workers' pids, their
outputs equal the in-process executor's, and a worker killed with SIGKILL in the middle of a step costs that
step one rerun on the other worker (Dask's allowed-failures), nothing else, and leaves no partial output."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

dg = pytest.importorskip("dagster")
pytest.importorskip("dagster_dask")
distributed = pytest.importorskip("distributed")

from assets_defs import definitions, executors  # noqa: E402
from assets_defs import run as run_module  # noqa: E402
from builders import sample  # noqa: E402
from assets_defs.resources import run_config_for  # noqa: E402
from pipeline.io.store import OutputStore  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
HUMAN_CHAIN = ["keypoints_2d", "keypoints_3d", "human_trajectory", "feasibility_replay", "object_state",
               "human_verdict"]
KILLED_STEP = "feasibility_replay"  # the chain's longest step (~1.5 s on the tiny demo)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _stop(procs: list[subprocess.Popen]) -> None:
    for proc in reversed(procs):
        if proc.poll() is None:
            proc.terminate()
    for proc in reversed(procs):
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def dask_cluster(tmp_path_factory):
    """`dask scheduler` + two one-thread `dask worker` processes (each under its nanny, which restarts a killed
    worker) on loopback. The workers preload the definitions so a step does not pay the imports. Yields a
    function that waits for the workers and returns (scheduler address, worker pids)."""
    folder = tmp_path_factory.mktemp("dask")
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
           "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    log = open(folder / "cluster.log", "wb")
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                               "--port", str(port), "--no-dashboard"], env=env, cwd=folder, stdout=log,
                              stderr=subprocess.STDOUT)]
    try:
        for i in range(2):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", address, "--host", "127.0.0.1",
                 "--nthreads", "1", "--nworkers", "1", "--no-dashboard", "--name", f"w{i}",
                 "--preload", "assets_defs.definitions", "--local-directory", str(folder / f"w{i}")],
                env=env, cwd=folder, stdout=log, stderr=subprocess.STDOUT))
        started = {}

        def ready() -> tuple[str, set[int]]:
            """Wait for both workers (their imports overlap the `world` fixture's reference runs)."""
            if not started:
                with distributed.Client(address, timeout=60) as client:
                    client.wait_for_workers(2, timeout=240)
                    started["pids"] = set(client.run(os.getpid).values())
            return address, started["pids"]

        yield ready
    finally:
        _stop(procs)
        log.close()
    assert all(proc.poll() is not None for proc in procs)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """One human demo and its calibration; calibration run in-process, then the human chain in-process (the
    reference outputs). Yields the instance home, the raw root, a calibration-only store and the reference."""
    from assets_defs.raw import register_raw, scan_raw

    tmp = tmp_path_factory.mktemp("dask-world")
    raw = sample.write_tiny_raw(tmp / "raw", human=1, robot=0, seed=1)
    home = tmp / "home"
    home.mkdir()
    (home / "dagster.yaml").write_text("telemetry:\n  enabled: false\n")
    demo = sample.human_id(0)
    reference, calibrated = tmp / "out_in_process", tmp / "out_calibration"
    with dg.DagsterInstance.from_config(str(home)) as instance:
        register_raw(instance, scan_raw(raw).folders)
        _run(run_module.calibration_job, instance, raw, calibrated, sample.SESSION,
             executors.per_demo_execution(True))
        shutil.copytree(calibrated, reference)
        _run(run_module.human_demo_job, instance, raw, reference, demo, executors.per_demo_execution(True))
    return {"home": home, "raw": raw, "demo": demo, "calibrated": calibrated, "reference": reference}


def _run(job_builder, instance, raw, out, partition, execution) -> str:
    config = {**run_config_for(raw, out, "ci", {"torch_threads": 1}), **execution}
    with dg.execute_job(dg.reconstructable(job_builder), instance=instance, run_config=config,
                        tags={"dagster/partition": partition}) as result:
        assert result.success
        return result.run_id


def _step_events(instance, run_id, event_type) -> list[tuple[str, int]]:
    return [(r.event_log_entry.dagster_event.step_key, r.event_log_entry.dagster_event.pid)
            for r in instance.get_records_for_run(run_id, of_type=event_type).records]


def _assert_outputs_equal(reference: Path, other: Path, demo: str) -> None:
    a, b = OutputStore(reference), OutputStore(other)
    compared = 0
    for asset in HUMAN_CHAIN:
        if a.exists(asset, demo):
            assert a.read_table(asset, demo).equals(b.read_table(asset, demo)), asset
            compared += 1
        elif a.exists(asset, demo, ".json"):
            assert a.read_json(asset, demo) == b.read_json(asset, demo), asset
            compared += 1
    assert compared >= 4
    visible = sorted(str(p.relative_to(other)) for p in other.rglob("*") if p.is_file() and
                     not p.name.startswith("."))
    assert visible == sorted(str(p.relative_to(reference)) for p in reference.rglob("*") if p.is_file() and
                             not p.name.startswith("."))


def _temp_files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.is_file() and run_module.TEMP_FILE.match(p.name)]


def test_per_demo_steps_run_on_dask_workers_with_equal_outputs(dask_cluster, world, tmp_path):
    address, worker_pids = dask_cluster()
    remote = tmp_path / "out_dask"
    shutil.copytree(world["calibrated"], remote)
    with dg.DagsterInstance.from_config(str(world["home"])) as instance:
        tic = time.perf_counter()
        run_id = _run(definitions.human_demo_job_dask, instance, world["raw"], remote, world["demo"],
                      executors.dask_execution(address))
        print(f"human_demo_job on dask (2 workers): {time.perf_counter() - tic:.1f} s")
        successes = dict(_step_events(instance, run_id, dg.DagsterEventType.STEP_SUCCESS))
    assert sorted(successes) == sorted(HUMAN_CHAIN)
    assert set(successes.values()) <= worker_pids and os.getpid() not in successes.values()
    _assert_outputs_equal(world["reference"], remote, world["demo"])
    assert _temp_files(remote) == []


def _kill_worker_in_step(home: Path, step_key: str, worker_pids: set[int], killed: dict,
                         stop: threading.Event) -> None:
    """Watch the event log (own instance); SIGKILL the worker that starts `step_key` of the Dask run."""
    with dg.DagsterInstance.from_config(str(home)) as instance:
        while not stop.is_set():
            runs = instance.get_runs(dg.RunsFilter(job_name="human_demo_job_dask",
                                                   statuses=[dg.DagsterRunStatus.STARTED]), limit=1)
            for run in runs:
                for key, pid in _step_events(instance, run.run_id, dg.DagsterEventType.STEP_START):
                    if key == step_key and pid in worker_pids:
                        os.kill(pid, signal.SIGKILL)
                        killed.update(run_id=run.run_id, pid=pid, at=time.time())
                        return
            time.sleep(0.02)


def test_killed_worker_reruns_only_its_step_and_leaves_no_partial_output(dask_cluster, world, tmp_path):
    address, worker_pids = dask_cluster()
    remote = tmp_path / "out_dask_killed"
    shutil.copytree(world["calibrated"], remote)
    killed: dict = {}
    stop = threading.Event()
    watcher = threading.Thread(target=_kill_worker_in_step,
                               args=(world["home"], KILLED_STEP, worker_pids, killed, stop), daemon=True)
    watcher.start()
    try:
        with dg.DagsterInstance.from_config(str(world["home"])) as instance:
            tic = time.perf_counter()
            run_id = _run(definitions.human_demo_job_dask, instance, world["raw"], remote, world["demo"],
                          executors.dask_execution(address))
            print(f"human_demo_job on dask with a worker killed in {KILLED_STEP}: "
                  f"{time.perf_counter() - tic:.1f} s")
            starts = _step_events(instance, run_id, dg.DagsterEventType.STEP_START)
            successes = _step_events(instance, run_id, dg.DagsterEventType.STEP_SUCCESS)
            failures = _step_events(instance, run_id, dg.DagsterEventType.STEP_FAILURE)
    finally:
        stop.set()
        watcher.join(timeout=10)
    assert killed.get("run_id") == run_id, "the watcher never saw the step start on a worker"
    # The killed attempt started and never finished; Dask reran that task, and only it, on the other worker.
    assert failures == []
    assert sorted(k for k, _ in successes) == sorted(HUMAN_CHAIN)
    started_twice = sorted({k for k, _ in starts if [s for s, _ in starts].count(k) > 1})
    assert started_twice == [KILLED_STEP]
    assert (KILLED_STEP, killed["pid"]) in starts and (KILLED_STEP, killed["pid"]) not in successes
    assert dict(successes)[KILLED_STEP] not in (killed["pid"], os.getpid())  # the survivor or the restarted one
    # Every visible output is complete and equal to the in-process run's; a temp file the killed writer may
    # have left is hidden from readers and swept by the main job's sweep_temp_files.
    _assert_outputs_equal(world["reference"], remote, world["demo"])
    run_module.sweep_temp_files(remote, killed["at"])
    assert _temp_files(remote) == []
