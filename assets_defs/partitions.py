"""Partition sets: one partition per raw folder (calibration session, human demo, robot demo), and one per task
for the fan-in (tasks are read from the demos' meta.json by the sensor and the main job)."""

import dagster as dg

calibration_sessions = dg.DynamicPartitionsDefinition(name="calibration_sessions")
human_demos = dg.DynamicPartitionsDefinition(name="human_demos")
robot_demos = dg.DynamicPartitionsDefinition(name="robot_demos")
tasks = dg.DynamicPartitionsDefinition(name="tasks")
