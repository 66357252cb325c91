"""Planning latency of HDFlow and its ablations (hdflow, hd, hf, fd), plus training throughput.

For each model size (the paper's, and a small one for CPU runs) and variant, in one process:

- **replanning step**: one call of the MPC replanning (high-level subgoals + low-level segment to the
  first subgoal; for `fd` the flat DDPM over the whole K*H-step trajectory), batch 1;
- **network-only time** of that step: the same denoiser / energy-model calls (recorded with forward
  hooks during a replanning step, replayed with the same inputs, the energy model's gradient
  included), without the sampler's own arithmetic, neighbour search and PCA;
- **select_action per env step**: mean over 2 * H steps (filtering + IDM every step, replanning every H);
- **training samples/s** of stage 1 (world-model windows) and stage 2 (planner samples), and the
  process's peak resident memory after each phase (CUDA: peak allocated memory of the phase).

All variants use the paper's step counts: high level 100 DDPM steps (hf: rectified flow, 20 ODE steps),
low level rectified flow with Dormand-Prince (20 steps' initial step size; the evaluations actually used
are reported) or 100 DDPM steps (hd), fd 100 DDPM steps. Networks are untrained: the zero-initialised
output heads are re-initialised with small random weights so that the adaptive ODE solver sees a
non-trivial velocity field; timings of trained models may differ (dopri5's evaluation count depends on
the field). Observations are state vectors (no image encoder), as with the franka `state` datasets.

Usage: python benchmarks/planning_latency.py [--sizes small paper] [--variants hdflow hd hf fd]
Writes benchmarks/results/planning_latency.md (command, machine, date) and prints the tables.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

import torch
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_hdflow.configuration_hdflow import HDFlowConfig
from lerobot_hdflow.latent_dataset import LatentDataset
from lerobot_hdflow.modeling_hdflow import HDFlowPolicy

STATE_DIM, ENV_DIM, ACTION_DIM = 14, 14, 8  # franka one_leg: agent_pos 14, two parts x 7, 8-D actions
PAPER_STEP_COUNTS = {"num_train_timesteps": 1000, "num_inference_steps": 100, "ode_solver": "dopri5", "ode_steps": 20}
SIZES = {
    # Paper (Appendix tables): 32x32 categorical + 1024 deterministic latent, DiT / EBM 4 layers, 8 heads, 512.
    "paper": {},
    # The CPU size of configs/one_leg_state_cpu.json and the demo: 8x8 + 128 latent, 2-layer 128-wide transformers.
    "small": {"stoch_num_vars": 8, "stoch_num_classes": 8, "deter_dim": 128, "wm_hidden_dim": 128,
              "embed_dim": 64, "planner_num_layers": 2, "planner_num_heads": 4, "planner_hidden_dim": 128,
              "ebm_num_layers": 2, "ebm_num_heads": 4, "ebm_hidden_dim": 128, "idm_hidden_dim": 128},
}
# one_leg: T_max 700 = K 20 x H 35.
HORIZON = {"num_subgoals": 20, "subgoal_interval": 35}


def make_config(size: str, variant: str) -> HDFlowConfig:
    config = HDFlowConfig(device="cpu", variant=variant, **PAPER_STEP_COUNTS, **HORIZON, **SIZES[size])
    config.input_features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
        "observation.environment_state": PolicyFeature(FeatureType.ENV, (ENV_DIM,)),
    }
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}
    return config


def make_policy(config: HDFlowConfig, generator: torch.Generator) -> HDFlowPolicy:
    policy = HDFlowPolicy(config)
    for module in policy.modules():  # untrained zero heads would make every velocity / noise zero
        if hasattr(module, "head") and isinstance(module.head, torch.nn.Linear):
            torch.nn.init.normal_(module.head.weight, std=0.02)
    d = policy.world_model.latent_dim
    if policy.projector is not None:
        policy.projector.set_bank(torch.randn(config.manifold_bank_size, config.plan_length, d, generator=generator))
    config.goal_tasks = ["benchmark"]
    policy.task_goals = torch.randn(1, d, generator=generator)
    return policy.eval()


def observation(generator: torch.Generator) -> dict:
    return {"observation.state": torch.randn(1, STATE_DIM, generator=generator),
            "observation.environment_state": torch.randn(1, ENV_DIM, generator=generator), "task": ["benchmark"]}


class CallRecorder:
    """Records every forward call (inputs and grad mode) of the planners' networks during a replanning step."""

    def __init__(self, policy: HDFlowPolicy):
        self.calls: list[tuple[torch.nn.Module, tuple, bool]] = []
        nets = [policy.low_level.denoiser]
        if policy.high_level is not None:
            nets.append(policy.high_level.denoiser)
        if policy.energy_model is not None:
            nets.append(policy.energy_model)
        self.handles = [net.register_forward_pre_hook(self._record) for net in nets]
        self.names = {id(net): name for net, name in zip(nets, ["low", "high", "energy"], strict=False)}

    def _record(self, module, args):
        cloned = tuple(a.detach().clone() if isinstance(a, torch.Tensor) else a for a in args)
        self.calls.append((module, cloned, torch.is_grad_enabled()))

    def remove(self):
        for handle in self.handles:
            handle.remove()

    def count(self, name: str) -> int:
        return sum(1 for module, _, _ in self.calls if self.names[id(module)] == name)

    def replay(self) -> float:
        """Seconds to re-run the recorded calls (with the energy gradient where it was taken)."""
        start = time.perf_counter()
        for module, args, grad in self.calls:
            if grad:
                with torch.enable_grad():
                    x = args[0].requires_grad_(True)
                    out = module(x, *args[1:])
                    torch.autograd.grad(out.sum(), x)
            else:
                with torch.no_grad():
                    module(*args)
        return time.perf_counter() - start


