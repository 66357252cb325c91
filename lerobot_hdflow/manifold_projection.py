"""Manifold projection of guided subgoal samples onto a local PCA subspace of successful plans.

Reading of the paper (Method, "Manifold-Aware Guidance"; paper-notes item 4): the Tweedie estimate
z^{0|l-1} of the guided sample selects the k nearest successful subgoal sequences by cosine
similarity; those neighbours are forward-diffused to noise level l-1; the rank-r PCA of the noisy
neighbours (r the fewest components keeping ``variance_retention`` of their variance) gives U and
the local mean mu; the guided sample is replaced by P(z) = mu + U U^T (z - mu). A subgoal sequence
is treated as one vector of K*D numbers (restricted to the query's valid subgoal slots).

Note: k neighbours span at most k-1 directions, so in K*D dimensions the projection keeps little
of the sample's own noise: the projected sample carries roughly the neighbour mean's noise
(about 1/sqrt(k) of the level's noise norm). That is what the literal method does; the ablation
switch (no projection) is the way to measure its effect.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_hdflow.diffusion import forward_diffuse_to_level


def local_pca_basis(
    neighbours: Tensor, variance_retention: float = 0.99, weights: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Mean and rank-r principal basis of ``neighbours`` (..., n, M).

    Returns ``(mean (..., M), basis (..., M, n), rank (...,))``: the first ``rank`` columns of
    ``basis`` are orthonormal principal directions (largest variance first) and the rest are zero,
    so ``basis @ basis^T`` is the rank-r projector. ``rank`` is the smallest r whose components
    hold at least ``variance_retention`` of the total variance. ``weights`` (..., n) in {0, 1}
    drop neighbours (e.g. bank sequences that do not cover the query's subgoal slots).
    Uses the n x n Gram matrix, so the cost is O(n^2 M) for any M.
    """
    if not 0.0 < variance_retention <= 1.0:
        raise ValueError(f"variance_retention must be in (0, 1], got {variance_retention}.")
    if weights is None:
        mean = neighbours.mean(dim=-2)
        centred = neighbours - mean[..., None, :]
    else:
        w = weights.to(neighbours.dtype)[..., None]
        mean = (neighbours * w).sum(dim=-2) / w.sum(dim=-2).clamp_min(1.0)
        centred = (neighbours - mean[..., None, :]) * w
    gram = centred @ centred.transpose(-1, -2)  # (..., n, n)
    eigvals, eigvecs = torch.linalg.eigh(gram)  # ascending
    eigvals = eigvals.flip(-1).clamp_min(0.0)
    eigvecs = eigvecs.flip(-1)
    total = eigvals.sum(dim=-1, keepdim=True)
    held_before = torch.cumsum(eigvals, dim=-1) - eigvals
    # Keep a component while the ones before it hold less than the target share; drop numerically
    # null directions (centring removes one, coincident neighbours more).
    tiny = torch.finfo(eigvals.dtype).eps * eigvals.shape[-1] * eigvals[..., :1]
    keep = (held_before < variance_retention * total) & (eigvals > tiny)
    inv_sqrt = torch.where(keep, eigvals.clamp_min(torch.finfo(eigvals.dtype).tiny).rsqrt(), 0.0)
    basis = (centred.transpose(-1, -2) @ eigvecs) * inv_sqrt[..., None, :]
    return mean, basis, keep.sum(dim=-1)


def project_onto_local_subspace(z: Tensor, mean: Tensor, basis: Tensor) -> Tensor:
    """P(z) = mean + U U^T (z - mean) for z, mean (..., M) and basis U (..., M, r)."""
    coeffs = ((z - mean)[..., None, :] @ basis).squeeze(-2)
    return mean + (basis @ coeffs[..., None]).squeeze(-1)


