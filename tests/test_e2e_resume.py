"""A lerobot-train run killed midway (SIGKILL, no clean-up) resumes with `--resume=true` and finishes.

The resumed run is started the way LeRobot documents it, from the last checkpoint's train_config.json
alone, and must end at the original `--steps` with the training state (step counter, both stages)
carried over.
"""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import tiny_policy_flags

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]

LEROBOT_TRAIN = str(Path(sys.executable).parent / "lerobot-train")
STEPS, SAVE_FREQ, WORLD_MODEL_STEPS = 60, 10, 30
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false"}


def last_checkpoint_step(out: Path) -> int | None:
    last = out / "checkpoints" / "last"
    return int(last.resolve().name) if last.is_symlink() and last.resolve().is_dir() else None


def test_killed_run_resumes_to_the_same_number_of_steps(point_dataset, tmp_path):
    out = tmp_path / "run"
    cmd = [LEROBOT_TRAIN, "--policy.type=hdflow", f"--dataset.repo_id={point_dataset.repo_id}",
           f"--dataset.root={point_dataset.root}", f"--output_dir={out}", "--policy.device=cpu",
           "--policy.push_to_hub=false", "--num_workers=0", "--batch_size=8", f"--steps={STEPS}",
           f"--save_freq={SAVE_FREQ}", "--log_freq=5", f"--policy.world_model_steps={WORLD_MODEL_STEPS}",
           *tiny_policy_flags()]
    with open(tmp_path / "first.log", "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=ENV)
        deadline = time.monotonic() + 240
        while last_checkpoint_step(out) is None and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, (tmp_path / "first.log").read_text()[-3000:]
    killed_at = last_checkpoint_step(out)
    assert killed_at is not None and killed_at < STEPS, "the run must be killed before its end"
    assert not (out / "checkpoints" / f"{STEPS:06d}").exists()

    config_path = out / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    result = subprocess.run([LEROBOT_TRAIN, f"--config_path={config_path}", "--resume=true"],
                            capture_output=True, text=True, env=ENV, timeout=300)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-6000:]

    assert last_checkpoint_step(out) == STEPS
    logged = [(int(s), float(g)) for s, g in re.findall(r"step:(\d+) .*?stage:([0-9.]+)", output)]
    assert logged and min(s for s, _ in logged) > killed_at  # continued, did not start over
    assert max(s for s, _ in logged) == STEPS
    assert any(g == 2.0 for _, g in logged)  # the planner stage ran after the resume

    from lerobot_hdflow.modeling_hdflow import HDFlowPolicy

    policy = HDFlowPolicy.from_pretrained(out / "checkpoints" / "last" / "pretrained_model")
    assert int(policy.training_step) == STEPS and policy.config.goal_tasks
