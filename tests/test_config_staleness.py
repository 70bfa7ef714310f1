"""A config change stales exactly the stages that read the changed key (and their downstream), for the main job's
`--set`, a preset, or a launchpad run alike: the stage declarations (pipeline/stages.py) give each stage's version
under the config a run actually used, read back from that run's own run config."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import dagster as dg  # noqa: E402
import pytest  # noqa: E402

from builders import sample  # noqa: E402
from assets_defs.definitions import defs  # noqa: E402
from assets_defs.resources import DEFINITIONS_CONFIG, run_config_for  # noqa: E402
from assets_defs.run import (EVALUATION_PHASES, PHASES, POLICY_METHOD, _JOB_PARTITIONS, live_state_storage,  # noqa: E402
                             materialize_all)
from instance_helpers import TINY, last_event_id, materialized_since  # noqa: E402
from pipeline import stages  # noqa: E402
from pipeline.config import asset_version, changed_stages, load_config, stage_version  # noqa: E402
from pipeline.eval.bench import BenchConfig  # noqa: E402
from pipeline.learning.methods import METHOD_TABLE  # noqa: E402

HUMANS = [sample.human_id(i) for i in range(2)]
REPO = Path(__file__).resolve().parent.parent


def _run(world, overrides):
    return materialize_all(world / "raw", world / "out", world / "home", mode="in_process", preset="ci",
                           overrides=overrides, log=lambda _: None)


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    world = tmp_path_factory.mktemp("config_baseline")
    sample.write_tiny_raw(world / "raw", human=2, robot=2, seed=1)
    summary = _run(world, TINY)
    assert not summary.failures, summary.table()
    return world


@pytest.fixture
def world(baseline, tmp_path):
    copy = tmp_path / "world"
    shutil.copytree(baseline, copy)
    return copy


def _downstream_in_task(asset):
    """The asset and its declared downstream that are per task (what a task-level config change reruns)."""
    return {asset, *(a for a in stages.downstream(asset) if stages.stage(a).partition == "task"
                     and stages.stage(a).group == "training")}


def test_policy_budget_reruns_exactly_the_policies_that_read_it_and_back(world):
    before = last_event_id(world)
    summary = _run(world, {**TINY, "policy.num_steps": 3})
    assert not summary.failures, summary.table()
    low_dim = {spec.asset for spec in METHOD_TABLE.values() if spec.state_kind != "image"}
    assert materialized_since(world, before) == {(a, sample.TASK) for a in low_dim}
    # The main job says so before it runs them, with the key and both values.
    assert any(line.startswith("policy_naive") and "policy.num_steps 2 -> 3" in line
               for line in summary.config_stale), summary.config_stale
    # Back to the old budget: the same policies are stale again (the last materialization used 3 steps).
    again = last_event_id(world)
    assert not _run(world, TINY).failures
    assert materialized_since(world, again) == {(a, sample.TASK) for a in low_dim}


def test_classifier_budget_reruns_the_classifier_and_what_reads_its_k_star(world):
    before = last_event_id(world)
    summary = _run(world, {**TINY, "classifier.num_steps": 41})
    assert not summary.failures, summary.table()
    expected = _downstream_in_task("kstar_classifier")
    assert expected >= {"kstar_classifier", "kstar_annotations", "policy_xdiffusion"}
    assert "policy_naive" not in expected and "training_chunks" not in expected
    assert materialized_since(world, before) == {(a, sample.TASK) for a in expected}


def _training_runs(world):
    with dg.DagsterInstance.from_config(str(world / "home")) as instance:
        return {r.dagster_run.run_id: r for r in instance.get_run_records(dg.RunsFilter(job_name="training_job"))}


def test_pool_mode_trains_the_fan_in_first_then_the_policies_split_across_two_runs(world):
    """`make demo`'s mode: a pool of two runs. A classifier key stales the classifier, its k* and the policies that
    read it; the training phase runs the task's fan-in first, then its policies in two runs at once, and
    materializes exactly what one run per task does (the test above)."""
    before, earlier = last_event_id(world), set(_training_runs(world))
    overrides = {**TINY, "classifier.num_steps": 41}
    code = ("import sys, json; from assets_defs.run import materialize_all; "
            "s = materialize_all(sys.argv[1] + '/raw', sys.argv[1] + '/out', sys.argv[1] + '/home', mode='pool', "
            f"parallel_runs=2, preset='ci', overrides={overrides!r}, log=lambda _: None, "
            "console_log_level='CRITICAL'); print(json.dumps([o.job for o in s.failures]))")
    out = subprocess.run([sys.executable, "-c", code, str(world)], env={**os.environ, "PYTHONPATH": str(REPO)},
                         cwd=REPO, capture_output=True, text=True, timeout=400)
    assert out.returncode == 0 and out.stdout.strip().endswith("[]"), out.stdout + out.stderr
    expected = _downstream_in_task("kstar_classifier")
    assert materialized_since(world, before) == {(a, sample.TASK) for a in expected}
    runs = [r for run_id, r in _training_runs(world).items() if run_id not in earlier]
    chosen = [{a.to_user_string() for a in r.dagster_run.asset_selection} for r in runs]
    policies = {a for a in expected if a in POLICY_METHOD}
    fan_in = [r for r, assets in zip(runs, chosen) if not assets & policies]
    policy_runs = [(r, assets) for r, assets in zip(runs, chosen) if assets & policies]
    assert len(fan_in) == 1 and set().union(*chosen) == expected
    assert len(policy_runs) == 2 and all(len(assets) == 1 for _, assets in policy_runs)
    assert all(r.start_time >= fan_in[0].end_time for r, _ in policy_runs)


def test_triangulation_key_reruns_triangulation_and_its_per_demo_downstream_only(world):
    before = last_event_id(world)
    summary = _run(world, {**TINY, "triangulation.smooth_window": 9})
    assert not summary.failures, summary.table()
    done = materialized_since(world, before)
    per_demo = {"keypoints_3d", *(a for a in stages.downstream("keypoints_3d") if stages.stage(a).per_demo)}
    assert {(a, h) for a in per_demo for h in HUMANS} == {(a, p) for a, p in done if p in HUMANS}
    # Nothing upstream of triangulation or on the robot side reruns; the task fan-in reruns only through the
    # manifest, whose data version is the demos' stored content.
    assert not {a for a, _ in done} & {"camera_rig", "keypoints_2d", "robot_trajectory", "robot_object_state",
                                        "robot_verdict"}
    assert {a for a, p in done if p == sample.TASK} <= {s.asset for s in stages.stages_of("task")}


def test_a_key_no_stage_reads_reruns_nothing(world):
    before = last_event_id(world)
    summary = _run(world, {**TINY, "torch_threads": 2})
    assert not summary.failures and summary.config_stale == []
    assert materialized_since(world, before) == set()


def test_a_launchpad_run_with_overrides_is_stale_for_the_main_job(world):
    """A run started outside the main job (the UI's launchpad, a sensor) records its settings in its run config;
    the next main job reads them back."""
    config = run_config_for(world / "raw", world / "out", "ci", {**TINY, "policy.num_steps": 4})
    with dg.DagsterInstance.from_config(str(world / "home")) as instance:
        job = defs.resolve_job_def("training_job")
        with live_state_storage(instance):
            result = job.execute_in_process(run_config=config, instance=instance, partition_key=sample.TASK,
                                            asset_selection=[dg.AssetKey("policy_naive")])
        assert result.success
    before = last_event_id(world)
    summary = _run(world, TINY)
    assert not summary.failures
    assert materialized_since(world, before) == {("policy_naive", sample.TASK)}
    assert any("policy.num_steps 4 -> 2" in line for line in summary.config_stale)


def test_changed_stages_follow_the_declared_reads():
    base = load_config("main_job")
    assert changed_stages(base, load_config("main_job", {"triangulation.smooth_window": 9})) == ["keypoints_3d"]
    assert changed_stages(base, load_config("main_job", {"quality.max_ee_speed_m_s": 3.0})) == [
        s.asset for s in stages.STAGES.values() if "quality" in s.reads]
    # The classifier noises with the policy's schedule, so a schedule change reaches it (it did not before).
    assert "kstar_classifier" in changed_stages(base, load_config("main_job",
                                                                  {"policy.diffusion.num_train_timesteps": 50}))
    assert changed_stages(base, load_config("main_job", {"torch_threads": 3})) == []


def test_every_asset_is_declared_and_built_from_its_declaration():
    graph = defs.resolve_asset_graph()
    assets = {k.to_user_string() for k in graph.materializable_asset_keys}
    assert assets == set(stages.STAGES)
    for name, st in stages.STAGES.items():
        key = dg.AssetKey(name)
        node = graph.get(key)
        assert node.code_version == asset_version(name, DEFINITIONS_CONFIG), name
        assert (node.partitions_def.name if node.partitions_def else None) == \
            {"calibration_session": "calibration_sessions", "human_demo": "human_demos", "robot_demo": "robot_demos",
             "task": "tasks", "global": None}[st.partition], name
        assert node.group_name == st.group, name
        assert {k.to_user_string() for k in node.parent_keys} == set(st.inputs), name
        for upstream in st.inputs:  # partition for partition within a kind, every partition across kinds
            kind = stages.RAW_SOURCES.get(upstream) or stages.stage(upstream).partition
            mapping = graph.get_partition_mapping(key, dg.AssetKey(upstream))
            assert isinstance(mapping, dg.AllPartitionMapping if kind != st.partition else
                              dg.IdentityPartitionMapping), (name, upstream, mapping)
        assert node.description, name
    assert isinstance(graph.get_partition_mapping(dg.AssetKey("keypoints_2d"), dg.AssetKey("camera_rig")),
                      dg.AllPartitionMapping)
    # The main job runs each job over the partitions of the stages it selects.
    for job in {j for _, names in (*PHASES, *EVALUATION_PHASES) for j in names}:
        selected = defs.resolve_job_def(job).asset_layer.selected_asset_keys
        assert selected and {(graph.get(k).partitions_def.name if graph.get(k).partitions_def else None)
                             for k in selected} == {_JOB_PARTITIONS[job]}, job


def test_no_stage_asset_passes_its_declaration_by_hand():
    """Every asset of assets_defs/stages is built by common.stage_asset: no other module there calls @dg.asset
    itself or passes what the declaration gives (partitions, group, code version, deps)."""
    import ast
    from pathlib import Path

    from assets_defs.stages.common import DECLARED_KWARGS

    by_hand = []
    for path in sorted((Path(__file__).resolve().parent.parent / "assets_defs" / "stages").glob("*.py")):
        if path.name == "common.py":
            continue
        for node in (n for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.Call)):
            if ast.unparse(node.func) in ("dg.asset", "asset", "dg.multi_asset", "multi_asset"):
                by_hand.append(f"{path.name}:{node.lineno} {ast.unparse(node.func)}(...)")
            by_hand += [f"{path.name}:{node.lineno} {kw.arg}=" for kw in node.keywords
                        if kw.arg in DECLARED_KWARGS and kw.arg != "name"]
    assert by_hand == []


def test_the_bench_key_and_the_asset_code_version_agree():
    bench = BenchConfig(preset="main_job", tasks=["push_plate"], image_size=DEFINITIONS_CONFIG.perception.policy_image_size)
    run = bench.run_config()
    for name in stages.STAGES:
        assert asset_version(name, run) == asset_version(name, DEFINITIONS_CONFIG), name
    # A key the classifier reads moves the bench's classifier key exactly when it moves the asset's version.
    moved = BenchConfig(preset="main_job", tasks=["push_plate"], image_size=bench.image_size,
                        overrides={"policy.diffusion.num_train_timesteps": 50})
    assert moved.fingerprint(what="classifier") != bench.fingerprint(what="classifier")
    assert asset_version("kstar_classifier", moved.run_config()) != asset_version("kstar_classifier", run)
    idle = BenchConfig(preset="main_job", tasks=["push_plate"], image_size=bench.image_size,
                       overrides={"torch_threads": 2})
    assert idle.fingerprint(what="classifier") == bench.fingerprint(what="classifier")
    assert stage_version("kstar_classifier", idle.run_config()) == stage_version("kstar_classifier", run)


def test_the_docs_stage_table_is_the_declarations():
    """docs/pipeline.md carries pipeline.stages.stages_markdown() verbatim: regenerate it when a stage changes."""
    from pathlib import Path

    docs = (Path(__file__).resolve().parent.parent / "docs" / "pipeline.md").read_text()
    assert stages.stages_markdown() in docs
