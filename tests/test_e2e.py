"""The demo in miniature, through the real command lines: record -> lerobot-train -> lerobot-eval.

Same wiring as `python -m lerobot_hdflow.demo` (its CPU network sizes are imported from the demo
module), shrunk to a tiny budget: 2 successful + 1 failed one_leg episodes cut at 400 steps (the expert
succeeds in about 290), a few training steps through both stages, 2 evaluation episodes of 20 steps.
The same recorded dataset serves the in-training evaluation of configs/one_leg_state_cpu.json and the
feature-mismatch check.
"""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_hdflow.demo import CPU_POLICY_FLAGS

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
       "TOKENIZERS_PARALLELISM": "false"}
# Cheap samplers for the rollouts of a test (the demo keeps the paper's 100 DDPM steps and dopri5).
FAST_SAMPLERS = ["--policy.num_inference_steps=10", "--policy.ode_solver=euler", "--policy.ode_steps=4"]


def run(cmd: list[str], timeout: int = 300) -> str:
    result = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=timeout, cwd=REPO)
    output = result.stdout + result.stderr
    assert result.returncode == 0, f"$ {' '.join(cmd)}\n{output[-6000:]}"
    return output


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("e2e") / "one_leg_low_mini"
    output = run([sys.executable, "-m", "sim_envs.record", "--task", "one_leg", "--randomness", "low",
                  "--obs-type", "state", "--successes", "2", "--failures", "1", "--root", str(root),
                  "--repo-id", "local/one_leg_low_mini", "--seed", "0", "--num-workers", "1",
                  "--max-episode-steps", "400"])
    assert "3 episodes (2 successful, 1 failed)" in output, output[-2000:]
    return root


@pytest.fixture(scope="module")
def trained(recorded, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("e2e") / "train"
    policy_flags = [f"--policy.{k}={v}" for k, v in CPU_POLICY_FLAGS.items()]
    output = run([str(BIN / "lerobot-train"), "--policy.type=hdflow", "--dataset.repo_id=local/one_leg_low_mini",
                  f"--dataset.root={recorded}", f"--output_dir={out}", "--steps=6", "--policy.world_model_steps=3",
                  "--batch_size=4", "--policy.vision_backbone=cnn", "--policy.device=cpu",
                  "--policy.push_to_hub=false", "--save_freq=6", "--log_freq=3", "--num_workers=0", "--seed=0",
                  *policy_flags, *FAST_SAMPLERS])
    assert "Static latent dataset: 3 episodes (2 successful, 1 failed)" in output, output[-3000:]
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    assert (checkpoint / "model.safetensors").is_file()
    return checkpoint


def lerobot_eval(checkpoint: Path, out: Path, *flags: str) -> subprocess.CompletedProcess:
    cmd = [str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", "--env.type=franka_assembly",
           "--env.randomness=low", "--policy.device=cpu", f"--output_dir={out}", "--seed=10000", *flags]
    return subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=300, cwd=REPO)


def test_eval_writes_two_episodes_and_their_videos(trained, tmp_path):
    out = tmp_path / "eval"
    result = lerobot_eval(trained, out, "--env.task=one_leg", "--env.obs_type=state", "--eval.n_episodes=2",
                          "--eval.batch_size=2", "--env.episode_length=20")
    assert result.returncode == 0, (result.stdout + result.stderr)[-6000:]
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2
    assert len(info["per_task"][0]["metrics"]["successes"]) == 2
    videos = [Path(p) for p in info["overall"]["video_paths"]]
    assert len(videos) == 2 and all(p.suffix == ".mp4" and p.stat().st_size > 0 for p in videos)
    assert sorted(p.name for p in (out / "videos").rglob("*.mp4")) == ["eval_episode_0.mp4", "eval_episode_1.mp4"]


