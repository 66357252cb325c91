"""How learnable a recorded dataset is: a plain behaviour-cloning probe trained on its successful episodes.

Fits an MLP (raw state + part poses -> action, MSE, the policy's normalisation with its deviation
floor) to the successful episodes of each dataset and rolls it out in the env from unseen seeds,
reporting the phases each episode completes. It is not a method we ship; it isolates the data: with the
true state as input and no world model in between, a dataset whose probe cannot complete even the first
phase shows too little of the state space near the expert's path for any learner to recover from its
own small errors (the plain script never leaves its path; `sim_envs.record --perturbation-probability`
widens it). Appends one section per run to benchmarks/results/coverage_probe.md.

Usage: python benchmarks/coverage_probe.py --dataset-root <dataset> [--dataset-root <other> ...]
           [--steps 2500] [--episodes 6]
"""

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from sim_bench_utils import RESULTS_DIR, append_result, command_line, header, machine_info, now

from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot_hdflow.configuration_hdflow import HDFlowConfig
from sim_envs.env import FrankaAssemblyEnv

MD_PATH = RESULTS_DIR / "coverage_probe.md"
STD_FLOOR = HDFlowConfig.state_std_floor  # the policy's default deviation floor


def successful_frames(root: Path) -> tuple[np.ndarray, np.ndarray]:
    data = LeRobotDataset("local/probe", root=root).hf_dataset.with_format("numpy")
    keep = np.asarray(data["episode_success"]).ravel().astype(bool)
    inputs = np.concatenate([np.asarray(data["observation.state"]), np.asarray(data["observation.environment_state"])], 1)
    return inputs[keep].astype(np.float32), np.asarray(data["action"])[keep].astype(np.float32)


def train_probe(inputs: np.ndarray, actions: np.ndarray, steps: int, seed: int):
    torch.manual_seed(seed)
    mean, std = inputs.mean(0), np.maximum(inputs.std(0), STD_FLOOR)
    x, y = torch.from_numpy((inputs - mean) / std), torch.from_numpy(actions)
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 512), torch.nn.Mish(), torch.nn.Linear(512, 512),
                              torch.nn.Mish(), torch.nn.Linear(512, y.shape[1]))
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    for _ in range(steps):
        idx = torch.randint(0, len(x), (256,))
        loss = ((net(x[idx]) - y[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return lambda obs: net(torch.from_numpy(((obs - mean) / std).astype(np.float32))).detach().numpy(), loss.item()


def rollout_phases(policy, task: str, randomness: str, seeds: range) -> list[int]:
    env = FrankaAssemblyEnv(task, randomness, render_mode=None)
    phases = []
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        with torch.no_grad():
            while True:
                obs, _, terminated, truncated, info = env.step(
                    policy(np.concatenate([obs["agent_pos"], obs["environment_state"]])))
                if terminated or truncated:
                    break
        phases.append(int(info["phases_completed"]))
    env.close()
    return phases


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset-root", type=Path, action="append", required=True)
    p.add_argument("--steps", type=int, default=2500, help="probe training steps (batch 256)")
    p.add_argument("--episodes", type=int, default=6, help="rollouts per dataset, seeds 10000..")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)
    lines = [header("Coverage probe (BC MLP on the true state)", machine_info(), command_line(), now()),
             "| dataset | recorded with | successful frames | final loss | phases per rollout | mean |\n",
             "| --- | --- | --- | --- | --- | --- |\n"]
    for root in args.dataset_root:
        recording = json.loads((root / "meta" / "sim_envs_recording.json").read_text())
        settings = recording["settings"]
        inputs, actions = successful_frames(root)
        policy, loss = train_probe(inputs, actions, args.steps, args.seed)
        phases = rollout_phases(policy, settings["task"], settings["randomness"],
                                range(10_000, 10_000 + args.episodes))
        how = f"perturbation {recording.get('perturbation')}"
        lines.append(f"| `{root}` | {how} | {len(inputs)} | {loss:.4f} | {phases} | {np.mean(phases):.2f} |\n")
        print(lines[-1], end="", flush=True)
    append_result(MD_PATH, "".join(lines) + "\n")


if __name__ == "__main__":
    main()
