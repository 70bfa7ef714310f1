"""Storage pieces of the asset graph: atomic Parquet/JSON IO manager, checkpoints, plots, hashing."""

import base64
import json

import dagster as dg
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import torch
from upath import UPath

from pipeline.io.folder_hash import content_hash, stat_fingerprint
from assets_defs.resources import ModelIOManager, ParquetJsonIOManager
from assets_defs.stages.common import figure_metadata
from pipeline.io.store import OutputStore, atomic_write


def _materialize(assets, resources, partition=None, instance=None):
    return dg.materialize(assets, resources=resources, partition_key=partition, instance=instance,
                          raise_on_error=False)


def test_parquet_output_is_written_with_uri_rows_and_schema(tmp_path):
    parts = dg.StaticPartitionsDefinition(["a", "b"])

    @dg.asset(partitions_def=parts)
    def table(context) -> pd.DataFrame:
        return pd.DataFrame({"x": [1, 2, 3], "name": ["p", "q", context.partition_key]})

    @dg.asset(partitions_def=parts)
    def doubled(table: pd.DataFrame) -> pd.DataFrame:
        return table.assign(x=table["x"] * 2)

    io = ParquetJsonIOManager(base_path=str(tmp_path))
    result = _materialize([table, doubled], {"io_manager": io}, partition="b")
    assert result.success
    path = tmp_path / "table" / "b.parquet"
    assert pq.read_table(path).column("name").to_pylist() == ["p", "q", "b"]
    assert pd.read_parquet(tmp_path / "doubled" / "b.parquet")["x"].tolist() == [2, 4, 6]
    meta = result.asset_materializations_for_node("table")[0].metadata
    assert meta["dagster/uri"].value == str(path)
    assert meta["dagster/row_count"].value == 3
    schema = meta["dagster/column_schema"].value
    assert [c.name for c in schema.columns] == ["x", "name"]
    assert schema.columns[0].type == "int64" and schema.columns[1].type in ("string", "large_string")
    assert not list(tmp_path.rglob(".*.tmp"))


def test_dict_outputs_go_to_json_and_other_types_are_refused(tmp_path):
    @dg.asset
    def settings() -> dict:
        return {"a": 1}

    @dg.asset
    def bad() -> list:
        return [1, 2]

    io = ParquetJsonIOManager(base_path=str(tmp_path))
    assert _materialize([settings], {"io_manager": io}).success
    assert json.loads((tmp_path / "settings.json").read_text()) == {"a": 1}
    result = _materialize([bad], {"io_manager": io})
    assert not result.success
    assert not (tmp_path / "bad.json").exists() and not (tmp_path / "bad.parquet").exists()


def test_failed_write_keeps_previous_file_and_leaves_no_temp(tmp_path):
    target = UPath(tmp_path / "t.parquet")
    atomic_write(target, lambda fh: fh.write(b"old"))

    def explode(fh):
        fh.write(b"partial")
        raise OSError("disk full")

    with pytest.raises(OSError):
        atomic_write(target, explode)
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["t.parquet"]


def test_store_dataset_reads_only_requested_existing_partitions(tmp_path):
    store = OutputStore(tmp_path)
    for key in ("d1", "d2"):
        path = store.asset_path("traj", key, ".parquet")
        path.parent.mkdir(parents=True, exist_ok=True)
        pd.DataFrame({"demo": [key] * 2, "v": [1.0, 2.0]}).to_parquet(path)
    (tmp_path / "traj" / ".d3.parquet.123.tmp").write_bytes(b"junk")
    dataset = store.dataset("traj", ["d1", "d2", "d9"])
    assert sorted(set(dataset.to_table().column("demo").to_pylist())) == ["d1", "d2"]
    assert store.dataset("traj", ["d1"]).count_rows() == 2
    assert store.dataset("traj", ["nope"]) is None


def _tiny_policy():
    from pipeline.learning.learning_config import ChunkConfig, TrainConfig, UNetConfig
    from pipeline.learning.normalizer import ChunkNormalizer
    from pipeline.learning.policy import DenoiserNet, DiffusionPolicy

    cfg = TrainConfig(unet=UNetConfig(down_dims=[8, 16]), chunk=ChunkConfig())
    normalizer = ChunkNormalizer.fit(torch.rand(5, 2, 3), torch.rand(5, 16, 4))
    return DiffusionPolicy({"policy": DenoiserNet((3,), 4, cfg)}, normalizer, cfg, (3,), state_columns=["a", "b", "c"],
                           action_columns=["p", "q", "r", "s"])


