"""Per-task bench data on the product's own path: generate (cached), then every demo through pipeline.process
into an output store with the asset graph's layout, then the fan-in (pipeline.learning.dataset).

Cache layout (BenchConfig.cache_dir / <task>):
    gen/raw, gen/truth, gen/DONE.json   pipeline.sim.generate output (robot demos narrow, human demos wide)
    outputs/                            an OutputStore: camera_rig/, human_trajectory/, robot_trajectory/,
                                        object_state/, observations/, feasibility_replay/, human_verdict/, ...
    outputs/bench_stamps/<demo>.json    raw content hash + per-demo stage versions + the assets it wrote

A demo is reprocessed only when its raw bytes or a per-demo stage's version (code revision + config) change,
so the bench shares the asset graph's per-demo caching rule. From truth/ only feasibility.json is read, and
only for the report's classifier figure.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from pipeline import process
from pipeline.config import RunConfig, config_hash, stage_version
from pipeline.errors import DataError
from pipeline.geometry.rig import Rig, rig_from_json
from pipeline.io import atomic
from pipeline.io.folder_hash import content_hash
from pipeline.io.layout import demo_dir, list_demos, truth_dir
from pipeline.io.store import OutputStore
from pipeline.learning.data import ChunkSet
from pipeline.stages import per_demo_versions
from pipeline.learning.dataset import (FEASIBILITY_ASSET, OBJECT_STATE_ASSET, TRAJECTORY_ASSET, VERDICT_ASSET,
                                       TaskChunks, image_state_chunks, observations_asset, task_chunks_from_store)
from pipeline.sim.generate import GenerateConfig, demo_name, generate

CALIBRATION_SESSION = "calib_000"
SIM_VERSION = 4  # 4: no MSAA in the rendered videos; 3: pan and mug handles got colours of their own (object orientation); bump when the simulator's demos change (the generated cache is then rebuilt)


def per_demo_version(cfg: RunConfig) -> str:
    """The bench data cache's key: the versions of calibration and every per-demo stage (pipeline.stages)."""
    return config_hash([stage_version(s, cfg) for s in ("camera_rig", *per_demo_versions())])


@dataclass
class TaskData:
    task: str
    rig: Rig
    folder: Path
    store: OutputStore
    raw: Path
    chunk_cfg: object
    demos: dict  # demo id -> embodiment, feasible_pred, feasible_true, strategy (truth: report only)
    excluded: dict = field(default_factory=dict)  # demo -> why it is not trained on (processing errors included)
    _tables: dict = field(default_factory=dict)

    def task_chunks(self, state_kind: str = "lowdim") -> TaskChunks:
        """The fan-in of the asset graph (pipeline.learning.dataset) over the stored per-demo outputs."""
        if state_kind not in self._tables:
            kind = "keypoints" if state_kind == "keypoints" else "lowdim"
            humans = [d for d, v in self.demos.items() if v["embodiment"] == "human"]
            robots = [d for d, v in self.demos.items() if v["embodiment"] == "robot"]
            self._tables[state_kind] = task_chunks_from_store(self.store, self.raw, self.task, humans, robots,
                                                              dataclasses.replace(self.chunk_cfg, state_kind=kind))
        return self._tables[state_kind]

    def chunks(self, state_kind: str, image_size: int = 48) -> ChunkSet:
        """The task's chunks for a state kind; "image": the asset graph's image-state chunks
        (dataset.image_state_chunks with the bench's rig), DataError when no robot and human demo has images."""
        if state_kind != "image":
            return self.task_chunks(state_kind).chunks
        chunks, missing = image_state_chunks(self.store, self.task_chunks("lowdim").chunks, image_size, rig=self.rig)
        if chunks is None:
            raise DataError(f"task {self.task!r}: no robot and human demos with stored masked images "
                            f"({len(missing)} demo(s) without)", path=str(self.store.root), field="observations",
                            demo=next(iter(missing), None))
        return chunks

    @property
    def feasible(self) -> dict[str, bool]:
        return self.task_chunks("lowdim").feasible


def _generate(task: str, folder: Path, robot_demos: int, human_demos: int, seed: int, workers: int,
              progress: bool, robot_distribution: str = "narrow", human_version: int = 4) -> None:
    marker = folder / "gen" / "DONE.json"
    want = {"task": task, "robot_demos": robot_demos, "human_demos": human_demos, "seed": seed, "sim": SIM_VERSION,
            "robot_distribution": robot_distribution, "human_version": int(human_version)}
    if marker.is_file() and json.loads(marker.read_text()) == want:
        return
    # Demos are deterministic per (seed, task, index): a cache from the same seed and sim version only
    # needs the missing indices (e.g. going from 20 to 100 human demos).
    old = json.loads(marker.read_text()) if marker.is_file() else {}
    same_source = all(old.get(k) == want.get(k) for k in ("task", "seed", "sim", "robot_distribution",
                                                          "human_version"))
    generate(generate_config(task, folder, robot_demos, human_demos, seed, workers, robot_distribution,
                             human_version, skip_existing=same_source), progress=progress)
    atomic.write_json(marker, want)


def generate_config(task: str, folder: Path, robot_demos: int, human_demos: int, seed: int, workers: int,
                    robot_distribution: str = "narrow", human_version: int = 4, *, skip_existing: bool = False):
    """The simulator's GenerateConfig of a bench task's demos (videos rendered, no truth masks) into folder/gen."""
    return GenerateConfig(task=task, robot_demos=robot_demos, human_demos=human_demos, seed=seed, out=folder / "gen",
                          overwrite=True, workers=workers, render_video=True, truth_masks=False,
                          skip_existing=skip_existing, robot_distribution=robot_distribution,
                          human_version=int(human_version))


