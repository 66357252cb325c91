"""Energy model: contrastive loss formula, masking, and learning to rank successes below failures."""

import math

import pytest
import torch

from lerobot_hdflow.energy_model import EnergyModel, energy_contrastive_loss


def _tiny(latent_dim=4, **kw):
    torch.manual_seed(0)
    return EnergyModel(latent_dim, num_layers=1, num_heads=2, hidden_dim=32, max_subgoals=8, **kw)


def test_contrastive_loss_is_softplus_of_energy_gap():
    e_pos, e_neg = torch.tensor([0.0, 1.0, -2.0]), torch.tensor([1.0, 1.0, 3.0])
    expected = sum(math.log1p(math.exp(p - n)) for p, n in zip(e_pos.tolist(), e_neg.tolist(), strict=True)) / 3
    assert energy_contrastive_loss(e_pos, e_neg).item() == pytest.approx(expected, rel=1e-6)
    all_pairs = energy_contrastive_loss(e_pos, e_neg[:2], pairing="all")
    expected_all = sum(math.log1p(math.exp(p - n)) for p in e_pos.tolist() for n in e_neg[:2].tolist()) / 6
    assert all_pairs.item() == pytest.approx(expected_all, rel=1e-6)
    with pytest.raises(ValueError, match="pairing='all'"):
        energy_contrastive_loss(e_pos, e_neg[:2])


def test_energy_shape_and_padded_subgoals_are_ignored():
    model = _tiny()
    for p in model.parameters():  # leave the zero-initialised adaLN of a fresh model
        p.data.add_(0.1 * torch.randn_like(p))
    g = torch.Generator().manual_seed(1)
    z = torch.randn(3, 5, 4, generator=g)
    zs, zg = torch.randn(3, 4, generator=g), torch.randn(3, 4, generator=g)
    mask = torch.tensor([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1], [1, 0, 0, 0, 0]], dtype=torch.bool)
    e = model(z, mask, zs, zg)
    assert e.shape == (3,)
    z2 = z.clone()
    z2[~mask] = 100.0
    assert torch.allclose(model(z2, mask, zs, zg), e, atol=1e-5)
    assert not torch.allclose(model(z2, None, zs, zg), e, atol=1e-3)
    with pytest.raises(ValueError, match="subgoals must be"):
        model(z[..., :3], mask, zs, zg)


def test_energy_learns_to_rank_successes_below_failures():
    g = torch.Generator().manual_seed(2)
    model = _tiny()
    direction = torch.randn(4, generator=g)

    def batch(n):
        zs, zg = torch.randn(n, 4, generator=g), torch.randn(n, 4, generator=g)
        base = torch.randn(n, 3, 4, generator=g) * 0.5
        return base + direction, base - direction, zs, zg  # successes along +direction

    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(60):
        pos, neg, zs, zg = batch(32)
        loss = energy_contrastive_loss(model(pos, None, zs, zg), model(neg, None, zs, zg))
        opt.zero_grad()
        loss.backward()
        opt.step()
    pos, neg, zs, zg = batch(200)
    with torch.no_grad():
        e_pos, e_neg = model(pos, None, zs, zg), model(neg, None, zs, zg)
    assert (e_pos < e_neg).float().mean().item() > 0.95
    assert loss.item() < 0.2
