"""Exponential moving average (EMA) of the stage-2 networks' weights, which the policy plans with.

The paper does not say how its planners' weights are read out; diffusion planners usually sample with an EMA of
them (Diffuser: 0.995), because single weights of a denoiser trained at a constant learning rate fluctuate from
step to step and so do the plans sampled with them. The averaged copies are trained by nothing: `update` blends
the live networks into them after every stage-2 optimiser step.
"""

from __future__ import annotations

import copy

import torch
from torch import nn


def ema_decay(num_updates: int, max_decay: float) -> float:
    """Decay of the `num_updates + 1`-th update: n / (n + 10), capped at `max_decay`.

    The first update copies the live weights (decay 0), so the average never holds the random initialisation;
    early on it follows the live weights closely and averages over ever longer windows (about a tenth of the
    steps taken, until 1 / (1 - max_decay) steps).
    """
    return min(max_decay, num_updates / (num_updates + 10))


@torch.no_grad()
def blend_(averaged: nn.Module, live: nn.Module, decay: float) -> None:
    """averaged <- decay * averaged + (1 - decay) * live for every parameter; buffers are copied."""
    for a, p in zip(averaged.parameters(), live.parameters(), strict=True):
        a.lerp_(p.detach(), 1.0 - decay)
    for a, b in zip(averaged.buffers(), live.buffers(), strict=True):
        a.copy_(b)


class WeightAverage(nn.Module):
    """EMA copies of named networks. `networks(live)` returns the copies once `update` has run, else `live`."""

    def __init__(self, networks: dict[str, nn.Module], max_decay: float):
        super().__init__()
        self.max_decay = max_decay
        self.averaged = nn.ModuleDict({k: copy.deepcopy(m).requires_grad_(False) for k, m in networks.items()})
        # Persistent: a resumed run continues the average with the right decay.
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))

    @property
    def ready(self) -> bool:
        return int(self.num_updates) > 0

    def update(self, networks: dict[str, nn.Module]) -> None:
        decay = ema_decay(int(self.num_updates), self.max_decay)
        for name, live in networks.items():
            blend_(self.averaged[name], live, decay)
        self.num_updates += 1

    def networks(self, live: dict[str, nn.Module]) -> dict[str, nn.Module]:
        if not self.ready:
            return live
        return {name: self.averaged[name] for name in live}
