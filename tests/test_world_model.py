"""RSSM world model: API, categorical latents, KL balancing, losses, masking, the use_rssm=False path."""

import math

import pytest
import torch

from lerobot_hdflow.world_model import (
    WorldModel,
    info_nce_loss,
    kl_balance_loss,
    straight_through_one_hot,
    unimix_logits,
)

FEATURES = {
    "observation.state": (4,),
    "observation.images.front": (3, 16, 16),
    "observation.images.front_depth": (1, 16, 16),
}
ACTION_DIM = 2
TINY = dict(rgb_backbone="cnn", stoch_vars=4, stoch_classes=4, deter_dim=16, hidden_dim=32, embed_dim=8,
            cnn_channels=4, cnn_image_size=16, decoder_image_size=8, idm_hidden_dim=32, contrastive_dim=8,
            goal_warmup_steps=3)



def make_model(seed=0, **overrides):
    torch.manual_seed(seed)
    return WorldModel(FEATURES, ACTION_DIM, **{**TINY, **overrides})


def make_batch(batch=4, steps=6, seed=0):
    """Synthetic episodes: success episodes drift one way, failures the other; images follow the state."""
    gen = torch.Generator().manual_seed(seed)
    success = torch.arange(batch) % 2 == 0
    direction = torch.where(success, 1.0, -1.0)[:, None, None]
    actions = 0.3 * direction + 0.1 * torch.randn(batch, steps, ACTION_DIM, generator=gen)
    position = torch.cumsum(actions, dim=1)
    state = torch.cat([position, torch.sin(position)], dim=-1)
    brightness = torch.sigmoid(position.mean(-1))[:, :, None, None, None]
    images = (brightness * torch.ones(batch, steps, 3, 16, 16)).clamp(0, 1)
    depth = (1 - brightness) * torch.ones(batch, steps, 1, 16, 16)
    obs = {"observation.state": state, "observation.images.front": images, "observation.images.front_depth": depth}
    pad = torch.zeros(batch, steps, dtype=torch.bool)
    goal = {k: v[:, -1] for k, v in obs.items()}
    return obs, actions, pad, goal, success


# ----- API ---------------------------------------------------------------------------------------
def test_api_shapes():
    wm = make_model()
    obs, actions, pad, goal, success = make_batch(batch=3, steps=5)
    assert wm.latent_dim == 16 + 4 * 4
    state = wm.initial_state(3)
    state = wm.observe_step(state, {k: v[:, 0] for k, v in obs.items()}, None)
    assert wm.latent(state).shape == (3, wm.latent_dim)
    states = wm.observe(obs, actions)
    assert wm.latent(states).shape == (3, 5, wm.latent_dim)
    assert wm.encode_goal(goal).shape == (3, wm.latent_dim)
    stoch = states["stoch"]
    assert stoch.shape == (3, 5, 4, 4)
    torch.testing.assert_close(stoch.sum(-1), torch.ones(3, 5, 4))  # one-hot per variable
    loss, terms = wm.loss(obs, actions, pad, goal, success)
    assert loss.dim() == 0 and torch.isfinite(loss)
    expected = {"loss", "wm", "recon", "kl", "kl_dyn", "kl_rep", "idm", "contrastive", "contrastive_active",
                "contrastive_anchors", "contrastive_negatives"} | {f"recon/{k}" for k in FEATURES}
    assert set(terms) == expected and all(isinstance(v, float) for v in terms.values())
    assert terms["loss"] == pytest.approx(terms["wm"] + 0.1 * terms["idm"] + 0.1 * terms["contrastive"], rel=1e-5)
    assert terms["recon"] == pytest.approx(sum(terms[f"recon/{k}"] for k in FEATURES), rel=1e-5)
    recon = wm.decode(wm.latent(states)[:, 0])
    assert recon["observation.images.front"].shape == (3, 3, 8, 8) and recon["observation.state"].shape == (3, 4)


@pytest.mark.parametrize("action_conditioned", [False, True])
def test_stepwise_filtering_matches_sequence_observe(action_conditioned):
    wm = make_model(action_conditioned=action_conditioned).eval()
    obs, actions, *_ = make_batch(batch=2, steps=5)
    batched = wm.latent(wm.observe(obs, actions))
    state, prev_action = wm.initial_state(2), None
    for t in range(5):
        state = wm.observe_step(state, {k: v[:, t] for k, v in obs.items()}, prev_action)
        torch.testing.assert_close(wm.latent(state), batched[:, t])
        prev_action = actions[:, t]


