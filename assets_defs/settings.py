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
