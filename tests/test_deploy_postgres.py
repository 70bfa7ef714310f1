"""deploy/dagster.yaml against a real PostgreSQL server started by the test (initdb + pg_ctl on 127.0.0.1):
sensor ticks -> queued per-demo runs, dequeued and launched by a real `dagster-daemon run` process (the
QueuedRunCoordinator, DefaultRunLauncher, a `dagster code-server` on loopback) -> the task's fan-in, event log
and data versions in Postgres, and a second instance (another webserver/daemon) on the same database sees
the same runs. Every server is started and stopped by the test."""

from __future__ import annotations

import json
import os
import pwd
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

dg = pytest.importorskip("dagster")
pytest.importorskip("dagster_postgres")
psycopg2 = pytest.importorskip("psycopg2")

from assets_defs import run as run_module  # noqa: E402
from builders import sample  # noqa: E402
from assets_defs.automation import evaluate_raw_sensor  # noqa: E402
from assets_defs.definitions import defs  # noqa: E402
from assets_defs.executors import per_demo_execution  # noqa: E402
from assets_defs.raw import RAW_KINDS  # noqa: E402
from assets_defs.resources import run_config_for  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEPLOY_YAML = REPO / "deploy" / "dagster.yaml"
TINY = {"classifier.num_steps": 40, "policy.num_steps": 2, "policy.optim.warmup_steps": 1,
        "quality.min_classifier_accuracy": 0.0, "torch_threads": 1}


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def postgres():
    """A throwaway PostgreSQL cluster on 127.0.0.1 (and a unix socket in its own folder); stopped afterwards.
    initdb refuses to run as root, so as root the server runs as the `postgres` system user."""
    if not (shutil.which("initdb") and shutil.which("pg_ctl")):
        pytest.skip("PostgreSQL server binaries (initdb, pg_ctl) are not on PATH")
    as_user: list[str] = []
    folder = Path(tempfile.mkdtemp(prefix="xdiff-pg-"))
    if os.geteuid() == 0:
        try:
            user = pwd.getpwnam("postgres")
        except KeyError:
            pytest.skip("running as root and there is no unprivileged `postgres` user for initdb")
        if not shutil.which("runuser"):
            pytest.skip("running as root without runuser to start initdb as `postgres`")
        os.chown(folder, user.pw_uid, user.pw_gid)
        as_user = ["runuser", "-u", "postgres", "--"]
    data, port = folder / "data", _free_port()
    subprocess.run([*as_user, "initdb", "-D", str(data), "-U", "postgres", "--auth=trust", "-E", "UTF8",
                    "--no-sync"], check=True, capture_output=True)
    options = f"-c listen_addresses=127.0.0.1 -p {port} -k {folder} -c fsync=off -c max_connections=100"
    subprocess.run([*as_user, "pg_ctl", "-D", str(data), "-o", options, "-l", str(folder / "server.log"),
                    "-w", "-t", "30", "start"], check=True, capture_output=True)
    try:
        conn = psycopg2.connect(host="127.0.0.1", port=port, user="postgres", dbname="postgres")
        conn.autocommit = True
        conn.cursor().execute("CREATE DATABASE dagster")
        conn.close()
        yield {"DAGSTER_PG_HOST": "127.0.0.1", "DAGSTER_PG_PORT": str(port), "DAGSTER_PG_USER": "postgres",
               "DAGSTER_PG_PASSWORD": "trust-auth", "DAGSTER_PG_DB": "dagster", "folder": folder, "port": port}
    finally:
        subprocess.run([*as_user, "pg_ctl", "-D", str(data), "-m", "fast", "-w", "stop"], capture_output=True)
        shutil.rmtree(folder, ignore_errors=True)


def _home(path: Path, env: dict, monkeypatch) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    shutil.copy(DEPLOY_YAML, path / "dagster.yaml")
    for key, value in env.items():
        if key.startswith("DAGSTER_PG_"):
            monkeypatch.setenv(key, value)
    return path


def _tick(instance, raw: Path, cursor):
    """One sensor evaluation, applied the way the daemon applies it: partitions, observations, runs."""
    result = evaluate_raw_sensor(instance, raw, cursor, [k.job_name for k in RAW_KINDS], settle_seconds=0.0)
    for request in result.dynamic_partitions_requests:
        instance.add_dynamic_partitions(request.partitions_def_name, list(request.partition_keys))
    for event in result.asset_events:
        instance.report_runless_asset_event(event)
    return result