def test_action_conditioning_option():
    obs, actions, *_ = make_batch(batch=2, steps=4)
    other_actions = actions + 1.0
    free = make_model().eval()
    torch.testing.assert_close(free.latent(free.observe(obs, actions)), free.latent(free.observe(obs, other_actions)))
    cond = make_model(action_conditioned=True).eval()
    lat, other = cond.latent(cond.observe(obs, actions)), cond.latent(cond.observe(obs, other_actions))
    torch.testing.assert_close(lat[:, 0], other[:, 0])  # a_{t-1} only matters from the second step on
    assert not torch.allclose(lat[:, 1:], other[:, 1:])
    with pytest.raises(ValueError, match="action-conditioned"):
        cond.observe(obs, None)


def test_goal_latent_holds_goal_observation_for_warmup_steps():
    wm = make_model().eval()
    *_, goal, _ = make_batch(batch=2)
    state = wm.initial_state(2)
    for _ in range(TINY["goal_warmup_steps"]):
        state = wm.observe_step(state, goal)
    torch.testing.assert_close(wm.encode_goal(goal), wm.latent(state))


def test_eval_mode_latents_are_deterministic_train_mode_samples():
    wm = make_model()
    obs, actions, *_ = make_batch()
    wm.eval()
    torch.testing.assert_close(wm.latent(wm.observe(obs, actions)), wm.latent(wm.observe(obs, actions)))
    wm.train()
    samples = torch.stack([wm.observe(obs, actions)["stoch"] for _ in range(5)])
    assert not all(torch.equal(samples[0], s) for s in samples[1:])


# ----- categorical latents and KL ----------------------------------------------------------------
def test_straight_through_one_hot_passes_gradients():
    torch.manual_seed(0)
    logits = torch.randn(3, 4, 5, requires_grad=True)
    for sample in (True, False):
        one_hot = straight_through_one_hot(logits, sample)
        assert torch.allclose(one_hot.detach(), torch.nn.functional.one_hot(one_hot.detach().argmax(-1), 5).float())
        (one_hot * torch.randn(3, 4, 5)).sum().backward()
        assert logits.grad is not None and logits.grad.abs().sum() > 0
        logits.grad = None


def test_unimix_keeps_every_class_probable():
    logits = torch.tensor([[50.0, -50.0, -50.0, -50.0]])
    probs = unimix_logits(logits, 0.01).exp()
    torch.testing.assert_close(probs.sum(-1), torch.ones(1))
    assert probs.min() >= 0.01 / 4 - 1e-7


def test_kl_below_free_nats_gives_zero_gradient():
    torch.manual_seed(0)
    post = torch.randn(2, 32, 32).mul(0.01).requires_grad_()
    prior = torch.randn(2, 32, 32).mul(0.01).requires_grad_()
    loss, dyn, rep = kl_balance_loss(post, prior, free_nats=1.0)
    assert (dyn < 1).all() and (rep < 1).all()
    torch.testing.assert_close(loss, torch.full((2,), 0.5 + 0.1))
    loss.sum().backward()
    assert post.grad.abs().max() == 0 and prior.grad.abs().max() == 0


def test_kl_above_free_nats_is_balanced():
    torch.manual_seed(0)
    post = torch.randn(2, 32, 32).mul(3).requires_grad_()
    prior = torch.randn(2, 32, 32).mul(3).requires_grad_()
    loss, dyn, rep = kl_balance_loss(post, prior, free_nats=1.0)
    assert (dyn > 1).all()
    torch.testing.assert_close(dyn, rep)  # same value, different gradient routing
    torch.testing.assert_close(loss, 0.5 * dyn + 0.1 * rep)
    # dyn trains only the prior, rep only the posterior.
    dyn.sum().backward(retain_graph=True)
    assert post.grad is None and prior.grad.abs().sum() > 0
    prior.grad = None
    rep.sum().backward()
    assert prior.grad is None and post.grad.abs().sum() > 0


