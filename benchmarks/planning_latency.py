"""Planning latency of HDFlow and its ablations (hdflow, hd, hf, fd), plus training throughput.

For each model size (the paper's, and a small one for CPU runs) and variant, in one process:

- **replanning step**: one call of the MPC replanning (high-level subgoals + low-level segment to the
  first subgoal; for `fd` the flat DDPM over the whole K*H-step trajectory), batch 1. The variants'
  replanning steps are timed round-robin (hdflow, hd, ..., hdflow, hd, ...), so a change of machine load
  hits all of them alike; each is timed as wall-clock time and as the process's CPU time (on a shared
  machine the latter leaves out the time spent waiting for a core);
- **network-only time** of that step: the same network work (the denoiser / energy-model forward calls,
  recorded with forward hooks during a replanning step, the energy model's gradient included, and the
  context / adaLN conditioning they precompute), replayed with the same inputs, without the sampler's own
  arithmetic, neighbour search and PCA; also per call type, which gives the lower bound that the fixed
  step counts put on each ratio (see the results file);
- **select_action per env step**: (a step that does not replan) + (replanning step) / H;
- **training samples/s** of stage 1 (world-model windows) and stage 2 (planner samples), and the
  process's peak resident memory after each phase (CUDA: peak allocated memory of the phase).

Variants: hdflow, hd, hf, fd with their config defaults, and `hdflow-literal`: hdflow with the literal
reading of the projection's Tweedie estimate (projection_denoiser="guided_sample": one extra denoiser call
on each projected step) instead of the default reuse of the step's own noise prediction.

All variants use the paper's step counts: high level 100 DDPM steps (hf: rectified flow, 20 ODE steps),
low level rectified flow with Dormand-Prince (20 steps' initial step size; the evaluations actually used
are reported) or 100 DDPM steps (hd), fd 100 DDPM steps. Networks are untrained: the zero-initialised
output heads are re-initialised with small random weights so that the adaptive ODE solver sees a
non-trivial velocity field; timings of trained models may differ (dopri5's evaluation count depends on
the field). Observations are state vectors (no image encoder), as with the franka `state` datasets.

Usage: python benchmarks/planning_latency.py [--sizes small paper] [--variants hdflow hdflow-literal hd hf fd]
Writes benchmarks/results/planning_latency.md (command, machine, date) and prints the tables.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import torch
from lerobot.configs import FeatureType, PolicyFeature

import lerobot_hdflow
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


# name -> (config variant, extra config fields)
VARIANTS = {
    "hdflow": ("hdflow", {}),
    "hdflow-literal": ("hdflow", {"projection_denoiser": "guided_sample"}),
    "hd": ("hd", {}),
    "hf": ("hf", {}),
    "fd": ("fd", {}),
}


def make_config(size: str, variant: str) -> HDFlowConfig:
    base, extra = VARIANTS[variant]
    config = HDFlowConfig(device="cpu", variant=base, **PAPER_STEP_COUNTS, **HORIZON, **SIZES[size], **extra)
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
    """Records every network evaluation of the planners during a replanning step: the forward calls of the
    denoisers and the energy model (inputs and grad mode) and the context / adaLN conditioning they precompute
    (``ContextTransformer.condition``), so that `replay` re-runs exactly the step's network work."""

    def __init__(self, policy: HDFlowPolicy):
        self.calls: list[tuple[str, object, tuple, dict, bool]] = []
        planning = policy.planning_networks()  # the networks inference plans with
        nets = {"low": planning["low_level"].denoiser}
        if "high_level" in planning:
            nets["high"] = planning["high_level"].denoiser
        if "energy_model" in planning:
            nets["energy"] = planning["energy_model"]
        self.handles = [net.register_forward_pre_hook(self._recorder(name, net), with_kwargs=True)
                        for name, net in nets.items()]
        # (Library versions before the precomputed conditioning have no `condition`: A/B runs against them.)
        self.backbones = [net.backbone for net in nets.values() if hasattr(net.backbone, "condition")]
        for backbone in self.backbones:
            backbone.condition = self._recording(backbone.condition)

    def _recorder(self, name, net):
        def record(module, args, kwargs):
            cloned = tuple(a.detach().clone() if isinstance(a, torch.Tensor) else a for a in args)
            self.calls.append((name, net, cloned, dict(kwargs), torch.is_grad_enabled()))
        return record

    def _recording(self, condition):
        def record(*args, **kwargs):
            self.calls.append(("condition", condition, args, kwargs, False))
            return condition(*args, **kwargs)
        return record

    def remove(self):
        for handle in self.handles:
            handle.remove()
        for backbone in self.backbones:
            del backbone.condition  # back to the class method

    def count(self, name: str) -> int:
        return sum(1 for call in self.calls if call[0] == name)

    def replay(self) -> dict[str, Times]:
        """Re-run the recorded calls (with the energy gradient where it was taken); times per call type."""
        totals: dict[str, Times] = {}
        for name, fn, args, kwargs, grad in self.calls:
            with Stopwatch() as watch:
                if grad:
                    with torch.enable_grad():
                        x = args[0].requires_grad_(True)
                        out = fn(x, *args[1:], **kwargs)
                        torch.autograd.grad(out.sum(), x)
                else:
                    with torch.no_grad():
                        fn(*args, **kwargs)
            totals[name] = totals.get(name, Times(0.0, 0.0)) + watch.times
        return totals


