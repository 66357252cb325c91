"""Energy-based model E_phi(z | z_0, z_G) over subgoal sequences and its contrastive loss.

Low energy = likely to succeed: p(success | z, c) is read as proportional to exp(-E(z | c)), so the
planner's guidance descends this energy (see HighLevelPlanner).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from lerobot_hdflow.networks import Conditioning, ContextTransformer


class EnergyModel(nn.Module):
    """A transformer over the subgoal tokens behind (z_start, z_goal) context tokens, mean-pooled
    over the valid subgoals to one scalar energy per sequence."""

    def __init__(
        self,
        latent_dim: int,
        num_layers: int = 4,
        num_heads: int = 8,
        hidden_dim: int = 512,
        max_subgoals: int = 64,
        mlp_ratio: float = 4.0,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.latent_dim = latent_dim
        self.backbone = ContextTransformer(
            latent_dim, max_subgoals, 2, hidden_dim, num_layers, num_heads, mlp_ratio, dropout, use_time=False
        )
        self.head = nn.Sequential(nn.Linear(hidden_dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, 1))

    def condition(self, z_start: Tensor, z_goal: Tensor) -> Conditioning:
        """The context's share of the forward, computed once for many energies (e.g. a guided sampling chain)."""
        return self.backbone.condition(torch.stack([z_start, z_goal], dim=1))

    def forward(
        self,
        subgoals: Tensor,
        subgoal_mask: Tensor | None,
        z_start: Tensor | None = None,
        z_goal: Tensor | None = None,
        conditioning: Conditioning | None = None,
    ) -> Tensor:
        """subgoals (B,K,D), subgoal_mask (B,K) bool (True = real subgoal) or None, z_start/z_goal
        (B,D) (or their precomputed ``conditioning``, see ``condition``) -> energy (B,)."""
        if subgoals.dim() != 3 or subgoals.shape[-1] != self.latent_dim:
            raise ValueError(f"subgoals must be (B, K, {self.latent_dim}), got {tuple(subgoals.shape)}.")
        if conditioning is None:
            conditioning = self.condition(z_start, z_goal)
        hidden = self.backbone(subgoals, mask=subgoal_mask, conditioning=conditioning)
        if subgoal_mask is None:
            pooled = hidden.mean(dim=1)
        else:
            weights = subgoal_mask.to(hidden.dtype)[..., None]
            pooled = (hidden * weights).sum(dim=1) / weights.sum(dim=1).clamp_min(1.0)
        return self.head(pooled).squeeze(-1)


def energy_contrastive_loss(e_pos: Tensor, e_neg: Tensor, pairing: str = "elementwise") -> Tensor:
    """L_EBM = log(1 + exp(E(z_pos) - E(z_neg))) = softplus(E_pos - E_neg), averaged.

    pairing="elementwise": e_pos[i] against e_neg[i] (same shapes); "all": every positive against
    every negative (1-D tensors of any lengths), the same expectation with more pairs per batch.
    """
    if pairing == "elementwise":
        if e_pos.shape != e_neg.shape:
            raise ValueError(
                f"elementwise pairing needs equal shapes, got {tuple(e_pos.shape)} and {tuple(e_neg.shape)}; "
                "use pairing='all' for batches of different sizes."
            )
        diff = e_pos - e_neg
    elif pairing == "all":
        diff = e_pos.reshape(-1, 1) - e_neg.reshape(1, -1)
    else:
        raise ValueError(f"Unknown pairing {pairing!r}; choose 'elementwise' or 'all'.")
    return F.softplus(diff).mean()
