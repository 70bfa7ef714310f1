"""Embodiment classifier c(k, A^k, s) -> logit of "robot", its training and per-k accuracy.

Variants (ClassifierConfig.variant):
  action_only          c(k, A^k): never sees the state.
  state_conditioned    c(k, A^k, s): the paper's classifier.
  state_prior_removed  c(k, A^k, s) with the state prior p(robot | s) taken out: the decision
                       logit is z(k, A^k, s) - z_ref(s), where z_ref is the classifier's own logit
                       on pure noise at k = K-1 ("pure_noise") or a jointly trained state-only
                       classifier ("state_only"). Thresholding sigmoid(difference) at 0.5 asks
                       "does the noised chunk look more robot-like than the state alone suggests?".

Folds (`make_folds`, ClassifierConfig.cross_fit_folds): one classifier per fold, each held-out chunk scored only by
the fold that held it out (`heldout_logits`); a task's only robot (or human) demo is cut into time blocks. The
held-out logits give the per-k accuracy, the calibration (ClassifierConfig.calibrate, pipeline.learning.calibration),
the held-out robot chunks' k* and the reliability curve. docs/learning.md, "Cross-fitted, calibrated k*".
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
from pipeline.learning.artifact import load_artifact, module_state, save_artifact, subtree
from pipeline.learning.learning_config import ClassifierConfig, DiffusionConfig, from_dict, to_dict
from pipeline.learning.calibration import cross_checked_coverage, fit_calibration, kstar_of, reliability
from pipeline.learning.data import ChunkSet, concat_chunks
from pipeline.learning.symmetry import Mirror, symmetric_copy, task_of_demos, task_symmetry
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
    losses: list[float] = field(default_factory=list)  # per step (the folds' mean when cross-fitted)
    val_accuracy: Optional[dict[str, np.ndarray]] = None  # held-out per-k accuracy (every fold on its held-out chunks)
    # Cross-fitting: every fold's classifier (fold 0 is `model`) and what each trained on and held out (Fold.describe).
    fold_models: list[EmbodimentClassifier] = field(default_factory=list)
    folds: list[dict] = field(default_factory=list)
    # ClassifierConfig.calibrate: {"a", "b", "platt_b", "offset"} per k; the decision logit z at k reads a[k] z + b[k].
    calibration: Optional[dict[str, np.ndarray]] = None
    # Each held-out robot chunk's k* (paper rule, calibrated when calibrating), scored by the one fold that did not
    # see it, with that fold's index; the reliability-curve data (calibration.reliability); the calibration's
    # out-of-sample coverage (calibration.cross_checked_coverage, with >= 2 folds).
    heldout_robot_kstar: Optional[np.ndarray] = None
    heldout_robot_fold: Optional[np.ndarray] = None
    reliability: Optional[dict] = None
    calibration_check: Optional[dict] = None
    symmetry: str = ""  # the symmetry whose robot copies trained every fold ("" none)

    @property
    def models(self) -> list[EmbodimentClassifier]:
        """The folds' classifiers (one without cross-fitting)."""
        return self.fold_models or [self.model]

    def heldout_summary(self) -> dict:
        """Held-out robot chunks' k* distribution, overall and per fold, plus the calibration's cross-check."""
        ks = self.heldout_robot_kstar
        if ks is None or len(ks) == 0:
            return {}
        K = self.diffusion.num_train_timesteps
        fold = self.heldout_robot_fold if self.heldout_robot_fold is not None else np.zeros(len(ks), np.int64)
        out = {"folds": len(self.models), "heldout_robot_chunks": int(len(ks)),
               "heldout_robot_kstar0_share": float(np.mean(ks == 0)),
               "heldout_robot_kstar_median": float(np.median(ks)),
               "heldout_robot_kstar_p90": float(np.percentile(ks, 90)),
               "heldout_robot_never_share": float(np.mean(ks >= K)),
               "heldout_robot_kstar0_share_per_fold": [float(np.mean(ks[fold == f] == 0)) if (fold == f).any()
                                                       else None for f in range(len(self.models))],
               "calibrated": self.calibration is not None, "symmetry": self.symmetry}
        if self.calibration_check:
            out["crosschecked_robot_kstar0_share"] = self.calibration_check.get("kstar0_share")
        return out

    def save(self, folder, *, metrics: Optional[dict] = None, extra: Optional[dict] = None):
        """<folder>/config.json + model.pt (every fold's classifier and the normalizer in one state dict)."""
        m = self.model

        def plain(value):
            return None if value is None else np.asarray(value).tolist()

        config = {"format": CLASSIFIER_FORMAT, "classifier": to_dict(self.config), "diffusion": to_dict(self.diffusion),
                  "horizon": m.horizon, "action_dim": m.action_dim, "obs_shape": list(m.obs_shape),
                  "n_obs_steps": m.n_obs_steps, "position_dims": list(m.position_dims),
                  "rotation_dims": list(m.rotation_dims),
                  "train_demos": self.train_demos, "val_demos": self.val_demos,
                  "losses": list(self.losses),
                  "val_accuracy": {k: np.asarray(v).tolist() for k, v in (self.val_accuracy or {}).items()},
                  "n_folds": len(self.models), "folds": self.folds,
                  "calibration": {k: plain(v) for k, v in self.calibration.items()} if self.calibration else None,
                  "heldout_robot_kstar": plain(self.heldout_robot_kstar),
                  "heldout_robot_fold": plain(self.heldout_robot_fold),
                  "reliability": self.reliability, "calibration_check": self.calibration_check,
                  "symmetry": self.symmetry,
                  "metrics": dict(metrics if metrics is not None else getattr(self, "metrics", {})), **(extra or {})}
        tensors = {"model": m.state_dict(), "normalizer": self.normalizer.state_dict()}
        if len(self.models) > 1:
            tensors["fold_models"] = {str(i): f.state_dict() for i, f in enumerate(self.models[1:], start=1)}
        return save_artifact(folder, config, tensors)

    @classmethod
    def load(cls, folder) -> "ClassifierResult":
        config, tensors = load_artifact(folder, CLASSIFIER_FORMAT)
        cfg, diffusion = from_dict(ClassifierConfig, config["classifier"]), from_dict(DiffusionConfig, config["diffusion"])

        def build(prefix: str) -> EmbodimentClassifier:
            model = EmbodimentClassifier(config["horizon"], config["action_dim"], tuple(config["obs_shape"]),
                                         config["n_obs_steps"], cfg, diffusion.num_train_timesteps,
                                         config.get("position_dims", ()), config.get("rotation_dims", ()))
            model.load_state_dict(module_state(tensors, prefix))
            return model.eval().requires_grad_(False)

        model = build("model")
        n_folds = int(config.get("n_folds", 1))
        folds = [model, *(build(f"fold_models.{i}") for i in range(1, n_folds))] if n_folds > 1 else []
        accuracy = {k: np.asarray(v) for k, v in config.get("val_accuracy", {}).items()} or None

        def array(name, dtype=np.int64):
            value = config.get(name)
            return None if value is None else np.asarray(value, dtype)

        calibration = config.get("calibration")
        return cls(model, ChunkNormalizer.from_state_dict(subtree(tensors, "normalizer")), cfg, diffusion,
                   config["train_demos"], config["val_demos"], config.get("losses", []), accuracy, folds,
                   config.get("folds", []),
                   {k: np.asarray(v, np.float64) for k, v in calibration.items()} if calibration else None,
                   array("heldout_robot_kstar"), array("heldout_robot_fold"), config.get("reliability"),
                   config.get("calibration_check"), config.get("symmetry", ""))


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


