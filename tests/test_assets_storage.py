"""Storage pieces of the asset graph: atomic Parquet/JSON IO manager, checkpoints, plots, hashing."""

import base64
import json

import dagster as dg
import matplotlib.pyplot as plt
import pandas as pd
import pyarrow.parquet as pq
import pytest
import torch
from upath import UPath

from assets_defs.checkpoints import Checkpoint, CheckpointIOManager, load_checkpoint, save_checkpoint
from pipeline.io.folder_hash import content_hash, stat_fingerprint
from assets_defs.plots import plot_metadata
from assets_defs.storage import OutputStore, ParquetJsonIOManager, atomic_write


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
    store = OutputStore(base_path=str(tmp_path))
    for key in ("d1", "d2"):
        path = store.asset_path("traj", key, ".parquet")
        path.parent.mkdir(parents=True, exist_ok=True)
        pd.DataFrame({"demo": [key] * 2, "v": [1.0, 2.0]}).to_parquet(path)
    (tmp_path / "traj" / ".d3.parquet.123.tmp").write_bytes(b"junk")
    dataset = store.dataset("traj", ["d1", "d2", "d9"])
    assert sorted(set(dataset.to_table().column("demo").to_pylist())) == ["d1", "d2"]
    assert store.dataset("traj", ["d1"]).count_rows() == 2
    assert store.dataset("traj", ["nope"]) is None


def test_checkpoint_roundtrip_is_weights_only(tmp_path):
    model = torch.nn.Linear(3, 2)
    ckpt = Checkpoint(state_dict=model.state_dict(), config={"in": 3, "out": 2},
                      normalizer={"scale": torch.ones(3)}, metrics={"accuracy": 0.9})
    folder = UPath(tmp_path / "clf")
    meta = save_checkpoint(folder, ckpt)
    assert meta["num_parameters"] == 8 and meta["metric/accuracy"] == 0.9
    loaded = load_checkpoint(folder)
    assert torch.equal(loaded.state_dict["weight"], model.weight.detach())
    assert loaded.config == {"in": 3, "out": 2} and loaded.metrics == {"accuracy": 0.9}
    torch.load(folder / "weights.pt", weights_only=True)  # loadable without unpickling code
    with pytest.raises(TypeError, match="never the model"):
        save_checkpoint(folder, Checkpoint(state_dict=model, config={}))
    with pytest.raises(TypeError, match="expected a tensor"):
        save_checkpoint(folder, Checkpoint(state_dict={"w": model}, config={}))


def test_checkpoint_io_manager_records_metadata(tmp_path):
    @dg.asset(io_manager_key="checkpoint_io_manager")
    def tiny_model() -> Checkpoint:
        return Checkpoint(state_dict=torch.nn.Linear(2, 1).state_dict(), config={"dim": 2})

    @dg.asset(io_manager_key="checkpoint_io_manager")
    def not_a_checkpoint():
        return torch.nn.Linear(2, 1)

    mgr = CheckpointIOManager(base_path=str(tmp_path))
    result = _materialize([tiny_model], {"checkpoint_io_manager": mgr})
    assert result.success
    meta = result.asset_materializations_for_node("tiny_model")[0].metadata
    assert meta["dagster/uri"].value == str(tmp_path / "tiny_model")
    assert meta["num_parameters"].value == 3
    assert not _materialize([not_a_checkpoint], {"checkpoint_io_manager": mgr}).success
    assert not (tmp_path / "not_a_checkpoint").exists()


def test_plot_metadata_embeds_png_and_saves_file(tmp_path):
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    meta = plot_metadata(fig, "demo/curve", OutputStore(base_path=str(tmp_path)))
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
