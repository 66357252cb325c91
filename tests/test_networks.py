"""Transformer backbones: the precomputed (context, timestep) conditioning the samplers use gives the plain
forward's output, for one step and for every step of a schedule computed at once."""

import torch

from lerobot_hdflow.diffusion import ddpm_reverse_loop
from lerobot_hdflow.energy_model import EnergyModel
from lerobot_hdflow.low_level_planner import LowLevelPlanner
from lerobot_hdflow.networks import SequenceDenoiser

D, S = 6, 7


def _randomised(module, seed=0):
    """Perturb every parameter: the zero-initialised adaLN gates and heads would make outputs trivial."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g))
    return module.eval()


def _inputs(b=3, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, S, D, generator=g), torch.randn(b, 2, D, generator=g)


def test_schedule_conditioning_equals_the_plain_forward_at_every_step():
    net = _randomised(SequenceDenoiser(D, S, 2, hidden_dim=16, num_layers=2, num_heads=2))
    x, context = _inputs()
    drop = torch.tensor([False, True, False])
    mask = torch.tensor([[True] * S, [True] * 3 + [False] * 4, [True] * S])
    timesteps = torch.tensor([0.0, 10.0, 500.0, 999.0])
    with torch.no_grad():
        schedule = net.condition(context, timesteps[:, None].expand(-1, 3), drop)
        for j, t in enumerate(timesteps):
            plain = net(x, t.expand(3), context, mask, drop)
            torch.testing.assert_close(net(x, mask=mask, conditioning=schedule.at(j)), plain)  # rounding only
        # one step's conditioning, and the context encoded once for times not known in advance (ODE solvers)
        t = torch.full((3,), 321.0)
        encoded = net.encode_context(context, drop)
        for conditioning in (net.condition(context, t, drop), net.condition(timestep=t, encoded=encoded)):
            torch.testing.assert_close(net(x, mask=mask, conditioning=conditioning), net(x, t, context, mask, drop))


def test_energy_with_precomputed_context_equals_the_plain_energy_and_its_gradient():
    ebm = _randomised(EnergyModel(D, num_layers=2, num_heads=2, hidden_dim=16, max_subgoals=S))
    x, context = _inputs()
    z_start, z_goal = context[:, 0], context[:, 1]
    with torch.no_grad():
        conditioning = ebm.condition(z_start, z_goal)
    grads = []
    for kwargs in ({"z_start": z_start, "z_goal": z_goal}, {"conditioning": conditioning}):
        x_req = x.clone().requires_grad_(True)
        energy = ebm(x_req, None, **kwargs)
        grads.append((energy, torch.autograd.grad(energy.sum(), x_req)[0]))
    torch.testing.assert_close(grads[0][0], grads[1][0])
    torch.testing.assert_close(grads[0][1], grads[1][1])


def test_low_level_ddpm_sample_equals_the_loop_over_plain_forwards():
    torch.manual_seed(0)
    ll = LowLevelPlanner(D, S, generator="diffusion", num_layers=1, num_heads=2, hidden_dim=16,
                         num_train_steps=100, num_inference_steps=12)
    _randomised(ll)
    z_start, z_end = torch.randn(2, D), torch.randn(2, D)
    out = ll.sample(z_start, z_end, generator=torch.Generator().manual_seed(3))
    g = torch.Generator().manual_seed(3)
    context = torch.stack([z_start, z_end], dim=1)
    with torch.no_grad():
        ref = ddpm_reverse_loop(
            ll.schedule, lambda x, j: ll.denoiser(x, ll.schedule.inference_timesteps[j].expand(2), context),
            torch.randn(2, S, D, generator=g), generator=g,
        )
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-5)