def _store_demo(store: OutputStore, result) -> list[str]:
    """Write one DemoResult in the asset graph's layout; returns the assets written."""
    demo, kind = result.meta.demo_id, result.meta.embodiment
    tables = [(TRAJECTORY_ASSET[kind], result.trajectory)]
    if result.object_state is not None:
        tables += [(OBJECT_STATE_ASSET[kind], result.object_state), (observations_asset(kind), result.observations)]
    if result.feasibility is not None:
        tables.append((FEASIBILITY_ASSET, result.feasibility))
    tables.append((VERDICT_ASSET[kind], result.verdict))
    for asset, table in tables:
        store.write_table(asset, demo, table)
    return [asset for asset, _ in tables]


def mp_daemon() -> bool:
    """True inside a daemonic pool worker (a bench job), which may not start processes of its own."""
    return bool(mp.current_process().daemon)


def _up_to_date(store: OutputStore, raw, kind: str, demo: str, stamp: str) -> tuple[bool, dict]:
    """Whether the demo's stored outputs are from these raw bytes and these per-demo stage versions, and every asset
    the stamp lists is still where the chunk builder reads it (a renamed or deleted one makes the demo stale). A
    stamp without its list of assets is stale."""
    want = {"raw_hash": content_hash(demo_dir(raw, kind, demo)), "version": stamp}
    stamp_path = store.asset_path("bench_stamps", demo, ".json")
    if not stamp_path.exists():
        return False, want
    stamped = json.loads(stamp_path.read_text())
    if {key: stamped.get(key) for key in want} != want:
        return False, want
    assets = stamped.get("assets")
    return bool(assets) and all(store.exists(asset, demo) for asset in assets), want


def _process_demo(job: tuple) -> tuple[str, Optional[str]]:
    """One demo through pipeline.process into the store (a pool worker): (demo, error or None)."""
    raw, store_root, kind, demo, rig_json, cfg, stamp = job
    store = OutputStore(store_root)
    rig = rig_from_json(rig_json)
    fresh, want = _up_to_date(store, raw, kind, demo, stamp)
    if fresh:
        return demo, None
    raw_hash = want["raw_hash"]
    try:
        fn = process.process_human_demo if kind == "human" else process.process_robot_demo
        assets = _store_demo(store, fn(raw, demo, rig, cfg, raw_hash=raw_hash))
    except DataError as exc:  # the asset graph's step would fail the same way: the demo has no verdict
        return demo, str(exc)
    store.write_json("bench_stamps", demo, {**want, "assets": assets})
    return demo, None


def prepare_task_data(task: str, cache_dir, cfg: RunConfig, *, robot_demos: int = 5, human_demos: int = 100,
                      seed: int = 0, workers: int = 0, progress: bool = True, log=print,
                      robot_distribution: str = "narrow", human_version: int = 4) -> TaskData:
    """Generate (cached) and process one task's demos through pipeline.process into the task's output store.

    workers: processes for generation and for the per-demo pass (0: the CPU count, at most 4).
    human_version: the simulated human (GenerateConfig.human_version; 5: bench v5's).
    """
    folder = Path(cache_dir) / task
    _generate(task, folder, robot_demos, human_demos, seed, workers, progress, robot_distribution, human_version)
    raw, truth = folder / "gen" / "raw", folder / "gen" / "truth"
    store = OutputStore(folder / "outputs")
    if store.exists("camera_rig", CALIBRATION_SESSION, ".json") and \
            store.read_json("camera_rig", CALIBRATION_SESSION).get("_version") == stage_version("camera_rig", cfg):
        rig = rig_from_json(store.read_json("camera_rig", CALIBRATION_SESSION))
    else:
        result, _ = process.calibrate(raw, CALIBRATION_SESSION, cfg)
        rig = result.rig
        store.write_json("camera_rig", CALIBRATION_SESSION, {**rig.to_json(), "_version": stage_version("camera_rig", cfg)})
    wanted = {demo_name(task, "robot", i) for i in range(robot_demos)} | \
        {demo_name(task, "human", i) for i in range(human_demos)}
    stamp = per_demo_version(cfg)
    jobs = [(raw, str(store.root), kind, demo, rig.to_json(), cfg, stamp)
            for kind in ("robot", "human") for demo in list_demos(raw, kind) if demo in wanted]
    stale = [job for job in jobs if not _up_to_date(store, raw, job[2], job[3], stamp)[0]]
    n_workers = min(int(workers) or min(os.cpu_count() or 1, 4), len(stale))
    if n_workers <= 1 or mp_daemon():
        outputs = [_process_demo(job) for job in jobs]
    else:
        with mp.get_context("spawn").Pool(n_workers) as pool:
            outputs = pool.map(_process_demo, jobs)
    data = TaskData(task, rig, folder, store, raw, cfg.chunk, {})
    for (_, _, kind, demo, *_), (_, error) in zip(jobs, outputs):
        if error:
            log(f"[{task}] {demo}: not processed: {error}")
            data.excluded[demo] = error
            continue
        info = {"embodiment": kind, "feasible_pred": kind == "robot", "feasible_true": True, "strategy": "expert"}
        if kind == "human":
            verdict = store.read_frame(VERDICT_ASSET["human"], demo)
            truth_feas = json.loads((truth_dir(truth, "human", demo) / "feasibility.json").read_text())
            info.update(feasible_pred=bool(verdict["feasible"].iloc[0]), feasible_true=bool(truth_feas["feasible"]),
                        strategy=truth_feas.get("strategy"), failure_true=truth_feas.get("failure_reason"))
        data.demos[demo] = info
    data.excluded.update(data.task_chunks("lowdim").excluded)
    return data

