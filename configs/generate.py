"""Writes the ``lerobot-train --config_path=configs/<name>.json`` files of this folder.

One config per task of the suite and observation type (``state``, ``pixels_state``) at the paper's sizes,
plus ``one_leg_state_cpu.json`` with the CPU demo's settings (``lerobot_hdflow.demo.CPU_POLICY_FLAGS``: small
networks, no RSSM, H = 20, the IDM's lookahead refit and read-ahead) and budget (3000 + 2000 steps). The JSON files
are committed; edit this script and re-run it (``python configs/generate.py``) rather than editing them by hand, so
they stay consistent (tests/test_e2e_configs.py checks that they match).

What the files fix, and why:

- ``policy.subgoal_interval``: the paper's per-task H (one_leg 35, lamp 55, round_table 75, cabinet 75,
  Table "Task-dependent high-level planning subgoal intervals"), K = 20 subgoals.
- Paper sizes: HDFlowConfig's defaults are the paper's (RSSM 32x32 + 1024, planners 4 layers x 8 heads
  x 512, 1000 diffusion steps / 100 at inference, dopri5 with 20 steps); the ``pixels_state`` configs
  add the paper's inputs: DINOv2 on the front and wrist RGB cameras plus the depth cameras
  (``env.use_depth``; record the dataset with ``--use-depth``), with stage-1 windows read through
  LeRobot's loader (``policy.stage1_windows=loader``: video frames are decoded per window, not held in
  memory). Batch size 64, lr 1e-4 (paper).
  The paper counts epochs (100 for the world model, 10,000 for the planners); LeRobot counts optimiser
  steps, so ``steps`` / ``policy.world_model_steps`` are our budget (100k / 50k), not the paper's.
- ``env``: ``franka_assembly`` with the task, ``low`` randomness and the obs type, so ``env_eval_freq``
  evaluates the policy in simulation during training (LeRobot 0.6.1 names the flag
  ``--env_eval_freq``); ``eval`` sets the episodes of those evaluations.
- ``dataset``: ``local/<task>_low_<obs_type>`` under ``data/``, where the README's recording command
  writes it; override with ``--dataset.repo_id=... --dataset.root=...``.
"""

import json
from pathlib import Path

from lerobot_hdflow.configuration_hdflow import PAPER_SUBGOAL_INTERVALS
# The CPU config takes the demo's settings whole (small networks, H = 20, Euler steps, replanning); the paper's
# configs keep HDFlowConfig's defaults but for the per-task H.
from lerobot_hdflow.demo import CPU_POLICY_FLAGS as CPU_POLICY

CONFIG_DIR = Path(__file__).resolve().parent
OBS_TYPES = ("state", "pixels_state")



def paper_config(task: str, obs_type: str) -> dict:
    name = f"{task}_low_{obs_type}"
    pixels = obs_type != "state"
    env = {"type": "franka_assembly", "task": task, "randomness": "low", "obs_type": obs_type}
    policy = {
        "type": "hdflow",
        "subgoal_interval": PAPER_SUBGOAL_INTERVALS[task],
        "num_subgoals": 20,
        "world_model_steps": 50_000,
        "vision_backbone": "dinov2",
        "push_to_hub": False,
    }
    if pixels:
        env["use_depth"] = True
        policy["stage1_windows"] = "loader"
    return {
        "dataset": {"repo_id": f"local/{name}", "root": f"data/{name}"},
        "env": env,
        "policy": policy,
        "job_name": f"hdflow_{name}",
        "seed": 1000,
        "steps": 100_000,
        "batch_size": 64,
        # Video datasets decode frames: worth worker processes. State windows come from memory (in-process).
        "num_workers": 4 if pixels else 0,
        "log_freq": 200,
        "save_freq": 10_000,
        "env_eval_freq": 10_000,
        "eval": {"n_episodes": 10, "batch_size": 5, "use_async_envs": True},
        "wandb": {"enable": False},
    }


def cpu_config() -> dict:
    config = paper_config("one_leg", "state")
    config["policy"].update(CPU_POLICY, device="cpu", vision_backbone="cnn", world_model_steps=3_000)
    config.update(
        job_name="hdflow_one_leg_low_state_cpu",
        steps=5_000,
        batch_size=32,
        log_freq=100,
        save_freq=2_500,
        # One evaluation, at the end: a 700-step episode takes tens of seconds on a CPU.
        env_eval_freq=5_000,
        eval={"n_episodes": 4, "batch_size": 2, "use_async_envs": True},
    )
    return config


def all_configs() -> dict[str, dict]:
    configs = {
        f"{task}_{obs_type}": paper_config(task, obs_type)
        for task in PAPER_SUBGOAL_INTERVALS
        for obs_type in OBS_TYPES
    }
    configs["one_leg_state_cpu"] = cpu_config()
    return configs


def render(config: dict) -> str:
    return json.dumps(config, indent=4) + "\n"


def main() -> None:
    for name, config in all_configs().items():
        (CONFIG_DIR / f"{name}.json").write_text(render(config))
        print(CONFIG_DIR / f"{name}.json")


if __name__ == "__main__":
    main()
