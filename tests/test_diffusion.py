"""DDPM schedule and reverse-process functions against their closed forms."""

import math

import pytest
import torch

from lerobot_hdflow.diffusion import (
    DDPMSchedule,
    ddpm_reverse_loop,
    linear_beta_schedule,
    noise_from_prediction,
    q_sample,
    respaced_timesteps,
    reverse_step_mean,
    reverse_step_variance,
    tweedie_estimate,
)


def test_linear_schedule_paper_defaults():
    betas = linear_beta_schedule()
    assert betas.shape == (1000,)
    assert betas[0].item() == pytest.approx(1e-4)
    assert betas[-1].item() == pytest.approx(2e-2)
    assert torch.all(betas[1:] > betas[:-1])
    with pytest.raises(ValueError, match="beta"):
        linear_beta_schedule(10, 0.5, 0.1)


def test_closed_form_marginal_equals_composed_one_step_kernels():
    """q(x_t|x_0) = N(sqrt(abar_t) x0, 1 - abar_t) is the composition of the kernels
    N(sqrt(1 - beta_t) x_{t-1}, beta_t): mean factor and variance by the exact recursion."""
    sched = DDPMSchedule()
    betas = linear_beta_schedule().tolist()
    mean_coef, var = 1.0, 0.0
    for t, beta in enumerate(betas):
        mean_coef *= math.sqrt(1.0 - beta)
        var = (1.0 - beta) * var + beta
        if t in (0, 10, 499, 999):
            assert sched.sqrt_alphas_cumprod[t].item() == pytest.approx(mean_coef, rel=1e-5)
            assert sched.sqrt_one_minus_alphas_cumprod[t].item() ** 2 == pytest.approx(var, rel=1e-5)


def test_q_sample_monte_carlo_moments():
    g = torch.Generator().manual_seed(0)
    sched = DDPMSchedule()
    n = 200_000
    x0 = torch.full((n, 1), 1.5)
    for t_val in (50, 400, 999):
        t = torch.full((n,), t_val)
        x_t = q_sample(sched, x0, t, torch.randn(n, 1, generator=g))
        abar = sched.alphas_cumprod[t_val].item()
        assert x_t.mean().item() == pytest.approx(math.sqrt(abar) * 1.5, abs=0.01)
        assert x_t.var().item() == pytest.approx(1 - abar, rel=0.02, abs=2e-4)


def test_tweedie_inverts_known_noise_exactly():
    g = torch.Generator().manual_seed(1)
    sched = DDPMSchedule().double()
    x0 = torch.randn(16, 5, 3, generator=g, dtype=torch.float64)
    eps = torch.randn(16, 5, 3, generator=g, dtype=torch.float64)
    t = torch.randint(0, 1000, (16,), generator=g)
    t[0], t[1] = 0, 999
    x_t = q_sample(sched, x0, t, eps)
    assert torch.allclose(tweedie_estimate(sched, x_t, t, eps), x0, atol=1e-9)


def test_respaced_timesteps():
    ts = respaced_timesteps(1000, 100)
    assert ts.shape == (100,) and ts[0] == 0 and ts[-1] == 999
    assert torch.all(ts[1:] > ts[:-1])
    assert torch.equal(respaced_timesteps(7, 7), torch.arange(7))
    with pytest.raises(ValueError, match="num_inference_steps"):
        respaced_timesteps(10, 11)


def test_respaced_posterior_equals_full_schedule_when_not_respaced():
    sched = DDPMSchedule(num_train_steps=1000, num_inference_steps=1000)
    betas = linear_beta_schedule()
    abar = torch.cumprod(1 - betas, 0)
    for t in (0, 1, 2, 500, 999):
        step = sched.reverse_steps[t]
        abar_prev = abar[t - 1].item() if t > 0 else 1.0
        assert step.timestep == t
        assert step.beta == pytest.approx(betas[t].item(), rel=1e-9)
        assert reverse_step_variance(step) == pytest.approx(
            betas[t].item() * (1 - abar_prev) / (1 - abar[t].item()), rel=1e-9, abs=1e-15
        )
        assert step.eps_coef == pytest.approx(betas[t].item() / math.sqrt(1 - abar[t].item()), rel=1e-9)
        assert step.sqrt_recip_alpha == pytest.approx(1 / math.sqrt(1 - betas[t].item()), rel=1e-9)


