"""Outputs on an S3 object store: moto's server mode on 127.0.0.1 (started and stopped by the test) as the
endpoint, `s3://` roots through fsspec/s3fs. The output store, model artifacts and a Dagster run write there,
and the atomic-write promise holds: a reader sees the old object or the new one, never a partial one."""

from __future__ import annotations

import hashlib
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

pytest.importorskip("moto")
s3fs = pytest.importorskip("s3fs")

from pipeline.io.store import OutputStore, atomic_write  # noqa: E402

BUCKET = "xdiff-test"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def s3_endpoint():
    """`python -m moto.server` on a loopback port; AWS_* env points botocore/s3fs at it; stopped afterwards."""
    port = _free_port()
    endpoint = f"http://127.0.0.1:{port}"
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    saved = {k: os.environ.get(k) for k in ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_DEFAULT_REGION",
                                            "AWS_ENDPOINT_URL")}
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                urllib.request.urlopen(f"{endpoint}/moto-api/", timeout=2)
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"moto server did not start on {endpoint}")
                time.sleep(0.1)
        os.environ.update(AWS_ACCESS_KEY_ID="testing", AWS_SECRET_ACCESS_KEY="testing",
                          AWS_DEFAULT_REGION="us-east-1", AWS_ENDPOINT_URL=endpoint)
        s3fs.S3FileSystem.clear_instance_cache()
        s3fs.S3FileSystem().mkdir(BUCKET)
        yield endpoint
    finally:
        s3fs.S3FileSystem.clear_instance_cache()
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert proc.poll() is not None


def _keys(prefix: str) -> list[str]:
    fs = s3fs.S3FileSystem()
    fs.invalidate_cache()
    return sorted(fs.find(f"{BUCKET}/{prefix}"))


def test_output_store_and_model_artifacts_on_s3(s3_endpoint):
    from pipeline.learning.artifact import load_artifact, save_artifact

    store = OutputStore(f"s3://{BUCKET}/store")
    frame = pd.DataFrame({"frame": np.arange(50, dtype=np.int32), "x": np.linspace(0, 1, 50)})
    path = store.write_table("keypoints_3d", "h_demo_0", frame)
    assert str(path) == f"s3://{BUCKET}/store/keypoints_3d/h_demo_0.parquet"
    assert store.exists("keypoints_3d", "h_demo_0") and not store.exists("keypoints_3d", "h_demo_1")
    assert store.read_frame("keypoints_3d", "h_demo_0").equals(frame)
    store.write_table("keypoints_3d", "h_demo_1", frame.assign(x=frame.x * 2))
    dataset = store.dataset("keypoints_3d", ["h_demo_0", "h_demo_1", "h_demo_9"])
    assert dataset.to_table().num_rows == 100
    store.write_json("human_verdict", "h_demo_0", {"usable": True, "value": np.float32(0.5)})
    assert store.read_json("human_verdict", "h_demo_0") == {"usable": True, "value": 0.5}
    store.write_artifact("report/index.html", b"<html></html>")

    import torch

    tensors = {"net.weight": torch.arange(6, dtype=torch.float32).reshape(2, 3)}
    save_artifact(store.folder("policy_xdiffusion", "push_plate"), {"format": "test", "steps": 3}, tensors)
    config, loaded = load_artifact(store.folder("policy_xdiffusion", "push_plate"), "test")
    assert config["steps"] == 3 and torch.equal(loaded["net.weight"], tensors["net.weight"])
    assert _keys("store") == sorted(f"{BUCKET}/store/{k}" for k in [
        "keypoints_3d/h_demo_0.parquet", "keypoints_3d/h_demo_1.parquet", "human_verdict/h_demo_0.json",
        "artifacts/report/index.html", "policy_xdiffusion/push_plate/config.json",
        "policy_xdiffusion/push_plate/model.pt"])  # one object per output, no temp objects


