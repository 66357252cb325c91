"""Local PCA projection and the ManifoldProjector bank."""

import io

import pytest
import torch
from safetensors.torch import load_model, save_model

from lerobot_hdflow.manifold_projection import ManifoldProjector, local_pca_basis, project_onto_local_subspace


def _points_on_plane(n, dim, generator, offset=3.0, noise=0.0):
    """n points on a random 2-D affine plane in R^dim (plus optional off-plane noise)."""
    basis, _ = torch.linalg.qr(torch.randn(dim, 2, generator=generator, dtype=torch.float64))
    coords = torch.randn(n, 2, generator=generator, dtype=torch.float64) * torch.tensor([3.0, 1.0], dtype=torch.float64)
    pts = offset + coords @ basis.T
    return pts + noise * torch.randn(n, dim, generator=generator, dtype=torch.float64), basis


def test_projection_is_idempotent_and_lands_on_the_local_subspace():
    g = torch.Generator().manual_seed(0)
    neighbours, plane = _points_on_plane(10, 6, g)
    mean, basis, rank = local_pca_basis(neighbours)
    assert rank.item() == 2
    u = basis[:, :2]
    assert torch.allclose(u.T @ u, torch.eye(2, dtype=torch.float64), atol=1e-10)
    assert torch.all(basis[:, 2:] == 0)
    # the principal subspace is the plane
    assert torch.allclose(u @ u.T, plane @ plane.T, atol=1e-8)
    z = torch.randn(5, 6, generator=g, dtype=torch.float64) * 4
    p = project_onto_local_subspace(z, mean, basis)
    assert torch.allclose(project_onto_local_subspace(p, mean, basis), p, atol=1e-10)
    assert torch.allclose((z - p) @ u, torch.zeros(5, 2, dtype=torch.float64), atol=1e-10)  # residual orthogonal to U
    assert torch.allclose(project_onto_local_subspace(neighbours, mean, basis), neighbours, atol=1e-10)


@pytest.mark.parametrize("variances, expected_rank", [([90.0, 9.2, 0.5, 0.3], 2), ([90.0, 8.95, 0.65, 0.4], 3)])
def test_rank_is_fewest_components_keeping_99_percent(variances, expected_rank):
    """Neighbours built with exactly these principal variances (random rotation in R^7)."""
    g = torch.Generator().manual_seed(1)
    n, dim = 8, 7
    # centred, mutually orthogonal columns of an n x 4 matrix give exact principal variances
    q, _ = torch.linalg.qr(torch.randn(n, n, generator=g, dtype=torch.float64))
    q = q[:, 1:5] - q[:, 1:5].mean(0)
    q, _ = torch.linalg.qr(q)
    rot, _ = torch.linalg.qr(torch.randn(dim, 4, generator=g, dtype=torch.float64))
    pts = 5.0 + (q * torch.tensor(variances, dtype=torch.float64).sqrt()) @ rot.T
    _, _, rank = local_pca_basis(pts, variance_retention=0.99)
    assert rank.item() == expected_rank


def test_weights_drop_neighbours_and_batches_are_independent():
    g = torch.Generator().manual_seed(2)
    good, _ = _points_on_plane(6, 5, g)
    outliers = torch.randn(3, 5, generator=g, dtype=torch.float64) * 50
    pts = torch.cat([good, outliers])[None].repeat(2, 1, 1)
    weights = torch.tensor([[True] * 6 + [False] * 3, [True] * 9])
    mean, basis, rank = local_pca_basis(pts, weights=weights)
    ref_mean, ref_basis, ref_rank = local_pca_basis(good)
    assert torch.allclose(mean[0], ref_mean) and rank[0] == ref_rank == 2
    assert torch.allclose(basis[0] @ basis[0].T, ref_basis @ ref_basis.T, atol=1e-8)
    assert rank[1] > 2


def _bank(n=12, k=3, d=4, seed=3):
    g = torch.Generator().manual_seed(seed)
    flat, _ = _points_on_plane(n, k * d, g)
    return flat.float().view(n, k, d)


