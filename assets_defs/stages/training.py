"""Fan-in assets over every demo: training_chunks, embodiment_classifier, kstar_annotations, policy_<method>."""

MISSING: dict[str, str] = {}
ASSETS: list = []