class ManifoldProjector(nn.Module):
    """Holds the bank of successful subgoal sequences and projects samples onto their local PCA.

    The bank (N, K, D) and its mask (N, K) are persistent buffers, so they are saved in the
    checkpoint; loading a state dict resizes them to the stored N (bit-exact copy).
    """

    def __init__(
        self, max_subgoals: int, latent_dim: int, num_neighbours: int = 10, variance_retention: float = 0.99
    ):
        super().__init__()
        if num_neighbours < 2:
            raise ValueError(f"num_neighbours must be >= 2 for a PCA, got {num_neighbours}.")
        self.max_subgoals = max_subgoals
        self.latent_dim = latent_dim
        self.num_neighbours = num_neighbours
        self.variance_retention = variance_retention
        self.register_buffer("bank", torch.zeros(0, max_subgoals, latent_dim))
        self.register_buffer("bank_mask", torch.zeros(0, max_subgoals, dtype=torch.bool))
        # Squared norm of every bank subgoal (N, K), for the cosine similarities: derived from the bank (not
        # saved), so a neighbour search does not re-read the whole N x K x D bank.
        self.register_buffer("bank_sq_norms", torch.zeros(0, max_subgoals), persistent=False)

    @property
    def num_sequences(self) -> int:
        return self.bank.shape[0]

    def _check_bank(self, bank: Tensor, mask: Tensor) -> None:
        expected = (self.max_subgoals, self.latent_dim)
        if bank.dim() != 3 or tuple(bank.shape[1:]) != expected:
            raise ValueError(f"Bank must be (N, {expected[0]}, {expected[1]}), got {tuple(bank.shape)}.")
        if tuple(mask.shape) != tuple(bank.shape[:2]):
            raise ValueError(f"Bank mask must be {tuple(bank.shape[:2])}, got {tuple(mask.shape)}.")

    @torch.no_grad()
    def set_bank(self, subgoals: Tensor, subgoal_mask: Tensor | None = None) -> None:
        """Replace the bank with successful subgoal sequences (N, K, D); padded slots are zeroed."""
        if subgoal_mask is None:
            subgoal_mask = torch.ones(subgoals.shape[:2], dtype=torch.bool, device=subgoals.device)
        self._check_bank(subgoals, subgoal_mask)
        mask = subgoal_mask.to(device=self.bank.device, dtype=torch.bool)
        self.bank = subgoals.to(device=self.bank.device, dtype=self.bank.dtype) * mask[..., None]
        self.bank_mask = mask
        self._update_norms()

    def _update_norms(self) -> None:
        self.bank_sq_norms = self.bank.square().sum(dim=-1)

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
        # Buffers are pre-sized at construction (N = 0); resize them to the stored bank so the
        # default copy_ in nn.Module succeeds for any N.
        bank, mask = state_dict.get(prefix + "bank"), state_dict.get(prefix + "bank_mask")
        if bank is not None and mask is not None:
            self._check_bank(bank, mask)
            self.bank = torch.empty_like(bank, dtype=self.bank.dtype, device=self.bank.device)
            self.bank_mask = torch.empty_like(mask, dtype=torch.bool, device=self.bank_mask.device)
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )
        with torch.no_grad():
            self._update_norms()

    def validate_coverage(self, subgoal_mask: Tensor | None) -> None:
        """Raise unless every query has at least 2 bank sequences covering its valid slots.

        Called once per sampling call (one host sync), not per denoising step.
        """
        if self.num_sequences < 2:
            raise ValueError(
                f"Manifold projection needs at least 2 successful sequences in the bank, it has "
                f"{self.num_sequences}; call ManifoldProjector.set_bank(...) with successful plans."
            )
        if subgoal_mask is None:
            covering = self.bank_mask.all(dim=1).sum()[None]
        else:
            covering = self._covers(subgoal_mask).sum(dim=1)
        if bool((covering < 2).any()):
            raise ValueError(
                "Some queries have fewer than 2 bank sequences with all of their subgoal slots valid; "
                "add longer successful sequences to the bank or plan fewer subgoals."
            )

    def _covers(self, subgoal_mask: Tensor) -> Tensor:
        """(B, N) bool: bank sequence n has every slot that query b uses."""
        missing = subgoal_mask.float() @ (~self.bank_mask).float().T
        return missing == 0

    def nearest_neighbours(
        self, x0_hat: Tensor, subgoal_mask: Tensor | None = None, k: int | None = None
    ) -> tuple[Tensor, Tensor]:
        """The k bank sequences most cosine-similar to ``x0_hat`` (B, K, D) over its valid slots.

        Returns ``(neighbours (B, k, K, D), valid (B, k) bool)``; ``valid`` is False for picks that
        do not cover the query's slots (only when fewer than k sequences cover them).
        """
        k = min(k or self.num_neighbours, self.num_sequences)
        if subgoal_mask is None:
            subgoal_mask = torch.ones(x0_hat.shape[:2], dtype=torch.bool, device=x0_hat.device)
        maskf = subgoal_mask.to(x0_hat.dtype)
        query = (x0_hat * maskf[..., None]).flatten(1)
        bank = self.bank.to(x0_hat.dtype)
        dots = query @ bank.flatten(1).T  # (B, N); bank padding is zero
        bank_norm = (maskf @ self.bank_sq_norms.to(maskf.dtype).T).sqrt()  # bank norm on the query's slots
        sim = dots / (query.norm(dim=1, keepdim=True) * bank_norm).clamp_min(1e-12)
        covers = self._covers(subgoal_mask)
        sim = sim.masked_fill(~covers, float("-inf"))
        top_sim, idx = sim.topk(k, dim=1)
        return bank[idx], torch.isfinite(top_sim)

    def project(
        self,
        z: Tensor,
        x0_hat: Tensor,
        alpha_cumprod: float,
        subgoal_mask: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Project the guided sample ``z`` (B, K, D) at noise level ``alpha_cumprod`` (abar_{l-1})
        onto the local PCA subspace of the forward-diffused neighbours of ``x0_hat``."""
        neighbours, valid = self.nearest_neighbours(x0_hat, subgoal_mask)
        if alpha_cumprod < 1.0:
            noise = torch.randn(neighbours.shape, device=z.device, dtype=z.dtype, generator=generator)
            neighbours = forward_diffuse_to_level(neighbours, noise, alpha_cumprod)
        if subgoal_mask is not None:
            m = subgoal_mask.to(z.dtype)[..., None]
            neighbours = neighbours * m[:, None]
            z = z * m
        mean, basis, _ = local_pca_basis(neighbours.flatten(2), self.variance_retention, weights=valid)
        projected = project_onto_local_subspace(z.flatten(1), mean, basis).view_as(z)
        return projected if subgoal_mask is None else projected * m

    def projection_loss(
        self, z: Tensor, subgoal_mask: Tensor | None = None, sample_weights: Tensor | None = None
    ) -> Tensor:
        """L_projection = mean ||z - P_M(z)||^2 over valid entries, P_M the projection onto the local
        PCA of z's clean nearest successful sequences. Gradients flow into z; neighbour choice and
        basis are constants (they are a lookup). ``sample_weights`` (B,) scale each sequence's
        squared residual."""
        self.validate_coverage(subgoal_mask)
        with torch.no_grad():
            neighbours, valid = self.nearest_neighbours(z.detach(), subgoal_mask)
            if subgoal_mask is not None:
                neighbours = neighbours * subgoal_mask.to(z.dtype)[:, None, :, None]
            mean, basis, _ = local_pca_basis(neighbours.flatten(2), self.variance_retention, weights=valid)
        flat = z.flatten(1) if subgoal_mask is None else (z * subgoal_mask.to(z.dtype)[..., None]).flatten(1)
        sq = (flat - project_onto_local_subspace(flat, mean, basis)).square()
        if sample_weights is not None:
            sq = sq * sample_weights.to(sq.dtype)[:, None]
        if subgoal_mask is None:
            return sq.mean()
        return sq.sum() / (subgoal_mask.sum().clamp_min(1) * z.shape[-1])