def test_nearest_neighbours_by_cosine_similarity_and_coverage():
    bank = _bank()
    proj = ManifoldProjector(max_subgoals=3, latent_dim=4, num_neighbours=4)
    mask = torch.ones(12, 3, dtype=torch.bool)
    mask[5, 2] = False  # sequence 5 is shorter
    proj.set_bank(bank, mask)
    query = 7.0 * bank[[3, 5]]  # cosine ignores scale
    neigh, valid = proj.nearest_neighbours(query)
    assert torch.equal(neigh[0, 0], bank[3])
    assert not torch.equal(neigh[1, 0], proj.bank[5])  # 5 lacks a slot the query uses
    assert valid.all()
    short = torch.tensor([[True, True, False]] * 2)
    neigh, _ = proj.nearest_neighbours(query, short)
    assert torch.equal(neigh[1, 0], proj.bank[5])  # restricted to 2 slots, 5 is the best match
    proj.validate_coverage(None)
    tiny = ManifoldProjector(3, 4)
    tiny.set_bank(bank[:2], torch.tensor([[True, True, False], [True, True, True]]))
    with pytest.raises(ValueError, match="fewer than 2"):
        tiny.validate_coverage(None)
    with pytest.raises(ValueError, match="at least 2"):
        ManifoldProjector(3, 4).validate_coverage(None)


def test_project_without_noise_lands_on_the_bank_plane():
    bank = _bank(n=10)
    proj = ManifoldProjector(3, 4, num_neighbours=10)
    proj.set_bank(bank)
    z = torch.randn(2, 3, 4, generator=torch.Generator().manual_seed(4)) * 3
    out = proj.project(z, z, alpha_cumprod=1.0)
    mean, basis, _ = local_pca_basis(bank.flatten(1).double())
    expected = project_onto_local_subspace(z.flatten(1).double(), mean, basis).view(2, 3, 4)
    assert torch.allclose(out.double(), expected, atol=1e-3)
    noisy = proj.project(z, z, alpha_cumprod=0.5, generator=torch.Generator().manual_seed(5))
    assert noisy.shape == z.shape and torch.isfinite(noisy).all()


def test_projection_loss_zero_on_manifold_and_differentiable_off_it():
    bank = _bank(n=10)
    proj = ManifoldProjector(3, 4, num_neighbours=10)
    proj.set_bank(bank)
    assert proj.projection_loss(bank[:4]).item() < 1e-8
    z = (bank[:4] + torch.randn(4, 3, 4, generator=torch.Generator().manual_seed(6))).requires_grad_(True)
    loss = proj.projection_loss(z, torch.ones(4, 3, dtype=torch.bool), sample_weights=torch.ones(4))
    loss.backward()
    assert loss.item() > 0.1 and z.grad.abs().sum() > 0


def test_bank_state_dict_round_trip_bit_exact_with_different_sizes():
    bank = torch.randn(7, 3, 4, generator=torch.Generator().manual_seed(7))
    mask = torch.rand(7, 3, generator=torch.Generator().manual_seed(8)) > 0.3
    src = ManifoldProjector(3, 4)
    src.set_bank(bank, mask)
    buf = io.BytesIO()
    torch.save(src.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf)
    presized = ManifoldProjector(3, 4)
    presized.set_bank(torch.randn(2, 3, 4))  # a bank of another size already in place
    for dst in (ManifoldProjector(3, 4), presized):
        dst.load_state_dict(state)
        assert dst.num_sequences == 7
        assert torch.equal(dst.bank.view(torch.int32), src.bank.view(torch.int32))
        assert torch.equal(dst.bank_mask, src.bank_mask)
        assert torch.equal(dst.bank_sq_norms, src.bank_sq_norms)  # derived buffer follows the loaded bank
    with pytest.raises(ValueError, match="Bank must be"):
        ManifoldProjector(3, 5).load_state_dict(state)


def test_bank_safetensors_round_trip_as_in_lerobot_checkpoints(tmp_path):
    src = ManifoldProjector(3, 4)
    src.set_bank(torch.randn(9, 3, 4, generator=torch.Generator().manual_seed(9)))
    save_model(src, str(tmp_path / "model.safetensors"))
    dst = ManifoldProjector(3, 4)
    dst.set_bank(torch.randn(4, 3, 4))
    load_model(dst, str(tmp_path / "model.safetensors"))
    assert torch.equal(dst.bank, src.bank) and torch.equal(dst.bank_mask, src.bank_mask)
    query = torch.randn(2, 3, 4, generator=torch.Generator().manual_seed(10))
    for a, b in zip(dst.nearest_neighbours(query), src.nearest_neighbours(query), strict=True):
        assert torch.equal(a, b)
