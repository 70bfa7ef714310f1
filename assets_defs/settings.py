"""Training sizes, as a resource so the main job, tests and the UI launchpad can choose them."""

import dagster as dg

from assets_defs.executors import CPU_COUNT


class TrainingSettings(dg.ConfigurableResource):
    classifier_steps: int = 3000
    policy_steps: int = 3000
    batch_size: int = 256
    kstar_draws: int = 4
    seed: int = 0
    torch_threads: int = CPU_COUNT
    unet_down_dims: list[int] = [64, 128, 256]  # policy denoiser width
    classifier_hidden_dims: list[int] = [256, 256, 256]
    min_classifier_accuracy: float = 0.6  # held-out balanced accuracy over the low-noise quarter of k


class EvaluationSettings(dg.ConfigurableResource):
    """Closed-loop bench sizes for the `evaluation` asset (pipeline.eval; not part of the main job)."""

    rollouts: int = 20  # per policy, from the bench's seeded wide-distribution initial states
    videos: int = 1  # rollouts per policy saved as video + frame strip
    timeout_factor: float = 1.4
    bench_seed: int = 7
    torch_threads: int = CPU_COUNT
    methods: list[str] = []  # empty: every policy_<method> in the graph
