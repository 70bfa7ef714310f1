"""How a closed-loop episode is observed and executed (`RolloutConfig`), and the executor options a policy
artifact records (`rollout_config_for` reads them back)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from pipeline.errors import DataError
from pipeline.learning.policy import EXECUTION_KEY, STORED_IMAGE_SIZE_KEY

# Bench v5's gripper command (docs/evaluation.md, "Gripper command"): close above 0.6, open at 0.4 or below.
V5_GRIPPER_HYSTERESIS = {"gripper_close_above": 0.6, "gripper_open_below": 0.4}
# The executor options a policy artifact may record (policy.record_execution; rollout_config_for reads them back).
EXECUTION_OPTIONS = ("gripper_close_above", "gripper_open_below")


# Bump when what an image-state policy is shown or how its actions are executed changes (bench result keys of the
# image-state method include it). 2: masked images drawn at the stored size, then resized, as in training.
IMAGE_ROLLOUT_REVISION = 2


@dataclass
class RolloutConfig:
    timeout_factor: float = 1.4  # rollout length = factor x task.episode_seconds
    collision_depth_m: float = 0.002
    joint_limit_fraction: float = 0.05
    lift_m: float = 0.03
    image_size: int = 48  # masked-image side (pixels), as in the training table
    # The side the per-demo perception stage stores masked images at (PerceptionConfig.stored_image_size, whose
    # default this is): the observer draws at this size and resizes to image_size, as the training fan-in does.
    stored_image_size: int = 96
    # Renderers made by `observer.make_renderer` (batched rollouts): image scale against the cameras' own 640x480,
    # and MSAA samples (None: the model's, pipeline.sim.scene.RENDER_SAMPLES, as the demo videos were rendered).
    render_scale: float = 1.0
    render_samples: Optional[int] = None
    # The segmenter's chroma restoration (undoes MP4 4:2:0 colour bleed in the demo videos);
    # rendered rollout frames are not compressed. Used by `observer.make_segmenter_for`.
    restore_chroma: bool = True
    # Motion Tracks: the triangulated gripper points of a plan's track actions smoothed over this many actions
    # (order-1 Savitzky-Golay) before the Kabsch fit (points.poses_from_track_plan); 1: each action lifted alone.
    # Chosen on the dev starts (docs/learning.md, "Why it failed, and the two fixes"); other actions ignore it.
    track_smooth_window: int = 5
    # The gripper command from an action's gripper value (`executor.gripper_commands`): an open gripper closes when
    # the value is above gripper_close_above, a closed one opens when it is at or below gripper_open_below, and in
    # between the command keeps its state. Equal thresholds (the default, 0.5 / 0.5) are the stateless `value > 0.5`
    # every v4 result was rolled out with; v5 uses V5_GRIPPER_HYSTERESIS (0.6 / 0.4).
    gripper_close_above: float = 0.5
    gripper_open_below: float = 0.5
    # A grasp that ends with the object at most this far above its start height set it down (released_off_target);
    # higher, it fell (dropped_in_transport). The same 1 cm as the "ends back near its start height" rule.
    set_down_m: float = 0.01

    def __post_init__(self) -> None:
        if not self.gripper_open_below <= self.gripper_close_above:
            raise ValueError(f"gripper_open_below {self.gripper_open_below} must be <= gripper_close_above "
                             f"{self.gripper_close_above}")


def rollout_config_for(policy, state_kind: str, **fields) -> RolloutConfig:
    """A RolloutConfig that shows `policy` its observations as in training: an image policy's masked-image side
    from its obs_shape, and the stored side from its artifact (the default for artifacts saved without one); and
    that executes its actions as the bench did: the executor options its artifact records (`policy.EXECUTION_KEY`,
    bench v5's gripper hysteresis; none recorded: the v4 defaults)."""
    recorded = {**((getattr(policy, "artifact_config", None) or {}).get(EXECUTION_KEY) or {}),
                **((getattr(policy, "artifact_extra", None) or {}).get(EXECUTION_KEY) or {})}
    unknown = sorted(set(recorded) - set(EXECUTION_OPTIONS))
    if unknown:
        raise DataError(f"unknown executor option(s) {unknown} (known: {list(EXECUTION_OPTIONS)})",
                        field=f"{EXECUTION_KEY}.{unknown[0]}")
    for key, value in recorded.items():
        fields.setdefault(key, float(value))
    if state_kind == "image":
        fields.setdefault("image_size", int(policy.obs_shape[-1]))
        stored = (getattr(policy, "artifact_config", None) or {}).get(STORED_IMAGE_SIZE_KEY)
        if stored is not None:
            fields.setdefault("stored_image_size", int(stored))
    return RolloutConfig(**fields)
