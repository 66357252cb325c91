"""Low-level planner: dense H-step latent segment between consecutive subgoals (z_{k-1}, z_k).

A ``segment`` (B, H, D) holds the H latents after z_start, its last row being z_end (the paper's
tau_k "between z_{k-1} and z_k", ending at z_k).

generator="flow" (HDFlow): conditional rectified flow, v_theta(tau_u, u, c_k), sampled by solving
the ODE from u = 0 to 1 (dopri5 by default). Source tau_0 (paper-notes item 6):
  "gaussian": tau_0 ~ N(0, I) (standard rectified flow);
  "held_start": tau_0 = z_{k-1} repeated H times + held_start_noise * N(0, I) (the literal reading:
  a standing-still segment transported into the demonstrated one).
The network predicts (``flow_prediction``) the velocity tau_1 - tau_0 (the paper's v_theta, trained by the
flow-matching MSE) or the clean segment tau_1 itself ("sample", trained by its MSE, as the DDPM low level's
"sample" prediction is), read as the velocity (tau_1_hat - tau_u) / (1 - u) by the ODE solver.
generator="diffusion" (the paper's hd ablation): DDPM (``prediction_type``: the noise or the clean
segment, see diffusion.py), 100 respaced steps.
Flat diffusion (fd ablation): the same class with generator="diffusion", segment_length = K * H
(the plan length) and z_end = z_goal; an episode shorter than the plan is padded with its last latent
(latent_dataset.py), so no mask is needed.
No classifier-free guidance at this level (the paper uses it for the high level only).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_hdflow.diffusion import PREDICTION_TYPES, DDPMSchedule, ddpm_reverse_loop, noise_from_prediction, q_sample
from lerobot_hdflow.networks import SequenceDenoiser, masked_mse
from lerobot_hdflow.ode_solvers import (
    FLOW_TIME_SCALE, ODE_METHODS, SAMPLE_PREDICTION_METHODS, integrate, rectified_flow_interpolation,
    velocity_towards_sample,
)

LOW_LEVEL_GENERATORS = ("flow", "diffusion")
FLOW_SOURCES = ("gaussian", "held_start")
FLOW_PREDICTIONS = ("velocity", "sample")


def retime_segment(z_start: Tensor, segment: Tensor, remaining: Tensor) -> Tensor:
    """The planned path z_start -> segment (B, H, D) walked in `remaining` (B,) steps instead of H.

    Latent i of the result is the path's linear interpolation (z_start at 0, segment row q - 1 at q) at
    (i + 1) * H / remaining; rows from `remaining` on hold the segment's last latent. `remaining` >= H
    returns the segment unchanged.
    """
    b, h, _ = segment.shape
    path = torch.cat([z_start[:, None], segment], dim=1)
    pace = h / remaining.clamp(min=1, max=h).to(segment.dtype)
    position = (torch.arange(1, h + 1, device=segment.device, dtype=segment.dtype)[None] * pace[:, None]).clamp(max=h)
    below = position.floor().long().clamp(max=h - 1)
    fraction = (position - below)[..., None]
    rows = torch.arange(b, device=segment.device)[:, None]
    return path[rows, below] + fraction * (path[rows, below + 1] - path[rows, below])


class LowLevelPlanner(nn.Module):
    """Conditional generator of latent segments (B, H, D) given (z_start, z_end) (see module doc)."""

    def __init__(
        self,
        latent_dim: int,
        segment_length: int,
        generator: str = "flow",
        num_layers: int = 4,
        num_heads: int = 8,
        hidden_dim: int = 512,
        mlp_ratio: float = 4.0,
        dropout: float = 0.0,
        ode_method: str = "dopri5",
        ode_steps: int = 20,
        ode_rtol: float = 1e-3,
        ode_atol: float = 1e-4,
        ode_max_evals: int = 1000,
        source: str = "gaussian",
        held_start_noise: float = 0.1,
        num_train_steps: int = 1000,
        num_inference_steps: int = 100,
        beta_start: float = 1e-4,
        beta_end: float = 2e-2,
        prediction_type: str = "epsilon",
        flow_prediction: str = "velocity",
    ):
        super().__init__()
        if prediction_type not in PREDICTION_TYPES:
            raise ValueError(f"prediction_type must be one of {PREDICTION_TYPES}, got {prediction_type!r}.")
        if generator not in LOW_LEVEL_GENERATORS:
            raise ValueError(f"Unknown low-level generator {generator!r}; choose one of {LOW_LEVEL_GENERATORS}.")
        if ode_method not in ODE_METHODS:
            raise ValueError(f"Unknown ODE method {ode_method!r}; choose one of {ODE_METHODS}.")
        if source not in FLOW_SOURCES:
            raise ValueError(f"Unknown flow source {source!r}; choose one of {FLOW_SOURCES}.")
        if flow_prediction not in FLOW_PREDICTIONS:
            raise ValueError(f"flow_prediction must be one of {FLOW_PREDICTIONS}, got {flow_prediction!r}.")
        if generator == "diffusion" and flow_prediction != "velocity":
            raise ValueError("flow_prediction is a rectified-flow option; a DDPM low level predicts what "
                             "prediction_type says.")
        if generator == "flow" and flow_prediction == "sample" and ode_method not in SAMPLE_PREDICTION_METHODS:
            raise ValueError(f"flow_prediction='sample' integrates with one of {SAMPLE_PREDICTION_METHODS}, not "
                             f"{ode_method!r}: its velocity (x_1_hat - x_u) / (1 - u) is 0 / 0 at u = 1.")
        if generator == "diffusion" and source != "gaussian":
            raise ValueError("source='held_start' is a rectified-flow option; DDPM always starts from N(0, I).")
        if held_start_noise < 0:
            raise ValueError(f"held_start_noise must be >= 0, got {held_start_noise}.")
        self.latent_dim = latent_dim
        self.segment_length = segment_length
        self.generator = generator
        self.ode_method = ode_method
        self.ode_steps = ode_steps
        self.ode_rtol = ode_rtol
        self.ode_atol = ode_atol
        self.ode_max_evals = ode_max_evals
        self.source = source
        self.held_start_noise = held_start_noise
        self.prediction_type = prediction_type  # of the DDPM (diffusion) generator only
        self.flow_prediction = flow_prediction  # of the rectified-flow generator only
        self.denoiser = SequenceDenoiser(
            latent_dim, segment_length, 2, hidden_dim, num_layers, num_heads, mlp_ratio, dropout
        )
        if generator == "diffusion":
            self.schedule = DDPMSchedule(num_train_steps, beta_start, beta_end, num_inference_steps)

    def _check_context(self, z_start: Tensor, z_end: Tensor, segment_mask: Tensor | None) -> None:
        b = z_start.shape[0]
        if tuple(z_start.shape) != (b, self.latent_dim) or tuple(z_end.shape) != (b, self.latent_dim):
            raise ValueError(
                f"z_start and z_end must be (B, {self.latent_dim}), got {tuple(z_start.shape)} and {tuple(z_end.shape)}."
            )
        if segment_mask is not None and tuple(segment_mask.shape) != (b, self.segment_length):
            raise ValueError(f"segment_mask must be (B, {self.segment_length}), got {tuple(segment_mask.shape)}.")

    def _source(self, z_start: Tensor, generator: torch.Generator | None) -> Tensor:
        shape = (z_start.shape[0], self.segment_length, self.latent_dim)
        noise = torch.randn(shape, device=z_start.device, dtype=z_start.dtype, generator=generator)
        if self.source == "gaussian":
            return noise
        return z_start[:, None, :] + self.held_start_noise * noise

    def loss(
        self,
        segment: Tensor,
        z_start: Tensor,
        z_end: Tensor,
        segment_mask: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """L_LL over valid steps: the MSE of what the network predicts (flow: the velocity or the clean segment;
        diffusion: the noise or the clean segment)."""
        if tuple(segment.shape[1:]) != (self.segment_length, self.latent_dim):
            raise ValueError(
                f"segment must be (B, {self.segment_length}, {self.latent_dim}), got {tuple(segment.shape)}."
            )
        self._check_context(z_start, z_end, segment_mask)
        b, device = segment.shape[0], segment.device
        context = torch.stack([z_start, z_end], dim=1)
        if self.generator == "flow":
            u = torch.rand(b, device=device, generator=generator)
            x_u, path_velocity = rectified_flow_interpolation(self._source(z_start, generator), segment, u)
            pred = self.denoiser(x_u, u * FLOW_TIME_SCALE, context, segment_mask)
            target = segment if self.flow_prediction == "sample" else path_velocity
        else:
            t = self.schedule.sample_timesteps(b, device, generator)
            noise = torch.randn(segment.shape, device=device, dtype=segment.dtype, generator=generator)
            pred = self.denoiser(q_sample(self.schedule, segment, t, noise), t.float(), context, segment_mask)
            target = segment if self.prediction_type == "sample" else noise
        return masked_mse(pred, target, segment_mask)

    @torch.no_grad()
    def sample(
        self,
        z_start: Tensor,
        z_end: Tensor,
        segment_mask: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Sample a segment (B, H, D) from z_start towards z_end (padded steps, if masked, are zero)."""
        self._check_context(z_start, z_end, segment_mask)
        b = z_start.shape[0]
        context = torch.stack([z_start, z_end], dim=1)
        x = self._source(z_start, generator)
        # The context's share of every network call is computed once (for DDPM: with every step's timestep).
        if self.generator == "flow":
            encoded = self.denoiser.encode_context(context)  # ODE times are not known in advance

            def velocity(x_u: Tensor, u: float) -> Tensor:
                ts = torch.full((b,), u * FLOW_TIME_SCALE, device=x_u.device)
                conditioning = self.denoiser.condition(timestep=ts, encoded=encoded)
                prediction = self.denoiser(x_u, mask=segment_mask, conditioning=conditioning)
                return velocity_towards_sample(x_u, prediction, u) if self.flow_prediction == "sample" else prediction

            out = integrate(
                velocity, x, self.ode_method, self.ode_steps,
                rtol=self.ode_rtol, atol=self.ode_atol, max_evals=self.ode_max_evals,
            )
        else:
            sched = self.schedule
            conditioning = self.denoiser.condition(context, sched.inference_timesteps[:, None].expand(-1, b))

            def predict_noise(x_l: Tensor, j: int) -> Tensor:
                prediction = self.denoiser(x_l, mask=segment_mask, conditioning=conditioning.at(j))
                return noise_from_prediction(x_l, prediction, sched.reverse_steps[j].alpha_cumprod, self.prediction_type)

            out = ddpm_reverse_loop(sched, predict_noise, x, generator=generator)
        if segment_mask is not None:
            out = out * segment_mask.to(out.dtype)[..., None]
        return out
