"""The main job's per-demo plan: a partition Dagster calls stale only because its input cursor lags (the event-log
state concurrent runs left in CI) is in sync when its input kept the data version it recorded; a real new input
version is still rerun. Built on an ephemeral instance with a two-asset graph."""

import hashlib
import weakref

import dagster as dg
import pytest
from dagster._core.definitions.data_version import (CODE_VERSION_TAG, DATA_VERSION_TAG, StaleStatus,
                                                    get_input_data_version_tag, get_input_event_pointer_tag)
from dagster._core.definitions.definitions_load_context import DefinitionsLoadContext
from dagster._core.storage.defs_state.base import _current_storage

from assets_defs.run import inputs_unchanged, live_state_storage, stale_resolver, unsynced_plan

DEMOS = dg.StaticPartitionsDefinition(["demo-a", "demo-b"])
VERSIONS = {"demo-a": "raw-a-1", "demo-b": "raw-b-1"}


@dg.asset(partitions_def=DEMOS, code_version="1")
def trajectory(context: dg.AssetExecutionContext):
    return dg.Output(1, data_version=dg.DataVersion(VERSIONS[context.partition_key]))


@dg.asset(partitions_def=DEMOS, code_version="1")
def verdict(trajectory):
    return trajectory


GRAPH = dg.Definitions(assets=[trajectory, verdict]).resolve_asset_graph()
KEYS = [dg.AssetKey("trajectory"), dg.AssetKey("verdict")]


def _materialize(instance, assets, partition):
    with live_state_storage(instance):
        _materialize_plain(instance, assets, partition)


def _materialize_plain(instance, assets, partition):
    assert dg.materialize(assets, instance=instance, partition_key=partition,
                          resources={"io_manager": dg.mem_io_manager}).success


def _verdict_with_lagging_cursor(instance, partition: str, cursor: int, input_version: str) -> None:
    """A verdict record whose input pointer lags its input's own record, as the CI race left it."""
    instance.report_runless_asset_event(dg.AssetMaterialization(
        "verdict", partition=partition, tags={
            CODE_VERSION_TAG: "1", DATA_VERSION_TAG: "verdict-version",
            get_input_data_version_tag(dg.AssetKey("trajectory")): hashlib.sha256(input_version.encode()).hexdigest(),
            get_input_event_pointer_tag(dg.AssetKey("trajectory")): str(cursor)}))


def test_a_lagging_input_cursor_with_an_unchanged_input_version_is_in_sync():
    with dg.instance_for_test() as instance:
        _materialize(instance, [trajectory], "demo-b")
        other = instance.fetch_materializations(dg.AssetKey("trajectory"), limit=1).records[0].storage_id
        _materialize(instance, [trajectory], "demo-a")
        _verdict_with_lagging_cursor(instance, "demo-a", other, VERSIONS["demo-a"])
        _materialize(instance, [trajectory, verdict], "demo-b")

        resolver = stale_resolver(instance, GRAPH)
        verdict_key = dg.AssetKey("verdict")
        # Dagster's resolver calls demo-a's verdict stale (the cursor predates demo-a's trajectory record) ...
        assert resolver.get_status(verdict_key, "demo-a") == StaleStatus.STALE
        assert [c.reason for c in resolver.get_stale_causes(verdict_key, "demo-a")] == \
            ["has a new dependency data version"]
        # ... but its input is the version it was made from: nothing to rerun.
        assert inputs_unchanged(instance, resolver, verdict_key, "demo-a")
        assert unsynced_plan(instance, GRAPH, KEYS, ["demo-a", "demo-b"]) == {}

        # A real new input version is rerun, with the lagging cursor or without.
        VERSIONS["demo-a"] = "raw-a-2"
        try:
            _materialize(instance, [trajectory], "demo-a")
            resolver = stale_resolver(instance, GRAPH)
            assert not inputs_unchanged(instance, resolver, verdict_key, "demo-a")
            assert unsynced_plan(instance, GRAPH, KEYS, ["demo-a", "demo-b"]) == {"demo-a": [verdict_key]}
        finally:
            VERSIONS["demo-a"] = "raw-a-1"


def test_missing_partitions_are_planned():
    with dg.instance_for_test() as instance:
        _materialize(instance, [trajectory, verdict], "demo-b")
        assert unsynced_plan(instance, GRAPH, KEYS, ["demo-a", "demo-b"]) == {"demo-a": KEYS}


class _Gone:
    """Stands for a collected instance: its only reference dies at once (CPython frees it on the last del)."""


def _gone_instance_storage():
    """A definitions-state storage whose instance is gone, as Dagster leaves one in its context variable after the
    instance is collected. Made deterministic: waiting for the collector made this test itself flaky (an instance
    can outlive `gc.collect()` while the suite holds a reference elsewhere)."""
    with dg.instance_for_test() as instance:
        storage = instance.defs_state_storage
    gone = _Gone()
    storage._instance_weakref = weakref.ref(gone)
    del gone
    return storage


def test_a_run_after_an_instance_was_collected_does_not_fail(monkeypatch):
    """Dagster leaves the definitions-state storage of the last instance entered in a context variable; once that
    instance is collected, loading definitions fails. live_state_storage (every main-job run) points it at the
    run's own instance: the flaky failure of this file under load, replayed deterministically. (A definitions-load
    context that an earlier test left set class-wide skips the storage look-up; it is cleared here so both halves
    see the state the failure needs.)"""
    monkeypatch.setattr(DefinitionsLoadContext, "_instance", None)
    with dg.instance_for_test() as instance:
        _current_storage.set(_gone_instance_storage())
        with pytest.raises(dg.DagsterInvariantViolationError, match="undefined DagsterInstance weakref"):
            _materialize_plain(instance, [trajectory], "demo-a")
        _current_storage.set(_gone_instance_storage())
        _materialize(instance, [trajectory], "demo-a")
