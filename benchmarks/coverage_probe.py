"""How learnable a recorded dataset is: a plain behaviour-cloning probe trained on its successful episodes.

Fits an MLP (raw state + part poses -> action, MSE, the policy's normalisation with its deviation
floor) to the successful episodes of each dataset and rolls it out in the env from unseen seeds,
reporting the phases each episode completes. It is not a method we ship; it isolates the data: with the
true state as input and no world model in between, a dataset whose probe cannot complete even the first
phase shows too little of the state space near the expert's path for any learner to recover from its
own small errors (the plain script never leaves its path; `sim_envs.record --perturbation-probability`
widens it). Appends one section per run to benchmarks/results/coverage_probe.md.

With --checkpoint the probe's input is an HDFlow checkpoint's belief instead of the true state: the latent
its world model filters the observations into, exactly as the policy does at inference (labels and outputs
in the policy's action normalisation). What it completes is what that belief supports with the planners
and the inverse dynamics model left out: below the true-state probe, the world model loses what the task
needs; above HDFlow's own rollouts, the planners or the IDM do.

Usage: python benchmarks/coverage_probe.py --dataset-root <dataset> [--dataset-root <other> ...]
           [--steps 2500] [--episodes 6] [--checkpoint <run>/checkpoints/last/pretrained_model]
"""

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from sim_bench_utils import RESULTS_DIR, append_result, command_line, header, machine_info, now

from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors
from lerobot_hdflow.configuration_hdflow import HDFlowConfig
from lerobot_hdflow.modeling_hdflow import HDFlowPolicy
from sim_envs.env import FrankaAssemblyEnv

MD_PATH = RESULTS_DIR / "coverage_probe.md"
STD_FLOOR = HDFlowConfig.state_std_floor  # the policy's default deviation floor


def successful_frames(root: Path) -> dict[str, np.ndarray]:
    """observation.state, observation.environment_state, action and episode_index of the successful episodes."""
    data = LeRobotDataset("local/probe", root=root).hf_dataset.with_format("numpy")
    keep = np.asarray(data["episode_success"]).ravel().astype(bool)
    keys = ("observation.state", "observation.environment_state", "action", "episode_index")
    return {k: np.asarray(data[k])[keep] for k in keys}


class TrueState:
    """Probe input: the raw state and part poses; labels and outputs: raw actions."""

    def reset(self) -> None:
        pass

    def dataset(self, frames: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        inputs = np.concatenate([frames["observation.state"], frames["observation.environment_state"]], 1)
        return inputs.astype(np.float32), frames["action"].astype(np.float32)

    def observe(self, obs: dict) -> np.ndarray:
        return np.concatenate([obs["agent_pos"], obs["environment_state"]])

    def act(self, output: np.ndarray) -> np.ndarray:
        return output


class Belief:
    """Probe input: the latent a checkpoint's world model filters the observations into, as the policy does at
    inference (the previous action is the one taken); labels and outputs: the policy's normalised actions."""

    def __init__(self, checkpoint: str):
        self.policy = HDFlowPolicy.from_pretrained(checkpoint).eval()
        self.pre, self.post = make_pre_post_processors(self.policy.config, pretrained_path=checkpoint)

    def reset(self) -> None:
        self.policy.reset()

    def _normalised(self, state: np.ndarray, env_state: np.ndarray, action: np.ndarray | None = None) -> dict:
        batch = {"observation.state": torch.as_tensor(state, dtype=torch.float32),
                 "observation.environment_state": torch.as_tensor(env_state, dtype=torch.float32)}
        if action is not None:
            batch["action"] = torch.as_tensor(action, dtype=torch.float32)
        return self.pre(batch)

    def _filter(self, batch: dict, t: int) -> torch.Tensor:
        return self.policy._observe({k: batch[k][t : t + 1] for k in self.policy.config.world_model_input_features})[0]

    @torch.no_grad()
    def dataset(self, frames: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        batch = self._normalised(frames["observation.state"], frames["observation.environment_state"], frames["action"])
        episodes = frames["episode_index"].ravel()
        latents = []
        for t in range(len(episodes)):
            if t == 0 or episodes[t] != episodes[t - 1]:
                self.reset()
            latents.append(self._filter(batch, t))
            self.policy._prev_action = batch["action"][t : t + 1]
        return torch.stack(latents).numpy(), batch["action"].numpy()

    @torch.no_grad()
    def observe(self, obs: dict) -> np.ndarray:
        return self._filter(self._normalised(obs["agent_pos"][None], obs["environment_state"][None]), 0).numpy()

    def act(self, output: np.ndarray) -> np.ndarray:
        normalised = torch.as_tensor(output)[None]
        self.policy._prev_action = normalised
        return self.post(normalised)[0].numpy()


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


def rollout_phases(probe, inputs, task: str, randomness: str, seeds: range) -> list[int]:
    env = FrankaAssemblyEnv(task, randomness, render_mode=None)
    phases = []
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        inputs.reset()
        with torch.no_grad():
            while True:
                obs, _, terminated, truncated, info = env.step(inputs.act(probe(inputs.observe(obs))))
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
    p.add_argument("--checkpoint", default=None,
                   help="an HDFlow checkpoint: the probe reads its world model's belief instead of the true state")
    args = p.parse_args()
    torch.set_num_threads(1)
    inputs = TrueState() if args.checkpoint is None else Belief(args.checkpoint)
    title = ("BC MLP on the true state" if args.checkpoint is None
             else f"BC MLP on the belief of {args.checkpoint}")
    lines = [header(f"Coverage probe ({title})", machine_info(), command_line(), now()),
             "| dataset | recorded with | successful frames | final loss | phases per rollout | mean |\n",
             "| --- | --- | --- | --- | --- | --- |\n"]
    for root in args.dataset_root:
        recording = json.loads((root / "meta" / "sim_envs_recording.json").read_text())
        settings = recording["settings"]
        x, y = inputs.dataset(successful_frames(root))
        probe, loss = train_probe(x, y, args.steps, args.seed)
        phases = rollout_phases(probe, inputs, settings["task"], settings["randomness"],
                                range(10_000, 10_000 + args.episodes))
        how = f"perturbation {recording.get('perturbation')}"
        lines.append(f"| `{root}` | {how} | {len(x)} | {loss:.4f} | {phases} | {np.mean(phases):.2f} |\n")
        print(lines[-1], end="", flush=True)
    append_result(MD_PATH, "".join(lines) + "\n")


if __name__ == "__main__":
    main()