def test_respaced_reverse_mean_is_exact_posterior_of_kept_chain():
    """With the true noise, the respaced mean equals the posterior mean of q(x_prev | x_t, x_0)
    between the kept timesteps, and the respaced betas compose to the kept abar values."""
    sched = DDPMSchedule(num_train_steps=1000, num_inference_steps=100).double()
    g = torch.Generator().manual_seed(2)
    x0 = torch.randn(4, 6, generator=g, dtype=torch.float64)
    eps = torch.randn(4, 6, generator=g, dtype=torch.float64)
    prod = 1.0
    for j, step in enumerate(sched.reverse_steps):
        prod *= 1.0 - step.beta
        assert prod == pytest.approx(sched.alphas_cumprod[step.timestep].item(), rel=1e-6)
        x_t = q_sample(sched, x0, torch.full((4,), step.timestep), eps)
        a_t, a_prev = step.alpha_cumprod, step.alpha_cumprod_prev
        coef_x0 = math.sqrt(a_prev) * step.beta / (1 - a_t)
        coef_xt = math.sqrt(1 - step.beta) * (1 - a_prev) / (1 - a_t)
        if j in (0, 1, 50, 99):
            assert torch.allclose(reverse_step_mean(x_t, eps, step), coef_x0 * x0 + coef_xt * x_t, atol=1e-6)
    assert sched.reverse_steps[0].variance == 0.0


def _gaussian_oracle(sched, mean, std):
    """Exact eps_theta for data N(mean, std^2): eps = sqrt(1-abar) (x - sqrt(abar) m) / Var[x_t]."""

    def predict_noise(x, j):
        abar = sched.reverse_steps[j].alpha_cumprod
        return math.sqrt(1 - abar) * (x - math.sqrt(abar) * mean) / (abar * std**2 + 1 - abar)

    return predict_noise


def test_reverse_loop_recovers_point_mass_exactly():
    sched = DDPMSchedule(num_inference_steps=100)
    target = torch.tensor([0.3, -1.2, 2.0])
    x = torch.randn(8, 3, generator=torch.Generator().manual_seed(3))
    out = ddpm_reverse_loop(sched, _gaussian_oracle(sched, target, 0.0), x, generator=torch.Generator().manual_seed(4))
    assert torch.allclose(out, target.expand(8, 3), atol=1e-4)


def test_respaced_sampling_of_a_gaussian_follows_the_exact_linear_recursion():
    """With the oracle eps for N(m, s^2) data, each reverse step is affine in x plus Gaussian noise,
    so the sampler's output moments follow an exact recursion; the full 1000-step chain recovers
    the data moments (respacing with the 'fixed small' posterior variance shrinks the spread a
    little, by construction of that variance choice)."""
    m, s = 1.0, 0.5
    for num_steps, check_data_std in ((100, False), (1000, True)):
        sched = DDPMSchedule(num_inference_steps=num_steps)
        g = torch.Generator().manual_seed(5)
        out = ddpm_reverse_loop(sched, _gaussian_oracle(sched, m, s), torch.randn(40_000, 1, generator=g), generator=g)
        mean, var = 0.0, 1.0
        for step in reversed(sched.reverse_steps):
            abar = step.alpha_cumprod
            c = math.sqrt(1 - abar) / (abar * s**2 + 1 - abar)
            gain = step.sqrt_recip_alpha * (1 - step.eps_coef * c)
            offset = step.sqrt_recip_alpha * step.eps_coef * c * math.sqrt(abar) * m
            mean, var = gain * mean + offset, gain**2 * var + step.variance
        assert out.mean().item() == pytest.approx(mean, abs=0.01)
        assert out.std().item() == pytest.approx(math.sqrt(var), rel=0.02)
        if check_data_std:
            assert math.sqrt(var) == pytest.approx(s, rel=0.02) and mean == pytest.approx(m, abs=1e-3)


def test_noise_from_a_clean_sample_prediction_is_the_noise_that_was_added():
    sched = DDPMSchedule(1000, num_inference_steps=10)
    g = torch.Generator().manual_seed(0)
    x0, noise = torch.randn(4, 3, 5, generator=g), torch.randn(4, 3, 5, generator=g)
    for t in (0, 400, 999):
        x_t = q_sample(sched, x0, torch.full((4,), t), noise)
        abar = float(sched.alphas_cumprod[t])
        assert torch.allclose(noise_from_prediction(x_t, x0, abar, "sample"), noise, atol=2e-3)
        assert noise_from_prediction(x_t, noise, abar, "epsilon") is noise
