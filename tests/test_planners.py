"""High- and low-level planners: CFG batching, EBM guidance, projection schedule, masks, flow learning."""

import pytest
import torch

from lerobot_hdflow.diffusion import ddpm_reverse_loop
from lerobot_hdflow.energy_model import EnergyModel
from lerobot_hdflow.high_level_planner import HighLevelPlanner, projection_step_flags
from lerobot_hdflow.low_level_planner import LowLevelPlanner, retime_segment
from lerobot_hdflow.manifold_projection import ManifoldProjector
from lerobot_hdflow.networks import Conditioning

D, K = 4, 5


def _randomise(module, scale=0.2, seed=0):
    """Perturb every parameter so zero-initialised heads/gates do not make outputs trivially zero."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))
    return module


def _tiny_hl(**kw):
    torch.manual_seed(0)
    kw = {"num_layers": 1, "num_heads": 2, "hidden_dim": 32, "num_inference_steps": 30, **kw}
    return _randomise(HighLevelPlanner(D, K, **kw))


def _context(b=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, D, generator=g), torch.randn(b, D, generator=g)


class CallRecorder:
    def __init__(self, module):
        self.batch_sizes = []
        module.register_forward_hook(lambda m, args, out: self.batch_sizes.append(args[0].shape[0]))


def test_cfg_single_batched_forward_equals_two_separate_forwards():
    hl = _tiny_hl()
    zs, zg = _context()
    calls = CallRecorder(hl.denoiser)
    out = hl.sample(zs, zg, generator=torch.Generator().manual_seed(2))
    assert calls.batch_sizes == [6] * 30  # one batched [cond; uncond] call per step

    g = torch.Generator().manual_seed(2)
    ctx = torch.stack([zs, zg], dim=1)
    drop = torch.ones(3, dtype=torch.bool)

    def two_forwards(x, j):
        t = hl.schedule.inference_timesteps[j].expand(3)
        cond, uncond = hl.denoiser(x, t, ctx), hl.denoiser(x, t, ctx, drop_context=drop)
        return uncond + hl.cfg_scale * (cond - uncond)

    with torch.no_grad():
        ref = ddpm_reverse_loop(hl.schedule, two_forwards, torch.randn(3, K, D, generator=g), generator=g)
    assert torch.allclose(out, ref, atol=1e-4)
    uncond_only = hl.sample(zs, zg, generator=torch.Generator().manual_seed(2), cfg_scale=1.0)
    assert not torch.allclose(out, uncond_only, atol=1e-3)  # the guidance scale matters


def test_high_level_sample_shapes_and_masks():
    hl = _tiny_hl()
    zs, zg = _context()
    mask = torch.tensor([[1, 1, 1, 1, 1], [1, 1, 0, 0, 0], [1, 0, 0, 0, 0]], dtype=torch.bool)
    out = hl.sample(zs, zg, mask, generator=torch.Generator().manual_seed(3))
    assert out.shape == (3, K, D) and torch.isfinite(out).all()
    assert torch.all(out[~mask] == 0)
    # key padding: the denoiser's output on real subgoals ignores whatever sits in padded slots
    x = torch.randn(3, K, D, generator=torch.Generator().manual_seed(4))
    x2 = x.clone()
    x2[~mask] = 50.0
    t = torch.full((3,), 500.0)
    ctx = torch.stack([zs, zg], dim=1)
    with torch.no_grad():
        a, b = hl.denoiser(x, t, ctx, mask), hl.denoiser(x2, t, ctx, mask)
    assert torch.allclose(a[mask], b[mask], atol=1e-5)
    with pytest.raises(ValueError, match="subgoal_mask must be"):
        hl.sample(zs, zg, mask[:, :3])
    with pytest.raises(ValueError, match="z_start and z_goal"):
        hl.sample(zs[:, :2], zg)


class GaussianOracle(torch.nn.Module):
    """Exact eps_theta for N(0, I) subgoals: eps = sqrt(1 - abar_t) x_t (samples are then ~N(0, I)), with the
    denoiser interface the sampler uses (precomputed conditioning: here, just the timesteps)."""

    def __init__(self, schedule):
        super().__init__()
        self.schedule = schedule

    def condition(self, context=None, timestep=None, drop_context=None, encoded=None):
        return Conditioning(context, (), timestep, timestep)

    def forward(self, x, timestep=None, context=None, mask=None, drop_context=None, conditioning=None):
        t = conditioning.timestep if conditioning is not None else timestep
        abar = self.schedule.alphas_cumprod[t.long()]
        return (1 - abar).sqrt()[:, None, None] * x


def test_ebm_guidance_moves_samples_to_lower_energy():
    hl = _tiny_hl()
    hl.denoiser = GaussianOracle(hl.schedule)
    zs, zg = _context(b=64)
    target = torch.full((K, D), 1.5)

    def quadratic_energy(z, mask, z_start, z_goal):
        return (z - target).square().sum(dim=(1, 2))

    torch.manual_seed(5)
    learned_energy = _randomise(EnergyModel(D, num_layers=1, num_heads=2, hidden_dim=32, max_subgoals=K), seed=6)
    # the paper's scale 0.1 for the quadratic; a random small network has weak gradients, so 1.0
    for energy, scale in ((quadratic_energy, None), (learned_energy, 1.0)):
        plain = hl.sample(zs, zg, generator=torch.Generator().manual_seed(7))
        guided = hl.sample(zs, zg, energy_model=energy, ebm_scale=scale, generator=torch.Generator().manual_seed(7))
        assert 0.8 < plain.std() < 1.1  # the oracle planner samples N(0, I)
        with torch.no_grad():
            e_plain, e_guided = energy(plain, None, zs, zg), energy(guided, None, zs, zg)
        assert e_guided.mean() < e_plain.mean() - 0.05 * e_plain.std(), (energy, e_guided.mean(), e_plain.mean())
        assert (e_guided < e_plain).float().mean() > 0.75  # same noise stream: per-sample comparison
    # a larger scale moves further down the energy
    energies = [
        quadratic_energy(
            hl.sample(zs, zg, energy_model=quadratic_energy, ebm_scale=w, generator=torch.Generator().manual_seed(7)),
            None, zs, zg,
        ).mean()
        for w in (0.1, 0.5)
    ]
    assert energies[1] < energies[0]


def test_projection_step_flags_cover_the_middle_third():
    flags = projection_step_flags(100, (1 / 3, 2 / 3))
    on = [j for j, f in enumerate(flags) if f]
    assert len(on) == 33 and on[0] == 33 and on[-1] == 65  # paper steps l = 34 ... 66


class RecordingProjector(ManifoldProjector):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.levels = []

    def project(self, z, x0_hat, alpha_cumprod, subgoal_mask=None, generator=None):
        self.levels.append(alpha_cumprod)
        return super().project(z, x0_hat, alpha_cumprod, subgoal_mask, generator)


@pytest.mark.parametrize("denoiser, extra_calls", [("guided_sample", 11), ("reverse_step", 0)])
def test_manifold_projection_runs_on_middle_third_at_the_next_noise_level(denoiser, extra_calls):
    hl = _tiny_hl(projection_denoiser=denoiser)
    zs, zg = _context()
    proj = RecordingProjector(K, D, num_neighbours=4)
    proj.set_bank(torch.randn(20, K, D, generator=torch.Generator().manual_seed(8)))
    calls = CallRecorder(hl.denoiser)
    out = hl.sample(zs, zg, projector=proj, generator=torch.Generator().manual_seed(9))
    assert out.shape == (3, K, D) and torch.isfinite(out).all()
    steps = hl.schedule.reverse_steps
    expected = [steps[j].alpha_cumprod_prev for j in reversed(range(30)) if hl.projection_flags[j]]
    assert proj.levels == expected and len(expected) == 11  # l in [10, 20] of L = 30
    assert len(calls.batch_sizes) == 30 + extra_calls
    plain = hl.sample(zs, zg, generator=torch.Generator().manual_seed(9))
    assert not torch.allclose(out, plain)


def test_flow_high_level_planner_and_its_guidance_errors():
    hl = _tiny_hl(generator="flow", flow_ode_method="rk4", flow_ode_steps=4)
    zs, zg = _context()
    mask = torch.tensor([[1, 1, 1, 1, 1], [1, 1, 0, 0, 0], [1, 0, 0, 0, 0]], dtype=torch.bool)
    calls = CallRecorder(hl.denoiser)
    out = hl.sample(zs, zg, mask)
    assert out.shape == (3, K, D) and torch.all(out[~mask] == 0)
    assert calls.batch_sizes == [6] * 16
    loss, extras = hl.loss(torch.randn(3, K, D), mask, zs, zg)
    assert loss.ndim == 0 and extras["denoised_estimate"].shape == (3, K, D)
    with pytest.raises(ValueError, match="diffusion high-level planner only"):
        hl.sample(zs, zg, energy_model=lambda *a: a[0].sum())
    with pytest.raises(ValueError, match="Unknown high-level generator"):
        HighLevelPlanner(D, K, generator="gan")
    capped = _tiny_hl(generator="flow", flow_ode_method="dopri5", flow_ode_max_evals=5)
    with pytest.raises(RuntimeError, match="max_evals=5"):
        capped.sample(zs, zg)


def test_high_level_loss_ignores_padding_and_returns_projection_loss():
    hl = _tiny_hl()
    zs, zg = _context()
    sg = torch.randn(3, K, D, generator=torch.Generator().manual_seed(10))
    mask = torch.tensor([[1, 1, 1, 1, 1], [1, 1, 1, 0, 0], [1, 1, 0, 0, 0]], dtype=torch.bool)
    sg2 = sg.clone()
    sg2[~mask] = 9.0
    proj = ManifoldProjector(K, D, num_neighbours=4)
    proj.set_bank(torch.randn(10, K, D, generator=torch.Generator().manual_seed(11)))
    loss, extras = hl.loss(sg, mask, zs, zg, projector=proj, generator=torch.Generator().manual_seed(12))
    loss2, _ = hl.loss(sg2, mask, zs, zg, projector=proj, generator=torch.Generator().manual_seed(12))
    assert torch.allclose(loss, loss2)
    assert set(extras) == {"denoised_estimate", "projection_loss"}
    (loss + 0.05 * extras["projection_loss"]).backward()
    assert all(p.grad is not None for p in hl.denoiser.head.parameters())
    sample_src = _tiny_hl(projection_loss_source="sample", num_inference_steps=5)
    _, extras = sample_src.loss(sg, mask, zs, zg, projector=proj)
    extras["projection_loss"].backward()
    assert sample_src.denoiser.head.weight.grad.abs().sum() > 0  # differentiable through the chain


class ConstantDenoiser(torch.nn.Module):
    """Stands in for the DiT: outputs `value` ((1 or B), K, D) whatever its input; keeps its conditioning API."""

    def __init__(self, inner, value):
        super().__init__()
        self.inner, self.value = inner, value

    def encode_context(self, *args, **kwargs):
        return self.inner.encode_context(*args, **kwargs)

    def condition(self, *args, **kwargs):
        return self.inner.condition(*args, **kwargs)

    def forward(self, x, *args, **kwargs):
        return self.value.expand(x.shape[0], -1, -1) if self.value.shape[0] == 1 else self.value


def test_sample_prediction_of_a_single_plan_samples_exactly_that_plan():
    """If every training plan is x*, the ideal clean-sample predictor outputs x* everywhere: DDPM sampling with
    it (noise estimate converted from the prediction, CFG and all) must return x* itself."""
    hl = _tiny_hl(prediction_type="sample")
    target = torch.randn(1, K, D, generator=torch.Generator().manual_seed(3))
    hl.denoiser = ConstantDenoiser(hl.denoiser, target)
    zs, zg = _context()
    out = hl.sample(zs, zg, generator=torch.Generator().manual_seed(4))
    assert torch.allclose(out, target.expand(3, -1, -1), atol=1e-4)


def test_sample_prediction_loss_regresses_the_clean_subgoals_and_is_the_estimate():
    zs, zg = _context()
    sg = torch.randn(3, K, D, generator=torch.Generator().manual_seed(10))
    hl = _tiny_hl(prediction_type="sample")
    hl.denoiser = ConstantDenoiser(hl.denoiser, sg)
    loss, extras = hl.loss(sg, None, zs, zg, generator=torch.Generator().manual_seed(12))
    assert loss.item() == pytest.approx(0.0, abs=1e-10)
    assert torch.equal(extras["denoised_estimate"], sg)
    eps_hl = _tiny_hl()  # the same output read as a noise prediction is far off
    eps_hl.denoiser = ConstantDenoiser(eps_hl.denoiser, sg)
    assert eps_hl.loss(sg, None, zs, zg, generator=torch.Generator().manual_seed(12))[0] > 1.0
    with pytest.raises(ValueError, match="prediction_type"):
        HighLevelPlanner(D, K, prediction_type="v")


def test_low_level_ddpm_with_sample_prediction_regresses_and_samples_the_segment():
    torch.manual_seed(0)
    ll = LowLevelPlanner(D, 6, generator="diffusion", num_layers=1, num_heads=2, hidden_dim=32, num_inference_steps=20,
                         prediction_type="sample")
    zs, ze = _context()
    segment = torch.randn(1, 6, D, generator=torch.Generator().manual_seed(5))
    ll.denoiser = ConstantDenoiser(ll.denoiser, segment)
    assert ll.loss(segment.expand(3, -1, -1), zs, ze).item() == pytest.approx(0.0, abs=1e-10)
    assert torch.allclose(ll.sample(zs, ze, generator=torch.Generator().manual_seed(6)), segment.expand(3, -1, -1), atol=1e-4)


def test_low_level_flow_with_sample_prediction_regresses_and_samples_the_segment():
    """flow_prediction="sample": the loss regresses the clean segment, and a network that predicts one segment
    everywhere makes the ODE land on it (from either source, in the recipe's 4 Euler steps)."""
    zs, ze = _context()
    segment = torch.randn(1, 6, D, generator=torch.Generator().manual_seed(5))
    for source in ("gaussian", "held_start"):
        ll = LowLevelPlanner(D, 6, num_layers=1, num_heads=2, hidden_dim=32, ode_method="euler", ode_steps=4,
                             source=source, flow_prediction="sample")
        ll.denoiser = ConstantDenoiser(ll.denoiser, segment)
        assert ll.loss(segment.expand(3, -1, -1), zs, ze).item() == pytest.approx(0.0, abs=1e-10)
        assert torch.allclose(ll.sample(zs, ze, generator=torch.Generator().manual_seed(6)), segment.expand(3, -1, -1),
                              atol=1e-5)
    velocity_ll = LowLevelPlanner(D, 6, num_layers=1, num_heads=2, hidden_dim=32)  # the same output read as a velocity
    velocity_ll.denoiser = ConstantDenoiser(velocity_ll.denoiser, segment)
    assert velocity_ll.loss(segment.expand(3, -1, -1), zs, ze).item() > 0.5
    with pytest.raises(ValueError, match="flow_prediction"):
        LowLevelPlanner(D, 6, ode_method="euler", flow_prediction="epsilon")
    with pytest.raises(ValueError, match="rectified-flow option"):
        LowLevelPlanner(D, 6, generator="diffusion", ode_method="euler", flow_prediction="sample")
    with pytest.raises(ValueError, match="0 / 0 at u = 1"):
        LowLevelPlanner(D, 6, flow_prediction="sample")  # the default dopri5


def _mixture(n, g):
    sign = torch.randint(0, 2, (n, 1), generator=g) * 2 - 1
    return torch.cat([2.0 * sign, torch.zeros(n, 1)], dim=1) + 0.3 * torch.randn(n, 2, generator=g)


def test_rectified_flow_learns_a_2d_mixture():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    ll = LowLevelPlanner(2, 1, num_layers=2, num_heads=2, hidden_dim=32, ode_method="midpoint", ode_steps=8)
    opt = torch.optim.Adam(ll.parameters(), lr=5e-3)
    ctx = torch.zeros(128, 2)
    for _ in range(300):
        loss = ll.loss(_mixture(128, g)[:, None], ctx, ctx, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    s = ll.sample(torch.zeros(1000, 2), torch.zeros(1000, 2), generator=torch.Generator().manual_seed(1))[:, 0]
    # data: modes at x = +-2 (std 0.3), y ~ N(0, 0.3^2): mean 0, var_x 4.09, var_y 0.09
    assert s.mean(0).abs().max() < 0.3
    assert 3.3 < s[:, 0].var() < 4.9 and s[:, 1].var() < 0.3
    assert (s[:, 0].abs() > 1.0).float().mean() > 0.9  # two modes, little mass in between
    assert 0.4 < (s[:, 0] > 0).float().mean() < 0.6


@pytest.mark.parametrize("source", ["gaussian", "held_start"])
def test_flow_source_distribution(source):
    """With the fresh (zero-output) velocity head the ODE is the identity, so samples are the source."""
    ll = LowLevelPlanner(D, 6, num_layers=1, num_heads=2, hidden_dim=32, source=source, held_start_noise=0.1)
    z_start = torch.randn(400, D, generator=torch.Generator().manual_seed(13))
    out = ll.sample(z_start, torch.zeros(400, D), generator=torch.Generator().manual_seed(14))
    assert out.shape == (400, 6, D)
    if source == "gaussian":
        assert out.mean().abs() < 0.05 and abs(out.std().item() - 1.0) < 0.05
    else:
        dev = out - z_start[:, None]
        assert dev.mean().abs() < 0.01 and abs(dev.std().item() - 0.1) < 0.01
    seg = torch.randn(8, 6, D)
    assert ll.loss(seg, z_start[:8], seg[:, -1]).ndim == 0


@pytest.mark.parametrize("ode_method", ["dopri5", "euler", "midpoint", "rk4"])
def test_low_level_flow_sample_with_each_solver(ode_method):
    ll = _randomise(LowLevelPlanner(D, 6, num_layers=1, num_heads=2, hidden_dim=32, ode_method=ode_method, ode_steps=5))
    zs, ze = _context()
    out = ll.sample(zs, ze)
    assert out.shape == (3, 6, D) and torch.isfinite(out).all()


def test_low_level_diffusion_variant_and_flat_use_with_masks():
    # hd ablation: DDPM segments; fd ablation: one long "segment" from z_start to z_goal with a mask
    torch.manual_seed(0)
    flat = _randomise(LowLevelPlanner(D, 12, generator="diffusion", num_layers=1, num_heads=2, hidden_dim=32, num_inference_steps=10))
    zs, zg = _context()
    mask = torch.arange(12)[None] < torch.tensor([[12], [7], [3]])
    calls = CallRecorder(flat.denoiser)
    out = flat.sample(zs, zg, segment_mask=mask, generator=torch.Generator().manual_seed(15))
    assert out.shape == (3, 12, D) and torch.all(out[~mask] == 0) and torch.isfinite(out).all()
    assert calls.batch_sizes == [3] * 10  # no CFG at this level
    traj = torch.randn(3, 12, D)
    traj2 = traj.clone()
    traj2[~mask] = 7.0
    l1 = flat.loss(traj, zs, zg, mask, generator=torch.Generator().manual_seed(16))
    l2 = flat.loss(traj2, zs, zg, mask, generator=torch.Generator().manual_seed(16))
    assert torch.allclose(l1, l2)
    with pytest.raises(ValueError, match="held_start"):
        LowLevelPlanner(D, 12, generator="diffusion", source="held_start")
    with pytest.raises(ValueError, match="Unknown ODE method"):
        LowLevelPlanner(D, 12, ode_method="adams")
    with pytest.raises(ValueError, match="segment must be"):
        flat.loss(traj[:, :5], zs, zg)


def test_retime_segment_walks_a_straight_path_faster_and_holds_its_end():
    """A segment along a straight line, walked in r of its H steps: row i sits at min((i + 1) * H / r, H)
    steps along the line; r = H (or more) leaves the segment as planned."""
    torch.manual_seed(0)
    h, z_start, velocity = 6, torch.randn(3, D), torch.randn(3, 1, D)
    segment = z_start[:, None] + torch.arange(1, h + 1)[None, :, None] * velocity
    remaining = torch.tensor([6, 4, 1])
    out = retime_segment(z_start, segment, remaining)
    torch.testing.assert_close(out[0], segment[0])
    along = (torch.arange(1, h + 1)[None] * h / remaining[:, None]).clamp(max=h)
    torch.testing.assert_close(out, z_start[:, None] + along[..., None] * velocity)
    assert torch.equal(out[2], segment[2, -1].expand(h, D))  # one step left: the subgoal at once
    curved = torch.randn(1, h, D)  # a bent path is interpolated between its planned latents
    half = retime_segment(z_start[:1], curved, torch.tensor([3]))
    torch.testing.assert_close(half[0, :3], curved[0, 1::2])
    torch.testing.assert_close(retime_segment(z_start[:1], curved, torch.tensor([12])), curved)
