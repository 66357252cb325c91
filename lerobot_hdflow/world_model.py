"""Stage 1 of HDFlow: the RSSM world model with contrastive and inverse-dynamics objectives.

Readings of the paper this module follows (see /work/shared/reference/paper-notes.md):

- **Latent layout (DreamerV3).** "Stochastic 32, deterministic 1024, combined 2048" is read as 32
  categorical variables x 32 classes (a 1024-wide one-hot z_t, straight-through gradients, 1% uniform
  mix) plus a 1024-wide GRU state h_t; planners work on the combined latent [h_t, z_t] (`latent`).
- **Dynamics.** The paper writes h_{t+1} = f(h_t, z_t) with no action. `action_conditioned=False`
  (default) follows that literally; `action_conditioned=True` uses h_{t+1} = f(h_t, z_t, a_t) as in
  Dreamer. Either way the prior is p(z_t | h_t) and the posterior q(z_t | h_t, e_t). The literal
  reading is workable because HDFlow never imagines with the prior: planning happens in latent space
  by the generative planners and actions come from the inverse dynamics model, so the world model
  only filters observations (posterior). Without actions the prior predicts the next latent averaged
  over the data's behaviour (successful and failed), which only shapes the latent through the KL.
- **Objective.** L_WM = reconstruction + KL, with the KL split DreamerV3-style into a dynamics term
  KL(sg(q) || p) and a representation term KL(q || sg(p)), weighted 0.5 / 0.1, each clipped below at
  `free_nats` (1 nat, summed over the 32 variables) so that it gives no gradient once small. The
  reconstruction is the Gaussian log-likelihood up to constants: the squared error summed over each
  feature's dimensions (`recon_reduction="sum"`, DreamerV3's scale; "mean" averages within each
  feature instead), on symlog targets for state vectors, 64 px targets for images and depth.
- **Contrastive loss (InfoNCE).** Anchors are the latents of all valid steps of successful episodes;
  the positive of an anchor is f(z_G) of its own episode; negatives are the latents of all valid
  steps of the failed episodes in the batch. The positive is included in the denominator (standard
  InfoNCE / N-pair form), so the loss is >= 0. A batch without successes or failures gives loss 0
  and `contrastive_active = 0` in the logged dict.
- **Goal latent.** z_G = `encode_goal(goal_obs)`: the filtered latent after observing the goal
  observation held still for `goal_warmup_steps` steps from the initial state (zero actions when
  action-conditioned). The same function is used in stage 2 and at inference, so goals live in the
  same part of latent space during all stages.
- **Loss weights** (paper table): 1.0 * L_WM + 0.1 * L_IDM + 0.1 * L_contrastive; the IDM's gradient
  flows into the world model.
- **Sampling.** In training mode z_t is sampled from the posterior; in eval mode (inference, latent
  dataset generation) it is the posterior mode, so latents are deterministic.
- **`use_rssm=False`**: latents are the encoder features e_t; no KL; reconstruction, IDM and
  contrastive losses are applied to e_t. Not the paper's "w/o RSSM" ablation, which plans on the raw,
  untrained DINOv2 embeddings: here the encoders (and the projection after DINOv2) are trained.

Batches follow LeRobot's layout: obs_seq key -> (B, T, ...), actions (B, T, A) with actions[:, t]
taken at step t, pad_mask (B, T) True beyond the episode end (padding must be a suffix, as LeRobot
pads at the end of an episode), goal_obs key -> (B, ...), episode_success (B,) bool.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from lerobot_hdflow.encoders import ObservationEncoder, mlp, num_conv_stages, resize_images
from lerobot_hdflow.inverse_dynamics import InverseDynamics

State = dict[str, Tensor]
RECON_REDUCTIONS = ("sum", "mean")


def symlog(x: Tensor) -> Tensor:
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: Tensor) -> Tensor:
    return torch.sign(x) * torch.expm1(x.abs())


def unimix_logits(logits: Tensor, unimix: float) -> Tensor:
    """Log-probabilities of (1 - unimix) * softmax(logits) + unimix * uniform over the last dim."""
    if unimix <= 0:
        return torch.log_softmax(logits, dim=-1)
    probs = (1 - unimix) * torch.softmax(logits, dim=-1) + unimix / logits.shape[-1]
    return torch.log(probs)


def straight_through_one_hot(logits: Tensor, sample: bool) -> Tensor:
    """One-hot sample (or mode) over the last dim with straight-through gradients to the probabilities."""
    probs = torch.softmax(logits, dim=-1)
    if sample:
        index = torch.multinomial(probs.reshape(-1, probs.shape[-1]), 1).reshape(probs.shape[:-1])
    else:
        index = probs.argmax(dim=-1)
    one_hot = F.one_hot(index, probs.shape[-1]).to(probs.dtype)
    return one_hot + probs - probs.detach()


def categorical_kl(lhs_logits: Tensor, rhs_logits: Tensor) -> Tensor:
    """KL(lhs || rhs) of (..., S, C) categorical log-probabilities, summed over the S variables."""
    lhs_log = torch.log_softmax(lhs_logits, dim=-1)
    rhs_log = torch.log_softmax(rhs_logits, dim=-1)
    return (lhs_log.exp() * (lhs_log - rhs_log)).sum(dim=(-2, -1))


def kl_balance_loss(
    post_logits: Tensor, prior_logits: Tensor, free_nats: float = 1.0, dyn_scale: float = 0.5,
    rep_scale: float = 0.1,
) -> tuple[Tensor, Tensor, Tensor]:
    """DreamerV3 KL balancing with free nats, per step.

    Returns (loss, dyn_kl, rep_kl), all of shape (...,): loss = dyn_scale * max(free_nats, dyn_kl)
    + rep_scale * max(free_nats, rep_kl), dyn_kl = KL(sg(q) || p) trains the prior, rep_kl =
    KL(q || sg(p)) trains the posterior. Below free_nats a term has zero gradient.
    """
    dyn = categorical_kl(post_logits.detach(), prior_logits)
    rep = categorical_kl(post_logits, prior_logits.detach())
    loss = dyn_scale * dyn.clamp(min=free_nats) + rep_scale * rep.clamp(min=free_nats)
    return loss, dyn, rep


def info_nce_loss(anchors: Tensor, positives: Tensor, negatives: Tensor, temperature: float) -> Tensor:
    """-mean log[exp(sim(a, p)/tau) / (exp(sim(a, p)/tau) + sum_j exp(sim(a, n_j)/tau))].

    anchors, positives (N, d) (row i of positives pairs with anchor i), negatives (M, d); sim is the
    cosine similarity.
    """
    a = F.normalize(anchors, dim=-1)
    pos = (a * F.normalize(positives, dim=-1)).sum(-1, keepdim=True) / temperature
    neg = a @ F.normalize(negatives, dim=-1).T / temperature
    logits = torch.cat([pos, neg], dim=-1)
    return (torch.logsumexp(logits, dim=-1) - pos.squeeze(-1)).mean()


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of values over entries where mask is True (0 when none); masked-out values never leak in."""
    return torch.where(mask, values, 0.0).sum() / mask.sum().clamp(min=1)


