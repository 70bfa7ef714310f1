"""Embodiment classifier c(k, A^k, s) -> logit of "robot", its training and per-k accuracy.

Variants (ClassifierConfig.variant):
  action_only          c(k, A^k): never sees the state.
  state_conditioned    c(k, A^k, s): the paper's classifier.
  state_prior_removed  c(k, A^k, s) with the state prior p(robot | s) taken out: the decision
                       logit is z(k, A^k, s) - z_ref(s), where z_ref is the classifier's own logit
                       on pure noise at k = K-1 ("pure_noise") or a jointly trained state-only
                       classifier ("state_only"). Thresholding sigmoid(difference) at 0.5 asks
                       "does the noised chunk look more robot-like than the state alone suggests?".
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm.auto import tqdm

from pipeline.errors import DataError
from pipeline.learning.learning_config import ClassifierConfig, DiffusionConfig, from_dict, to_dict
from pipeline.learning.data import ChunkSet
from pipeline.schema import EE_POS, EE_ROT6D
from pipeline.learning.encoders import build_encoder
from pipeline.learning.noise import make_train_scheduler, noise_chunks
from pipeline.learning.normalizer import ChunkNormalizer
from pipeline.learning.unet import SinusoidalStepEmbedding

PRIOR_DRAWS = 16  # pure-noise draws averaged for the "pure_noise" state-prior reference


def _mlp(dims: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(dims[:-1], dims[1:]):
        layers += [nn.Linear(a, b), nn.SiLU()]
    return nn.Sequential(*layers[:-1])


class EmbodimentClassifier(nn.Module):
    """Logit of "robot" for normalized noised chunks. An MLP over [A^k, emb(k), enc(s)].

    The first layer is split by input block so that state and step terms can be computed once per
    chunk / per k and broadcast (see `grid_logits`), which makes k* annotation cheap.
    """

    def __init__(self, horizon: int, action_dim: int, obs_shape: tuple[int, ...], n_obs_steps: int,
                 cfg: ClassifierConfig, num_train_timesteps: int, position_dims: Sequence[int] = (),
                 rotation_dims: Sequence[int] = ()) -> None:
        super().__init__()
        cfg.validate()
        self.action_frame, self.position_dims = cfg.action_frame, [int(d) for d in position_dims]
        self.rotation_dims = [int(d) for d in rotation_dims]
        if self.action_frame != "absolute" and not self.position_dims:
            raise DataError(f"classifier action_frame {self.action_frame!r} needs the chunk's TCP position columns "
                            f"({', '.join(EE_POS)}) among its action columns", field="classifier.action_frame")
        if self.action_frame in ("yaw_aligned", "motion_only"):
            if len(self.rotation_dims) != 6:
                raise DataError(f"classifier action_frame {self.action_frame!r} needs the chunk's 6D rotation columns "
                                f"({', '.join(EE_ROT6D)}) among its action columns", field="classifier.action_frame")
            # The action normalizer's affine map, to turn the heading in metric space (set by `set_action_limits`).
            self.register_buffer("action_scale", torch.ones(action_dim))
            self.register_buffer("action_offset", torch.zeros(action_dim))
        self.smooth_window = int(cfg.smooth_window)
        self.variant, self.prior_reference, self.K = cfg.variant, cfg.prior_reference, num_train_timesteps
        self.horizon, self.action_dim, self.obs_shape, self.n_obs_steps = (int(horizon), int(action_dim),
                                                                            tuple(obs_shape), int(n_obs_steps))
        hidden = list(cfg.hidden_dims)
        self.k_embed = SinusoidalStepEmbedding(cfg.k_embed_dim)
        self.in_action = nn.Linear(horizon * action_dim, hidden[0])
        self.in_k = nn.Linear(cfg.k_embed_dim, hidden[0], bias=False)
        self.uses_state = cfg.variant != "action_only"
        self.state_steps = min(int(cfg.state_steps), n_obs_steps)
        if self.uses_state:
            self.encoder = build_encoder(tuple(obs_shape), self.state_steps, cfg.encoder)
            self.in_state = nn.Linear(self.encoder.output_dim, hidden[0], bias=False)
        self.trunk = nn.Sequential(nn.SiLU(), _mlp([*hidden, 1]))
        self.prior_net = None
        if cfg.variant == "state_prior_removed" and cfg.prior_reference == "state_only":
            self.prior_encoder = build_encoder(tuple(obs_shape), self.state_steps, cfg.encoder)
            self.prior_net = _mlp([self.prior_encoder.output_dim, *hidden, 1])

    def current_state(self, obs: torch.Tensor) -> torch.Tensor:
        """The last `state_steps` observation steps of (B, n_obs_steps, ...) histories."""
        return obs[:, -self.state_steps:]

    def state_term(self, obs: torch.Tensor) -> torch.Tensor:
        return self.in_state(self.encoder(self.current_state(obs))) if self.uses_state else torch.zeros(())

    def k_term(self, k: torch.Tensor) -> torch.Tensor:
        return self.in_k(self.k_embed(k))

    def set_action_limits(self, scale: torch.Tensor, offset: torch.Tensor) -> None:
        if self.action_frame in ("yaw_aligned", "motion_only"):
            self.action_scale.copy_(scale)
            self.action_offset.copy_(offset)

    def action_features(self, noisy: torch.Tensor) -> torch.Tensor:
        """(..., H, A) noised chunks as the classifier reads them (ClassifierConfig.action_frame, then
        ClassifierConfig.smooth_window)."""
        framed = self._framed(noisy)
        if self.smooth_window <= 1:
            return framed
        # Centred moving average along the horizon, edges repeated: the chunk's motion below the sensor's jitter.
        flat = framed.reshape(-1, *framed.shape[-2:]).transpose(1, 2)  # (N, A, H)
        left = (self.smooth_window - 1) // 2
        padded = torch.nn.functional.pad(flat, (left, self.smooth_window - 1 - left), mode="replicate")
        smooth = torch.nn.functional.avg_pool1d(padded, self.smooth_window, stride=1)
        return smooth.transpose(1, 2).reshape(framed.shape)

    def _framed(self, noisy: torch.Tensor) -> torch.Tensor:
        if self.action_frame == "absolute":
            return noisy
        dims = self.position_dims
        relative = noisy.clone()
        if self.action_frame == "chunk_relative":
            relative[..., dims] = noisy[..., dims] - noisy[..., :1, dims]
            return relative
        metric = (noisy - self.action_offset) / self.action_scale
        x_axis, y_axis = metric[..., self.rotation_dims[:3]], metric[..., self.rotation_dims[3:]]
        heading = torch.atan2(x_axis[..., :1, 1], x_axis[..., :1, 0])  # (..., 1): the first action's tool x axis
        cos, sin = torch.cos(heading), torch.sin(heading)

        def unturn(v: torch.Tensor) -> torch.Tensor:  # rotate (..., H, 3) vectors by -heading about z
            return torch.stack([cos * v[..., 0] + sin * v[..., 1], -sin * v[..., 0] + cos * v[..., 1], v[..., 2]], -1)

        position = metric[..., dims]
        relative[..., dims] = unturn(position - position[..., :1, :]) * self.action_scale[dims]
        if self.action_frame == "yaw_aligned":
            relative[..., self.rotation_dims[:3]] = unturn(x_axis)
            relative[..., self.rotation_dims[3:]] = unturn(y_axis)
            return relative
        # motion_only: every action's tool axes in the first action's tool frame (R_0^T x_i, R_0^T y_i).
        first = _orthonormal_frame(x_axis[..., :1, :], y_axis[..., :1, :])  # (..., 1, 3, 3), columns = axes
        relative[..., self.rotation_dims[:3]] = (x_axis.unsqueeze(-2) @ first).squeeze(-2)
        relative[..., self.rotation_dims[3:]] = (y_axis.unsqueeze(-2) @ first).squeeze(-2)
        return relative

    def forward(self, k: torch.Tensor, noisy: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        h = self.in_action(self.action_features(noisy).flatten(1)) + self.k_term(k)
        if self.uses_state:
            h = h + self.state_term(obs)
        return self.trunk(h).squeeze(-1)

    def state_only_logit(self, obs: torch.Tensor) -> torch.Tensor:
        if self.prior_net is None:
            raise RuntimeError("this classifier has no state-only head")
        return self.prior_net(self.prior_encoder(self.current_state(obs))).squeeze(-1)

    def grid_logits(self, noisy: torch.Tensor, k_values: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Logits for a (chunks, ks, draws) grid without repeating per-chunk/per-k work.

        noisy: (C, nK, D, H, A) noised chunks; k_values: (nK,); obs: (C, n_obs, ...). -> (C, nK, D)
        """
        h = self.in_action(self.action_features(noisy).flatten(3))  # (C, nK, D, hidden)
        h = h + self.k_term(k_values)[None, :, None, :]
        if self.uses_state:
            h = h + self.state_term(obs)[:, None, None, :]
        return self.trunk(h).squeeze(-1)


