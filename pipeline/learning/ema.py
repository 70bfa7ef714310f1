"""Exponential moving average of weights with Diffusion Policy's warm-up schedule.

decay(step) = min(max_decay, 1 - (1 + step) ** -power), i.e. EMAModel(inv_gamma=1, power=0.75).
"""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA:
    def __init__(self, model: nn.Module, *, power: float = 0.75, max_decay: float = 0.9999) -> None:
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.max_decay = power, max_decay
        self.step = 0

    def decay(self) -> float:
        return 0.0 if self.step <= 0 else min(self.max_decay, 1.0 - (1.0 + self.step) ** -self.power)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """ema = d * ema + (1 - d) * param over all parameters in two foreach kernels; buffers are copied."""
        self.step += 1
        d = self.decay()
        ema_params, params = list(self.model.parameters()), [p.detach() for p in model.parameters()]
        if len(params) != len(ema_params):
            raise ValueError(f"EMA holds {len(ema_params)} parameters, the model has {len(params)}")
        torch._foreach_mul_(ema_params, d)
        torch._foreach_add_(ema_params, params, alpha=1.0 - d)
        buffers = list(model.buffers())
        if buffers:
            torch._foreach_copy_(list(self.model.buffers()), buffers)

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "step": torch.tensor(self.step)}

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.step = int(state["step"])