@dataclass
class Fold:
    """One classifier's split of a task's chunks (masks over the ChunkSet)."""
    train: np.ndarray  # (N,) bool: the chunks it trains on
    heldout: np.ndarray  # (N,) bool: the chunks it scores for the held-out figures (no other fold scores them)
    heldout_demos: list[str] = field(default_factory=list)  # demos held out whole
    heldout_blocks: dict[str, list[int]] = field(default_factory=dict)  # demo -> [first, last] frame held out

    def describe(self, chunks: ChunkSet) -> dict:
        robot = chunks.is_robot.numpy()
        return {"heldout_demos": sorted(self.heldout_demos), "heldout_blocks": dict(sorted(self.heldout_blocks.items())),
                "train_robot_chunks": int((self.train & robot).sum()), "train_human_chunks": int((self.train & ~robot).sum()),
                "heldout_robot_chunks": int((self.heldout & robot).sum()),
                "heldout_human_chunks": int((self.heldout & ~robot).sum())}


def time_block(chunks: ChunkSet, demo: str, n_blocks: int, block: int) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Block `block` of `n_blocks` equal spans of one demo's frames: (held-out mask, mask of the demo's chunks a fold
    holding it out may train on, [first, last] frame). Chunks within min(horizon, half a block) frames of the block
    are left out of training too, since neighbouring chunks share most of their actions."""
    mask = chunks.demo == demo
    frames = np.asarray(chunks.frame, np.int64)
    lo, hi = int(frames[mask].min()), int(frames[mask].max()) + 1
    edges = np.linspace(lo, hi, n_blocks + 1)
    start, end = edges[block], edges[block + 1]
    gap = min(chunks.horizon, int((hi - lo) / n_blocks) // 2)
    held = mask & (frames >= start) & (frames < end)
    keep = mask & ((frames < start - gap) | (frames >= end + gap))
    return held, keep, [int(np.ceil(start)), int(np.ceil(end)) - 1]


def make_folds(chunks: ChunkSet, cfg: ClassifierConfig) -> list[Fold]:
    """The classifier's folds (ClassifierConfig.cross_fit_folds; docs/learning.md "Cross-fitted, calibrated k*").

    cross_fit_folds >= 2: F = min(cross_fit_folds, robot demos) folds (cross_fit_folds with one robot demo). Per
    embodiment, its demos in a seeded order go to the folds in turn, each fold holding out its share; an embodiment
    with fewer demos than F is cut into F time blocks instead, fold j holding out block j of each of its demos.
    Otherwise one fold: whole demos held out by `split_demos`, except that an embodiment with a single demo holds
    out its last time block (1 / val_fraction blocks) rather than nothing."""
    n = len(chunks)
    for kind in ("robot", "human"):
        if not chunks.demos(kind):
            raise DataError(f"no {kind} demos to train the classifier on", field="embodiment")
    folds: list[Fold]
    if cfg.cross_fit_folds >= 2:
        robot_demos = chunks.demos("robot")
        n_folds = min(cfg.cross_fit_folds, len(robot_demos)) if len(robot_demos) >= 2 else cfg.cross_fit_folds
        rng = np.random.default_rng(cfg.seed)
        folds = [Fold(np.ones(n, bool), np.zeros(n, bool)) for _ in range(n_folds)]
        for kind in ("robot", "human"):
            demos = chunks.demos(kind)
            if len(demos) >= n_folds:
                for position, i in enumerate(rng.permutation(len(demos))):
                    fold, mask = folds[position % n_folds], chunks.demo == demos[i]
                    fold.heldout |= mask
                    fold.train &= ~mask
                    fold.heldout_demos.append(demos[i])
            else:
                for demo in demos:
                    mask = chunks.demo == demo
                    for j, fold in enumerate(folds):
                        held, keep, span = time_block(chunks, demo, n_folds, j)
                        fold.heldout |= held
                        fold.train &= ~mask | keep
                        fold.heldout_blocks[demo] = span
    else:
        _, val = split_demos(chunks, cfg.val_fraction, cfg.seed)
        single = [chunks.demos(kind)[0] for kind in ("robot", "human") if len(chunks.demos(kind)) == 1]
        val = [d for d in val if d not in single]
        heldout = np.isin(chunks.demo, np.asarray(val, dtype=object))
        fold = Fold(~heldout, heldout, sorted(val))
        if cfg.val_fraction > 0:
            blocks = max(2, int(round(1.0 / cfg.val_fraction)))
            for demo in single:
                held, keep, span = time_block(chunks, demo, blocks, blocks - 1)
                fold.heldout |= held
                fold.train &= (chunks.demo != demo) | keep
                fold.heldout_blocks[demo] = span
        folds = [fold]
    robot = chunks.is_robot.numpy()
    for j, fold in enumerate(folds):
        for kind, want in (("robot", robot), ("human", ~robot)):
            if not (fold.train & want).any():
                raise DataError(f"classifier fold {j} of {len(folds)} has no {kind} chunks to train on (its "
                                f"{kind} demos are too short for {len(folds)} time blocks): add {kind} demos or "
                                f"lower classifier.cross_fit_folds", field="cross_fit_folds")
    return folds


def _fit_fold(train: ChunkSet, chunks: ChunkSet, cfg: ClassifierConfig, diffusion: DiffusionConfig,
              normalizer: ChunkNormalizer, seed: int, symmetry: Optional[Mirror], label: str
              ) -> tuple[EmbodimentClassifier, list[float]]:
    """One classifier on `train` (BCE, batches half robot, half human; robot copies under `symmetry` join the robot
    side)."""
    robot, human = train.robot(), train.human()
    if symmetry is not None:
        robot = concat_chunks([robot, symmetric_copy(robot, symmetry)])
    r_obs, r_act = normalizer.normalize_obs(robot.obs), normalizer.action.normalize(robot.actions)
    h_obs, h_act = normalizer.normalize_obs(human.obs), normalizer.action.normalize(human.actions)

    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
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
    for _ in tqdm(range(cfg.num_steps), disable=not cfg.progress, desc=label):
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
    return model.eval().requires_grad_(False), losses


def train_classifier(chunks: ChunkSet, cfg: Optional[ClassifierConfig] = None,
                     diffusion: Optional[DiffusionConfig] = None, *, normalizer: Optional[ChunkNormalizer] = None,
                     evaluate: bool = True, eval_draws: int = 2, task: Optional[str] = None) -> ClassifierResult:
    """Train c(k, A^k, s) with BCE on batches drawn half from robot, half from human chunks, one classifier per fold
    (`make_folds`), and score every held-out chunk with the fold that did not see it.

    normalizer: the action/obs normalizer whose space A^k lives in. Pass the xdiffusion policy's
        (fitted on its training mix); by default it is fitted on all of `chunks`, which is the
        xdiffusion mix, so k* and the policy see the same noise scale.
    evaluate: compute held-out per-k accuracy (ClassifierResult.val_accuracy).
    task: for ClassifierConfig.symmetric_copies, the task whose symmetry applies (default: the one the demo ids name).
    Held-out scoring (eval_draws noise draws per chunk and k) feeds the accuracy, the calibration
    (ClassifierConfig.calibrate), the held-out robot chunks' k* and the reliability curve.
    """
    cfg = cfg or ClassifierConfig()
    diffusion = diffusion or DiffusionConfig()
    cfg.validate()
    folds = make_folds(chunks, cfg)
    if normalizer is None:
        normalizer = ChunkNormalizer.fit(chunks.obs, chunks.actions, lowdim_obs=len(chunks.obs_shape) == 1)
    symmetry = task_symmetry(task or task_of_demos(chunks.demos())) if cfg.symmetric_copies else None
    models, fold_losses = [], []
    for j, fold in enumerate(folds):
        label = f"classifier {cfg.variant}" + (f" fold {j + 1}/{len(folds)}" if len(folds) > 1 else "")
        model, losses = _fit_fold(chunks.subset(fold.train), chunks, cfg, diffusion, normalizer, cfg.seed + j,
                                  symmetry, label)
        models.append(model)
        fold_losses.append(losses)
    train_demos = sorted(set(np.concatenate([chunks.demo[f.train] for f in folds]).tolist()))
    val_demos = sorted(set(np.concatenate([chunks.demo[f.heldout] for f in folds]).tolist()))
    losses = fold_losses[0] if len(folds) == 1 else np.mean(fold_losses, axis=0).tolist()
    result = ClassifierResult(models[0], normalizer, cfg, diffusion, train_demos, val_demos, losses,
                              fold_models=models if len(models) > 1 else [],
                              folds=[f.describe(chunks) for f in folds], symmetry=symmetry.name if symmetry else "")
    if not val_demos or not (evaluate or cfg.calibrate or len(folds) > 1):
        if cfg.calibrate:
            raise DataError("classifier calibration needs held-out chunks: set classifier.val_fraction > 0 or "
                            "classifier.cross_fit_folds >= 2", field="calibrate")
        return result
    index, fold_of, logits = heldout_logits(result, chunks, folds, num_draws=eval_draws, seed=cfg.seed + 1)
    is_robot = chunks.is_robot.numpy()[index]
    if evaluate:
        result.val_accuracy = accuracy_from_logits(logits, is_robot, result.config.variant)
    decision = logits["decision"].numpy()
    if cfg.calibrate:
        result.calibration = fit_calibration(decision, is_robot, cfg.calibration_robot_coverage)
        if len(folds) > 1:
            result.calibration_check = cross_checked_coverage(decision, is_robot, fold_of,
                                                              cfg.calibration_robot_coverage)
    if is_robot.any() and (~is_robot).any():
        result.reliability = reliability(decision, is_robot, result.calibration)
    result.heldout_robot_kstar = kstar_of(decision[is_robot], result.calibration)
    result.heldout_robot_fold = fold_of[is_robot].astype(np.int64)
    return result


def _grid_blocks(models: Sequence[EmbodimentClassifier], result: ClassifierResult, chunks: ChunkSet, num_draws: int,
                 seed: int, chunks_per_batch: int) -> Iterator[tuple[slice, torch.Tensor, torch.Tensor]]:
    """grid_logit_blocks for several classifiers on the same noised chunks: logits (F, C, K, draws), z_ref (F, C)."""
    K = result.diffusion.num_train_timesteps
    scheduler = make_train_scheduler(result.diffusion)
    generator = torch.Generator().manual_seed(seed)
    obs_all = result.normalizer.normalize_obs(chunks.obs)
    act_all = result.normalizer.action.normalize(chunks.actions)
    k_values = torch.arange(K)
    horizon, adim = chunks.horizon, chunks.action_dim
    first = models[0]
    with torch.inference_mode():
        for start in range(0, len(chunks), chunks_per_batch):
            sl = slice(start, min(start + chunks_per_batch, len(chunks)))
            clean, obs = act_all[sl], obs_all[sl]
            c = clean.shape[0]
            rows = clean[:, None, None].expand(c, K, num_draws, horizon, adim).reshape(-1, horizon, adim)
            ks = k_values[None, :, None].expand(c, K, num_draws).reshape(-1)
            noise = torch.randn(rows.shape, generator=generator)
            noisy = noise_chunks(scheduler, rows, ks, noise).view(c, K, num_draws, horizon, adim)
            logits = torch.stack([m.grid_logits(noisy, k_values, obs) for m in models])
            z_ref = torch.zeros(len(models), c)
            if first.variant == "state_prior_removed":
                if first.prior_reference == "state_only":
                    z_ref = torch.stack([m.state_only_logit(obs) for m in models])
                else:  # own logit on (almost) pure noise at k = K-1
                    prior_rows = clean[:, None].expand(c, PRIOR_DRAWS, horizon, adim).reshape(-1, horizon, adim)
                    prior_k = torch.full((prior_rows.shape[0],), K - 1, dtype=torch.long)
                    prior_noisy = noise_chunks(scheduler, prior_rows, prior_k,
                                               torch.randn(prior_rows.shape, generator=generator))
                    z_ref = torch.stack([m.grid_logits(prior_noisy.view(c, 1, PRIOR_DRAWS, horizon, adim),
                                                       k_values[-1:], obs).mean(dim=(1, 2)) for m in models])
            yield sl, logits, z_ref


def grid_logit_blocks(result: ClassifierResult, chunks: ChunkSet, num_draws: int, seed: int, chunks_per_batch: int,
                      model: Optional[EmbodimentClassifier] = None
                      ) -> Iterator[tuple[slice, torch.Tensor, torch.Tensor]]:
    """Yield (chunk slice, logits (C, K, draws), reference logit z_ref (C,)) block by block, for `model` (default:
    result.model).

    z_ref is 0 except for the state_prior_removed variant.
    """
    for sl, logits, z_ref in _grid_blocks([model or result.model], result, chunks, num_draws, seed, chunks_per_batch):
        yield sl, logits[0], z_ref[0]


def fold_grid_logit_blocks(result: ClassifierResult, chunks: ChunkSet, num_draws: int, seed: int,
                           chunks_per_batch: int) -> Iterator[tuple[slice, torch.Tensor, torch.Tensor]]:
    """grid_logit_blocks for every fold's classifier on the same noise draws: logits (F, C, K, draws), z_ref (F, C)."""
    yield from _grid_blocks(result.models, result, chunks, num_draws, seed, chunks_per_batch)