class Times(NamedTuple):
    """Wall-clock and process CPU seconds."""

    wall: float
    cpu: float

    def __add__(self, other: Times) -> Times:  # type: ignore[override]
        return Times(self.wall + other.wall, self.cpu + other.cpu)


class Stopwatch:
    """``with Stopwatch() as w: ...`` then ``w.times``: wall-clock and CPU time of the block."""

    def __enter__(self) -> Stopwatch:
        self._start = Times(time.perf_counter(), time.process_time())
        return self

    def __exit__(self, *exc) -> None:
        self.times = Times(time.perf_counter() - self._start.wall, time.process_time() - self._start.cpu)


def median_times(samples: list[Times]) -> Times:
    return Times(statistics.median(t.wall for t in samples), statistics.median(t.cpu for t in samples))


def time_planning(policies: dict[str, HDFlowPolicy], repeats: dict[str, int], warmup: bool,
                  generator: torch.Generator) -> dict[str, dict]:
    """Replanning step (median of `repeats[variant]`, the variants timed round-robin), its network calls
    replayed, and select_action per env step.

    select_action per env step = (time of a step that does not replan) + (replanning step) / H, the MPC
    schedule of Algorithm 2 (one replanning every H steps), measured from its two parts.
    """
    rows = torch.arange(1)
    for policy in policies.values():
        policy.reset()
        with torch.no_grad():
            policy._start_step(observation(generator))  # filter one observation, look up the goal
        if warmup:
            policy._plan(rows)
    recorders = {name: CallRecorder(policy) for name, policy in policies.items()}  # the first timed step's calls
    plan_times: dict[str, list[Times]] = {name: [] for name in policies}
    network: dict[str, list[dict[str, Times]]] = {name: [] for name in policies}
    for i in range(max(repeats.values())):
        for name, policy in policies.items():
            if i < repeats[name]:
                with Stopwatch() as watch:
                    policy._plan(rows)
                plan_times[name].append(watch.times)
                if i == 0:
                    recorders[name].remove()
                network[name].append(recorders[name].replay())  # right after the step: under the same load
    results = {}
    for name, policy in policies.items():
        horizon = policy.config.subgoal_interval
        steps = min(horizon - 1, 10)  # steps after a plan do not replan (steps_done < H)
        observations = [observation(generator) for _ in range(steps)]
        with Stopwatch() as watch:
            for obs in observations:
                policy.select_action(obs)
        step = watch.times.wall / steps
        replan = median_times(plan_times[name])
        per_type = {kind: median_times([r.get(kind, Times(0.0, 0.0)) for r in network[name]])
                    for kind in ("high", "low", "energy", "condition")}
        total = median_times([sum(r.values(), Times(0.0, 0.0)) for r in network[name]])
        counts = {kind: recorders[name].count(kind) for kind in per_type}
        results[name] = {"replan": replan, "network": total, "per_type": per_type, "counts": counts,
                         "step_ms": 1e3 * step, "select_ms": 1e3 * (step + replan.wall / horizon)}
    return results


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
        actions=torch.rand(episodes * length, ACTION_DIM, generator=generator) * 2 - 1,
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
    "paper": {"repeats": 2, "fd_repeats": 1, "warmup": False, "train_iters": 1, "train_batch": (4, 4)},
    "small": {"repeats": 5, "fd_repeats": 5, "warmup": True, "train_iters": 2, "train_batch": (8, 16)},
}
PAPER_MS = {"hdflow": 88, "hd": 142, "hf": 53, "fd": 197}  # paper, lamp (hardware and batch not given)


