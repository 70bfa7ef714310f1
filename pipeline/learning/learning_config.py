"""Configs for the learning core, as plain dataclasses that round-trip through JSON."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Optional

from pipeline.learning.methods import METHODS  # noqa: E402  (the method table is the one list)
CLASSIFIER_VARIANTS = ("action_only", "state_conditioned", "state_prior_removed")
CLASSIFIER_ACTION_FRAMES = ("absolute", "chunk_relative", "yaw_aligned", "motion_only")
KSTAR_BY_FEASIBILITY = ("", "drop_infeasible", "feasible_at_every_k")
CLASSIFIER_CALIBRATIONS = ("", "platt")


@dataclass
class ChunkConfig:
    """How trajectories are cut into (obs, action-chunk) samples, as in Diffusion Policy."""
    horizon: int = 16  # H: length of the predicted action chunk
    n_obs_steps: int = 2  # states given to the policy
    n_action_steps: int = 8  # actions executed per chunk
    # Rotation of the default action/state columns. "rot6d": position, the 6D rotation (first two
    # columns of R) and gripper -- continuous. "rotvec": the schema's q_t (Q_COLUMNS); its
    # axis-angle flips sign near |r| = pi, which is where a downward-pointing Panda TCP sits.
    rotation: str = "rot6d"
    # None: the q columns for `rotation` plus every obj_<name>_<x|y|z> column, sorted.
    state_columns: Optional[list[str]] = None
    action_columns: Optional[list[str]] = None  # None: the q columns for `rotation` (a_t = q_{t+1})
    # "lowdim": state columns as above; "keypoints": end-effector points + object points (pointpolicy).
    state_kind: str = "lowdim"
    # Bench v5: the low-dim state also carries the measured finger width (`gripper_width`, right after the binary
    # `gripper`; learning.data.resolve_state_columns). False: v4's state.
    measured_width: bool = False

    def validate(self) -> None:
        if self.horizon < 1 or self.n_obs_steps < 1 or self.n_action_steps < 1:
            raise ValueError("horizon, n_obs_steps and n_action_steps must be >= 1")
        if self.n_obs_steps - 1 + self.n_action_steps > self.horizon:
            raise ValueError("n_obs_steps - 1 + n_action_steps must be <= horizon")
        if self.rotation not in ("rot6d", "rotvec"):
            raise ValueError(f"unknown rotation {self.rotation!r}; expected 'rot6d' or 'rotvec'")
        if self.state_kind not in ("lowdim", "keypoints", "image"):
            raise ValueError(f"unknown state_kind {self.state_kind!r}")


@dataclass
class DiffusionConfig:
    num_train_timesteps: int = 100  # K
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "epsilon"
    clip_sample: bool = True
    num_inference_steps: int = 10  # DDIM steps
    # "trailing" (diffusers) starts DDIM at t = K-1, the high-noise end where infeasible human chunks train;
    # "leading" (the old default) started at t = 90 of 100 and never visited 91-99.
    timestep_spacing: str = "trailing"


@dataclass
class UNetConfig:
    down_dims: list[int] = field(default_factory=lambda: [64, 128, 256])
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 128


@dataclass
class EncoderConfig:
    """Observation encoder. `name` picks a registered encoder (see encoders.register_encoder)."""
    name: str = "lowdim_identity"  # "lowdim_identity", "lowdim_mlp", or a registered image encoder
    hidden_dims: list[int] = field(default_factory=lambda: [256])
    output_dim: int = 64  # only for encoders that choose their width (mlp, image)
    kwargs: dict[str, Any] = field(default_factory=dict)


@dataclass
class OptimConfig:
    lr: float = 1e-4
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.95, 0.999)
    warmup_steps: int = 500
    grad_clip_norm: float = 1.0
    ema_power: float = 0.75  # Diffusion Policy's EMA warm-up schedule
    ema_max_decay: float = 0.9999


@dataclass
class TrainConfig:
    method: str = "robot_only"
    num_steps: int = 20000
    batch_size: int = 256
    seed: int = 0
    log_every: int = 50
    checkpoint_every: int = 0  # 0: only at the end (when a checkpoint path is given)
    progress: bool = True
    num_threads: Optional[int] = None  # torch threads; None leaves torch's setting alone
    # "fp32", or "bf16": CPU autocast of the denoiser forward (weights, optimizer, EMA stay fp32).
    precision: str = "fp32"
    demodiffusion_human_fraction: float = 0.6  # share of reverse steps run by the human-data policy
    # xdiffusion batches: "valid_pairs" draws (chunk, k) uniformly from the pairs with k >= k*
    # (every draw counts); "masked" draws chunks and k uniformly and masks k < k* (the same
    # objective in expectation, with the masked share of each batch spent on nothing).
    kstar_sampling: str = "valid_pairs"
    # xdiffusion ablations that take the method apart with the feasibility replay's verdicts (filtered's data):
    # "" (the method), "drop_infeasible" (infeasible demos' chunks never train: k* = K), "feasible_at_every_k"
    # (feasible demos' chunks train at every k: k* = 0). Dev diagnostics, not a reported method.
    kstar_by_feasibility: str = ""
    # Share of each batch drawn from robot chunks, for every method that trains on both embodiments (naive,
    # filtered, xdiffusion, pointpolicy, motiontracks), so the robot data weighs the same for all of them.
    # None: draw uniformly from the pooled chunks (the robot share is then whatever the data mix is).
    robot_fraction: Optional[float] = 0.5
    chunk: ChunkConfig = field(default_factory=ChunkConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    unet: UNetConfig = field(default_factory=UNetConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)

    def validate(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; expected one of {METHODS}")
        if self.precision not in ("fp32", "bf16"):
            raise ValueError(f"unknown precision {self.precision!r}")
        if self.kstar_sampling not in ("valid_pairs", "masked"):
            raise ValueError(f"unknown kstar_sampling {self.kstar_sampling!r}; expected 'valid_pairs' or 'masked'")
        if self.kstar_by_feasibility not in KSTAR_BY_FEASIBILITY:
            raise ValueError(f"unknown kstar_by_feasibility {self.kstar_by_feasibility!r}; "
                             f"expected {KSTAR_BY_FEASIBILITY}")
        if self.robot_fraction is not None and not 0.0 < self.robot_fraction < 1.0:
            raise ValueError("robot_fraction must be in (0, 1) or None")
        if not 0.0 <= self.demodiffusion_human_fraction <= 1.0:
            raise ValueError("demodiffusion_human_fraction must be in [0, 1]")
        self.chunk.validate()


@dataclass
class ClassifierConfig:
    # Default chosen by the synthetic state-prior experiment in docs/learning.md.
    variant: str = "action_only"
    # For state_prior_removed: "pure_noise" (own logit at k=K-1 on pure noise) or "state_only".
    prior_reference: str = "pure_noise"
    hidden_dims: list[int] = field(default_factory=lambda: [256, 256, 256])
    state_steps: int = 1  # the classifier sees s_t only (the paper's c(k, A^k, s_t)), not the whole history
    # How the classifier reads the noised chunk's TCP positions. "absolute": as the policy does. "chunk_relative":
    # relative to the chunk's first action (orientation and gripper unchanged), so where in the workspace a chunk
    # lies cannot tell the embodiments apart -- only how it moves and how the hand or gripper is held. Robot demos
    # from a narrow start region against human demos from a wide one otherwise give "human" away by position.
    # "yaw_aligned": also turned about the vertical so the first action's tool x axis points along +x: the chunk's
    # heading (which follows the object's yaw) is gone too, its tilt from vertical and its motion stay.
    # "motion_only": positions as yaw_aligned, and every action's orientation taken relative to the first action's
    # (its tool axes read in the first action's tool frame): how the tool is held, tilt included, is gone; only how
    # the chunk moves and turns stays.
    action_frame: str = "absolute"
    # > 1: the classifier reads the (framed) noised chunk through a centred moving average of this many steps
    # along the horizon, so frame-to-frame jitter of the retargeted hand (8x the robot's in rotation,
    # docs/learning.md) cannot tell the embodiments apart; 0 or 1: as is.
    smooth_window: int = 0
    k_embed_dim: int = 32
    num_steps: int = 3000
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    val_fraction: float = 0.2  # share of demos (per embodiment) held out
    seed: int = 0
    progress: bool = True
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    # Cross-fitting (docs/learning.md, "Cross-fitted, calibrated k*"). 0 or 1: one classifier, whole demos held out
    # by `val_fraction` (the paper's form). >= 2: F = min(cross_fit_folds, robot demos) classifiers (F =
    # cross_fit_folds with a single robot demo); every demo is held out by exactly one fold (an embodiment with
    # fewer demos than F is cut into F time blocks instead), so every robot demo trains some fold and each held-out
    # chunk is scored only by the fold that did not see it. A human chunk's p(robot | k) for k* is the folds' mean.
    cross_fit_folds: int = 0
    # "" (off) or "platt": a per-k Platt fit on the held-out chunks' logits (robot and human weighed equally), then
    # a per-k offset so that `calibration_robot_coverage` of the held-out robot chunks pass p >= 0.5 (k* = 0).
    calibrate: str = ""
    calibration_robot_coverage: float = 0.98
    # Train every fold on its robot chunks' symmetric copies too, under the task's registered symmetry
    # (pipeline.learning.symmetry.TASK_SYMMETRIES); a task without one trains without copies (the result says so).
    symmetric_copies: bool = False

    def validate(self) -> None:
        if self.variant not in CLASSIFIER_VARIANTS:
            raise ValueError(f"unknown classifier variant {self.variant!r}; expected {CLASSIFIER_VARIANTS}")
        if self.prior_reference not in ("pure_noise", "state_only"):
            raise ValueError(f"unknown prior_reference {self.prior_reference!r}")
        if self.smooth_window < 0:
            raise ValueError(f"classifier smooth_window must be >= 0, got {self.smooth_window}")
        if self.action_frame not in CLASSIFIER_ACTION_FRAMES:
            raise ValueError(f"unknown classifier action_frame {self.action_frame!r}; "
                             f"expected {CLASSIFIER_ACTION_FRAMES}")
        if self.cross_fit_folds < 0:
            raise ValueError(f"classifier cross_fit_folds must be >= 0, got {self.cross_fit_folds}")
        if self.calibrate not in CLASSIFIER_CALIBRATIONS:
            raise ValueError(f"unknown classifier calibrate {self.calibrate!r}; expected {CLASSIFIER_CALIBRATIONS}")
        if not 0.5 <= self.calibration_robot_coverage <= 1.0:
            raise ValueError("classifier calibration_robot_coverage must be in [0.5, 1]")


@dataclass
class KStarConfig:
    num_draws: int = 4  # independent noise draws averaged per (chunk, k)
    threshold: float = 0.5
    rule: str = "paper"  # "paper": min{k: p >= thr}; "monotone": first k after which p stays >= thr - eps
    monotone_eps: float = 0.05
    ema_alpha: float = 0.0  # 0: no smoothing; else p_s[k] = a*p_s[k-1] + (1-a)*p[k]
    chunks_per_batch: int = 32  # chunks evaluated together (x K x draws rows per forward)
    seed: int = 0

    def validate(self) -> None:
        if self.rule not in ("paper", "monotone"):
            raise ValueError(f"unknown k* rule {self.rule!r}")
        if self.num_draws < 1 or self.chunks_per_batch < 1:
            raise ValueError("num_draws and chunks_per_batch must be >= 1")
        if not 0.0 <= self.ema_alpha < 1.0:
            raise ValueError("ema_alpha must be in [0, 1)")


def to_dict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def to_json(cfg: Any) -> str:
    return json.dumps(to_dict(cfg), sort_keys=True)


def _build(cls: type, data: dict[str, Any]) -> Any:
    kwargs = {}
    hints = {f.name: f for f in dataclasses.fields(cls)}
    for name, value in data.items():
        if name not in hints:
            raise ValueError(f"{cls.__name__} has no field {name!r}")
        default = hints[name].default_factory() if hints[name].default_factory is not dataclasses.MISSING \
            else hints[name].default
        if dataclasses.is_dataclass(default) and isinstance(value, dict):
            value = _build(type(default), value)
        elif isinstance(default, tuple) and isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


def from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Inverse of to_dict for the config dataclasses above (nested configs included)."""
    return _build(cls, data)


def from_json(cls: type, text: str) -> Any:
    return from_dict(cls, json.loads(text))
