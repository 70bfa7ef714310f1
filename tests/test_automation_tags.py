"""What the UI shows before anything runs: each schedule run request says what it does (retrain vs refresh the
manifest, xdiff/does), and the project's dagster.yaml turns off telemetry and the community dialog."""

from __future__ import annotations

import dagster as dg
import yaml

from assets_defs.automation import DOES_TAG, retrain_requests
from assets_defs.raw import KIND_BY_NAME, RawFolder, observation
from assets_defs.run import write_instance_settings


def test_retrain_requests_say_which_task_retrains_and_which_only_refreshes_its_manifest():
    with dg.instance_for_test() as instance:
        instance.add_dynamic_partitions("robot_demos", ["r-0", "r-1"])
        instance.add_dynamic_partitions("tasks", ["push_plate", "pan_on_plate"])
        for demo, task in (("r-0", "push_plate"), ("r-1", "pan_on_plate")):
            instance.report_runless_asset_event(observation(RawFolder(KIND_BY_NAME["robot"], demo, "fp", "h", task)))
        instance.report_runless_asset_event(dg.AssetMaterialization("robot_verdict", partition="r-0"))
        requests = {r.partition_key: r for r in retrain_requests(instance)}
        assert requests["push_plate"].tags[DOES_TAG] == "retrain push_plate (1 new demo output(s))"
        assert requests["pan_on_plate"].tags[DOES_TAG].startswith("refresh manifest pan_on_plate")
        assert requests["pan_on_plate"].asset_selection == [dg.AssetKey("task_demos")]


def test_instance_settings_are_written_once_and_added_to_an_existing_file(tmp_path):
    config = tmp_path / "dagster.yaml"
    write_instance_settings(config)
    assert yaml.safe_load(config.read_text()) == {"telemetry": {"enabled": False}, "nux": {"enabled": False}}
    first = config.read_text()
    write_instance_settings(config)
    assert config.read_text() == first
    config.write_text("telemetry:\n  enabled: true\nrun_monitoring:\n  enabled: true")  # a user's own file
    write_instance_settings(config)
    assert yaml.safe_load(config.read_text()) == {"telemetry": {"enabled": True}, "run_monitoring": {"enabled": True},
                                                  "nux": {"enabled": False}}
    with dg.DagsterInstance.from_config(str(tmp_path)) as instance:  # Dagster reads the settings
        assert instance.nux_enabled is False