class RSSM(nn.Module):
    """Recurrent state-space model: h_t = GRU(h_{t-1}, [z_{t-1}, a_{t-1}]), p(z_t|h_t), q(z_t|h_t, e_t).

    State dict: "deter" (B, deter_dim) = h_t, "stoch" (B, stoch_vars, stoch_classes) one-hot z_t.
    `action_dim=0` makes the recurrence action-free (the paper's h_{t+1} = f(h_t, z_t)).
    """

    def __init__(self, embed_dim: int, action_dim: int = 0, stoch_vars: int = 32, stoch_classes: int = 32,
                 deter_dim: int = 1024, hidden_dim: int = 512, unimix: float = 0.01):
        super().__init__()
        self.action_dim = action_dim
        self.stoch_vars, self.stoch_classes = stoch_vars, stoch_classes
        self.deter_dim = deter_dim
        self.unimix = unimix
        stoch_dim = stoch_vars * stoch_classes
        self.img_in = nn.Sequential(nn.Linear(stoch_dim + action_dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.SiLU())
        self.gru = nn.GRUCell(hidden_dim, deter_dim)
        self.prior_net = mlp(deter_dim, hidden_dim, stoch_dim, 1)
        # The posterior's first layer is split into an h part and an e part so the e part can be
        # computed for a whole sequence in one call before the recurrent loop.
        self.post_embed = nn.Linear(embed_dim, hidden_dim)
        self.post_deter = nn.Linear(deter_dim, hidden_dim, bias=False)
        self.post_out = nn.Sequential(nn.LayerNorm(hidden_dim), nn.SiLU(), nn.Linear(hidden_dim, stoch_dim))

    def initial_state(self, batch_size: int, device: torch.device | None = None) -> State:
        return {
            "deter": torch.zeros(batch_size, self.deter_dim, device=device),
            "stoch": torch.zeros(batch_size, self.stoch_vars, self.stoch_classes, device=device),
        }

    def _logits(self, flat: Tensor) -> Tensor:
        return unimix_logits(flat.unflatten(-1, (self.stoch_vars, self.stoch_classes)), self.unimix)

    def prior_logits(self, deter: Tensor) -> Tensor:
        """(..., deter_dim) -> unimix log-probs (..., S, C) of p(z_t | h_t)."""
        return self._logits(self.prior_net(deter))

    def obs_step(self, state: State, embed_proj: Tensor, prev_action: Tensor | None, sample: bool
                 ) -> tuple[State, Tensor]:
        """One filtering step from (h_{t-1}, z_{t-1}); embed_proj = post_embed(e_t). Returns (state_t, q logits)."""
        x = state["stoch"].flatten(-2)
        if self.action_dim:
            x = torch.cat([x, prev_action], dim=-1)
        deter = self.gru(self.img_in(x), state["deter"])
        logits = self._logits(self.post_out(embed_proj + self.post_deter(deter)))
        return {"deter": deter, "stoch": straight_through_one_hot(logits, sample)}, logits

    def rollout(self, embed: Tensor, actions: Tensor | None, state: State, sample: bool) -> tuple[State, Tensor]:
        """Filter a sequence: embed (B, T, E), actions (B, T, A) (a_{t-1} drives step t; zero before
        the first step). Returns stacked states (B, T, ...) and posterior logits (B, T, S, C)."""
        embed_proj = self.post_embed(embed)
        zero_action = None
        if self.action_dim:
            zero_action = torch.zeros(embed.shape[0], self.action_dim, device=embed.device, dtype=embed.dtype)
        deters, stochs, logits = [], [], []
        for t in range(embed.shape[1]):
            prev_action = None
            if self.action_dim:
                prev_action = zero_action if t == 0 else actions[:, t - 1]
            state, step_logits = self.obs_step(state, embed_proj[:, t], prev_action, sample)
            deters.append(state["deter"])
            stochs.append(state["stoch"])
            logits.append(step_logits)
        return {"deter": torch.stack(deters, 1), "stoch": torch.stack(stochs, 1)}, torch.stack(logits, 1)


class ConvDecoder(nn.Module):
    """Linear to a 4x4 map, then stride-2 transposed convs up to (out_channels, image_size, image_size)."""

    def __init__(self, in_dim: int, out_channels: int, channels: int = 32, image_size: int = 64):
        super().__init__()
        stages = num_conv_stages(image_size)
        widths = [channels * 2 ** (stages - 1 - i) for i in range(stages)]
        self.top_channels = widths[0]
        self.inp = nn.Linear(in_dim, widths[0] * 16)
        layers: list[nn.Module] = []
        for w_in, w_out in zip(widths[:-1], widths[1:], strict=True):
            layers += [nn.ConvTranspose2d(w_in, w_out, 4, stride=2, padding=1), nn.GroupNorm(1, w_out), nn.SiLU()]
        layers.append(nn.ConvTranspose2d(widths[-1], out_channels, 4, stride=2, padding=1))
        self.deconvs = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.deconvs(self.inp(x).view(-1, self.top_channels, 4, 4))


class ObservationDecoder(nn.Module):
    """p(o_t | h_t, z_t): one MLP for all state vectors (symlog space) and one ConvDecoder for all image
    and depth features, stacked along channels (as DreamerV3 decodes all cameras with one network)."""

    def __init__(self, feature_shapes: Mapping[str, Sequence[int]], kinds: Mapping[str, str], latent_dim: int,
                 hidden_dim: int = 512, num_layers: int = 2, cnn_channels: int = 32, image_size: int = 64,
                 reduction: str = "sum"):
        super().__init__()
        if reduction not in RECON_REDUCTIONS:
            raise ValueError(f"Unknown recon_reduction '{reduction}'; valid: {RECON_REDUCTIONS}.")
        self.reduction = reduction
        self.image_size = image_size
        self.state_keys = [k for k in feature_shapes if kinds[k] == "state"]
        self.state_dims = [feature_shapes[k][0] for k in self.state_keys]
        self.image_keys = [k for k in feature_shapes if kinds[k] != "state"]
        self.image_channels = [feature_shapes[k][0] for k in self.image_keys]
        self.state_head = mlp(latent_dim, hidden_dim, sum(self.state_dims), num_layers) if self.state_keys else None
        self.image_head = None
        if self.image_keys:
            self.image_head = ConvDecoder(latent_dim, sum(self.image_channels), cnn_channels, image_size)

    def forward(self, latent: Tensor) -> dict[str, Tensor]:
        """latent (N, D) -> key -> prediction: symlog state (N, D_k) or image (N, C, image_size, image_size)."""
        preds: dict[str, Tensor] = {}
        if self.state_head is not None:
            preds.update(zip(self.state_keys, self.state_head(latent).split(self.state_dims, dim=-1), strict=True))
        if self.image_head is not None:
            images = self.image_head(latent).split(self.image_channels, dim=1)
            preds.update(zip(self.image_keys, images, strict=True))
        return preds

    def targets(self, obs: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """What the decoder is trained to output: symlog states, images resized to image_size."""
        out = {k: symlog(obs[k]) for k in self.state_keys}
        out.update({k: resize_images(obs[k], self.image_size) for k in self.image_keys})
        return out

    def loss(self, latent: Tensor, obs: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """Per-sample squared error (N,) for each key, summed (or averaged) over the feature's dims."""
        preds, targets = self(latent), self.targets(obs)
        reduce = torch.sum if self.reduction == "sum" else torch.mean
        return {k: reduce((preds[k] - targets[k]).pow(2).flatten(1), dim=1) for k in preds}

    def reconstruct(self, latent: Tensor) -> dict[str, Tensor]:
        """Reconstructed observations in input units (states symexp'd; images at image_size)."""
        preds = self(latent)
        return {k: symexp(v) if k in self.state_keys else v for k, v in preds.items()}


class WorldModel(nn.Module):
    """HDFlow's stage-1 world model: encoders -> RSSM -> decoder, plus contrastive head f and IDM.

    Args (paper defaults where the paper gives one; see the module docstring for the readings):
        feature_shapes: observation key -> shape ((D,) states, (3, H, W) RGB, (1, H, W) depth keys).
        action_dim: action width.
        use_rssm: False plans directly on the (trained) encoder features e_t.
        action_conditioned: h_{t+1} = f(h_t, z_t, a_t) instead of the paper's f(h_t, z_t).
        stoch_vars, stoch_classes, deter_dim: latent layout; latent_dim = deter + vars * classes.
        hidden_dim: width of RSSM, decoder and state-encoder MLPs.
        unimix: uniform mixture of the categorical distributions.
        embed_dim: per-feature embedding width of the encoder.
        rgb_backbone, dinov2_model, finetune_dinov2, dinov2_image_size, dinov2_config, cnn_channels,
            cnn_image_size: see `ObservationEncoder`.
        decoder_image_size: resolution of image / depth reconstruction targets.
        recon_reduction: "sum" (log-likelihood scale) or "mean" squared error per feature.
        free_nats, kl_dyn_scale, kl_rep_scale: KL balancing (DreamerV3).
        lambda_wm, lambda_idm, lambda_contrastive: loss weights (paper: 1.0, 0.1, 0.1).
        contrastive_dim, contrastive_temperature: projection head f output width and tau.
        idm_hidden_dim, idm_num_layers: inverse dynamics MLP size.
        idm_max_offset: None for the paper's one-step IDM; k_max for a multi-step one (inverse_dynamics.py).
        idm_successful_only: fit L_IDM on the transitions of successful episodes only (the paper's
            expectation does not name its data; the planners only ever ask the IDM for successful-like
            transitions, and the random actions of failed episodes' noise bursts are noise to it).
        goal_warmup_steps: steps the goal observation is held to obtain z_G.
    """

    def __init__(
        self,
        feature_shapes: Mapping[str, Sequence[int]],
        action_dim: int,
        *,
        use_rssm: bool = True,
        action_conditioned: bool = False,
        stoch_vars: int = 32,
        stoch_classes: int = 32,
        deter_dim: int = 1024,
        hidden_dim: int = 512,
        unimix: float = 0.01,
        embed_dim: int = 256,
        rgb_backbone: str = "dinov2",
        dinov2_model: str = "facebook/dinov2-small",
        finetune_dinov2: bool = False,
        dinov2_image_size: int = 224,
        dinov2_config: Mapping | None = None,
        cnn_channels: int = 32,
        cnn_image_size: int = 64,
        decoder_image_size: int = 64,
        recon_reduction: str = "sum",
        free_nats: float = 1.0,
        kl_dyn_scale: float = 0.5,
        kl_rep_scale: float = 0.1,
        lambda_wm: float = 1.0,
        lambda_idm: float = 0.1,
        lambda_contrastive: float = 0.1,
        contrastive_dim: int = 128,
        contrastive_temperature: float = 0.1,
        idm_hidden_dim: int = 512,
        idm_num_layers: int = 2,
        idm_max_offset: int | None = None,
        idm_successful_only: bool = False,
        goal_warmup_steps: int = 4,
    ):
        super().__init__()
        if action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {action_dim}.")
        if goal_warmup_steps < 1:
            raise ValueError(f"goal_warmup_steps must be >= 1, got {goal_warmup_steps}.")
        if contrastive_temperature <= 0:
            raise ValueError(f"contrastive_temperature must be > 0, got {contrastive_temperature}.")
        self.action_dim = action_dim
        self.use_rssm = use_rssm
        self.action_conditioned = action_conditioned
        self.free_nats, self.kl_dyn_scale, self.kl_rep_scale = free_nats, kl_dyn_scale, kl_rep_scale
        self.lambda_wm, self.lambda_idm, self.lambda_contrastive = lambda_wm, lambda_idm, lambda_contrastive
        self.contrastive_temperature = contrastive_temperature
        self.goal_warmup_steps = goal_warmup_steps
        self.idm_successful_only = idm_successful_only

        self.encoder = ObservationEncoder(
            feature_shapes, embed_dim=embed_dim, rgb_backbone=rgb_backbone, dinov2_model=dinov2_model,
            finetune_dinov2=finetune_dinov2, dinov2_image_size=dinov2_image_size, dinov2_config=dinov2_config,
            state_hidden_dim=hidden_dim,
            cnn_channels=cnn_channels, cnn_image_size=cnn_image_size,
        )
        self.feature_shapes = self.encoder.feature_shapes
        self.rssm = None
        if use_rssm:
            self.rssm = RSSM(self.encoder.out_dim, action_dim if action_conditioned else 0, stoch_vars,
                             stoch_classes, deter_dim, hidden_dim, unimix)
            self.latent_dim = deter_dim + stoch_vars * stoch_classes
        else:
            self.latent_dim = self.encoder.out_dim
        self.decoder = ObservationDecoder(self.feature_shapes, self.encoder.kinds, self.latent_dim, hidden_dim,
                                          cnn_channels=cnn_channels, image_size=decoder_image_size,
                                          reduction=recon_reduction)
        self.contrastive_head = mlp(self.latent_dim, hidden_dim, contrastive_dim, 1)
        self.inverse_dynamics = InverseDynamics(self.latent_dim, action_dim, idm_hidden_dim, idm_num_layers,
                                                idm_max_offset)

    # ----- filtering API -------------------------------------------------------------------------
    def initial_state(self, batch_size: int) -> State:
        """State before any observation: zeros (an all-zero z_{-1} and h_{-1})."""
        device = next(self.parameters()).device
        if self.rssm is None:
            return {"embed": torch.zeros(batch_size, self.latent_dim, device=device)}
        return self.rssm.initial_state(batch_size, device)

    def _sample(self, sample: bool | None) -> bool:
        return self.training if sample is None else sample

    def _zero_action(self, batch_size: int, device: torch.device) -> Tensor:
        return torch.zeros(batch_size, self.action_dim, device=device)

    def _filter_step(self, state: State, embed: Tensor, prev_action: Tensor | None, sample: bool) -> State:
        if self.rssm is None:
            return {"embed": embed}
        if self.action_conditioned and prev_action is None:
            prev_action = self._zero_action(embed.shape[0], embed.device)
        new_state, _ = self.rssm.obs_step(state, self.rssm.post_embed(embed), prev_action, sample)
        return new_state

    def observe_step(self, state: State, obs_t: Mapping[str, Tensor], prev_action: Tensor | None = None,
                     sample: bool | None = None) -> State:
        """One filtering step: state_{t-1}, o_t (key -> (B, ...)), a_{t-1} (B, A) or None (zeros) -> state_t.

        prev_action is ignored unless action_conditioned. sample=None samples z_t in training mode
        and takes the posterior mode in eval mode.
        """
        return self._filter_step(state, self.encoder(obs_t), prev_action, self._sample(sample))

    def encode_sequence(self, obs_seq: Mapping[str, Tensor]) -> Tensor:
        """Encoder features e_t of all frames in one batched call: key -> (B, T, ...) -> (B, T, E)."""
        self.encoder.validate(obs_seq, batch_dims=2)
        first = obs_seq[next(iter(self.feature_shapes))]
        batch, steps = first.shape[:2]
        flat = {k: obs_seq[k].flatten(0, 1) for k in self.feature_shapes}
        return self.encoder.embed(flat).unflatten(0, (batch, steps))

    def _rollout(self, embed: Tensor, actions: Tensor | None, state: State | None, sample: bool
                 ) -> tuple[State, Tensor | None]:
        if self.rssm is None:
            return {"embed": embed}, None
        if self.action_conditioned and actions is None:
            raise ValueError("This world model is action-conditioned: observe() needs actions (B, T, A).")
        if state is None:
            state = self.initial_state(embed.shape[0])
        return self.rssm.rollout(embed, actions, state, sample)

    def observe(self, obs_seq: Mapping[str, Tensor], actions: Tensor | None = None, state: State | None = None,
                sample: bool | None = None) -> State:
        """Filter a sequence: obs_seq key -> (B, T, ...), actions (B, T, A) (a_t taken at step t; the
        action before the first frame counts as zero) -> stacked states key -> (B, T, ...)."""
        states, _ = self._rollout(self.encode_sequence(obs_seq), actions, state, self._sample(sample))
        return states

    def latent(self, state: State) -> Tensor:
        """Planning latent [h, z] (or e_t without RSSM): (B, D) for a state, (B, T, D) for stacked states."""
        if self.rssm is None:
            return state["embed"]
        return torch.cat([state["deter"], state["stoch"].flatten(-2)], dim=-1)

    def encode_goal(self, obs: Mapping[str, Tensor], sample: bool | None = None) -> Tensor:
        """z_G (B, D): filtered latent after holding the goal observation for goal_warmup_steps steps."""
        embed = self.encoder(obs)
        if self.rssm is None:
            return embed
        sample = self._sample(sample)
        state = self.initial_state(embed.shape[0])
        zero_action = self._zero_action(embed.shape[0], embed.device) if self.action_conditioned else None
        embed_proj = self.rssm.post_embed(embed)  # the held observation is encoded once
        for _ in range(self.goal_warmup_steps):
            state, _ = self.rssm.obs_step(state, embed_proj, zero_action, sample)
        return self.latent(state)

    def decode(self, latent: Tensor) -> dict[str, Tensor]:
        """Reconstructed observations (N, ...) from latents (N, D), for inspection and plots."""
        return self.decoder.reconstruct(latent)

    # ----- training objective --------------------------------------------------------------------
    def _check_batch(self, actions: Tensor, pad_mask: Tensor, episode_success: Tensor, goal_obs: Mapping) -> None:
        if pad_mask.dtype != torch.bool or pad_mask.dim() != 2:
            raise ValueError(f"pad_mask must be a (B, T) bool tensor, got {tuple(pad_mask.shape)} {pad_mask.dtype}.")
        batch, steps = pad_mask.shape
        if tuple(actions.shape) != (batch, steps, self.action_dim):
            raise ValueError(f"actions must have shape {(batch, steps, self.action_dim)}, got {tuple(actions.shape)}.")
        if episode_success.dtype != torch.bool or tuple(episode_success.shape) != (batch,):
            raise ValueError(f"episode_success must be a ({batch},) bool tensor, got "
                             f"{tuple(episode_success.shape)} {episode_success.dtype}.")
        if not torch.isfinite(actions).all():
            raise ValueError("actions contain NaN or infinite values.")
        if steps > 1 and bool((pad_mask[:, :-1] & ~pad_mask[:, 1:]).any()):
            raise ValueError("pad_mask has padded steps before valid ones; padding must only follow the episode end.")
        missing = [k for k in self.feature_shapes if k not in goal_obs]
        if missing:
            raise ValueError(f"goal_obs is missing features {missing}.")

    def _contrastive(self, latents: Tensor, goal_latents: Tensor, valid: Tensor, success: Tensor
                     ) -> tuple[Tensor, int, int]:
        anchor_mask = valid & success[:, None]
        negative_mask = valid & ~success[:, None]
        num_anchors, num_negatives = int(anchor_mask.sum()), int(negative_mask.sum())
        if num_anchors == 0 or num_negatives == 0:
            return latents.new_zeros(()), num_anchors, num_negatives
        f = self.contrastive_head
        positives = goal_latents[:, None].expand_as(latents)[anchor_mask]
        loss = info_nce_loss(f(latents[anchor_mask]), f(positives), f(latents[negative_mask]),
                             self.contrastive_temperature)
        return loss, num_anchors, num_negatives

    def loss(self, obs_seq: Mapping[str, Tensor], actions: Tensor, pad_mask: Tensor, goal_obs: Mapping[str, Tensor],
             episode_success: Tensor) -> tuple[Tensor, dict[str, float]]:
        """Total stage-1 loss and a dict of floats with every term.

        Returns (loss, terms) with loss = lambda_wm * (recon + kl) + lambda_idm * idm + lambda_contrastive
        * contrastive; terms has "loss", "wm", "recon", "recon/<key>", "kl" (balanced, weighted),
        "kl_dyn", "kl_rep" (raw KL in nats), "idm", "contrastive", "contrastive_active" (1.0 when the
        batch had both successes and failures), "contrastive_anchors", "contrastive_negatives".
        Padded steps (pad_mask True) are excluded from every term.
        """
        self._check_batch(actions, pad_mask, episode_success, goal_obs)
        valid = ~pad_mask
        embed = self.encode_sequence(obs_seq)
        states, post_logits = self._rollout(embed, actions, None, self._sample(None))
        latents = self.latent(states)

        # Decode only the valid steps: padded frames cost nothing and cannot leak in.
        recon_terms = self.decoder.loss(latents[valid], {k: obs_seq[k][valid] for k in self.feature_shapes})
        num_valid = valid.sum().clamp(min=1)
        recon_terms = {k: v.sum() / num_valid for k, v in recon_terms.items()}
        recon = torch.stack(list(recon_terms.values())).sum()
        zero = latents.new_zeros(())
        kl, kl_dyn, kl_rep = zero, zero, zero
        if self.rssm is not None:
            kl_step, dyn_step, rep_step = kl_balance_loss(
                post_logits, self.rssm.prior_logits(states["deter"]), self.free_nats, self.kl_dyn_scale,
                self.kl_rep_scale)
            kl, kl_dyn, kl_rep = (masked_mean(x, valid) for x in (kl_step, dyn_step, rep_step))
        wm = recon + kl

        idm_valid = valid & episode_success[:, None] if self.idm_successful_only else valid
        idm = self.inverse_dynamics.loss(latents, actions, idm_valid)
        goal_latents = self.encode_goal(goal_obs)
        contrastive, num_anchors, num_negatives = self._contrastive(latents, goal_latents, valid, episode_success)

        total = self.lambda_wm * wm + self.lambda_idm * idm + self.lambda_contrastive * contrastive
        names = ["loss", "wm", "recon", "kl", "kl_dyn", "kl_rep", "idm", "contrastive"]
        values = [total, wm, recon, kl, kl_dyn, kl_rep, idm, contrastive]
        names += [f"recon/{k}" for k in recon_terms]
        values += list(recon_terms.values())
        terms = dict(zip(names, torch.stack([v.detach() for v in values]).tolist(), strict=True))  # one sync
        active = num_anchors > 0 and num_negatives > 0
        terms.update(contrastive_active=float(active), contrastive_anchors=float(num_anchors),
                     contrastive_negatives=float(num_negatives))
        return total, terms