# ----- contrastive loss --------------------------------------------------------------------------
def test_info_nce_matches_hand_computation():
    anchors = torch.tensor([[1.0, 0.0], [0.0, 2.0]])
    positives = torch.tensor([[1.0, 1.0], [0.0, 1.0]])
    negatives = torch.tensor([[-1.0, 0.0], [1.0, 0.0], [3.0, 4.0]])
    tau = 0.5

    def cos(u, v):
        return sum(a * b for a, b in zip(u, v)) / math.hypot(*u) / math.hypot(*v)

    expected = 0.0
    for a, p in zip(anchors.tolist(), positives.tolist()):
        pos = math.exp(cos(a, p) / tau)
        neg = sum(math.exp(cos(a, n) / tau) for n in negatives.tolist())
        expected += -math.log(pos / (pos + neg))
    loss = info_nce_loss(anchors, positives, negatives, tau)
    assert loss.item() == pytest.approx(expected / 2, rel=1e-6)


@pytest.mark.parametrize("all_success", [True, False])
def test_contrastive_is_zero_and_flagged_without_negatives_or_anchors(all_success):
    wm = make_model()
    obs, actions, pad, goal, _ = make_batch()
    success = torch.full((4,), all_success)
    loss, terms = wm.loss(obs, actions, pad, goal, success)
    assert terms["contrastive"] == 0.0 and terms["contrastive_active"] == 0.0
    assert math.isfinite(terms["loss"])
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in wm.parameters() if p.grad is not None)
    # A mixed batch activates it.
    _, terms = wm.loss(obs, actions, pad, goal, torch.tensor([True, False, True, False]))
    assert terms["contrastive_active"] == 1.0 and terms["contrastive"] > 0
    assert terms["contrastive_anchors"] == 12 and terms["contrastive_negatives"] == 12


def test_contrastive_pulls_success_latents_toward_goal_and_away_from_failures():
    # Only the contrastive term. Eval mode trains on posterior modes (straight-through gradients
    # still flow), so the test measures the objective's pull rather than categorical sampling noise.
    wm = make_model(lambda_wm=0.0, lambda_idm=0.0, lambda_contrastive=1.0, stoch_vars=8, stoch_classes=8).eval()
    obs, actions, pad, goal, success = make_batch(batch=6, steps=5)

    def similarity_gap():
        with torch.no_grad():
            f = wm.contrastive_head
            proj = torch.nn.functional.normalize(f(wm.latent(wm.observe(obs, actions))), dim=-1)
            goal_proj = torch.nn.functional.normalize(f(wm.encode_goal(goal)), dim=-1)
            to_goal = (proj[success] * goal_proj[success][:, None]).sum(-1).mean()
            to_fail = (proj[success].flatten(0, 1) @ proj[~success].flatten(0, 1).T).mean()
            return (to_goal - to_fail).item()

    before = similarity_gap()
    opt = torch.optim.Adam(wm.parameters(), lr=3e-3)
    for _ in range(30):
        loss, _ = wm.loss(obs, actions, pad, goal, success)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = similarity_gap()
    assert after > before + 0.3, (before, after)


# ----- training objective ------------------------------------------------------------------------
def test_loss_decreases_on_tiny_sequences():
    wm = make_model()
    obs, actions, pad, goal, success = make_batch(batch=4, steps=6)
    opt = torch.optim.Adam(wm.parameters(), lr=3e-3)
    history = []
    for _ in range(50):
        loss, terms = wm.loss(obs, actions, pad, goal, success)
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(terms)
    first, last = history[0], history[-1]
    assert last["loss"] < 0.5 * first["loss"], (first, last)
    assert last["recon"] < 0.5 * first["recon"]
    assert last["idm"] < first["idm"]


def test_idm_gradient_flows_into_world_model():
    wm = make_model(lambda_wm=0.0, lambda_contrastive=0.0, lambda_idm=1.0)
    obs, actions, pad, goal, success = make_batch()
    loss, _ = wm.loss(obs, actions, pad, goal, success)
    loss.backward()
    for module in (wm.encoder, wm.rssm.gru, wm.inverse_dynamics):
        assert sum(p.grad.abs().sum() for p in module.parameters() if p.grad is not None) > 0
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in wm.decoder.parameters())