def test_cpu_config_evaluates_in_simulation_during_training(recorded, tmp_path):
    """configs/one_leg_state_cpu.json has an env section: `--env_eval_freq` runs lerobot's eval loop."""
    out = tmp_path / "train_with_eval"
    output = run([str(BIN / "lerobot-train"), "--config_path=configs/one_leg_state_cpu.json",
                  "--dataset.repo_id=local/one_leg_low_mini", f"--dataset.root={recorded}", f"--output_dir={out}",
                  "--steps=4", "--policy.world_model_steps=2", "--batch_size=4", "--save_freq=4", "--log_freq=2",
                  "--env_eval_freq=4", "--eval.n_episodes=1", "--eval.batch_size=1", "--env.episode_length=10",
                  *FAST_SAMPLERS])
    assert "Eval policy at step 4" in output and "'n_episodes': 1" in output, output[-3000:]
    videos = list((out / "eval" / "videos_step_000004").rglob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 0


def test_demo_driver_reuses_a_recorded_dataset_trains_evaluates_and_summarises(recorded, tmp_path):
    """`python -m lerobot_hdflow.demo` itself, at a tiny budget, on the mini dataset placed where the demo
    looks for an earlier recording, with the episode limit it was recorded with (so it is reused, not re-recorded)."""
    out = tmp_path / "demo"
    (out / "data").mkdir(parents=True)
    (out / "data" / "one_leg_low_s2_f1_p0").symlink_to(recorded)  # the mini dataset is the plain script's
    samplers = [f"--policy-flag={flag.removeprefix('--policy.')}" for flag in FAST_SAMPLERS]
    output = run([sys.executable, "-m", "lerobot_hdflow.demo", "--out", str(out), "--successes", "2",
                  "--failures", "1", "--perturbation", "0", "--max-episode-steps", "400", "--steps", "4",
                  "--batch-size", "4", "--eval-episodes", "2", "--eval-episode-length", "10", "--workers", "1", *samplers])
    assert "Reusing the dataset recorded earlier" in output, output[-3000:]
    assert re.search(r"HDFlow on one_leg \(low\): \d+\.\d% success over 2 episodes, \d+\.\d\d phases", output)
    summary = json.loads(next((out / "runs").glob("*/demo_summary.json")).read_text())
    assert summary["eval_episodes"] == 2 and len(summary["videos"]) == 2
    assert set(summary["seconds"]) == {"train", "eval"}  # nothing recorded
    assert (Path(summary["checkpoint"]) / "model.safetensors").is_file()


# A one_leg state checkpoint (environment_state of 14: 2 parts) evaluated on lamp (3 parts: 21), and on
# one_leg with cameras only (no observation.state / environment_state at all).
MISMATCHES = {
    "another_task": (["--env.task=lamp", "--env.obs_type=state"], "observation.environment_state"),
    "another_obs_type": (["--env.task=one_leg", "--env.obs_type=pixels", "--env.image_size=64"], "observation.state"),
}


@pytest.fixture(scope="module", params=sorted(MISMATCHES))
def mismatched_eval(request, trained, tmp_path_factory) -> tuple[subprocess.CompletedProcess, str, Path]:
    flags, feature = MISMATCHES[request.param]
    out = tmp_path_factory.mktemp("e2e") / f"eval_{request.param}"
    result = lerobot_eval(trained, out, *flags, "--eval.n_episodes=1", "--eval.batch_size=1", "--env.episode_length=3")
    return result, feature, out


def test_eval_with_other_features_fails(mismatched_eval):
    result, _, out = mismatched_eval
    assert result.returncode != 0
    assert not (out / "eval_info.json").exists()


def test_eval_with_other_features_names_the_feature_and_the_checkpoint(mismatched_eval):
    result, feature, _ = mismatched_eval
    errors = re.findall(r"^[\w.]*(?:Error|Exception): .*$", result.stderr, flags=re.MULTILINE)
    assert errors, result.stderr[-3000:]
    error = errors[-1]  # the exception lerobot-eval exits with
    assert feature in error and ("checkpoint" in error or "trained" in error), error
