"""Inverse dynamics model of HDFlow: a_t = MLP(z_t, z_{t+1}) (paper eq. L_IDM).

Trained jointly with the world model (its MSE loss back-propagates into the latents, which is what
makes the latent space action-informative, see the paper's L_IDM ablation) and used at inference to
turn the low-level planner's dense latent segment into executable actions. With ``idm_lookahead`` > 1,
stage 2 refits it on the frozen latents with targets towards latents further ahead (latent_dataset.py).
With ``max_offset`` it is a multi-step inverse dynamics model, a_t = MLP(z_t, z_{t+k}, k): the first action of a
k-step path, which (z_t, z_t + (z_{t+k} - z_t) / k) alone cannot tell from that of a slower one-step move.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_hdflow.encoders import mlp


class InverseDynamics(nn.Module):
    """MLP on the concatenated pair of consecutive latents [z_t, z_{t+1}] -> predicted action a_t.

    Args:
        latent_dim: width of a latent z (the world model's `latent_dim`).
        action_dim: action width.
        hidden_dim, num_layers: MLP hidden width and number of hidden layers.
        max_offset: None for the paper's one-step model; k_max for a multi-step one, which also reads how many
            steps ahead its target is (as k / k_max, k in 1..k_max).
    """

    def __init__(self, latent_dim: int, action_dim: int, hidden_dim: int = 512, num_layers: int = 2,
                 max_offset: int | None = None):
        super().__init__()
        if max_offset is not None and max_offset < 1:
            raise ValueError(f"max_offset must be None or >= 1, got {max_offset}.")
        self.latent_dim = latent_dim
        self.action_dim = action_dim
        self.max_offset = max_offset
        self.net = mlp(2 * latent_dim + (max_offset is not None), hidden_dim, action_dim, num_layers)

    def forward(self, z_t: Tensor, z_target: Tensor, offset: Tensor | None = None) -> Tensor:
        """z_t, z_target: (..., latent_dim) -> action (..., action_dim). offset (...) or scalar: the steps from z_t
        to z_target, for a multi-step model only (1 when omitted: consecutive latents)."""
        inputs = [z_t, z_target]
        if self.max_offset is not None:
            steps = torch.ones((), device=z_t.device) if offset is None else torch.as_tensor(offset, device=z_t.device)
            inputs.append((steps.to(z_t.dtype) / self.max_offset).expand(z_t.shape[:-1]).unsqueeze(-1))
        elif offset is not None:
            raise ValueError("this inverse dynamics model reads consecutive latents only (max_offset=None); "
                             "a target more than one step ahead needs a multi-step model (--policy.idm_target=ahead).")
        return self.net(torch.cat(inputs, dim=-1))

    def squared_error(self, z_t: Tensor, z_target: Tensor, actions: Tensor, offset: Tensor | None = None) -> Tensor:
        """Squared error of the predicted action averaged over its dimensions: (..., D) pairs -> (...)."""
        return (self(z_t, z_target, offset) - actions).pow(2).mean(dim=-1)

    def loss(self, latents: Tensor, actions: Tensor, valid: Tensor | None = None) -> Tensor:
        """Mean squared error of a_t over transitions (z_t, z_{t+1}) of sequences.

        latents (B, T, D), actions (B, T, A) with actions[:, t] the action taken from step t to t+1,
        valid (B, T) bool: a transition counts only when both of its steps are valid. Returns 0 when
        no transition is valid.
        """
        sq_err = self.squared_error(latents[:, :-1], latents[:, 1:], actions[:, :-1])  # (B, T-1)
        if valid is None:
            return sq_err.mean()
        pair_valid = valid[:, :-1] & valid[:, 1:]
        return torch.where(pair_valid, sq_err, 0.0).sum() / pair_valid.sum().clamp(min=1)