def test_readers_see_the_old_object_or_the_new_one_never_a_partial_one(s3_endpoint):
    path = OutputStore(f"s3://{BUCKET}/atomic").asset_path("big", None, ".bin")
    versions = [np.random.default_rng(seed).bytes(12 * 2**20) for seed in range(2)]  # 12 MiB each
    digests = {hashlib.sha256(v).hexdigest(): i for i, v in enumerate(versions)}

    def write_in_two_halves(data: bytes, fail: bool = False):
        def write(fh):
            fh.write(data[: len(data) // 2])
            if fail:
                raise RuntimeError("writer died half-way")
            fh.write(data[len(data) // 2:])
        atomic_write(path, write)

    write_in_two_halves(versions[0])
    seen: list[int | str] = []
    listings: set[tuple[str, ...]] = set()
    stop = threading.Event()

    def read_forever():
        fs = s3fs.S3FileSystem(skip_instance_cache=True)
        while not stop.is_set():
            data = fs.cat_file(path.path)
            seen.append(digests.get(hashlib.sha256(data).hexdigest(), f"partial ({len(data)} bytes)"))
            listings.add(tuple(sorted(fs.ls(f"{BUCKET}/atomic", refresh=True))))

    readers = [threading.Thread(target=read_forever, daemon=True) for _ in range(2)]
    for reader in readers:
        reader.start()
    try:
        for i in range(1, 7):
            write_in_two_halves(versions[i % 2])
        with pytest.raises(RuntimeError, match="half-way"):
            write_in_two_halves(versions[1], fail=True)  # the last good write was versions[0]
        time.sleep(0.3)
    finally:
        stop.set()
        for reader in readers:
            reader.join(timeout=30)
    assert len(seen) >= 4, "the readers did not overlap the writes"
    assert set(seen) <= {0, 1}, [s for s in seen if s not in (0, 1)]
    assert listings == {(path.path,)}  # no temp object ever appeared next to it
    assert hashlib.sha256(path.read_bytes()).hexdigest() == hashlib.sha256(versions[0]).hexdigest()


def test_a_dagster_run_writes_its_outputs_to_s3_equal_to_a_local_run(s3_endpoint, tmp_path):
    dg = pytest.importorskip("dagster")
    from assets_defs import run as run_module
    from builders import sample
    from assets_defs.executors import per_demo_execution
    from assets_defs.raw import register_raw, scan_raw
    from assets_defs.resources import run_config_for

    raw = sample.write_tiny_raw(tmp_path / "raw", human=1, robot=0, seed=2)
    demo, remote, local = sample.human_id(0), f"s3://{BUCKET}/outputs", tmp_path / "outputs"
    home = tmp_path / "home"
    home.mkdir()
    (home / "dagster.yaml").write_text("telemetry:\n  enabled: false\n")
    with dg.DagsterInstance.from_config(str(home)) as instance:
        register_raw(instance, scan_raw(raw).folders)
        for out in (remote, local):
            for job, partition in ((run_module.calibration_job, sample.SESSION), (run_module.human_demo_job, demo)):
                config = {**run_config_for(raw, out, "ci", {"torch_threads": 1}), **per_demo_execution(True)}
                with dg.execute_job(dg.reconstructable(job), instance=instance, run_config=config,
                                    tags={"dagster/partition": partition}) as result:
                    assert result.success
            uris = [r.asset_materialization.metadata["dagster/uri"].value for r in instance.fetch_materializations(
                dg.AssetKey("keypoints_3d"), limit=1).records]
            assert uris and uris[0].startswith(remote if out == remote else str(local))
    local_files = sorted(str(p.relative_to(local)) for p in local.rglob("*") if p.is_file())
    assert local_files and not [f for f in local_files if Path(f).name.startswith(".")]
    assert _keys("outputs") == [f"{BUCKET}/outputs/{f}" for f in local_files]
    a, b = OutputStore(local), OutputStore(remote)
    for file in local_files:
        asset, name = str(Path(file).parent), Path(file).stem
        if file.endswith(".parquet"):
            assert a.read_table(asset, name).equals(b.read_table(asset, name)), file
        elif file.endswith(".json"):
            assert a.read_json(asset, name) == b.read_json(asset, name), file
    shutil.rmtree(local)