def _ms(t: Times) -> str:
    return f"{1e3 * t.wall:.1f} | {1e3 * t.cpu:.1f}"


def _ratio(a: Times, b: Times) -> str:
    return f"{a.wall / b.wall:.2f} (CPU {a.cpu / b.cpu:.2f})"


def lower_bound_lines(per_variant: dict[str, dict]) -> list[str]:
    """What the fixed step counts imply: a replanning step costs at least its network evaluations."""
    if "hdflow" not in per_variant or "hd" not in per_variant:
        return []
    flow, hd = per_variant["hdflow"], per_variant["hd"]
    n, c = flow["counts"], {k: v.cpu / max(flow["counts"][k], 1) for k, v in flow["per_type"].items()}
    c_low = hd["per_type"]["low"].cpu / hd["counts"]["low"]  # the hd low level's DDPM call (same network size)
    shared = flow["network"].cpu - flow["per_type"]["low"].cpu  # high level + energy + conditioning, per plan
    bound = flow["network"].cpu / hd["network"].cpu
    need = (0.5 * hd["counts"]["low"] - n["low"]) / 0.5  # shared <= need * c_low for hdflow / hd <= 0.5
    steps = PAPER_STEP_COUNTS["num_inference_steps"]  # high-level DDPM steps
    lines = [
        "", "### Lower bound of the ratios at the issue's fixed step counts", "",
        "A replanning step costs at least its network evaluations, whose number the step counts fix (high level: "
        f"{n['high']} denoiser calls, {n['energy']} energy-gradient calls; low level: {n['low']} flow evaluations for "
        f"hdflow, {hd['counts']['low']} DDPM calls for hd). Measured per-call CPU costs (hdflow's replay): high-level "
        f"CFG-batched call {1e3 * c['high']:.2f} ms, energy forward + backward {1e3 * c['energy']:.2f} ms, low-level "
        f"flow call {1e3 * c['low']:.2f} ms (hd's DDPM low-level call {1e3 * c_low:.2f} ms), conditioning "
        f"precomputations {1e3 * flow['per_type']['condition'].cpu:.1f} ms per plan in all.",
        "",
        "hdflow and hd share the whole high level (A = high-level + energy + conditioning work per plan, "
        f"{1e3 * shared:.0f} ms CPU here = {shared / c_low:.0f} low-level calls), so even with zero sampler "
        f"overhead hdflow / hd >= (A + {n['low']} c_low) / (A + {hd['counts']['low']} c_low) = network(hdflow) / "
        f"network(hd) = **{bound:.2f}** (CPU time; wall {flow['network'].wall / hd['network'].wall:.2f}). "
        f"hdflow / hd <= 0.5 needs A <= {need:.0f} c_low, i.e. a high-level step (denoiser call + energy "
        f"gradient) no dearer than {need / steps:.2f} of one low-level call; it costs {shared / c_low / steps:.2f} "
        "here. So 0.5 is out of reach at these step counts on "
        "this hardware unless the high-level calls get far cheaper than the low-level ones. (The paper's 0.62 "
        "corresponds to A = 113 low-level calls, i.e. about one low-level call's cost per high-level step, as on "
        "hardware where every small call costs about the same.)",
    ]
    if "fd" in per_variant:
        fd = per_variant["fd"]
        lines += ["", f"hdflow / fd >= network(hdflow) / network(fd) = **{flow['network'].cpu / fd['network'].cpu:.2f}** "
                  f"(CPU; wall {flow['network'].wall / fd['network'].wall:.2f}): fd's {fd['counts']['low']} calls over "
                  f"the whole dense trajectory cost {1e3 * fd['per_type']['low'].cpu / fd['counts']['low']:.0f} ms "
                  "(CPU) each."]
    return lines


