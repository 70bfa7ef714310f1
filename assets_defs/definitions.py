"""The Definitions that workspace.yaml loads (`dagster dev -w workspace.yaml`)."""

from assets_defs.graph import build_definitions

defs, graph = build_definitions()
