"""Per-dimension [-1, 1] normalizer, Diffusion Policy's "limits" mode.

scale = 2 / (max - min), offset = -1 - scale * min. Dimensions whose range is below `range_eps`
get scale 1 and are centred on 0 (as Diffusion Policy does), so constants never blow up.

`min_span` widens every range narrower than it around its midpoint. Without it, a feature that is
constant up to sensor noise (a fixed fork seen by the cameras, the downward TCP's rotation) is
stretched to [-1, 1]: its noise becomes a large input the network memorizes per frame, and in a
rollout the fresh noise conditions it on nonsense. Units are the table's (m, 6D rotation, 0/1).
"""

from __future__ import annotations

import torch

from pipeline.errors import DataError


DEFAULT_MIN_SPAN = 0.1  # 10 cm / 0.1 in 6D rotation units


class LimitsNormalizer:
    def __init__(self, scale: torch.Tensor, offset: torch.Tensor, data_min: torch.Tensor,
                 data_max: torch.Tensor) -> None:
        self.scale, self.offset = scale.float(), offset.float()
        self.data_min, self.data_max = data_min.float(), data_max.float()

    @classmethod
    def fit(cls, data: torch.Tensor, *, range_eps: float = 1e-4, min_span: float = 0.0,
            name: str = "data") -> "LimitsNormalizer":
        """Fit over all leading dims; statistics are per entry of the last dim."""
        flat = data.reshape(-1, data.shape[-1]).double()
        if flat.shape[0] == 0:
            raise DataError("cannot fit a normalizer on no samples", field=name)
        if not torch.isfinite(flat).all():
            raise DataError("cannot fit a normalizer on non-finite values", field=name)
        lo, hi = flat.min(0).values, flat.max(0).values
        if min_span > 0:
            mid, half = 0.5 * (lo + hi), 0.5 * torch.clamp(hi - lo, min=float(min_span))
            lo, hi = mid - half, mid + half
        span = hi - lo
        flat_dims = span < range_eps
        scale = torch.where(flat_dims, torch.ones_like(span), 2.0 / torch.where(flat_dims, torch.ones_like(span), span))
        offset = torch.where(flat_dims, -lo, -1.0 - scale * lo)
        return cls(scale, offset, lo, hi)

    @classmethod
    def identity(cls, dim: int) -> "LimitsNormalizer":
        ones, zeros = torch.ones(dim), torch.zeros(dim)
        return cls(ones, zeros, -ones, ones)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale.to(x) + self.offset.to(x)

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        return (y - self.offset.to(y)) / self.scale.to(y)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"scale": self.scale.clone(), "offset": self.offset.clone(), "data_min": self.data_min.clone(),
                "data_max": self.data_max.clone()}

    @classmethod
    def from_state_dict(cls, state: dict[str, torch.Tensor]) -> "LimitsNormalizer":
        return cls(state["scale"], state["offset"], state["data_min"], state["data_max"])


class ChunkNormalizer:
    """Normalizers for observations (per state feature) and actions (per action dim)."""

    def __init__(self, obs: LimitsNormalizer | None, action: LimitsNormalizer) -> None:
        self.obs, self.action = obs, action  # obs None: pass through (e.g. images)

    @classmethod
    def fit(cls, obs: torch.Tensor, actions: torch.Tensor, *, lowdim_obs: bool = True,
            min_span: float = DEFAULT_MIN_SPAN) -> "ChunkNormalizer":
        return cls(LimitsNormalizer.fit(obs, name="obs", min_span=min_span) if lowdim_obs else None,
                   LimitsNormalizer.fit(actions, name="actions", min_span=min_span))

    def normalize_obs(self, obs: torch.Tensor) -> torch.Tensor:
        return obs if self.obs is None else self.obs.normalize(obs)

    def state_dict(self) -> dict:
        out = {"action": self.action.state_dict()}
        if self.obs is not None:
            out["obs"] = self.obs.state_dict()
        return out

    @classmethod
    def from_state_dict(cls, state: dict) -> "ChunkNormalizer":
        obs = LimitsNormalizer.from_state_dict(state["obs"]) if "obs" in state else None
        return cls(obs, LimitsNormalizer.from_state_dict(state["action"]))
