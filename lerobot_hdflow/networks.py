"""Transformer backbones of the planners and the energy model (one block implementation, shared).

``ContextTransformer`` runs a token sequence (subgoals or a dense segment) behind a few context
tokens (e.g. z_start, z_goal). Each block is conditioned with adaLN-Zero (DiT, Peebles & Xie 2023)
on a vector made from the pooled context plus, for generators, an embedding of the diffusion
timestep / flow time. Context therefore enters twice: as tokens the sequence attends to, and as the
adaLN conditioning. Classifier-free guidance replaces the context by a learned null context.

``SequenceDenoiser`` adds a zero-initialised output head predicting noise (DDPM) or velocity
(rectified flow) per token; the energy model pools the hidden states to a scalar.

Samplers call a network many times with the same context, and DDPM samplers at timesteps known in
advance: ``ContextTransformer.condition`` computes the context tokens and every block's adaLN
modulation once (for a whole schedule of timesteps in one batched pass per layer), and
``forward(..., conditioning=...)`` then runs only the token pass. The result equals the plain
forward up to floating-point rounding.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn


def sinusoidal_frequencies(dim: int, max_period: float = 10000.0) -> Tensor:
    half = dim // 2
    return torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32) / half)


def sinusoidal_embedding(values: Tensor, dim: int, max_period: float = 10000.0, freqs: Tensor | None = None) -> Tensor:
    """Sinusoidal features of ``values`` (any shape) -> (*values.shape, dim); pass precomputed
    ``freqs`` (sinusoidal_frequencies) to skip rebuilding them on every call."""
    if freqs is None:
        freqs = sinusoidal_frequencies(dim, max_period).to(values.device)
    args = values.float()[..., None] * freqs
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = F.pad(emb, (0, 1))
    return emb


def masked_mse(pred: Tensor, target: Tensor, mask: Tensor | None) -> Tensor:
    """Mean squared error over the valid tokens of (B, S, D) tensors (mask (B, S) bool)."""
    if mask is None:
        return F.mse_loss(pred, target)
    weights = mask.to(pred.dtype)[..., None]
    return ((pred - target).square() * weights).sum() / (weights.sum() * pred.shape[-1]).clamp_min(1.0)


def _modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    return x * (1.0 + scale[:, None]) + shift[:, None]


class Conditioning(NamedTuple):
    """The part of a ContextTransformer forward that depends on (context, timestep) only.

    context_tokens (B, C, h); block_modulations one (..., B, 6h) tensor per block and final_modulation
    (..., B, 2h), where the optional leading dim indexes the steps of a schedule (see ``at``);
    timestep: what it was built for, (B,) or (S, B), None without time conditioning.
    """

    context_tokens: Tensor
    block_modulations: tuple[Tensor, ...]
    final_modulation: Tensor
    timestep: Tensor | None = None

    def at(self, step: int) -> Conditioning:
        """The conditioning of one step of a schedule-wide conditioning (views, no copies)."""
        return Conditioning(
            self.context_tokens, tuple(m[step] for m in self.block_modulations), self.final_modulation[step],
            None if self.timestep is None else self.timestep[step],
        )


class TransformerBlock(nn.Module):
    """Pre-norm self-attention + MLP block with adaLN-Zero modulation from a conditioning vector."""

    def __init__(self, hidden_dim: int, num_heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0):
        super().__init__()
        if hidden_dim % num_heads:
            raise ValueError(f"hidden_dim ({hidden_dim}) must be divisible by num_heads ({num_heads}).")
        self.num_heads = num_heads
        self.dropout = dropout
        self.norm1 = nn.LayerNorm(hidden_dim, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(hidden_dim, 3 * hidden_dim)
        self.attn_out = nn.Linear(hidden_dim, hidden_dim)
        self.norm2 = nn.LayerNorm(hidden_dim, elementwise_affine=False, eps=1e-6)
        mlp_dim = int(hidden_dim * mlp_ratio)
        self.mlp = nn.Sequential(
            nn.Linear(hidden_dim, mlp_dim), nn.GELU(approximate="tanh"), nn.Dropout(dropout),
            nn.Linear(mlp_dim, hidden_dim),
        )
        # adaLN-Zero: shift/scale/gate for attention and MLP; zero init makes the block the identity.
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden_dim, 6 * hidden_dim))
        nn.init.zeros_(self.modulation[1].weight)
        nn.init.zeros_(self.modulation[1].bias)

    def forward(self, x: Tensor, modulation: Tensor, attn_mask: Tensor | None = None) -> Tensor:
        """x (B,S,h); modulation (B,6h) = self.modulation(cond) for the conditioning vector cond (B,h);
        attn_mask (B,1,1,S) bool (True = may be attended) or None."""
        shift1, scale1, gate1, shift2, scale2, gate2 = modulation.chunk(6, dim=-1)
        b, s, h = x.shape
        qkv = self.qkv(_modulate(self.norm1(x), shift1, scale1))
        q, k, v = qkv.view(b, s, 3, self.num_heads, h // self.num_heads).permute(2, 0, 3, 1, 4)
        attn = F.scaled_dot_product_attention(
            q, k, v, attn_mask=attn_mask, dropout_p=self.dropout if self.training else 0.0
        )
        x = x + gate1[:, None] * self.attn_out(attn.transpose(1, 2).reshape(b, s, h))
        x = x + gate2[:, None] * self.mlp(_modulate(self.norm2(x), shift2, scale2))
        return x


class ContextTransformer(nn.Module):
    """[context tokens ; sequence tokens] -> conditioned transformer -> sequence hidden states.

    Args:
        token_dim: size of each sequence token and of each context vector (the latent size).
        max_seq_len: longest sequence (K subgoals or H segment steps) the positional table covers.
        num_context_tokens: number of context vectors (2: z_start and z_goal / z_end).
        use_time: add a timestep embedding to the adaLN conditioning (generators); the energy
            model conditions on context only.
    """

    def __init__(
        self,
        token_dim: int,
        max_seq_len: int,
        num_context_tokens: int = 2,
        hidden_dim: int = 512,
        num_layers: int = 4,
        num_heads: int = 8,
        mlp_ratio: float = 4.0,
        dropout: float = 0.0,
        use_time: bool = True,
    ):
        super().__init__()
        self.hidden_dim = hidden_dim
        self.max_seq_len = max_seq_len
        self.num_context_tokens = num_context_tokens
        self.use_time = use_time
        self.token_in = nn.Linear(token_dim, hidden_dim)
        self.context_in = nn.Linear(token_dim, hidden_dim)
        self.context_type = nn.Parameter(torch.randn(num_context_tokens, hidden_dim) * 0.02)
        self.context_cond = nn.Sequential(
            nn.Linear(num_context_tokens * token_dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim)
        )
        # Learned "no context" for classifier-free guidance, substituted for the raw context vectors.
        self.null_context = nn.Parameter(torch.zeros(num_context_tokens, token_dim))
        if use_time:
            self.register_buffer("time_freqs", sinusoidal_frequencies(hidden_dim), persistent=False)
            self.time_mlp = nn.Sequential(
                nn.Linear(hidden_dim, hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, hidden_dim)
            )
        self.register_buffer(
            "positions",
            sinusoidal_embedding(torch.arange(max_seq_len), hidden_dim, max_period=max(10000.0, 4.0 * max_seq_len)),
            persistent=False,
        )
        self.blocks = nn.ModuleList(
            TransformerBlock(hidden_dim, num_heads, mlp_ratio, dropout) for _ in range(num_layers)
        )
        self.final_norm = nn.LayerNorm(hidden_dim, elementwise_affine=False, eps=1e-6)
        self.final_modulation = nn.Sequential(nn.SiLU(), nn.Linear(hidden_dim, 2 * hidden_dim))
        nn.init.zeros_(self.final_modulation[1].weight)
        nn.init.zeros_(self.final_modulation[1].bias)

    def encode_context(self, context: Tensor, drop_context: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """The timestep-independent part of ``condition``: (context tokens (B,C,h), pooled context (B,h)) of
        context (B,C,D); drop_context (B,) bool selects the learned null context (classifier-free guidance)."""
        if drop_context is not None:
            context = torch.where(drop_context[:, None, None], self.null_context.to(context.dtype), context)
        return self.context_in(context) + self.context_type, self.context_cond(context.flatten(1))

    def condition(
        self,
        context: Tensor | None = None,
        timestep: Tensor | None = None,
        drop_context: Tensor | None = None,
        encoded: tuple[Tensor, Tensor] | None = None,
    ) -> Conditioning:
        """Context tokens and adaLN modulations for context (B,C,D) (or its ``encode_context`` output
        ``encoded``) at timestep (B,), or at every step of a schedule with timestep (S, B): then each layer
        runs once over all S * B conditioning vectors, and ``Conditioning.at(j)`` picks step j."""
        tokens, cond = self.encode_context(context, drop_context) if encoded is None else encoded
        if self.use_time:
            if timestep is None:
                raise ValueError("This transformer is time-conditioned: pass timestep.")
            cond = cond + self.time_mlp(sinusoidal_embedding(timestep, self.hidden_dim, freqs=self.time_freqs))
        return Conditioning(
            tokens,
            tuple(block.modulation(cond) for block in self.blocks),
            self.final_modulation(cond),
            timestep if self.use_time else None,
        )

    def forward(
        self,
        x: Tensor,
        context: Tensor | None = None,
        timestep: Tensor | None = None,
        mask: Tensor | None = None,
        drop_context: Tensor | None = None,
        conditioning: Conditioning | None = None,
    ) -> Tensor:
        """x (B,S,D); context (B,C,D); timestep (B,) float (diffusion step, or flow time x 1000);
        mask (B,S) bool, True = real token (padded tokens are never attended to);
        drop_context (B,) bool, True = use the learned null context (classifier-free guidance);
        or, instead of context / timestep / drop_context, their precomputed ``conditioning`` (one step's).
        Returns hidden states of the sequence tokens, (B,S,hidden_dim)."""
        b, s, _ = x.shape
        if s > self.max_seq_len:
            raise ValueError(f"Sequence length {s} exceeds max_seq_len={self.max_seq_len}.")
        if conditioning is None:
            if context is None:
                raise ValueError("Pass the context (or its precomputed conditioning).")
            conditioning = self.condition(context, timestep, drop_context)
        tokens = torch.cat([conditioning.context_tokens, self.token_in(x) + self.positions[:s]], dim=1)
        attn_mask = None
        if mask is not None:
            ctx_valid = mask.new_ones(b, self.num_context_tokens)
            attn_mask = torch.cat([ctx_valid, mask], dim=1)[:, None, None, :]
        for block, modulation in zip(self.blocks, conditioning.block_modulations, strict=True):
            tokens = block(tokens, modulation, attn_mask)
        shift, scale = conditioning.final_modulation.chunk(2, dim=-1)
        return _modulate(self.final_norm(tokens[:, self.num_context_tokens :]), shift, scale)


class SequenceDenoiser(nn.Module):
    """ContextTransformer + zero-initialised per-token head: eps_theta (DDPM) or v_theta (flow).

    The high-level DiT (subgoal sequence, context (z_start, z_goal)), the low-level rectified-flow
    transformer (H-step segment, context (z_{k-1}, z_k)) and the flat-diffusion ablation (whole
    trajectory, context (z_start, z_goal)) are all this module with different lengths.
    """

    def __init__(
        self,
        token_dim: int,
        max_seq_len: int,
        num_context_tokens: int = 2,
        hidden_dim: int = 512,
        num_layers: int = 4,
        num_heads: int = 8,
        mlp_ratio: float = 4.0,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.backbone = ContextTransformer(
            token_dim, max_seq_len, num_context_tokens, hidden_dim, num_layers, num_heads, mlp_ratio, dropout,
            use_time=True,
        )
        self.head = nn.Linear(hidden_dim, token_dim)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def encode_context(self, context: Tensor, drop_context: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """See ContextTransformer.encode_context (for samplers whose timesteps are not known in advance)."""
        return self.backbone.encode_context(context, drop_context)

    def condition(
        self,
        context: Tensor | None = None,
        timestep: Tensor | None = None,
        drop_context: Tensor | None = None,
        encoded: tuple[Tensor, Tensor] | None = None,
    ) -> Conditioning:
        """Precomputed conditioning for ``forward(..., conditioning=...)``; see ContextTransformer.condition."""
        return self.backbone.condition(context, timestep, drop_context, encoded)

    def forward(
        self,
        x: Tensor,
        timestep: Tensor | None = None,
        context: Tensor | None = None,
        mask: Tensor | None = None,
        drop_context: Tensor | None = None,
        conditioning: Conditioning | None = None,
    ) -> Tensor:
        return self.head(self.backbone(x, context, timestep, mask, drop_context, conditioning))
