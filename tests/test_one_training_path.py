"""The bench's side of the one training path: its run config is built once and follows its fields, and its
image-state chunks are the asset graph's (dataset.image_state_chunks), refusing a task without images."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import pytest

from pipeline.errors import DataError
from pipeline.eval import bench
from pipeline.eval.bench import BenchConfig
from pipeline.eval.bench_data import TaskData
from pipeline.io.store import OutputStore
from pipeline.learning import build_chunks
from builders.synthetic_strategies import SyntheticSpec, make_two_strategy_frame


def test_run_config_is_built_once_and_follows_its_fields(monkeypatch):
    calls = []
    real = bench.load_config
    monkeypatch.setattr(bench, "load_config", lambda preset, overrides: calls.append(preset) or real(preset, overrides))
    cfg = BenchConfig(preset="ci", tasks=["push_plate"])
    first = cfg.run_config()
    assert cfg.run_config() is first and cfg.rollout_config() and cfg.fingerprint(what="data")
    assert len(calls) == 1
    cfg.image_size = 32  # a field the config reads: rebuilt
    assert cfg.run_config().perception.policy_image_size == 32 and len(calls) == 2
    cfg.overrides = {"policy.num_steps": 7}
    assert cfg.run_config().policy.num_steps == 7 and len(calls) == 3
    copy = dataclasses.replace(cfg)  # the memo is no field: asdict and replace leave it out
    assert "_run_config_memo" not in dataclasses.asdict(cfg)
    assert copy.run_config() == cfg.run_config() and len(calls) == 4


def test_image_chunks_of_a_task_without_images_are_refused(tmp_path):
    chunks = build_chunks(make_two_strategy_frame(SyntheticSpec(n_robot=2, n_human=2, frames=12), seed=0)[0])
    data = TaskData("toy_task", None, tmp_path, OutputStore(tmp_path / "out"), tmp_path / "raw", None, {})
    data._tables["lowdim"] = SimpleNamespace(chunks=chunks, feasible={})
    assert data.chunks("lowdim") is chunks
    with pytest.raises(DataError, match="no robot and human demos with stored masked images") as err:
        data.chunks("image", 16)
    assert err.value.demo in chunks.demos() and err.value.field == "observations"
