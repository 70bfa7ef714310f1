"""Per-demo steps on Dask distributed (dagster-dask): a scheduler and two worker processes on 127.0.0.1, started
and stopped by the test. The steps run in the workers' pids and their outputs equal the in-process executor's."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

dg = pytest.importorskip("dagster")
pytest.importorskip("dagster_dask")
distributed = pytest.importorskip("distributed")

from assets_defs import executors  # noqa: E402
from assets_defs import run as run_module  # noqa: E402
from assets_defs import sample  # noqa: E402
from assets_defs.resources import run_config_for  # noqa: E402
from pipeline.io.store import OutputStore  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
HUMAN_CHAIN = ["keypoints_2d", "keypoints_3d", "retargeted_trajectory", "feasibility_replay", "object_state",
               "human_verdict"]


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture
def dask_cluster(tmp_path):
    """`dask scheduler` + two `dask worker` processes (1 thread each) on loopback; killed afterwards."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
           "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    procs = [subprocess.Popen([*dask, "--host", "127.0.0.1", "--port", str(port), "--dashboard-address", ":0",
                               "--no-dashboard"], env=env, cwd=tmp_path, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)]
    try:
        for i in range(2):
            procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address,
                                           "--host", "127.0.0.1", "--nthreads", "1", "--nworkers", "1",
                                           "--no-dashboard", "--name", f"w{i}", "--local-directory",
                                           str(tmp_path / f"w{i}")], env=env, cwd=tmp_path,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        client = distributed.Client(address, timeout=30)
        client.wait_for_workers(2, timeout=60)
        worker_pids = set(client.run(os.getpid).values())
        client.close()
        yield address, worker_pids
    finally:
        for proc in reversed(procs):
            proc.terminate()
        for proc in reversed(procs):
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _run(job_builder, instance, raw, out, partition, execution) -> str:
    config = {**run_config_for(raw, out, "ci", {"torch_threads": 1}), **execution}
    with dg.execute_job(dg.reconstructable(job_builder), instance=instance, run_config=config,
                        tags={"dagster/partition": partition}) as result:
        assert result.success
        return result.run_id


def _step_pids(instance, run_id) -> dict[str, int]:
    return {r.event_log_entry.dagster_event.step_key: r.event_log_entry.dagster_event.pid
            for r in instance.get_records_for_run(run_id, of_type=dg.DagsterEventType.STEP_SUCCESS).records}


# dagster-dask 0.29.27 (the release matching dagster 1.13) submits step arguments that dask >= 2025's
# `dask._task_spec.parse_input` iterates, and dagster's @record types refuse iteration:
# "Iteration is not allowed on `@record` KeyRangesPartitionsSubset" at client.submit. Not fixed upstream yet.
@pytest.mark.xfail(reason="dagster-dask 0.29.27 vs dask>=2025 task-spec parsing (see comment)", strict=False)
def test_per_demo_steps_run_on_dask_workers_with_equal_outputs(dask_cluster, tmp_path):
    from assets_defs.raw import register_raw, scan_raw

    address, worker_pids = dask_cluster
    raw = sample.write_tiny_raw(tmp_path / "raw", human=1, robot=0, seed=1)
    home = tmp_path / "home"
    home.mkdir()
    (home / "dagster.yaml").write_text("telemetry:\n  enabled: false\n")
    demo = sample.human_id(0)
    with dg.DagsterInstance.from_config(str(home)) as instance:
        register_raw(instance, scan_raw(raw).folders)
        local, remote = tmp_path / "out_local", tmp_path / "out_dask"
        _run(run_module.calibration_job, instance, raw, local, sample.SESSION, executors.per_demo_execution(True))
        shutil.copytree(local, remote)
        tic = time.perf_counter()
        _run(run_module.human_demo_job, instance, raw, local, demo, executors.per_demo_execution(True))
        in_process_s = time.perf_counter() - tic
        tic = time.perf_counter()
        run_id = _run(executors.human_demo_job_dask, instance, raw, remote, demo,
                      executors.dask_execution(address))
        dask_s = time.perf_counter() - tic
        pids = _step_pids(instance, run_id)
    print(f"human_demo_job: in_process {in_process_s:.1f} s, dask (2 workers) {dask_s:.1f} s")
    assert set(pids) == set(HUMAN_CHAIN)
    assert set(pids.values()) <= worker_pids and os.getpid() not in pids.values()

    a, b = OutputStore(local), OutputStore(remote)
    compared = 0
    for asset in HUMAN_CHAIN:
        if a.exists(asset, demo):
            assert b.exists(asset, demo), asset
            assert a.read_table(asset, demo).equals(b.read_table(asset, demo)), asset
            compared += 1
        elif a.exists(asset, demo, ".json"):
            assert a.read_json(asset, demo) == b.read_json(asset, demo), asset
            compared += 1
    assert compared >= 4
    leftovers = [p for p in Path(remote).rglob("*") if p.name.startswith(".") and p.is_file()]
    assert leftovers == []  # no temp file of an atomic write left behind