def time_planning(policy: HDFlowPolicy, repeats: int, warmup: bool, generator: torch.Generator) -> dict:
    """Replanning step (median of `repeats`), its network calls replayed, and select_action per env step.

    select_action per env step = (time of a step that does not replan) + (replanning step) / H, the MPC
    schedule of Algorithm 2 (one replanning every H steps), measured from its two parts.
    """
    horizon = policy.config.subgoal_interval
    policy.reset()
    with torch.no_grad():
        policy._start_step(observation(generator))  # filter one observation, look up the goal
    rows = torch.arange(1)
    if warmup:
        policy._plan(rows)
    recorder = CallRecorder(policy)  # records the calls of the first timed step
    plan_times = []
    for i in range(repeats):
        start = time.perf_counter()
        policy._plan(rows)
        plan_times.append(time.perf_counter() - start)
        if i == 0:
            recorder.remove()
    network = statistics.median(recorder.replay() for _ in range(repeats))
    steps = min(horizon - 1, 10)  # steps after a plan do not replan (steps_done < H)
    observations = [observation(generator) for _ in range(steps)]
    start = time.perf_counter()
    for obs in observations:
        policy.select_action(obs)
    step = (time.perf_counter() - start) / steps
    replan = statistics.median(plan_times)
    return {"replan_ms": 1e3 * replan, "network_ms": 1e3 * network, "high_evals": recorder.count("high"),
            "low_evals": recorder.count("low"), "energy_evals": recorder.count("energy"),
            "step_ms": 1e3 * step, "select_ms": 1e3 * (step + replan / horizon)}


def peak_memory_mb(device: str) -> float:
    if device.startswith("cuda"):
        return torch.cuda.max_memory_allocated() / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def time_training(policy: HDFlowPolicy, batch_sizes: tuple[int, int], iters: int, warmup: bool,
                  generator: torch.Generator) -> dict:
    config = policy.config
    policy.train()
    b1, b2 = batch_sizes
    t = config.sequence_length
    batch = {
        "observation.state": torch.randn(b1, t + 1, STATE_DIM, generator=generator),
        "observation.environment_state": torch.randn(b1, t + 1, ENV_DIM, generator=generator),
        "action": torch.rand(b1, t, ACTION_DIM, generator=generator) * 2 - 1,
        "observation.state_is_pad": torch.zeros(b1, t + 1, dtype=torch.bool),
        config.success_key: torch.arange(b1) % 2 == 0,
    }
    config.training_stage = "world_model"
    stage1 = _time_steps(policy, lambda: policy.forward(batch), iters, warmup) / b1
    mem1 = peak_memory_mb(config.device)
    episodes, length, d = 16, config.num_subgoals * config.subgoal_interval, policy.world_model.latent_dim
    policy._latent_data = LatentDataset(
        latents=torch.randn(episodes * length, d, generator=generator),
        starts=torch.arange(episodes) * length, lengths=torch.full((episodes,), length),
        success=torch.arange(episodes) % 2 == 0, task_index=torch.zeros(episodes, dtype=torch.long),
        goals=torch.randn(episodes, d, generator=generator), energy_goals=torch.randn(episodes, d, generator=generator),
        task_goals=torch.randn(1, d, generator=generator), task_has_goal=torch.ones(1, dtype=torch.bool),
        plan_length=config.plan_length, plan_stride=config.plan_stride, segment_length=config.subgoal_interval,
    )
    config.training_stage = "planner"
    stage2 = _time_steps(policy, lambda: policy._planner_loss(b2), iters, warmup) / b2
    config.training_stage = "both"
    policy.eval()
    return {"stage1_samples_s": 1 / stage1, "stage2_samples_s": 1 / stage2, "stage1_mem": mem1,
            "stage2_mem": peak_memory_mb(config.device)}


def _time_steps(policy, loss_fn, iters: int, warmup: bool) -> float:
    """Seconds per forward + backward (median; after one untimed warm-up step if `warmup`)."""
    params = [p for p in policy.parameters() if p.requires_grad]
    times = []
    for i in range(iters + int(warmup)):
        start = time.perf_counter()
        loss, _ = loss_fn()
        loss.backward()
        for p in params:
            p.grad = None
        if i or not warmup:
            times.append(time.perf_counter() - start)
    return statistics.median(times)


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    return (f"{platform.node()}: {cpu}, {os.cpu_count()} cores, torch {torch.__version__}, "
            f"{torch.get_num_threads()} intra-op threads, load average at the start {load}")