def heldout_logits(result: ClassifierResult, chunks: ChunkSet, folds: Sequence[Fold], *, num_draws: int, seed: int,
                   chunks_per_batch: int = 32) -> tuple[np.ndarray, np.ndarray, dict[str, torch.Tensor]]:
    """Every held-out chunk scored by the one fold that held it out: (chunk index into `chunks`, fold index,
    {"raw": z, "decision": z - z_ref, "ref": z_ref}), logits (N_heldout, K, draws)."""
    index, fold_of, raw, ref = [], [], [], []
    for j, (fold, model) in enumerate(zip(folds, result.models)):
        idx = np.nonzero(fold.heldout)[0]
        if len(idx) == 0:
            continue
        held = chunks.subset(idx)
        for sl, logits, z_ref in grid_logit_blocks(result, held, num_draws, seed, chunks_per_batch, model=model):
            raw.append(logits)
            ref.append(z_ref)
        index.append(idx)
        fold_of.append(np.full(len(idx), j, np.int64))
    z, z_ref = torch.cat(raw), torch.cat(ref)
    return (np.concatenate(index), np.concatenate(fold_of),
            {"raw": z, "decision": z - z_ref[:, None, None], "ref": z_ref})


def accuracy_from_logits(logits: dict[str, torch.Tensor], is_robot: np.ndarray, variant: str) -> dict[str, np.ndarray]:
    """per_k_accuracy's figures from held-out logits ({"raw": (N, K, D), "ref": (N,)})."""
    label = torch.as_tensor(np.asarray(is_robot, bool))
    n_robot, n_human = int(label.sum()), int((~label).sum())
    if n_robot == 0 or n_human == 0:
        raise DataError("per-k accuracy needs held-out chunks of both embodiments", field="embodiment")
    z = logits["raw"]
    K = z.shape[1]
    out = {"k": np.arange(K)}
    for suffix, value in (("", z), ("_adj", z - logits["ref"][:, None, None])):
        right = (value >= 0) == label[:, None, None]  # (N, K, D)
        robot_acc = ((right & label[:, None, None]).float().mean(-1).sum(0) / n_robot).numpy()
        human_acc = ((right & ~label[:, None, None]).float().mean(-1).sum(0) / n_human).numpy()
        if suffix == "":
            out["robot"], out["human"] = robot_acc, human_acc
            out["balanced"] = 0.5 * (robot_acc + human_acc)
        elif variant == "state_prior_removed":
            out["balanced_prior_removed"] = 0.5 * (robot_acc + human_acc)
    return out


def per_k_accuracy(result: ClassifierResult, chunks: ChunkSet, *, num_draws: int = 2, seed: int = 1,
                   chunks_per_batch: int = 32) -> dict[str, np.ndarray]:
    """Held-out accuracy at each k (per draw, threshold 0.5), balanced over embodiments, of result.model on `chunks`.

    Keys: k, robot, human, balanced (the classifier's own logit) and, for state_prior_removed,
    balanced_prior_removed (the decision logit z - z_ref).
    """
    raw, ref = [], []
    for sl, logits, z_ref in grid_logit_blocks(result, chunks, num_draws, seed, chunks_per_batch):
        raw.append(logits)
        ref.append(z_ref)
    if not raw:
        raise DataError("per-k accuracy needs held-out chunks of both embodiments", field="embodiment")
    return accuracy_from_logits({"raw": torch.cat(raw), "ref": torch.cat(ref)}, chunks.is_robot.numpy(),
                                result.config.variant)