@dataclass
class ClassifierResult:
    model: EmbodimentClassifier
    normalizer: ChunkNormalizer
    config: ClassifierConfig
    diffusion: DiffusionConfig
    train_demos: list[str]
    val_demos: list[str]
    losses: list[float] = field(default_factory=list)
    val_accuracy: Optional[dict[str, np.ndarray]] = None  # from per_k_accuracy on the held-out demos

    def save(self, folder, *, metrics: Optional[dict] = None, extra: Optional[dict] = None):
        """<folder>/config.json + model.pt (classifier and normalizer in one state dict)."""
        from pipeline.learning.artifact import save_artifact

        m = self.model
        config = {"format": CLASSIFIER_FORMAT, "classifier": to_dict(self.config), "diffusion": to_dict(self.diffusion),
                  "horizon": m.horizon, "action_dim": m.action_dim, "obs_shape": list(m.obs_shape),
                  "n_obs_steps": m.n_obs_steps, "position_dims": list(m.position_dims),
                  "rotation_dims": list(m.rotation_dims),
                  "train_demos": self.train_demos, "val_demos": self.val_demos,
                  "losses": list(self.losses),
                  "val_accuracy": {k: np.asarray(v).tolist() for k, v in (self.val_accuracy or {}).items()},
                  "metrics": dict(metrics if metrics is not None else getattr(self, "metrics", {})), **(extra or {})}
        return save_artifact(folder, config, {"model": m.state_dict(), "normalizer": self.normalizer.state_dict()})

    @classmethod
    def load(cls, folder) -> "ClassifierResult":
        from pipeline.learning.artifact import load_artifact, module_state, subtree

        config, tensors = load_artifact(folder, CLASSIFIER_FORMAT)
        cfg, diffusion = from_dict(ClassifierConfig, config["classifier"]), from_dict(DiffusionConfig, config["diffusion"])
        model = EmbodimentClassifier(config["horizon"], config["action_dim"], tuple(config["obs_shape"]),
                                     config["n_obs_steps"], cfg, diffusion.num_train_timesteps,
                                     config.get("position_dims", ()), config.get("rotation_dims", ()))
        model.load_state_dict(module_state(tensors, "model"))
        model.eval().requires_grad_(False)
        accuracy = {k: np.asarray(v) for k, v in config.get("val_accuracy", {}).items()} or None
        return cls(model, ChunkNormalizer.from_state_dict(subtree(tensors, "normalizer")), cfg, diffusion,
                   config["train_demos"], config["val_demos"], config.get("losses", []), accuracy)


