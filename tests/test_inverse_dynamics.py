"""Inverse dynamics models: a_t = MLP(z_t, z_{t+1}) and the multi-step a_t = MLP(z_t, z_{t+k}, k)."""

import pytest
import torch

from lerobot_hdflow.inverse_dynamics import InverseDynamics



def test_shapes():
    idm = InverseDynamics(latent_dim=6, action_dim=3, hidden_dim=16, num_layers=2)
    assert idm(torch.randn(4, 6), torch.randn(4, 6)).shape == (4, 3)
    assert idm(torch.randn(2, 5, 6), torch.randn(2, 5, 6)).shape == (2, 5, 3)


def test_fits_linear_dynamics():
    """a = W (z_{t+1} - z_t) is learned to a small fraction of the action variance."""
    torch.manual_seed(0)
    latent_dim, action_dim = 8, 3
    weight = torch.randn(action_dim, latent_dim)
    z_t = torch.randn(512, latent_dim)
    z_next = z_t + 0.5 * torch.randn(512, latent_dim)
    actions = (z_next - z_t) @ weight.T
    idm = InverseDynamics(latent_dim, action_dim, hidden_dim=64, num_layers=2)
    opt = torch.optim.Adam(idm.parameters(), lr=3e-3)
    for _ in range(300):
        loss = (idm(z_t, z_next) - actions).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    z_test = torch.randn(256, latent_dim)
    z_test_next = z_test + 0.5 * torch.randn(256, latent_dim)
    a_test = (z_test_next - z_test) @ weight.T
    test_mse = (idm(z_test, z_test_next) - a_test).pow(2).mean()
    assert test_mse < 0.05 * a_test.var(), (test_mse, a_test.var())


def test_sequence_loss_uses_valid_transitions_only():
    torch.manual_seed(0)
    idm = InverseDynamics(4, 2, hidden_dim=8, num_layers=1)
    latents, actions = torch.randn(2, 5, 4), torch.randn(2, 5, 2)
    valid = torch.tensor([[True] * 5, [True, True, True, False, False]])
    pred = idm(latents[:, :-1], latents[:, 1:])
    sq = (pred - actions[:, :-1]).pow(2).mean(-1)
    expected = (sq[0].sum() + sq[1, :2].sum()) / 6  # 4 + 2 transitions with both ends valid
    torch.testing.assert_close(idm.loss(latents, actions, valid), expected)
    changed_latents, changed_actions = latents.clone(), actions.clone()
    changed_latents[1, 3:] = 100.0
    changed_actions[1, 2:] = -100.0
    torch.testing.assert_close(idm.loss(changed_latents, changed_actions, valid), expected)
    torch.testing.assert_close(idm.loss(latents, actions), sq.mean())
    assert idm.loss(latents, actions, torch.zeros(2, 5, dtype=torch.bool)) == 0


def test_multi_step_model_reads_how_far_ahead_its_target_is():
    """First actions that depend on the path's length: a_t = s / k for z_{t+k} = z_t + k s. A one-step target
    z_t + (z_{t+k} - z_t) / k = z_t + s does not tell k, so no model of it can beat Var(1/k) E[s^2] (the closed
    form below); the multi-step model, told k, fits far below that."""
    torch.manual_seed(0)
    latent_dim, max_k = 4, 5

    def draw(n):
        z_t, s = torch.randn(n, latent_dim), torch.randn(n, latent_dim)
        k = torch.randint(1, max_k + 1, (n,))
        return z_t, z_t + k[:, None] * s, k, s / k[:, None]

    inv_k = 1.0 / torch.arange(1, max_k + 1, dtype=torch.float32)
    one_step_floor = inv_k.pow(2).mean() - inv_k.mean() ** 2  # Var(1/k) E[s^2], per action dimension
    idm = InverseDynamics(latent_dim, latent_dim, hidden_dim=128, num_layers=2, max_offset=max_k)
    opt = torch.optim.Adam(idm.parameters(), lr=3e-3)
    for _ in range(600):
        z_t, z_ahead, k, actions = draw(512)
        loss = idm.squared_error(z_t, z_ahead, actions, k).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    z_t, z_ahead, k, actions = draw(2048)
    assert idm.squared_error(z_t, z_ahead, actions, k).mean() < 0.1 * one_step_floor
    # Omitted, the offset is 1: consecutive latents, as stage 1 trains it.
    torch.testing.assert_close(idm(z_t, z_ahead), idm(z_t, z_ahead, torch.ones_like(k)))


def test_one_step_model_refuses_an_offset():
    idm = InverseDynamics(3, 2, hidden_dim=8, num_layers=1)
    with pytest.raises(ValueError, match="idm_target=ahead"):
        idm(torch.randn(4, 3), torch.randn(4, 3), torch.full((4,), 2))