def test_idm_on_successful_episodes_ignores_the_actions_of_failures():
    obs, actions, pad, goal, success = make_batch()
    wm = make_model(idm_successful_only=True).eval()  # deterministic latents
    _, terms = wm.loss(obs, actions, pad, goal, success)
    changed = actions.clone()
    changed[~success] += 5.0  # failed episodes' actions only
    _, terms_changed = wm.loss(obs, changed, pad, goal, success)
    assert terms_changed["idm"] == pytest.approx(terms["idm"])
    _, terms_all = make_model(idm_successful_only=False).eval().loss(obs, changed, pad, goal, success)
    assert terms_all["idm"] > terms["idm"] + 1.0


@pytest.mark.parametrize(("use_rssm", "action_conditioned"), [(True, False), (True, True), (False, False)])
def test_pad_mask_excludes_padded_steps(use_rssm, action_conditioned):
    wm = make_model(use_rssm=use_rssm, action_conditioned=action_conditioned).eval()
    obs, actions, pad, goal, success = make_batch(batch=4, steps=6)
    pad[1, 3:] = True
    pad[2, 5:] = True
    loss, terms = wm.loss(obs, actions, pad, goal, success)
    changed_obs = {k: v.clone() for k, v in obs.items()}
    changed_actions = actions.clone()
    gen = torch.Generator().manual_seed(1)
    for v in changed_obs.values():
        v[pad] = torch.rand(v[pad].shape, generator=gen)
    changed_actions[pad] = 5.0
    changed_actions[1, 2] = 7.0  # action at the last valid step leads into padding: unused too
    changed_loss, changed_terms = wm.loss(changed_obs, changed_actions, pad, goal, success)
    torch.testing.assert_close(changed_loss, loss)
    assert changed_terms == terms
    # Changing a valid step does change the loss (so the check above can fail).
    changed_obs["observation.state"][1, 2] += 1.0
    assert wm.loss(changed_obs, changed_actions, pad, goal, success)[0] != loss


def test_padding_must_be_a_suffix():
    wm = make_model()
    obs, actions, pad, goal, success = make_batch()
    pad[0, 1] = True
    with pytest.raises(ValueError, match="padding"):
        wm.loss(obs, actions, pad, goal, success)


def test_bad_batches_raise_clear_errors():
    wm = make_model()
    obs, actions, pad, goal, success = make_batch()
    obs["observation.state"][2, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="observation.state"):
        wm.loss(obs, actions, pad, goal, success)
    obs, actions, pad, goal, success = make_batch()
    with pytest.raises(ValueError, match="actions must have shape"):
        wm.loss(obs, actions[..., :1], pad, goal, success)
    with pytest.raises(ValueError, match="episode_success"):
        wm.loss(obs, actions, pad, goal, success.float())
    goal["observation.images.front_depth"][0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="observation.images.front_depth"):
        wm.loss(obs, actions, pad, goal, success)


def test_without_rssm_latents_are_encoder_features():
    wm = make_model(use_rssm=False)
    obs, actions, pad, goal, success = make_batch(batch=4, steps=5)
    assert wm.rssm is None and wm.latent_dim == wm.encoder.out_dim == 8 * len(FEATURES)
    states = wm.observe(obs, actions)
    torch.testing.assert_close(wm.latent(states), wm.encode_sequence(obs))
    state = wm.observe_step(wm.initial_state(4), {k: v[:, 0] for k, v in obs.items()}, actions[:, 0])
    torch.testing.assert_close(wm.latent(state), wm.latent(states)[:, 0])
    torch.testing.assert_close(wm.encode_goal(goal), wm.encoder(goal))
    loss, terms = wm.loss(obs, actions, pad, goal, success)
    assert terms["kl"] == 0.0 and terms["idm"] > 0 and terms["contrastive_active"] == 1.0
    loss.backward()
    assert sum(p.grad.abs().sum() for p in wm.encoder.parameters()) > 0


def test_constructor_validation():
    with pytest.raises(ValueError, match="recon_reduction"):
        make_model(recon_reduction="median")
    with pytest.raises(ValueError, match="goal_warmup_steps"):
        make_model(goal_warmup_steps=0)