CLASSIFIER_FORMAT = "xdiff-classifier-1"


def _column_indices(action_columns: Sequence[str], wanted: Sequence[str]) -> list[int]:
    columns = list(action_columns)
    return [columns.index(c) for c in wanted] if all(c in columns for c in wanted) else []


def _orthonormal_frame(x_axis: torch.Tensor, y_axis: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Gram-Schmidt of (..., 3) tool x and y axes (noised, so neither unit nor orthogonal) into (..., 3, 3)
    rotations whose columns are the tool's x, y and z axes."""
    e1 = x_axis / x_axis.norm(dim=-1, keepdim=True).clamp_min(eps)
    y = y_axis - (e1 * y_axis).sum(-1, keepdim=True) * e1
    e2 = y / y.norm(dim=-1, keepdim=True).clamp_min(eps)
    return torch.stack([e1, e2, torch.linalg.cross(e1, e2)], dim=-1)


def position_dims(action_columns: Sequence[str]) -> list[int]:
    """Indices of the TCP position columns (x, y, z) among a chunk's action columns; [] if absent."""
    return _column_indices(action_columns, EE_POS)


def rotation_dims(action_columns: Sequence[str]) -> list[int]:
    """Indices of the 6D rotation columns (tool x axis, then y axis) among a chunk's action columns; [] if absent."""
    return _column_indices(action_columns, EE_ROT6D)


def split_demos(chunks: ChunkSet, val_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """Hold out whole demos: round(val_fraction * n) per embodiment, at least one when n >= 2."""
    rng = np.random.default_rng(seed)
    train, val = [], []
    for kind in ("robot", "human"):
        demos = chunks.demos(kind)
        if not demos:
            raise DataError(f"no {kind} demos to train the classifier on", field="embodiment")
        n_val = int(round(val_fraction * len(demos)))
        if val_fraction > 0 and len(demos) >= 2:
            n_val = min(max(n_val, 1), len(demos) - 1)
        order = rng.permutation(len(demos))
        val += [demos[i] for i in order[:n_val]]
        train += [demos[i] for i in order[n_val:]]
    return sorted(train), sorted(val)


def train_classifier(chunks: ChunkSet, cfg: Optional[ClassifierConfig] = None,
                     diffusion: Optional[DiffusionConfig] = None, *, normalizer: Optional[ChunkNormalizer] = None,
                     evaluate: bool = True, eval_draws: int = 2) -> ClassifierResult:
    """Train c(k, A^k, s) with BCE on batches drawn half from robot, half from human chunks.

    normalizer: the action/obs normalizer whose space A^k lives in. Pass the xdiffusion policy's
        (fitted on its training mix); by default it is fitted on all of `chunks`, which is the
        xdiffusion mix, so k* and the policy see the same noise scale.
    evaluate: compute held-out per-k accuracy (ClassifierResult.val_accuracy).
    """
    cfg = cfg or ClassifierConfig()
    diffusion = diffusion or DiffusionConfig()
    cfg.validate()
    train_demos, val_demos = split_demos(chunks, cfg.val_fraction, cfg.seed)
    train = chunks.select_demos(train_demos)
    if normalizer is None:
        normalizer = ChunkNormalizer.fit(chunks.obs, chunks.actions, lowdim_obs=len(chunks.obs_shape) == 1)
    robot, human = train.robot(), train.human()
    r_obs, r_act = normalizer.normalize_obs(robot.obs), normalizer.action.normalize(robot.actions)
    h_obs, h_act = normalizer.normalize_obs(human.obs), normalizer.action.normalize(human.actions)

    torch.manual_seed(cfg.seed)
    generator = torch.Generator().manual_seed(cfg.seed)
    K = diffusion.num_train_timesteps
    model = EmbodimentClassifier(chunks.horizon, chunks.action_dim, chunks.obs_shape, chunks.obs.shape[1], cfg, K,
                                 position_dims(chunks.action_columns), rotation_dims(chunks.action_columns))
    model.set_action_limits(normalizer.action.scale, normalizer.action.offset)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.num_steps, 1))
    scheduler = make_train_scheduler(diffusion)
    half = max(cfg.batch_size // 2, 1)
    labels = torch.cat([torch.ones(half), torch.zeros(half)])
    losses: list[float] = []
    model.train()
    for _ in tqdm(range(cfg.num_steps), disable=not cfg.progress, desc=f"classifier {cfg.variant}"):
        ri = torch.randint(len(robot), (half,), generator=generator)
        hi = torch.randint(len(human), (half,), generator=generator)
        clean = torch.cat([r_act[ri], h_act[hi]])
        obs = torch.cat([r_obs[ri], h_obs[hi]])
        k = torch.randint(K, (2 * half,), generator=generator)
        noisy = noise_chunks(scheduler, clean, k, torch.randn(clean.shape, generator=generator))
        loss = F.binary_cross_entropy_with_logits(model(k, noisy, obs), labels)
        if model.prior_net is not None:
            loss = loss + F.binary_cross_entropy_with_logits(model.state_only_logit(obs), labels)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    model.eval().requires_grad_(False)
    result = ClassifierResult(model, normalizer, cfg, diffusion, train_demos, val_demos, losses)
    if evaluate and val_demos:
        result.val_accuracy = per_k_accuracy(result, chunks.select_demos(val_demos), num_draws=eval_draws,
                                             seed=cfg.seed + 1)
    return result


def grid_logit_blocks(result: ClassifierResult, chunks: ChunkSet, num_draws: int, seed: int, chunks_per_batch: int
                 ) -> Iterator[tuple[slice, torch.Tensor, torch.Tensor]]:
    """Yield (chunk slice, logits (C, K, draws), reference logit z_ref (C,)) block by block.

    z_ref is 0 except for the state_prior_removed variant.
    """
    model, K = result.model, result.diffusion.num_train_timesteps
    scheduler = make_train_scheduler(result.diffusion)
    generator = torch.Generator().manual_seed(seed)
    obs_all = result.normalizer.normalize_obs(chunks.obs)
    act_all = result.normalizer.action.normalize(chunks.actions)
    k_values = torch.arange(K)
    horizon, adim = chunks.horizon, chunks.action_dim
    with torch.inference_mode():
        for start in range(0, len(chunks), chunks_per_batch):
            sl = slice(start, min(start + chunks_per_batch, len(chunks)))
            clean, obs = act_all[sl], obs_all[sl]
            c = clean.shape[0]
            rows = clean[:, None, None].expand(c, K, num_draws, horizon, adim).reshape(-1, horizon, adim)
            ks = k_values[None, :, None].expand(c, K, num_draws).reshape(-1)
            noise = torch.randn(rows.shape, generator=generator)
            noisy = noise_chunks(scheduler, rows, ks, noise).view(c, K, num_draws, horizon, adim)
            logits = model.grid_logits(noisy, k_values, obs)
            z_ref = torch.zeros(c)
            if model.variant == "state_prior_removed":
                if model.prior_reference == "state_only":
                    z_ref = model.state_only_logit(obs)
                else:  # own logit on (almost) pure noise at k = K-1
                    prior_rows = clean[:, None].expand(c, PRIOR_DRAWS, horizon, adim).reshape(-1, horizon, adim)
                    prior_k = torch.full((prior_rows.shape[0],), K - 1, dtype=torch.long)
                    prior_noisy = noise_chunks(scheduler, prior_rows, prior_k,
                                               torch.randn(prior_rows.shape, generator=generator))
                    z_ref = model.grid_logits(prior_noisy.view(c, 1, PRIOR_DRAWS, horizon, adim),
                                              k_values[-1:], obs).mean(dim=(1, 2))
            yield sl, logits, z_ref


def per_k_accuracy(result: ClassifierResult, chunks: ChunkSet, *, num_draws: int = 2, seed: int = 1,
                   chunks_per_batch: int = 32) -> dict[str, np.ndarray]:
    """Held-out accuracy at each k (per draw, threshold 0.5), balanced over embodiments.

    Keys: k, robot, human, balanced (the classifier's own logit) and, for state_prior_removed,
    balanced_prior_removed (the decision logit z - z_ref).
    """
    K = result.diffusion.num_train_timesteps
    is_robot = chunks.is_robot
    correct = {name: torch.zeros(K) for name in ("robot", "human", "robot_adj", "human_adj")}
    for sl, logits, z_ref in grid_logit_blocks(result, chunks, num_draws, seed, chunks_per_batch):
        label = is_robot[sl][:, None, None]
        for suffix, z in (("", logits), ("_adj", logits - z_ref[:, None, None])):
            right = (z >= 0) == label  # (C, K, D)
            correct["robot" + suffix] += (right & label).float().mean(-1).sum(0)
            correct["human" + suffix] += (right & ~label).float().mean(-1).sum(0)
    n_robot, n_human = int(is_robot.sum()), int((~is_robot).sum())
    if n_robot == 0 or n_human == 0:
        raise DataError("per-k accuracy needs held-out chunks of both embodiments", field="embodiment")
    out = {"k": np.arange(K)}
    for suffix in ("", "_adj"):
        robot_acc = (correct["robot" + suffix] / n_robot).numpy()
        human_acc = (correct["human" + suffix] / n_human).numpy()
        if suffix == "":
            out["robot"], out["human"] = robot_acc, human_acc
            out["balanced"] = 0.5 * (robot_acc + human_acc)
        elif result.config.variant == "state_prior_removed":
            out["balanced_prior_removed"] = 0.5 * (robot_acc + human_acc)
    return out