# Per-size measurement budget: the paper size is slow on a CPU (fd's dense 700-token DDPM above all).
BUDGET = {
    "paper": {"repeats": 1, "warmup": False, "train_iters": 1, "train_batch": (4, 4)},
    "small": {"repeats": 3, "warmup": True, "train_iters": 2, "train_batch": (8, 16)},
}


def report(header: list[str], results: dict[str, dict[str, dict]], started: datetime.datetime) -> str:
    lines = list(header)
    for size, per_variant in results.items():
        latent, budget = make_config(size, "hdflow"), BUDGET[size]
        lines += [f"## Size `{size}` (latent {latent.deter_dim + latent.stoch_dim}, planner transformers "
                  f"{latent.planner_num_layers} layers x {latent.planner_hidden_dim}, {latent.planner_num_heads} heads)",
                  "", f"Replanning step: median of {budget['repeats']} (warm-up: {budget['warmup']}).", "",
                  "| variant | replanning step (ms) | network evaluations only (ms) | step / network | "
                  "high-level / low-level / energy network calls | env step without replanning (ms) | "
                  "select_action per env step (ms) |", "| --- | --- | --- | --- | --- | --- | --- |"]
        for variant, r in per_variant.items():
            lines.append(f"| {variant} | {r['replan_ms']:.1f} | {r['network_ms']:.1f} | "
                         f"{r['replan_ms'] / r['network_ms']:.2f} | {r['high_evals']} / {r['low_evals']} / "
                         f"{r['energy_evals']} | {r['step_ms']:.2f} | {r['select_ms']:.2f} |")
        if "hdflow" in per_variant:
            ratios = [f"hdflow / {v} = {per_variant['hdflow']['replan_ms'] / per_variant[v]['replan_ms']:.2f}"
                      for v in ("hd", "hf", "fd") if v in per_variant]
            if ratios:
                lines += ["", "Replanning-step ratios: " + ", ".join(ratios) + " (paper, lamp, from 88 / 142 / 53 / "
                          "197 ms: hdflow/hd 0.62, hdflow/hf 1.66, hdflow/fd 0.45)."]
        b1, b2 = budget["train_batch"]
        lines += ["", f"Training throughput (stage 1: batch {b1} windows of 32 frames; stage 2: batch {b2} planner "
                  "samples; forward + backward, no optimiser step). Peak memory: the process's peak resident set "
                  "size after the phase (cumulative over the run, so only increases are informative).", "",
                  "| variant | stage 1 samples/s | peak RSS after stage 1 (MiB) | stage 2 samples/s | "
                  "peak RSS after stage 2 (MiB) |", "| --- | --- | --- | --- | --- |"]
        for variant, r in per_variant.items():
            lines.append(f"| {variant} | {r['stage1_samples_s']:.2f} | {r['stage1_mem']:.0f} | "
                         f"{r['stage2_samples_s']:.2f} | {r['stage2_mem']:.0f} |")
        lines.append("")
    took = (datetime.datetime.now(datetime.UTC) - started).total_seconds()
    lines.append(f"Benchmark time so far: {took:.0f} s.")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", nargs="+", default=["small", "paper"], choices=list(SIZES))
    parser.add_argument("--variants", nargs="+", default=["hdflow", "hd", "hf", "fd"],
                        choices=["hdflow", "hd", "hf", "fd"])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--output", type=Path, default=Path(__file__).parent / "results" / "planning_latency.md")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    started = datetime.datetime.now(datetime.UTC)
    header = ["# Planning latency (HDFlow vs ablations)", "",
              f"- Command: `{' '.join([Path(sys.executable).name, *sys.argv])}`",
              f"- Machine: {machine()}", f"- Date: {started:%Y-%m-%d %H:%M} UTC", "- Device: CPU, batch 1",
              "- Step counts (all variants): high level 100 DDPM steps (hf: rectified flow, dopri5 from 20 steps); "
              "low level rectified flow dopri5 from 20 steps (hd: 100 DDPM steps); fd: 100 DDPM steps over the "
              "whole 700-step trajectory. K = 20 subgoals, H = 35 (one_leg). EBM guidance and manifold "
              "projection on for hdflow and hd (the config defaults), off for hf and fd.",
              "- Untrained networks with re-initialised output heads (see the script's docstring); "
              "observations are state vectors.", ""]
    args.output.parent.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, dict]] = {}
    for size in args.sizes:
        budget = BUDGET[size]
        results[size] = {}
        for variant in args.variants:
            generator = torch.Generator().manual_seed(0)
            torch.manual_seed(0)
            policy = make_policy(make_config(size, variant), generator)
            results[size][variant] = {
                **time_planning(policy, budget["repeats"], budget["warmup"], generator),
                **time_training(policy, budget["train_batch"], budget["train_iters"], budget["warmup"], generator),
            }
            print(size, variant, {k: round(v, 2) for k, v in results[size][variant].items()}, flush=True)
            del policy
            args.output.write_text(report(header, results, started))  # partial results survive an interruption
    print(args.output.read_text())


if __name__ == "__main__":
    main()
