"""What `forward` logs: the terms of the current stage only (plus `stage`), with keys that depend on the
config alone (LeRobot averages each key over its log window and reduces it across processes)."""

import pytest
import torch
from test_policy_contract import make_tiny, train_steps, training_batches

WORLD_MODEL_TERMS = {"wm", "recon", "kl", "kl_dyn", "kl_rep", "idm", "contrastive", "contrastive_active",
                     "contrastive_anchors", "contrastive_negatives"}
PLANNER_TERMS = {
    "hdflow": {"hl_loss", "ll_loss", "projection_loss", "ebm_loss", "energy_success", "energy_failure"},
    "hf": {"hl_loss", "ll_loss"},  # no energy model, no projection
    "fd": {"ll_loss"},  # flat: no high level
}


@pytest.mark.parametrize("variant", sorted(PLANNER_TERMS))
def test_each_stage_logs_its_own_terms_with_stable_keys(point_dataset, variant):
    torch.manual_seed(0)
    policy, pre, _, _ = make_tiny(point_dataset, variant=variant)  # world_model_steps=3
    logs = train_steps(policy, pre, training_batches(point_dataset, policy.config), 5)
    stage1, stage2 = logs[:3], logs[3:]
    recon_keys = {k for k in stage1[0] if k.startswith("recon/")}
    assert recon_keys == {"recon/observation.state", "recon/observation.environment_state"}
    assert set(stage1[0]) == {"loss", "stage"} | WORLD_MODEL_TERMS | recon_keys
    assert set(stage2[0]) == {"loss", "stage"} | PLANNER_TERMS[variant]
    for stage_logs in (stage1, stage2):
        assert all(set(terms) == set(stage_logs[0]) for terms in stage_logs)
    assert [t["stage"] for t in logs] == [1.0, 1.0, 1.0, 2.0, 2.0]
    # The logged total is the weighted sum of the logged terms.
    c = policy.config
    weights = {"hl_loss": c.lambda_hl, "ll_loss": c.lambda_ll, "ebm_loss": c.lambda_ebm, "projection_loss": c.lambda_proj}
    last = stage2[-1]
    assert last["loss"] == pytest.approx(sum(w * last[k] for k, w in weights.items() if k in last), rel=1e-5)
