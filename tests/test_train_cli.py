"""`lerobot-train --policy.type=hdflow` end to end, as a user runs it (subprocesses, tiny sizes, CPU).

Each run stays well under a minute on a 2-core machine: the sizes come from conftest.TINY_POLICY_KWARGS.
"""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import tiny_policy_flags
from safetensors.torch import load_file

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

LOG_LINE = re.compile(r"step:(\d+) .*? loss:([0-9.]+) .*stage:([0-9.]+)")
LERBOT_TRAIN = str(Path(sys.executable).parent / "lerobot-train")


def run_train(dataset, output_dir: Path, *flags: str, timeout: int = 240) -> str:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false"}
    cmd = [LERBOT_TRAIN, f"--dataset.repo_id={dataset.repo_id}", f"--dataset.root={dataset.root}",
           f"--output_dir={output_dir}", "--policy.device=cpu", "--policy.push_to_hub=false", "--num_workers=0",
           "--wandb.enable=false", "--log_freq=5", "--batch_size=8", *flags]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-6000:]
    return output


def logged_losses(output: str) -> dict[int, list[float]]:
    """Logged training loss per stage, in step order."""
    per_stage: dict[int, list[float]] = {}
    for _, loss, stage in sorted((int(s), float(l), float(g)) for s, l, g in LOG_LINE.findall(output)):
        per_stage.setdefault(int(stage), []).append(loss)
    return per_stage


def checkpoint(output_dir: Path, step: str = "last") -> Path:
    return output_dir / "checkpoints" / step / "pretrained_model"


TWO_STAGE_FLAGS = ("--policy.type=hdflow", "--steps=40", "--save_freq=20", "--policy.world_model_steps=20",
                   "--policy.optimizer_lr=1e-3", *tiny_policy_flags())


@pytest.fixture(scope="module")
def two_stage_run(point_dataset, tmp_path_factory):
    """One run through both stages (Algorithm 1), checkpointed at the stage switch and at the end."""
    out = tmp_path_factory.mktemp("cli") / "both"
    return out, run_train(point_dataset, out, *TWO_STAGE_FLAGS)


def test_train_both_stages_with_the_loss_going_down(two_stage_run):
    out, output = two_stage_run
    losses = logged_losses(output)
    assert sorted(losses) == [1, 2], output[-3000:]
    for stage, values in losses.items():
        assert len(values) == 4
        # The mean of the last two logged windows is below the first window, in each stage.
        assert sum(values[-2:]) / 2 < values[0], (stage, values)
    assert "Static latent dataset: 10 episodes (6 successful, 4 failed)" in output
    for term in ("wm:", "idm:", "contrastive:", "hl_loss:", "ll_loss:", "ebm_loss:", "projection_loss:"):
        assert term in output

    from lerobot_hdflow.modeling_hdflow import HDFlowPolicy

    policy = HDFlowPolicy.from_pretrained(checkpoint(out))
    assert int(policy.training_step) == 40 and policy.config.goal_tasks and policy.projector.num_sequences > 1


def test_the_same_command_trains_the_same_weights(point_dataset, two_stage_run, tmp_path):
    """lerobot-train's --seed (its default here) fixes both stages bit for bit: a benchmark's training is
    reproducible on one machine and install."""
    out = tmp_path / "again"
    run_train(point_dataset, out, *TWO_STAGE_FLAGS)
    first = load_file(checkpoint(two_stage_run[0], "000040") / "model.safetensors")
    again = load_file(checkpoint(out) / "model.safetensors")
    assert first.keys() == again.keys()
    assert [key for key in first if not torch.equal(first[key], again[key])] == []


def test_planner_stage_alone_from_policy_path(point_dataset, two_stage_run, tmp_path):
    """Stage 2 alone on top of a checkpoint given with --policy.path, with a changed planner setting."""
    ckpt = checkpoint(two_stage_run[0])
    out = tmp_path / "planner"
    output = run_train(point_dataset, out, f"--policy.path={ckpt}", "--policy.training_stage=planner",
                       "--steps=5", "--save_freq=5", "--policy.use_manifold_projection=false")
    assert set(logged_losses(output)) == {2}
    from lerobot_hdflow.modeling_hdflow import HDFlowPolicy

    before, after = HDFlowPolicy.from_pretrained(ckpt), HDFlowPolicy.from_pretrained(checkpoint(out))
    for key, value in before.world_model.state_dict().items():  # frozen: unchanged by stage 2
        assert torch.equal(value, after.world_model.state_dict()[key]), key
    assert after.projector is None and after.config.training_stage == "planner"


def test_planner_stage_on_a_stage_1_checkpoint_with_other_planner_shapes(point_dataset, two_stage_run, tmp_path):
    """The checkpoint at the stage switch has untrained planners: stage 2 may build them with another subgoal
    interval and count (the subgoal-count study on one world model) and keeps the world model as it was."""
    ckpt = checkpoint(two_stage_run[0], "000020")
    out = tmp_path / "other_shapes"
    output = run_train(point_dataset, out, f"--policy.path={ckpt}", "--policy.training_stage=planner",
                       "--steps=5", "--save_freq=5", "--policy.subgoal_interval=3", "--policy.num_subgoals=4")
    assert set(logged_losses(output)) == {2}
    from lerobot_hdflow.modeling_hdflow import HDFlowPolicy

    before, after = HDFlowPolicy.from_pretrained(ckpt), HDFlowPolicy.from_pretrained(checkpoint(out))
    assert not before.planners_trained and after.planners_trained
    for key, value in before.world_model.state_dict().items():
        assert torch.equal(value, after.world_model.state_dict()[key]), key
    assert after.low_level.segment_length == 3 and after.projector.max_subgoals == 4


def test_resume_continues_in_the_planner_stage(point_dataset, two_stage_run, tmp_path):
    # On a copy (links kept): resuming moves the checkpoints/last link, which other tests read in the shared run.
    out = tmp_path / "resumed"
    shutil.copytree(two_stage_run[0], out, symlinks=True)
    config_path = checkpoint(out, "000020") / "train_config.json"
    output = run_train(point_dataset, out, f"--config_path={config_path}", "--resume=true", "--steps=25")
    assert set(logged_losses(output)) == {2}, output[-3000:]  # steps 21..25 come after the switch
    assert "building the static latent dataset" in output


def test_train_image_dataset_both_stages(point_image_dataset, tmp_path):
    out = tmp_path / "image"
    output = run_train(point_image_dataset, out, "--policy.type=hdflow", "--steps=10", "--save_freq=10",
                       "--policy.world_model_steps=5", *tiny_policy_flags())
    assert sorted(logged_losses(output)) == [1, 2]
    assert "recon/observation.images.front" in output
    from lerobot_hdflow.modeling_hdflow import HDFlowPolicy

    from lerobot.policies.factory import make_pre_post_processors
    from test_policy_contract import observation

    policy = HDFlowPolicy.from_pretrained(checkpoint(out))
    assert "observation.images.front" in policy.config.image_features
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint(out)))
    obs = pre(observation(point_image_dataset, batch_size=2))
    assert obs["observation.images.front"].shape == (2, 3, 32, 32)
    assert post(policy.select_action(obs)).shape == (2, 8)
