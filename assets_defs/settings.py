"""Training sizes, as a resource so the main job, tests and the UI launchpad can choose them."""

import dagster as dg

from assets_defs.executors import CPU_COUNT


class TrainingSettings(dg.ConfigurableResource):
    # Defaults = the paper bench's validated CPU budget (docs/evaluation.md "Budget": 1500 policy steps
    # left a robot-only push_plate policy at 0/5 on its own training distribution, 6000 steps at 5/6).
    classifier_steps: int = 3000
    policy_steps: int = 6000
    batch_size: int = 64
    kstar_draws: int = 4
    seed: int = 0
    torch_threads: int = CPU_COUNT
    policy_lr: float = 1e-3  # AdamW peak learning rate of the policies (after the linear warm-up)
    policy_warmup_steps: int = 200
    unet_down_dims: list[int] = [32, 64, 128]  # policy denoiser width
    kstar_sampling: str = "valid_pairs"  # policy_xdiffusion batches: "valid_pairs" or "masked" (docs/learning.md)
    # policy_motiontracks (image state): its own budget; images are resized to image_size
    # (the rollout observer's masked-image size, pipeline.eval BenchConfig.image_size) and every camera stacked.
    image_policy_steps: int = 6000
    image_batch_size: int = 64
    image_size: int = 48
    image_encoder_widths: list[int] = [16, 32, 64]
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