def _stop(procs: list[subprocess.Popen]) -> None:
    for proc in procs:
        if proc.poll() is None:
            proc.terminate()
    for proc in procs:
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture
def daemon(postgres, tmp_path, monkeypatch):
    """`dagster code-server` (the definitions, on a loopback port) and `dagster-daemon run` on the Postgres
    instance of `<tmp>/home_a`; yields the workspace file. Both are stopped afterwards."""
    home, port = _home(tmp_path / "home_a", postgres, monkeypatch), _free_port()
    with dg.DagsterInstance.from_config(str(home)):
        pass  # creates the schema once, before two more processes connect
    workspace = tmp_path / "workspace.yaml"
    workspace.write_text(f"load_from:\n  - grpc_server:\n      host: 127.0.0.1\n      port: {port}\n"
                         f"      location_name: xdiff\n")
    env = {**os.environ, **{k: v for k, v in postgres.items() if k.startswith("DAGSTER_PG_")},
           "DAGSTER_HOME": str(home), "OMP_NUM_THREADS": "1",
           "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    bin_dir = Path(sys.executable).parent
    log = open(tmp_path / "servers.log", "wb")
    procs = [subprocess.Popen([str(bin_dir / "dagster"), "code-server", "start", "-m", "assets_defs.definitions",
                               "-h", "127.0.0.1", "-p", str(port)], env=env, cwd=REPO, stdout=log,
                              stderr=subprocess.STDOUT)]
    try:
        from dagster._core.workspace.context import WorkspaceProcessContext
        from dagster._core.workspace.load_target import WorkspaceFileTarget

        _wait_for_code_server(port, procs[0])
        with dg.DagsterInstance.from_config(str(home)) as instance, \
                WorkspaceProcessContext(instance, WorkspaceFileTarget([str(workspace)])) as process_context:
            assert process_context.create_request_context().has_code_location("xdiff")
            # The daemon starts once the code server serves the definitions (it would otherwise skip the
            # location until its next workspace refresh).
            procs.append(subprocess.Popen([str(bin_dir / "dagster-daemon"), "run", "-w", str(workspace)],
                                          env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT))
            yield process_context, procs, tmp_path / "servers.log"
    finally:
        _stop(procs)
        log.close()
    assert all(proc.poll() is not None for proc in procs)


def _wait_for_code_server(port: int, proc: subprocess.Popen, timeout_s: float = 240) -> None:
    """Until the code server answers list_repositories (it serves errors while the definitions import)."""
    from dagster._api.list_repositories import sync_list_repositories_grpc
    from dagster._grpc.client import DagsterGrpcClient

    client, deadline = DagsterGrpcClient(port=port, host="127.0.0.1"), time.monotonic() + timeout_s
    while True:
        try:
            sync_list_repositories_grpc(client)
            return
        except Exception:  # noqa: BLE001 - not up yet (connection refused) or still loading
            assert proc.poll() is None and time.monotonic() < deadline, "the code server did not start"
            time.sleep(1.0)


def _submit(instance, process_context, requests, raw: Path, out: Path) -> list[str]:
    """Queue the sensor's run requests the way the sensor daemon does (a run with the code location's origin,
    submitted to the QueuedRunCoordinator); the `dagster-daemon` process dequeues and launches them."""
    from dagster._cli.job import _create_run

    run_ids = []
    context = process_context.create_request_context()
    location = context.get_code_location("xdiff")
    repo = location.get_repository("__repository__")
    for request in requests:
        config = {**run_config_for(raw, out, "ci", TINY), **request.run_config, **per_demo_execution(in_process=True)}
        tags = {**request.tags, "dagster/partition": request.partition_key, "dagster/run_key": request.run_key}
        run = _create_run(instance=instance, code_location=location, remote_repo=repo,
                          remote_job=repo.get_full_job(request.job_name), run_config=config, tags=tags,
                          op_selection=None, run_id=None)
        assert instance.submit_run(run.run_id, context).status == dg.DagsterRunStatus.QUEUED
        run_ids.append(run.run_id)
    return run_ids


def _stale_per_demo_causes(instance) -> dict:
    """(asset, partition) -> Dagster's stale causes, for every per-demo asset the main job would run again
    (`run.unsynced_plan`: not fresh, and its inputs do not keep their recorded data versions)."""
    graph = defs.resolve_asset_graph()
    resolver = run_module.stale_resolver(instance, graph)
    causes = {}
    for kind in RAW_KINDS:
        job_keys = defs.resolve_job_def(kind.job_name).asset_layer.selected_asset_keys
        partitions = instance.get_dynamic_partitions(kind.partitions_def.name)
        plan = run_module.unsynced_plan(instance, graph, [k for k in job_keys if k != kind.source_key], partitions)
        for partition, planned in plan.items():
            for key in planned:
                causes[(key.to_user_string(), partition)] = [
                    f"{c.key.asset_key.to_user_string()}[{c.key.partition_key}]: {c.reason}"
                    for c in resolver.get_stale_causes(key, partition)]
    return causes


def _wait_for(instance, run_ids: list[str], timeout_s: float = 300) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        runs = [instance.get_run_by_id(run_id) for run_id in run_ids]
        if all(run.is_finished for run in runs):
            break
        assert time.monotonic() < deadline, {r.run_id: r.status for r in runs}
        time.sleep(1.0)
    assert all(r.status == dg.DagsterRunStatus.SUCCESS for r in runs), {r.job_name: r.status for r in runs}
    for run_id in run_ids:  # queued by the test, launched by the daemon (the test never calls launch_run)
        assert instance.get_records_for_run(run_id, of_type=dg.DagsterEventType.RUN_ENQUEUED).records
        assert instance.get_records_for_run(run_id, of_type=dg.DagsterEventType.RUN_STARTING).records
        start = instance.get_records_for_run(run_id, of_type=dg.DagsterEventType.RUN_START).records
        assert start and start[0].event_log_entry.dagster_event.pid != os.getpid()


def test_postgres_instance_runs_the_pipeline_and_is_shared(postgres, daemon, tmp_path, monkeypatch):
    from dagster._core.run_coordinator import QueuedRunCoordinator
    from dagster_postgres import PostgresEventLogStorage, PostgresRunStorage, PostgresScheduleStorage

    raw, out = tmp_path / "raw", tmp_path / "out"
    workspace, servers, server_log = daemon
    sample.write_tiny_raw(raw, human=2, robot=2, seed=1)  # the classifier check needs 2 a side
    home_a = _home(tmp_path / "home_a", postgres, monkeypatch)
    with dg.DagsterInstance.from_config(str(home_a)) as instance:
        assert isinstance(instance.run_storage, PostgresRunStorage)
        assert isinstance(instance.event_log_storage, PostgresEventLogStorage)
        assert isinstance(instance.schedule_storage, PostgresScheduleStorage)
        coordinator = instance.run_coordinator
        assert isinstance(coordinator, QueuedRunCoordinator)
        limits = {(d["key"], d["value"]): d["limit"] for d in coordinator.get_run_queue_config().tag_concurrency_limits}
        assert limits[("xdiff/kind", "per_demo")] == 12 and limits[("xdiff/kind", "training")] == 1

        # Tick 1: only the calibration session can run (demos wait for their camera rig).
        first = _tick(instance, raw, None)
        assert [r.job_name for r in first.run_requests] == ["calibration_job"]
        calibration_runs = _submit(instance, workspace, first.run_requests, raw, out)
        _wait_for(instance, calibration_runs)
        # Tick 2: the rig exists, so both demos are requested; tick 3 (same content) requests nothing.
        second = _tick(instance, raw, first.cursor)
        assert sorted(r.job_name for r in second.run_requests) == ["human_demo_job"] * 2 + ["robot_demo_job"] * 2
        assert len({r.run_key for r in second.run_requests}) == 4
        demo_runs = _submit(instance, workspace, second.run_requests, raw, out)
        _wait_for(instance, demo_runs)
        assert all(p.poll() is None for p in servers)  # the daemon and the code server are still up
        log = server_log.read_text()
        launched = [int(n) for n in re.findall(r"QueuedRunCoordinatorDaemon.*Launched (\d+) run", log)]
        assert sum(launched) == len(calibration_runs) + len(demo_runs)  # the daemon's own log
        third = _tick(instance, raw, second.cursor)
        assert third.run_requests == []
        # Every per-demo asset the daemon's runs made is in sync (fresh to Dagster's resolver, or its inputs keep
        # the data versions it recorded), so the fan-in below has nothing per-demo to redo; on failure, the
        # causes say which input moved.
        assert _stale_per_demo_causes(instance) == {}

        # The task's fan-in (training group) on the same instance: nothing per-demo is left to run.
        summary = run_module.materialize_all(raw, out, instance=instance, mode="in_process", preset="ci",
                                             overrides=TINY, log=lambda _: None)
        assert not summary.failures, summary.table()
        assert {r.job for r in summary.runs} == {"training_job"}
        chunks = instance.fetch_materializations(
            dg.AssetRecordsFilter(asset_key=dg.AssetKey("training_chunks"), asset_partitions=[sample.TASK]),
            limit=5).records
        assert len(chunks) == 1
        tags = chunks[0].asset_materialization.tags
        assert tags.get("dagster/code_version") and tags.get("dagster/data_version")
        verdict = instance.fetch_materializations(
            dg.AssetRecordsFilter(asset_key=dg.AssetKey("human_verdict")), limit=5).records
        assert sorted(r.partition_key for r in verdict) == [sample.human_id(0), sample.human_id(1)]
        assert verdict[0].run_id in demo_runs
        # Event log: every step of every run is stored, with its pid.
        steps = instance.get_records_for_run(demo_runs[0], of_type=dg.DagsterEventType.STEP_SUCCESS).records
        assert steps
        run_ids = {r.run_id for r in instance.get_runs()}
        assert set(calibration_runs + demo_runs) <= run_ids and len(run_ids) == 5 + len(summary.runs)
        newest = instance.event_log_storage.get_maximum_record_id()
        human_source = next(k.source_key for k in RAW_KINDS if k.name == "human")
        observed = instance.fetch_observations(human_source, limit=5).records
        assert observed and observed[0].asset_observation.tags["dagster/data_version"]

    # A second instance (another webserver / daemon host: own DAGSTER_HOME, same database) sees the same
    # runs, events and staleness: nothing is unsynced, and the sensor cursor stays valid.
    home_b = _home(tmp_path / "home_b", postgres, monkeypatch)
    with dg.DagsterInstance.from_config(str(home_b)) as other:
        assert {r.run_id for r in other.get_runs()} == run_ids
        assert other.event_log_storage.get_maximum_record_id() == newest
        assert all(r.status == dg.DagsterRunStatus.SUCCESS for r in other.get_runs())
        graph = defs.resolve_asset_graph()
        human_keys = defs.resolve_job_def("human_demo_job").asset_layer.selected_asset_keys
        assert run_module.unsynced_plan(other, graph, human_keys, [sample.human_id(0)]) == {}
        assert _tick(other, raw, third.cursor).run_requests == []
        again = run_module.materialize_all(raw, out, instance=other, mode="in_process", preset="ci",
                                           overrides=TINY, log=lambda _: None)
        assert again.runs == []
    # The data in Postgres, read without Dagster: the run table holds exactly these runs.
    conn = psycopg2.connect(host="127.0.0.1", port=postgres["port"], user="postgres", dbname="dagster")
    try:
        cur = conn.cursor()
        cur.execute("SELECT run_id FROM runs")
        assert {row[0] for row in cur.fetchall()} == run_ids
    finally:
        conn.close()
    assert json.loads(third.cursor)  # the cursor records every raw folder


def test_concurrent_materializations_never_move_the_latest_record_backwards(postgres, tmp_path, monkeypatch):
    """The race of two per-demo runs, replayed in order: run A's event gets the older storage id but upserts the
    asset's row last. dagster-postgres' own storage then points `last_materialization` at A (older), which made
    downstream steps record a stale input cursor; deploy/dagster.yaml's storage keeps the newer one."""
    from dagster_postgres import PostgresEventLogStorage

    from assets_defs.postgres_storage import OrderedPostgresEventLogStorage

    conn = psycopg2.connect(host="127.0.0.1", port=postgres["port"], user="postgres", dbname="postgres")
    conn.autocommit = True
    conn.cursor().execute("CREATE DATABASE ordering")
    conn.close()
    env = {**postgres, "DAGSTER_PG_DB": "ordering"}
    key = dg.AssetKey("robot_object_state")

    def latest_after_race(instance) -> tuple[int, int]:
        """(newest storage id, the row's last materialization id after A's late upsert)."""
        instance.report_runless_asset_event(dg.AssetMaterialization(key, partition="robot-a"))
        instance.report_runless_asset_event(dg.AssetMaterialization(key, partition="robot-b"))
        older, newer = sorted(instance.fetch_materializations(key, limit=2).records, key=lambda r: r.storage_id)
        storage = instance.event_log_storage
        with storage.index_transaction() as index_conn:
            storage._store_asset_event(index_conn, older.event_log_entry, older.storage_id)
        row = instance.get_asset_records([key])[0].asset_entry.last_materialization_record
        return newer.storage_id, row.storage_id

    with dg.DagsterInstance.from_config(str(_home(tmp_path / "ordered", env, monkeypatch))) as instance:
        assert type(instance.event_log_storage) is OrderedPostgresEventLogStorage
        newest, row = latest_after_race(instance)
        assert row == newest
        instance.wipe_assets([key])
    # The stock storage on the same database regresses (if a Dagster release fixes this, drop the subclass).
    stock_home = tmp_path / "stock"
    stock_home.mkdir()
    (stock_home / "dagster.yaml").write_text(
        (tmp_path / "ordered" / "dagster.yaml").read_text()
        .replace("module: assets_defs.postgres_storage", "module: dagster_postgres.event_log")
        .replace("class: OrderedPostgresEventLogStorage", "class: PostgresEventLogStorage"))
    with dg.DagsterInstance.from_config(str(stock_home)) as instance:
        assert type(instance.event_log_storage) is PostgresEventLogStorage
        newest, row = latest_after_race(instance)
        assert row < newest