def test_policy_artifact_roundtrip_is_weights_only_and_predicts_the_same(tmp_path):
    from pipeline.errors import DataError
    from pipeline.learning.policy import DiffusionPolicy

    policy = _tiny_policy()
    policy.metrics = {"final_loss": 0.5}
    folder = policy.save(tmp_path / "policy")
    config = json.loads((tmp_path / "policy" / "config.json").read_text())
    assert config["format"] == "xdiff-policy-2" and config["metrics"] == {"final_loss": 0.5}
    flat = torch.load(tmp_path / "policy" / "model.pt", weights_only=True)  # loadable without unpickling code
    assert any(k.startswith("normalizer.action.") for k in flat) and any(k.startswith("nets.policy.") for k in flat)
    loaded = DiffusionPolicy.load(folder)
    obs = np.random.default_rng(0).random((2, 3))
    assert np.array_equal(loaded.predict_chunk(obs, seed=1), policy.predict_chunk(obs, seed=1))
    (tmp_path / "policy" / "model.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(DataError, match="cannot load model weights"):
        DiffusionPolicy.load(folder)


def test_model_io_manager_saves_through_the_artifact(tmp_path):
    @dg.asset(io_manager_key="model_io_manager")
    def policy_naive():
        return _tiny_policy()

    @dg.asset(io_manager_key="model_io_manager")
    def not_a_model():
        return [1, 2]

    mgr = ModelIOManager(base_path=str(tmp_path))
    result = _materialize([policy_naive], {"model_io_manager": mgr})
    assert result.success
    assert result.asset_materializations_for_node("policy_naive")[0].metadata["dagster/uri"].value == \
        str(tmp_path / "policy_naive")
    assert (tmp_path / "policy_naive" / "model.pt").is_file()
    assert not _materialize([not_a_model], {"model_io_manager": mgr}).success
    assert not (tmp_path / "not_a_model").exists()


def test_plot_metadata_embeds_png_and_saves_file(tmp_path):
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    meta = figure_metadata(fig, "demo/curve", OutputStore(tmp_path))
    md = meta["plot/demo/curve"].value
    png = base64.b64decode(md.split("base64,")[1].rstrip(")"))
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "artifacts" / "demo" / "curve.png").read_bytes() == png


def test_content_hash_tracks_bytes_and_ignores_temp_files(tmp_path):
    (tmp_path / "cam0").mkdir()
    (tmp_path / "meta.json").write_text("{}")
    (tmp_path / "cam0" / "k.jsonl").write_text("a")
    first, fp = content_hash(tmp_path), stat_fingerprint(tmp_path)
    (tmp_path / ".meta.json.x.tmp").write_text("in flight")
    assert content_hash(tmp_path) == first and stat_fingerprint(tmp_path) == fp
    (tmp_path / "cam0" / "k.jsonl").write_text("b")
    assert content_hash(tmp_path) != first
    (tmp_path / "cam0" / "k.jsonl").write_text("a")
    assert content_hash(tmp_path) == first


def test_atomic_writes_get_the_mode_a_plain_open_gives(tmp_path):
    """mkstemp's 0600 must not leak into outputs other users (a webserver, a lab-mate) read."""
    import os
    import stat

    from pipeline.io import atomic

    atomic.write_json(tmp_path / "a.json", {"x": 1})
    with open(tmp_path / "b.json", "w") as f:
        f.write("{}")
    mode = lambda p: stat.S_IMODE(os.stat(p).st_mode)  # noqa: E731
    assert mode(tmp_path / "a.json") == mode(tmp_path / "b.json") == atomic.FILE_MODE


def test_an_image_policy_artifact_carries_its_stored_image_size_to_the_rollout_config(tmp_path):
    """record_image_sizes -> save -> load -> rollout_config_for: a server or viewer draws the masked images at the
    side training stored them at (not the default), kept on a re-save; artifacts without it get the default."""
    from pipeline.runtime.config import RolloutConfig, rollout_config_for
    from pipeline.learning.policy import DiffusionPolicy, record_image_sizes

    policy = _tiny_policy()
    record_image_sizes(policy, 64)
    loaded = DiffusionPolicy.load(policy.save(tmp_path / "a") or tmp_path / "a")
    cfg = rollout_config_for(loaded, "image", timeout_factor=2.0)
    assert (cfg.stored_image_size, cfg.image_size, cfg.timeout_factor) == (64, loaded.obs_shape[-1], 2.0)
    again = DiffusionPolicy.load(loaded.save(tmp_path / "b") or tmp_path / "b")
    assert rollout_config_for(again, "image").stored_image_size == 64
    plain = DiffusionPolicy.load(_tiny_policy().save(tmp_path / "c") or tmp_path / "c")
    assert rollout_config_for(plain, "image").stored_image_size == RolloutConfig.stored_image_size
    assert rollout_config_for(loaded, "lowdim") == RolloutConfig()