def report(header: list[str], results: dict[str, dict[str, dict]], started: datetime.datetime) -> str:
    lines = list(header)
    for size, per_variant in results.items():
        latent, budget = make_config(size, "hdflow"), BUDGET[size]
        planned = {v: r for v, r in per_variant.items() if "replan" in r}
        lines += [f"## Size `{size}` (latent {latent.deter_dim + latent.stoch_dim}, planner transformers "
                  f"{latent.planner_num_layers} layers x {latent.planner_hidden_dim}, {latent.planner_num_heads} heads)",
                  "", f"Replanning step: median of {budget['repeats']} (fd: {budget['fd_repeats']}), variants timed "
                  f"round-robin (warm-up: {budget['warmup']}). Wall-clock and process CPU time; the machine is "
                  "shared, so wall-clock times include waiting for a core.", "",
                  "| variant | replanning step, wall (ms) | replanning step, CPU (ms) | network evaluations only, wall "
                  "(ms) | network evaluations only, CPU (ms) | step / network (wall, CPU) | high-level / low-level / "
                  "energy calls, conditionings | env step without replanning (ms) | select_action per env step (ms) |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for variant, r in planned.items():
            n = r["counts"]
            lines.append(f"| {variant} | {_ms(r['replan'])} | {_ms(r['network'])} | "
                         f"{r['replan'].wall / r['network'].wall:.2f}, {r['replan'].cpu / r['network'].cpu:.2f} | "
                         f"{n['high']} / {n['low']} / {n['energy']}, {n['condition']} | {r['step_ms']:.2f} | "
                         f"{r['select_ms']:.2f} |")
        if "hdflow" in planned:
            ratios = [f"hdflow / {v} = {_ratio(planned['hdflow']['replan'], planned[v]['replan'])}"
                      for v in ("hd", "hf", "fd") if v in planned]
            if "hdflow-literal" in planned and "hd" in planned:
                ratios.append(f"hdflow-literal / hd = {_ratio(planned['hdflow-literal']['replan'], planned['hd']['replan'])}")
            paper = ", ".join(f"hdflow/{v} {PAPER_MS['hdflow'] / PAPER_MS[v]:.2f}" for v in ("hd", "hf", "fd"))
            lines += ["", "Replanning-step ratios: " + "; ".join(ratios) + f" (paper, lamp, 88 / 142 / 53 / 197 ms: {paper}).",
                      "Bar of the issue: hdflow / hd <= 0.5, hdflow / fd <= 0.35, step / network <= 1.5."]
            lines += lower_bound_lines(planned)
        b1, b2 = budget["train_batch"]
        lines += ["", f"Training throughput (stage 1: batch {b1} windows of 32 frames; stage 2: batch {b2} planner "
                  "samples; forward + backward, no optimiser step; one variant at a time, before the planning "
                  "timings). Peak memory: the process's peak resident set size after the phase (cumulative over the "
                  "run, so only increases are informative).", "",
                  "| variant | stage 1 samples/s | peak RSS after stage 1 (MiB) | stage 2 samples/s | "
                  "peak RSS after stage 2 (MiB) |", "| --- | --- | --- | --- | --- |"]
        for variant, r in per_variant.items():
            lines.append(f"| {variant} | {r['stage1_samples_s']:.2f} | {r['stage1_mem']:.0f} | "
                         f"{r['stage2_samples_s']:.2f} | {r['stage2_mem']:.0f} |")
        lines.append("")
    took = (datetime.datetime.now(datetime.UTC) - started).total_seconds()
    lines.append(f"Benchmark time so far: {took:.0f} s; load average now {', '.join(f'{x:.1f}' for x in os.getloadavg())}.")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", nargs="+", default=["small", "paper"], choices=list(SIZES))
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--output", type=Path, default=Path(__file__).parent / "results" / "planning_latency.md")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    started = datetime.datetime.now(datetime.UTC)
    header = ["# Planning latency (HDFlow vs ablations)", "",
              f"- Command: `OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '')} "
              f"{f'nice -n {os.nice(0)} ' if os.nice(0) else ''}{' '.join([Path(sys.executable).name, *sys.argv])}`",
              f"- Machine: {machine()}", f"- Date: {started:%Y-%m-%d %H:%M} UTC", "- Device: CPU, batch 1",
              f"- Code: {code_version()}",
              "- Step counts (all variants): high level 100 DDPM steps (hf: rectified flow, dopri5 from 20 steps); "
              "low level rectified flow dopri5 from 20 steps (hd: 100 DDPM steps); fd: 100 DDPM steps over the "
              "whole 700-step trajectory. K = 20 subgoals, H = 35 (one_leg). EBM guidance and manifold "
              "projection on for hdflow and hd (the config defaults), off for hf and fd. The projection's Tweedie "
              "estimate reuses the step's own noise prediction (default projection_denoiser=reverse_step); "
              "hdflow-literal is hdflow with the literal extra denoiser call (guided_sample).",
              "- Untrained networks with re-initialised output heads (see the script's docstring); "
              "observations are state vectors.",
              "- Wall-clock vs CPU time: the benchmark runs single-threaded (at nice 5 as the team runs it), so on an "
              "idle machine both coincide; on a shared, loaded machine the wall-clock columns are mostly time spent "
              "waiting for a core and change with the other jobs from one step to the next. Judge ratios and the "
              "step / network overhead on the CPU-time columns then.", ""]
    args.output.parent.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, dict]] = {}
    for size in args.sizes:
        budget = BUDGET[size]
        results[size] = {}
        for variant in args.variants:  # one policy at a time: the peak-RSS columns stay per variant
            generator = torch.Generator().manual_seed(0)
            torch.manual_seed(0)
            policy = make_policy(make_config(size, variant), generator)
            results[size][variant] = time_training(policy, budget["train_batch"], budget["train_iters"],
                                                   budget["warmup"], generator)
            del policy
        policies = {}
        for variant in args.variants:
            torch.manual_seed(0)
            policies[variant] = make_policy(make_config(size, variant), torch.Generator().manual_seed(0))
        repeats = {v: budget["fd_repeats" if v == "fd" else "repeats"] for v in args.variants}
        planning = time_planning(policies, repeats, budget["warmup"], torch.Generator().manual_seed(1))
        del policies
        for variant, r in planning.items():
            results[size][variant].update(r)
            print(size, variant, f"replan {1e3 * r['replan'].wall:.0f} ms (CPU {1e3 * r['replan'].cpu:.0f}), "
                  f"network {1e3 * r['network'].wall:.0f} ms (CPU {1e3 * r['network'].cpu:.0f})", flush=True)
        args.output.write_text(report(header, results, started))  # partial results survive an interruption
    print(args.output.read_text())


def code_version() -> str:
    """Commit of the lerobot_hdflow checkout that was imported (the one PYTHONPATH picked)."""
    package = Path(lerobot_hdflow.__file__).resolve().parent

    def git(*cmd: str) -> str:
        result = subprocess.run(["git", *cmd], capture_output=True, text=True, cwd=package, check=False)
        return result.stdout.strip()

    commit = git("rev-parse", "--short", "HEAD") or "unknown"
    dirty = " (with uncommitted changes)" if git("status", "--porcelain", "--", ".") else ""
    return f"lerobot_hdflow from {package}, commit {commit}{dirty}"


if __name__ == "__main__":
    main()
