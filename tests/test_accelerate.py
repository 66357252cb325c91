"""Multi-process training: `accelerate launch` of lerobot-train with hdflow, two CPU processes.

LeRobot's supported scale-out path. With accelerate 1.x, `--cpu` selects its single-process launcher,
so two CPU processes take `--multi_gpu --num_processes 2` (torchrun underneath) together with
`--policy.device=cpu`, which makes lerobot-train build `Accelerator(cpu=True)`: a gloo process group
over the two processes (this is also what a GPU-less CI machine runs). On GPUs drop
`--policy.device=cpu` and keep the rest.
"""

import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import tiny_policy_flags

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_cpu_processes_train_both_stages(point_dataset, tmp_path):
    out = tmp_path / "ddp"
    cmd = [str(BIN / "accelerate"), "launch", "--multi_gpu", "--num_processes", "2", "--num_machines", "1",
           "--mixed_precision", "no", "--dynamo_backend", "no", "--main_process_port", str(free_port()),
           str(BIN / "lerobot-train"), "--policy.type=hdflow", f"--dataset.repo_id={point_dataset.repo_id}",
           f"--dataset.root={point_dataset.root}", f"--output_dir={out}", "--policy.device=cpu",
           "--policy.push_to_hub=false", "--num_workers=0", "--batch_size=4", "--steps=6", "--save_freq=6",
           "--log_freq=2", "--policy.world_model_steps=3", *tiny_policy_flags()]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "TOKENIZERS_PARALLELISM": "false"}
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=240)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-6000:]
    # Two ranks, each with its own batch of 4; only the main process logs.
    assert "Effective batch size: 4 x 2 = 8" in output, output[-3000:]
    stages = {float(s) for s in re.findall(r"step:\d+ .*?stage:([0-9.]+)", output)}
    assert 1.0 in stages and 2.0 in stages, stages  # both stages ran under DDP

    from lerobot_hdflow.modeling_hdflow import HDFlowPolicy

    policy = HDFlowPolicy.from_pretrained(out / "checkpoints" / "last" / "pretrained_model")
    assert int(policy.training_step) == 6 and policy.config.goal_tasks
