"""High-level planner: conditional generator of K latent subgoals given c = (z_start, z_goal).

generator="diffusion" (HDFlow): DDPM with a DiT (``prediction_type``: the noise, as the paper, or the clean
subgoals; guidance and projection use the noise estimate either way), classifier-free guidance, and the
two-step manifold-aware EBM guidance of the paper at inference:
  Step 1 (guided sampling): z_temp ~ N(mu_theta(z_l) - w_ebm * Sigma_l * grad_z E(z_l | c), Sigma_l).
    The sign follows the stated intent (paper-notes item 3): p(success | z) ~ exp(-E), so the mean
    moves towards LOWER energy; the printed "+" would climb the energy. The gradient is taken at
    the noisy z_l, as printed.
  Step 2 (manifold projection): z_{l-1} = P(z_temp), see ManifoldProjector, on the steps
    l in [L/3, 2L/3] of the L inference steps (the middle third; the interval is symmetric, so
    counting l up or down gives the same steps). The Tweedie estimate of the clean plan that picks
    the k nearest successful sequences (``projection_denoiser``):
    "reverse_step" (default): the estimate the reverse step itself is built on,
      x0_hat = (z_l - sqrt(1 - abar_l) eps_cfg(z_l)) / sqrt(abar_l), from the step's own CFG noise
      prediction. The estimate only selects which neighbours span the local subspace (paper-notes
      item 4; it never enters the projected sample, which is P(z_temp) with the noised neighbours'
      mean and basis), and this is the same posterior-mean estimate of the clean plan one respaced
      step earlier, so it costs no network call.
    "guided_sample" (the printed formula): x0_hat = (z_temp - sqrt(1 - abar_{l-1}) eps(z_temp, l-1, c))
      / sqrt(abar_{l-1}), one extra conditional denoiser call on each projected step (a third of the
      steps; measured in benchmarks/planning_latency.py as the hdflow-literal variant).
generator="flow" (the paper's hf ablation): rectified flow over the subgoal sequence with the
same CFG on the velocity; EBM guidance and projection are not defined for it and raise.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_hdflow.diffusion import (
    PREDICTION_TYPES,
    DDPMSchedule,
    ddpm_reverse_loop,
    noise_from_prediction,
    q_sample,
    tweedie_at_level,
    tweedie_estimate,
)
from lerobot_hdflow.energy_model import EnergyModel
from lerobot_hdflow.networks import Conditioning, SequenceDenoiser, masked_mse
from lerobot_hdflow.ode_solvers import FLOW_TIME_SCALE, ODE_METHODS, integrate, rectified_flow_interpolation

GENERATORS = ("diffusion", "flow")


def _energy_function(energy_model, subgoal_mask: Tensor | None, z_start: Tensor, z_goal: Tensor):
    """x -> energy (B,) along one sampling chain: an EnergyModel with its context conditioning computed once,
    or any callable ``f(subgoals, mask, z_start, z_goal)``."""
    if isinstance(energy_model, EnergyModel):
        conditioning = energy_model.condition(z_start, z_goal)
        return lambda x: energy_model(x, subgoal_mask, conditioning=conditioning)
    return lambda x: energy_model(x, subgoal_mask, z_start, z_goal)


def projection_step_flags(num_inference_steps: int, window: tuple[float, float]) -> list[bool]:
    """flags[j] is True when the step from inference index j (paper l = j + 1) projects."""
    lo, hi = window
    return [lo * num_inference_steps <= j + 1 <= hi * num_inference_steps for j in range(num_inference_steps)]


class HighLevelPlanner(nn.Module):
    """Conditional subgoal generator (see module docstring for the paper readings).

    Args (paper defaults): latent_dim D; max_subgoals K (slots, a mask marks unused ones);
        generator "diffusion" | "flow"; DiT size; DDPM schedule (1000 linear-beta train steps,
        100 respaced inference steps); cfg_dropout (context dropped in training), cfg_scale w;
        ebm_scale w_ebm; projection_window (fractions of the inference steps that project);
        projection_denoiser: "reverse_step" (default: reuse this step's CFG noise prediction at z_l,
        free) or "guided_sample" (the printed formula: Tweedie of z_temp at level l-1, one extra
        conditional network call per projected step), see the module docstring; projection_loss_source: "tweedie" (cheap
        one-step Tweedie estimate of the noised training sample, default; paper-notes item 5) or
        "sample" (differentiable full sampling chain without guidance: expensive);
        flow_ode_* (solver, steps, dopri5 tolerances and evaluation cap) for generator="flow".
    """

    def __init__(
        self,
        latent_dim: int,
        max_subgoals: int,
        generator: str = "diffusion",
        num_layers: int = 4,
        num_heads: int = 8,
        hidden_dim: int = 512,
        mlp_ratio: float = 4.0,
        dropout: float = 0.0,
        num_train_steps: int = 1000,
        num_inference_steps: int = 100,
        beta_start: float = 1e-4,
        beta_end: float = 2e-2,
        cfg_dropout: float = 0.1,
        cfg_scale: float = 2.0,
        ebm_scale: float = 0.1,
        projection_window: tuple[float, float] = (1 / 3, 2 / 3),
        projection_denoiser: str = "reverse_step",
        projection_loss_source: str = "tweedie",
        flow_ode_method: str = "dopri5",
        flow_ode_steps: int = 20,
        flow_ode_rtol: float = 1e-3,
        flow_ode_atol: float = 1e-4,
        flow_ode_max_evals: int = 1000,
        prediction_type: str = "epsilon",
    ):
        super().__init__()
        if generator not in GENERATORS:
            raise ValueError(f"Unknown high-level generator {generator!r}; choose one of {GENERATORS}.")
        if not 0.0 <= cfg_dropout < 1.0:
            raise ValueError(f"cfg_dropout must be in [0, 1), got {cfg_dropout}.")
        if projection_denoiser not in ("guided_sample", "reverse_step"):
            raise ValueError(f"projection_denoiser must be 'guided_sample' or 'reverse_step', got {projection_denoiser!r}.")
        if prediction_type not in PREDICTION_TYPES:
            raise ValueError(f"prediction_type must be one of {PREDICTION_TYPES}, got {prediction_type!r}.")
        if projection_loss_source not in ("tweedie", "sample"):
            raise ValueError(f"projection_loss_source must be 'tweedie' or 'sample', got {projection_loss_source!r}.")
        if flow_ode_method not in ODE_METHODS:
            raise ValueError(f"Unknown ODE method {flow_ode_method!r}; choose one of {ODE_METHODS}.")
        if not 0.0 <= projection_window[0] <= projection_window[1] <= 1.0:
            raise ValueError(f"projection_window must satisfy 0 <= lo <= hi <= 1, got {projection_window}.")
        self.latent_dim = latent_dim
        self.max_subgoals = max_subgoals
        self.generator = generator
        self.cfg_dropout = cfg_dropout
        self.cfg_scale = cfg_scale
        self.ebm_scale = ebm_scale
        self.projection_denoiser = projection_denoiser
        self.prediction_type = prediction_type
        self.projection_loss_source = projection_loss_source
        self.flow_ode_method = flow_ode_method
        self.flow_ode_steps = flow_ode_steps
        self.flow_ode_tolerances = {"rtol": flow_ode_rtol, "atol": flow_ode_atol, "max_evals": flow_ode_max_evals}
        self.denoiser = SequenceDenoiser(
            latent_dim, max_subgoals, 2, hidden_dim, num_layers, num_heads, mlp_ratio, dropout
        )
        self.schedule = DDPMSchedule(num_train_steps, beta_start, beta_end, num_inference_steps)
        self.projection_flags = projection_step_flags(num_inference_steps, projection_window)

    # ------------------------------------------------------------------ training
    def _check_inputs(self, z_start: Tensor, z_goal: Tensor, subgoal_mask: Tensor | None) -> None:
        b = z_start.shape[0]
        if tuple(z_start.shape) != (b, self.latent_dim) or tuple(z_goal.shape) != (b, self.latent_dim):
            raise ValueError(
                f"z_start and z_goal must be (B, {self.latent_dim}), got {tuple(z_start.shape)} and {tuple(z_goal.shape)}."
            )
        if subgoal_mask is not None and tuple(subgoal_mask.shape) != (b, self.max_subgoals):
            raise ValueError(f"subgoal_mask must be (B, {self.max_subgoals}), got {tuple(subgoal_mask.shape)}.")

    def loss(
        self,
        subgoals: Tensor,
        subgoal_mask: Tensor | None,
        z_start: Tensor,
        z_goal: Tensor,
        projector=None,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """L_HL (noise MSE for diffusion, velocity MSE for flow) over valid subgoals, with the context
        dropped for a ``cfg_dropout`` share of the batch.

        Returns ``(loss, extras)``; extras["denoised_estimate"] is the differentiable one-step
        estimate of the clean subgoals (Tweedie for diffusion, x_u + (1 - u) v for flow), and with a
        ``projector`` extras["projection_loss"] is L_projection (weight it with lambda_proj): the
        projection residual of that estimate, weighted per sample by abar_t for diffusion (a choice:
        high-noise Tweedie estimates are mostly amplified noise), or of a full differentiable sample
        with projection_loss_source="sample" (unweighted)."""
        if tuple(subgoals.shape[1:]) != (self.max_subgoals, self.latent_dim):
            raise ValueError(f"subgoals must be (B, {self.max_subgoals}, {self.latent_dim}), got {tuple(subgoals.shape)}.")
        self._check_inputs(z_start, z_goal, subgoal_mask)
        b, device = subgoals.shape[0], subgoals.device
        if subgoal_mask is not None:
            subgoals = subgoals * subgoal_mask.to(subgoals.dtype)[..., None]
        context = torch.stack([z_start, z_goal], dim=1)
        drop = torch.rand(b, device=device, generator=generator) < self.cfg_dropout
        noise = torch.randn(subgoals.shape, device=device, dtype=subgoals.dtype, generator=generator)
        if self.generator == "diffusion":
            t = self.schedule.sample_timesteps(b, device, generator)
            x_t = q_sample(self.schedule, subgoals, t, noise)
            out = self.denoiser(x_t, t.float(), context, subgoal_mask, drop)
            if self.prediction_type == "sample":
                loss, estimate = masked_mse(out, subgoals, subgoal_mask), out
            else:
                loss, estimate = masked_mse(out, noise, subgoal_mask), tweedie_estimate(self.schedule, x_t, t, out)
            # Weighted by abar_t: at high noise the estimate is about the mean of many plans, which need
            # not lie on the manifold (and an eps-prediction's Tweedie estimate amplifies its errors by
            # sqrt((1 - abar) / abar), about 150 at t = T). README: the effective lambda_proj.
            weights = self.schedule.alphas_cumprod[t]
        else:
            u = torch.rand(b, device=device, generator=generator)
            x_u, target = rectified_flow_interpolation(noise, subgoals, u)
            v = self.denoiser(x_u, u * FLOW_TIME_SCALE, context, subgoal_mask, drop)
            loss = masked_mse(v, target, subgoal_mask)
            estimate = x_u + (1.0 - u.to(v.dtype))[:, None, None] * v
            weights = None  # x_u + (1 - u) v amplifies velocity errors by at most 1
        if subgoal_mask is not None:
            estimate = estimate * subgoal_mask.to(estimate.dtype)[..., None]
        extras = {"denoised_estimate": estimate}
        if projector is not None:
            if self.projection_loss_source == "sample":
                estimate = self._sample(z_start, z_goal, subgoal_mask, None, 0.0, None, generator, self.cfg_scale)
                weights = None
            extras["projection_loss"] = projector.projection_loss(estimate, subgoal_mask, weights)
        return loss, extras

    # ------------------------------------------------------------------ sampling
    def _guided_prediction(self, x: Tensor, conditioning: Conditioning, mask2: Tensor | None, cfg_scale: float) -> Tensor:
        """CFG prediction from ONE batched forward over [conditional ; unconditional] (conditioning of both halves)."""
        out = self.denoiser(torch.cat([x, x]), mask=mask2, conditioning=conditioning)
        cond, uncond = out.chunk(2)
        if cfg_scale == 1.0:
            return cond
        return torch.lerp(uncond, cond, cfg_scale)  # uncond + w (cond - uncond)

    @torch.no_grad()
    def sample(
        self,
        z_start: Tensor,
        z_goal: Tensor,
        subgoal_mask: Tensor | None = None,
        energy_model=None,
        ebm_scale: float | None = None,
        projector=None,
        generator: torch.Generator | None = None,
        cfg_scale: float | None = None,
    ) -> Tensor:
        """Sample subgoals (B, K, D) for context (z_start, z_goal) (B, D); padded slots are zero.

        ``energy_model`` (an EnergyModel, or any ``f(subgoals, mask, z_start, z_goal) -> (B,)``) enables
        EBM guidance (scale ``ebm_scale``, default the constructor's), ``projector`` (a ManifoldProjector)
        enables manifold projection; both only for generator="diffusion". Runs under no_grad (not
        inference_mode, so outputs stay usable in later autograd code); only the energy gradient
        is computed with grad enabled. The context's share of every network call (context tokens and,
        for the DDPM's known timesteps, every layer's adaLN modulation) is computed once per call.
        """
        self._check_inputs(z_start, z_goal, subgoal_mask)
        if self.generator == "flow" and (energy_model is not None or projector is not None):
            raise ValueError(
                "EBM guidance and manifold projection are defined for the diffusion high-level planner "
                "only (Step 1 shifts the DDPM reverse mean by its covariance); use generator='diffusion' "
                "or sample the flow planner without energy_model/projector."
            )
        if projector is not None:
            projector.validate_coverage(subgoal_mask)
        ebm_scale = self.ebm_scale if ebm_scale is None else ebm_scale
        cfg_scale = self.cfg_scale if cfg_scale is None else cfg_scale
        return self._sample(z_start, z_goal, subgoal_mask, energy_model, ebm_scale, projector, generator, cfg_scale)

    def _sample(self, z_start, z_goal, subgoal_mask, energy_model, ebm_scale, projector, generator, cfg_scale) -> Tensor:
        b = z_start.shape[0]
        shape = (b, self.max_subgoals, self.latent_dim)
        context = torch.stack([z_start, z_goal], dim=1)
        context2 = torch.cat([context, context])
        drop2 = torch.arange(2 * b, device=z_start.device) >= b
        mask2 = None if subgoal_mask is None else torch.cat([subgoal_mask, subgoal_mask])
        maskf = None if subgoal_mask is None else subgoal_mask.to(z_start.dtype)[..., None]
        x = torch.randn(shape, device=z_start.device, dtype=z_start.dtype, generator=generator)
        if maskf is not None:
            x = x * maskf

        if self.generator == "flow":
            encoded = self.denoiser.encode_context(context2, drop2)  # ODE times are not known in advance

            def velocity(x_u: Tensor, u: float) -> Tensor:
                ts = torch.full((2 * b,), u * FLOW_TIME_SCALE, device=x_u.device)
                conditioning = self.denoiser.condition(timestep=ts, encoded=encoded)
                v = self._guided_prediction(x_u, conditioning, mask2, cfg_scale)
                return v if maskf is None else v * maskf

            return integrate(velocity, x, self.flow_ode_method, self.flow_ode_steps, **self.flow_ode_tolerances)

        sched = self.schedule
        timesteps = sched.inference_timesteps[:, None]  # (L, 1): every step's timestep, known in advance
        conditioning = self.denoiser.condition(context2, timesteps.expand(-1, 2 * b), drop2)
        cache: dict[str, Tensor] = {}

        def predict_noise(x_l: Tensor, j: int) -> Tensor:
            eps = noise_from_prediction(x_l, self._guided_prediction(x_l, conditioning.at(j), mask2, cfg_scale),
                                        sched.reverse_steps[j].alpha_cumprod, self.prediction_type)
            cache["eps"] = eps
            return eps

        energy = None if energy_model is None else _energy_function(energy_model, subgoal_mask, z_start, z_goal)

        def energy_mean_shift(x_l: Tensor, j: int) -> Tensor:
            variance = sched.reverse_steps[j].variance
            with torch.enable_grad():
                x_req = x_l.detach().requires_grad_(True)
                (grad,) = torch.autograd.grad(energy(x_req).sum(), x_req)
            shift = (-ebm_scale * variance) * grad  # towards lower energy
            return shift if maskf is None else shift * maskf

        literal_tweedie = projector is not None and self.projection_denoiser == "guided_sample"
        # The literal reading's extra call is conditional only (no CFG), at the previous step's timestep.
        conditioning_cond = self.denoiser.condition(context, timesteps.expand(-1, b)) if literal_tweedie else None

        def project(x_prev: Tensor, x_l: Tensor, j: int) -> Tensor:
            if maskf is not None:
                x_prev = x_prev * maskf
            if projector is None or not self.projection_flags[j] or j == 0:
                return x_prev
            step = sched.reverse_steps[j]
            if literal_tweedie:
                prediction = self.denoiser(x_prev, mask=subgoal_mask, conditioning=conditioning_cond.at(j - 1))
                eps_prev = noise_from_prediction(x_prev, prediction, step.alpha_cumprod_prev, self.prediction_type)
                x0_hat = tweedie_at_level(x_prev, eps_prev, step.alpha_cumprod_prev)
            else:
                x0_hat = tweedie_at_level(x_l, cache["eps"], step.alpha_cumprod)
            return projector.project(x_prev, x0_hat, step.alpha_cumprod_prev, subgoal_mask, generator)

        return ddpm_reverse_loop(
            sched,
            predict_noise,
            x,
            mean_shift=energy_mean_shift if energy is not None and ebm_scale != 0.0 else None,
            post_step=project if (projector is not None or maskf is not None) else None,
            generator=generator,
        )

    def extra_repr(self) -> str:
        return f"generator={self.generator}, max_subgoals={self.max_subgoals}, latent_dim={self.latent_dim}"

