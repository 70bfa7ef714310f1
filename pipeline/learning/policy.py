"""The denoiser network and the inference wrapper that turns observation histories into actions."""

from __future__ import annotations

import json
import warnings
from typing import Optional, Union

import numpy as np
import torch
from torch import nn
from upath import UPath

from pipeline.errors import DataError
from pipeline.io.store import atomic_write
from pipeline.learning.artifact import load_artifact, module_state, save_artifact, subtree
from pipeline.learning.learning_config import TrainConfig, from_dict, to_dict
from pipeline.learning.encoders import build_encoder
from pipeline.learning.noise import make_inference_scheduler
from pipeline.learning.normalizer import ChunkNormalizer

from pipeline.learning.unet import SMALL_BATCH_GEMM, ConditionalUnet1D


class DenoiserNet(nn.Module):
    """eps_theta(A^k, k, s): observation encoder + FiLM U-Net. Works on normalized tensors."""

    def __init__(self, obs_shape: tuple[int, ...], action_dim: int, cfg: TrainConfig) -> None:
        super().__init__()
        levels = len(cfg.unet.down_dims)
        if cfg.chunk.horizon % (2 ** (levels - 1)) != 0:
            raise ValueError(f"horizon {cfg.chunk.horizon} must be divisible by 2**{levels - 1} "
                             f"for down_dims {cfg.unet.down_dims}")
        self.encoder = build_encoder(tuple(obs_shape), cfg.chunk.n_obs_steps, cfg.encoder)
        self.unet = ConditionalUnet1D(action_dim, self.encoder.output_dim, list(cfg.unet.down_dims),
                                      cfg.unet.kernel_size, cfg.unet.n_groups, cfg.unet.diffusion_step_embed_dim)

    def forward(self, noisy: torch.Tensor, k: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        return self.unet(noisy, k, self.encoder(obs))


ObsLike = Union[np.ndarray, torch.Tensor]


class DiffusionPolicy:
    """Action chunks from observation histories by DDIM sampling (EMA weights, unnormalized output).

    `nets` maps stage names to denoisers. One net ("policy") for most methods; DemoDiffusion has
    "human" and "robot": the human-data net runs the first `human_fraction` of the reverse steps.
    """

    def __init__(self, nets: dict[str, DenoiserNet], normalizer: ChunkNormalizer, cfg: TrainConfig,
                 obs_shape: tuple[int, ...], *, state_columns: Optional[list[str]] = None,
                 action_columns: Optional[list[str]] = None) -> None:
        self.nets = {name: net.eval().requires_grad_(False) for name, net in nets.items()}
        self.normalizer, self.cfg, self.obs_shape = normalizer, cfg, tuple(obs_shape)
        self.state_columns, self.action_columns = list(state_columns or []), list(action_columns or [])
        self.scheduler = make_inference_scheduler(cfg.diffusion)
        self._action_dim = int(normalizer.action.scale.numel())
        self._coefficients = None
        self.trace = True  # TorchScript-trace + freeze each U-Net per batch size on first use (small batches)
        self._traced: dict[tuple[str, int], torch.jit.ScriptModule] = {}

    @property
    def n_obs_steps(self) -> int:
        return self.cfg.chunk.n_obs_steps

    def set_inference_steps(self, steps: int) -> None:
        self.scheduler.set_timesteps(int(steps))
        self._coefficients = None

    def _ddim_coefficients(self) -> list[tuple[int, float, float, float, float]]:
        """(t, sqrt(abar_t), sqrt(1-abar_t), sqrt(abar_prev), sqrt(1-abar_prev)) per DDIM step (eta = 0).

        Taken from the DDIMScheduler's own timesteps and alphas_cumprod, so `_ddim_update` equals
        DDIMScheduler.step (tested) without its per-call tensor overhead.
        """
        if getattr(self, "_coefficients", None) is None:
            sched = self.scheduler
            ratio = sched.config.num_train_timesteps // sched.num_inference_steps
            out = []
            for t in sched.timesteps.tolist():
                a_t = float(sched.alphas_cumprod[t])
                prev = t - ratio
                a_prev = float(sched.alphas_cumprod[prev]) if prev >= 0 else float(sched.final_alpha_cumprod)
                out.append((int(t), a_t ** 0.5, (1 - a_t) ** 0.5, a_prev ** 0.5, (1 - a_prev) ** 0.5))
            self._coefficients = out
        return self._coefficients

    def _ddim_update(self, eps: torch.Tensor, x: torch.Tensor, coef: tuple) -> torch.Tensor:
        _, s_t, s1_t, s_prev, s1_prev = coef
        x0 = (x - s1_t * eps) / s_t
        if self.scheduler.config.clip_sample:
            x0 = x0.clamp(-self.scheduler.config.clip_sample_range, self.scheduler.config.clip_sample_range)
        return s_prev * x0 + s1_prev * eps

    def _stage_for_step(self, index: int, total: int) -> str:
        """Which net runs reverse step `index` of `total` (DemoDiffusion: human first, then robot)."""
        if "policy" in self.nets:
            return "policy"
        n_human = int(round(self.cfg.demodiffusion_human_fraction * total))
        return "human" if index < n_human else "robot"

    def _prepare_obs(self, obs: ObsLike) -> torch.Tensor:
        x = torch.as_tensor(np.asarray(obs) if not isinstance(obs, torch.Tensor) else obs, dtype=torch.float32)
        obs_rank = 1 + len(self.obs_shape)
        if x.dim() == obs_rank:  # (T, *obs_shape): one history
            x = x.unsqueeze(0)
        if x.dim() != obs_rank + 1:
            raise DataError(f"observation history has shape {tuple(x.shape)}; expected (T, *{self.obs_shape}) "
                            "or (B, T, ...)", field="obs")
        n = self.n_obs_steps
        if x.shape[1] < n:  # episode start: repeat the first state, as training padding does
            x = torch.cat([x[:, :1].expand(-1, n - x.shape[1], *x.shape[2:]), x], dim=1)
        return self.normalizer.normalize_obs(x[:, -n:])

    @torch.inference_mode()
    def predict_chunk(self, obs: ObsLike, *, seed: Optional[int] = None,
                      generator: Optional[torch.Generator] = None, use_scheduler_step: bool = False) -> np.ndarray:
        """Full predicted chunk (B, H, action_dim), or (H, action_dim) for a single history.

        obs: (T, obs_dim) or (B, T, obs_dim) most recent states (raw units); the last n_obs_steps
        are used, and shorter histories are front-padded with their first state.
        seed / generator: the initial noise (seed 0 when neither is given, so calls are repeatable).
        use_scheduler_step: run diffusers' DDIMScheduler.step instead of the equal, faster update.
        """
        single = (obs.dim() if isinstance(obs, torch.Tensor) else np.asarray(obs).ndim) == 1 + len(self.obs_shape)
        obs_n = self._prepare_obs(obs)
        if generator is None:
            generator = torch.Generator().manual_seed(0 if seed is None else int(seed))
        batch = obs_n.shape[0]
        x = torch.randn((batch, self.cfg.chunk.horizon, self._action_dim), generator=generator)
        features = {name: net.encoder(obs_n) for name, net in self.nets.items()}
        coefficients = self._ddim_coefficients()
        fast = self.scheduler.config.prediction_type == "epsilon" and not use_scheduler_step
        for i, coef in enumerate(coefficients):
            name = self._stage_for_step(i, len(coefficients))
            t = torch.full((batch,), coef[0], dtype=torch.long)
            eps = self._unet(name, batch, x, t, features[name])
            x = self._ddim_update(eps, x, coef) if fast else self.scheduler.step(eps, coef[0], x).prev_sample
        actions = self.normalizer.action.unnormalize(x).numpy()
        return actions[0] if single else actions

    def _unet(self, name: str, batch: int, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """The U-Net call; traced and frozen per (net, batch) for small batches, where Python
        overhead dominates (about 30% of a batch-1 chunk, see docs/learning.md)."""
        net = self.nets[name].unet
        if not self.trace or batch > SMALL_BATCH_GEMM:
            return net(x, t, cond)
        key = (name, batch)
        if key not in self._traced:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                warnings.simplefilter("ignore", DeprecationWarning)  # torch.compile: 90 s compile here, slower
                self._traced[key] = torch.jit.freeze(torch.jit.trace(net, (x, t, cond), check_trace=False).eval())
        return self._traced[key](x, t, cond)

    def predict_action(self, obs: ObsLike, **kwargs) -> np.ndarray:
        """The n_action_steps actions to execute now: chunk[n_obs_steps-1 : n_obs_steps-1+n_action_steps]."""
        chunk = self.predict_chunk(obs, **kwargs)
        start = self.n_obs_steps - 1
        return chunk[..., start:start + self.cfg.chunk.n_action_steps, :]

    # --- the model artifact (pipeline.learning.artifact) ---------------------------------------------------

    def save(self, folder, *, metrics: Optional[dict] = None, extra: Optional[dict] = None):
        """<folder>/config.json + model.pt (nets and normalizer in one state dict)."""
        config = {"format": POLICY_FORMAT, "train": to_dict(self.cfg), "obs_shape": list(self.obs_shape),
                  "action_dim": self._action_dim, "stages": list(self.nets), "state_columns": self.state_columns,
                  "action_columns": self.action_columns,
                  "metrics": dict(metrics if metrics is not None else getattr(self, "metrics", {})),
                  **(extra if extra is not None else getattr(self, "artifact_extra", {}))}
        tensors = {"nets": {name: net.state_dict() for name, net in self.nets.items()},
                   "normalizer": self.normalizer.state_dict()}
        return save_artifact(folder, config, tensors)

    @classmethod
    def load(cls, folder) -> "DiffusionPolicy":
        config, tensors = load_artifact(folder, POLICY_FORMAT)
        if not config.get("trained", True):
            raise DataError(f"this policy was not trained: {config.get('reason')}", path=str(folder), field="trained")
        cfg = from_dict(TrainConfig, config["train"])
        obs_shape = tuple(int(v) for v in config["obs_shape"])
        nets = {}
        for name in config["stages"]:
            net = DenoiserNet(obs_shape, int(config["action_dim"]), cfg)
            net.load_state_dict(module_state(tensors, f"nets.{name}"))
            nets[name] = net
        policy = cls(nets, ChunkNormalizer.from_state_dict(subtree(tensors, "normalizer")), cfg, obs_shape,
                     state_columns=config["state_columns"], action_columns=config["action_columns"])
        policy.artifact_config = config
        policy.artifact_extra = {k: config[k] for k in (STORED_IMAGE_SIZE_KEY, EXECUTION_KEY)
                                 if k in config}  # kept on a re-save
        return policy


POLICY_FORMAT = "xdiff-policy-2"

STORED_IMAGE_SIZE_KEY = "stored_image_size"  # an image policy's artifact: the side its training images were stored at


def record_image_sizes(policy, stored_image_size: int) -> None:
    """Note in an image-state policy's artifact (saved with it) the side its training images were stored at, so a
    server or viewer draws what it trained on (`rollout_config_for`)."""
    policy.artifact_extra = {**getattr(policy, "artifact_extra", {}), STORED_IMAGE_SIZE_KEY: int(stored_image_size)}


EXECUTION_KEY = "execution"  # a policy's artifact: the executor options it is rolled out with (bench v5's hysteresis)


def record_execution(policy, options: dict) -> None:
    """Note in a policy's artifact (saved with it) the rollout executor options it was trained to be run with (bench
    v5: the gripper hysteresis thresholds), so the bench, the policy server and the viewer execute its actions alike
    (`rollout.rollout_config_for`). Nothing is recorded for no options (v4 artifacts stay as they were)."""
    if options:
        policy.artifact_extra = {**getattr(policy, "artifact_extra", {}), EXECUTION_KEY: dict(options)}


class UntrainedPolicy:
    """What a policy asset stores when its method cannot train on the task's data (e.g. the image method on
    keypoint-only demos): a config.json saying why, no weights. `policy_trained` tells them apart."""

    def __init__(self, method: str, reason: str) -> None:
        self.method, self.reason = method, reason

    def save(self, folder):
        text = json.dumps({"format": POLICY_FORMAT, "trained": False, "method": self.method, "reason": self.reason})
        atomic_write(UPath(folder) / "config.json", lambda fh: fh.write(text.encode()))
        return folder


def policy_trained(folder) -> tuple[bool, str]:
    """(trained, reason) from a policy artifact's config.json."""
    path = UPath(folder) / "config.json"
    if not path.exists():
        return False, "not materialized"
    config = json.loads(path.read_text())
    return bool(config.get("trained", True)), str(config.get("reason", ""))
