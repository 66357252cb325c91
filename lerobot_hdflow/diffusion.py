"""DDPM noise schedule and the small pure functions of the forward and reverse processes.

Timesteps are 0-indexed here: train timestep ``t`` in ``{0, ..., T-1}`` is the paper's
``ell = t + 1``, so ``alphas_cumprod[t] = prod_{i <= t} (1 - beta_i)``.

Inference uses ``num_inference_steps`` of the ``num_train_steps`` timesteps ("respacing"). The betas
are recomputed for the kept timesteps so that each respaced reverse step is the exact DDPM
posterior ``q(x_{t_prev} | x_t, x_0)`` of the kept chain:
``beta'_j = 1 - abar[t_j] / abar[t_{j-1}]`` (with ``abar[t_{-1}] = 1``). With
``num_inference_steps == num_train_steps`` this reduces to the original schedule.

The denoiser predicts the noise ("epsilon", the paper's objective) or the clean sample ("sample");
samplers and guidance work on the noise estimate either way (``noise_from_prediction``).

The reverse-step variance is the posterior variance ``beta~`` (DDPM's "fixed small"), which is zero
on the last step, so the final step returns the mean. Latents are not clipped (they are not
bounded like images).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor, nn


def linear_beta_schedule(
    num_train_steps: int = 1000, beta_start: float = 1e-4, beta_end: float = 2e-2
) -> Tensor:
    """Linearly spaced betas (float64, shape (num_train_steps,)), as in DDPM."""
    if num_train_steps < 1:
        raise ValueError(f"num_train_steps must be >= 1, got {num_train_steps}.")
    if not 0.0 < beta_start <= beta_end < 1.0:
        raise ValueError(f"Need 0 < beta_start <= beta_end < 1, got {beta_start}, {beta_end}.")
    return torch.linspace(beta_start, beta_end, num_train_steps, dtype=torch.float64)


def respaced_timesteps(num_train: int, num_inference: int) -> Tensor:
    """Evenly spaced train timesteps kept for inference, ascending, always including 0 and T-1.

    Example: (1000, 100) -> [0, 10, 20, ..., 989, 999] (rounded linspace).
    """
    if not 1 <= num_inference <= num_train:
        raise ValueError(
            f"num_inference_steps must be in [1, num_train_steps={num_train}], got {num_inference}."
        )
    if num_inference == 1:
        return torch.tensor([num_train - 1], dtype=torch.long)
    return torch.linspace(0, num_train - 1, num_inference, dtype=torch.float64).round().long()


class ReverseStep(NamedTuple):
    """Coefficients of one respaced reverse step, as Python floats (no device syncs in the loop).

    ``mean = sqrt_recip_alpha * (x_t - eps_coef * eps)``, ``variance`` the posterior variance.
    """

    timestep: int  # train timestep t_j of the noisy input
    prev_timestep: int  # t_{j-1}, or -1 for the last step (clean data)
    alpha_cumprod: float
    alpha_cumprod_prev: float
    beta: float  # respaced beta'_j
    sqrt_recip_alpha: float
    eps_coef: float  # beta'_j / sqrt(1 - abar_j)
    variance: float  # beta'_j (1 - abar_{j-1}) / (1 - abar_j)


def respaced_reverse_steps(alphas_cumprod: Tensor, timesteps: Tensor) -> list[ReverseStep]:
    """Reverse-step coefficients for the kept ``timesteps`` (ascending), computed in float64."""
    abar = alphas_cumprod.double()
    steps = []
    for j, t in enumerate(timesteps.tolist()):
        prev_t = timesteps[j - 1].item() if j > 0 else -1
        a_t = abar[t].item()
        a_prev = abar[prev_t].item() if prev_t >= 0 else 1.0
        beta = 1.0 - a_t / a_prev
        steps.append(
            ReverseStep(
                timestep=t,
                prev_timestep=prev_t,
                alpha_cumprod=a_t,
                alpha_cumprod_prev=a_prev,
                beta=beta,
                sqrt_recip_alpha=1.0 / math.sqrt(1.0 - beta),
                eps_coef=beta / math.sqrt(1.0 - a_t),
                variance=beta * (1.0 - a_prev) / (1.0 - a_t),
            )
        )
    return steps


class DDPMSchedule(nn.Module):
    """Buffers of a linear-beta DDPM schedule plus its respaced inference steps.

    Buffers are non-persistent: they are a function of the constructor arguments, so checkpoints do
    not carry them (and changing ``num_inference_steps`` at load time just works).
    """

    def __init__(
        self,
        num_train_steps: int = 1000,
        beta_start: float = 1e-4,
        beta_end: float = 2e-2,
        num_inference_steps: int = 100,
    ):
        super().__init__()
        self.num_train_steps = num_train_steps
        self.num_inference_steps = num_inference_steps
        betas = linear_beta_schedule(num_train_steps, beta_start, beta_end)
        alphas_cumprod = torch.cumprod(1.0 - betas, dim=0)
        self.register_buffer("betas", betas.float(), persistent=False)
        self.register_buffer("alphas_cumprod", alphas_cumprod.float(), persistent=False)
        self.register_buffer("sqrt_alphas_cumprod", alphas_cumprod.sqrt().float(), persistent=False)
        self.register_buffer(
            "sqrt_one_minus_alphas_cumprod", (1.0 - alphas_cumprod).sqrt().float(), persistent=False
        )
        timesteps = respaced_timesteps(num_train_steps, num_inference_steps)
        # Kept as a buffer so the sampler can hand the network `inference_timesteps[j].expand(B)`
        # (a view: no allocation, no host->device copy per step).
        self.register_buffer("inference_timesteps", timesteps.float(), persistent=False)
        self.reverse_steps = respaced_reverse_steps(alphas_cumprod, timesteps)

    def sample_timesteps(self, batch_size: int, device: torch.device, generator=None) -> Tensor:
        return torch.randint(
            0, self.num_train_steps, (batch_size,), device=device, generator=generator
        )


def _per_sample(coef: Tensor, t: Tensor, like: Tensor) -> Tensor:
    """Gather a schedule coefficient per sample and shape it to broadcast against ``like``."""
    return coef[t].reshape(-1, *([1] * (like.dim() - 1))).to(like.dtype)


def q_sample(sched: DDPMSchedule, x0: Tensor, t: Tensor, noise: Tensor) -> Tensor:
    """Closed-form forward noising: x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise (t: (B,) long)."""
    return (
        _per_sample(sched.sqrt_alphas_cumprod, t, x0) * x0
        + _per_sample(sched.sqrt_one_minus_alphas_cumprod, t, x0) * noise
    )


def tweedie_estimate(sched: DDPMSchedule, x_t: Tensor, t: Tensor, eps: Tensor) -> Tensor:
    """Denoised estimate x0_hat = (x_t - sqrt(1 - abar_t) eps) / sqrt(abar_t) (t: (B,) long)."""
    return (
        x_t - _per_sample(sched.sqrt_one_minus_alphas_cumprod, t, x_t) * eps
    ) / _per_sample(sched.sqrt_alphas_cumprod, t, x_t)


def tweedie_at_level(x_t: Tensor, eps: Tensor, alpha_cumprod: float) -> Tensor:
    """Tweedie estimate at a noise level given as a Python float (used inside the sampling loop)."""
    return (x_t - math.sqrt(1.0 - alpha_cumprod) * eps) / math.sqrt(alpha_cumprod)


def forward_diffuse_to_level(x0: Tensor, noise: Tensor, alpha_cumprod: float) -> Tensor:
    """q_sample at a noise level given as a Python float."""
    return math.sqrt(alpha_cumprod) * x0 + math.sqrt(1.0 - alpha_cumprod) * noise


PREDICTION_TYPES = ("epsilon", "sample")


def noise_from_prediction(x_t: Tensor, prediction: Tensor, alpha_cumprod: float, prediction_type: str) -> Tensor:
    """The noise estimate eps at level abar from a denoiser's output: the output itself for "epsilon", and
    eps = (x_t - sqrt(abar) x0) / sqrt(1 - abar) for a clean-sample prediction x0 ("sample"). Affine in the
    output, so classifier-free guidance on either gives the same eps."""
    if prediction_type == "epsilon":
        return prediction
    return (x_t - math.sqrt(alpha_cumprod) * prediction) / math.sqrt(1.0 - alpha_cumprod)


def reverse_step_mean(x_t: Tensor, eps: Tensor, step: ReverseStep) -> Tensor:
    """Posterior mean of the respaced reverse step, from the noise prediction."""
    return step.sqrt_recip_alpha * (x_t - step.eps_coef * eps)


def reverse_step_variance(step: ReverseStep) -> float:
    """Posterior (isotropic) variance Sigma of the respaced reverse step."""
    return step.variance


def ddpm_reverse_loop(
    sched: DDPMSchedule,
    predict_noise: Callable[[Tensor, int], Tensor],
    x_init: Tensor,
    mean_shift: Callable[[Tensor, int], Tensor] | None = None,
    post_step: Callable[[Tensor, Tensor, int], Tensor] | None = None,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Ancestral DDPM sampling over the respaced steps, from x_init (pure noise) to x_0.

    ``predict_noise(x, j)`` returns eps at inference index ``j`` (timestep ``sched.reverse_steps[j]``).
    ``mean_shift(x, j)`` is added to the reverse mean (guidance, Step 1), ``post_step(x_prev, x, j)``
    maps the sampled x_{j-1} (e.g. manifold projection, Step 2, or re-applying a mask).
    """
    x = x_init
    noise = torch.empty_like(x)
    for j in reversed(range(sched.num_inference_steps)):
        step = sched.reverse_steps[j]
        mean = reverse_step_mean(x, predict_noise(x, j), step)
        if mean_shift is not None:
            mean = mean + mean_shift(x, j)
        if step.variance > 0.0:
            noise.normal_(generator=generator)
            x_prev = mean.add_(noise, alpha=math.sqrt(step.variance))
        else:
            x_prev = mean
        if post_step is not None:
            x_prev = post_step(x_prev, x, j)
        x = x_prev
    return x
