"""Figures and the planning-time measurement of the success tables (benchmarks/success_table.py).

- `success_bars`: success % by method and task/level, with 95% Wilson intervals (or phases completed per episode);
- `latency_vs_success`: the planner table's ms per planning step against success;
- `planned_subgoals`: one HDFlow episode, its planned subgoals (decoded by the world model to the hand's and the first
  part's positions) against the path the hand and the part actually took;
- `planning_ms`: median wall time of one re-plan of an HDFlow checkpoint, at an env's first observation.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from closed_loop_probe import load_policy, observation_batch, state_statistics  # noqa: E402
from sim_bench_utils import TCP  # noqa: E402
from success_table import success_percent  # noqa: E402

from sim_envs.env import FrankaAssemblyEnv  # noqa: E402

PART = slice(0, 3)  # observation.environment_state[:3]: the first part's position


def _rate_and_errors(row: dict) -> tuple[float, list[float]]:
    """Success % and its interval's distances below and above it (matplotlib's yerr)."""
    rate, low, high = success_percent(row)
    return rate, [rate - low, high - rate]


def success_bars(rows: list[dict], methods, cells: list[tuple[str, str]], path: Path, phases: bool = False) -> Path:
    """Success % by method and cell with its 95% interval; `phases`: phases completed per episode instead (no
    interval), which separates methods where none succeeds. Pooled training seeds: each seed's own value as a dot."""
    by_key = {(r["method"], r["task"], r["level"]): r for r in rows}
    fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(cells) * len(methods) / 2), 4))
    width = 0.8 / len(methods)
    any_seed_dots, highest = False, 1.0  # highest: the top of the phases axis
    for i, m in enumerate(methods):
        ran = [j for j, c in enumerate(cells) if (m.name, *c) in by_key]  # --finished-only: gaps for the rest
        cell_rows = [by_key[(m.name, *cells[j])] for j in ran]
        x = np.array(ran) + (i - (len(methods) - 1) / 2) * width
        if phases:
            heights, errors = [r["phases"] for r in cell_rows], None
        else:
            stats = [_rate_and_errors(r) for r in cell_rows]
            heights = [s[0] for s in stats]
            errors = [[s[1][0] for s in stats], [s[1][1] for s in stats]]  # below, above
        if ran:  # a method's colour is its place in the table, whichever methods have run
            ax.bar(x, heights, width, yerr=errors, capsize=3, label=m.label, color=f"C{i % 10}")
        for xj, row in zip(x, cell_rows):
            seeds = row.get("per_seed", [])
            values = [done if phases else 100 * won / eps for _, won, eps, done in seeds]
            if phases:
                highest = max([highest, row["phases"], *values])
            if len(seeds) > 1:
                ax.plot([xj] * len(seeds), values, "k.", markersize=5,
                        label="a training seed" if not any_seed_dots else None)
                any_seed_dots = True
    ax.set_xticks(np.arange(len(cells)), [f"{t}\n{level}" for t, level in cells])
    ax.set_xlim(-0.5, len(cells) - 0.5)
    ax.set_ylabel("phases completed per episode" if phases else "success % (95% interval)")
    ax.set_ylim(0, 1.25 * highest if phases else 100)
    counts = sorted({r["episodes"] for r in rows})
    n = str(counts[0]) if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"
    ax.set_title(f"{'Phases completed' if phases else 'Success'} by method, {n} episodes per bar"
                 + ("; dots: each training seed" if any_seed_dots else ""), fontsize=10)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def latency_vs_success(rows: list[dict], methods, latency_ms: dict[str, float], path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(5, 4))
    for m in methods:
        if m.name not in latency_ms:
            continue
        own = [r for r in rows if r["method"] == m.name]
        total = {"successes": sum(r["successes"] for r in own), "episodes": sum(r["episodes"] for r in own)}
        rate, err = _rate_and_errors(total)
        ax.errorbar([latency_ms[m.name]], [rate], yerr=[[err[0]], [err[1]]], fmt="o", capsize=3, label=m.label)
    ax.set_xlabel("ms per planning step")
    ax.set_ylabel("success % (95% interval)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _first_observation(pre, task: str, level: str, seed: int) -> tuple[FrankaAssemblyEnv, dict, dict]:
    env = FrankaAssemblyEnv(task=task, randomness=level, obs_type="state", render_mode=None)
    obs, _ = env.reset(seed=seed)
    return env, obs, observation_batch(pre, obs, env.task_description)


@torch.no_grad()
def planning_ms(checkpoint: Path, task: str, level: str, seed: int, repeats: int) -> float:
    """Median ms of `repeats` re-plans (high level + segment; fd: its flat trajectory), one thread, after one warm-up."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        policy, pre, _ = load_policy(str(checkpoint), [])
        _, _, batch = _first_observation(pre, task, level, seed)
        policy.reset()
        policy.select_action(batch)  # filters the observation, looks up the goal, plans once (warm-up)
        rows = torch.arange(1)
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            policy._plan(rows)
            times.append(1e3 * (time.perf_counter() - start))
        return statistics.median(times)
    finally:
        torch.set_num_threads(threads)


@torch.no_grad()
def trace_plans(checkpoint: Path, task: str, level: str, seed: int, steps: int | None) -> dict:
    """One closed-loop episode: observed hand / first-part positions per step, and each high-level plan's subgoals
    decoded to the same coordinates (with the step each was planned at)."""
    policy, pre, post = load_policy(str(checkpoint), [])
    state_mean, state_std = state_statistics(pre)
    env_mean, env_std = state_statistics(pre, "observation.environment_state")
    high_level = policy.planning_networks()["high_level"]
    plans: list[tuple[int, np.ndarray, np.ndarray]] = []
    step = 0
    sample = high_level.sample

    def recording_sample(*args, **kwargs):
        subgoals = sample(*args, **kwargs)  # (1, K, D) in the planners' coordinates
        decoded = policy.world_model.decode(policy.planner_latents.inverse(subgoals[0]))
        hand = decoded["observation.state"][:, TCP] * state_std[TCP] + state_mean[TCP]
        part = decoded["observation.environment_state"][:, PART] * env_std[PART] + env_mean[PART]
        plans.append((step, hand.numpy(), part.numpy()))
        return subgoals

    high_level.sample = recording_sample
    try:
        env, obs, batch = _first_observation(pre, task, level, seed)
        policy.reset()
        torch.manual_seed(seed)
        hands, parts, phases = [], [], 0
        for step in range(steps or env.assembly.max_episode_steps):
            hands.append(obs["agent_pos"][TCP].copy())
            parts.append(obs["environment_state"][PART].copy())
            action = post(policy.select_action(observation_batch(pre, obs, env.task_description)))[0].numpy()
            obs, _, terminated, truncated, info = env.step(action)
            phases = info["phases_completed"]
            if terminated or truncated:
                break
    finally:
        del high_level.sample  # back to the class's method
    return {"hand": np.array(hands), "part": np.array(parts), "plans": plans, "phases": phases,
            "success": bool(info["is_success"]), "interval": policy.config.subgoal_interval}


def planned_subgoals(checkpoint: Path, task: str, level: str, seed: int, steps: int | None, path: Path,
                     plans_shown: int = 4) -> Path:
    trace = trace_plans(checkpoint, task, level, seed, steps)
    shown = trace["plans"][:: max(1, len(trace["plans"]) // plans_shown)][:plans_shown]
    fig, axes = plt.subplots(2, 3, figsize=(12, 6), sharex=True)
    colours = plt.cm.viridis(np.linspace(0, 0.9, len(shown)))
    for row, (what, key) in enumerate((("hand (TCP)", "hand"), ("first part", "part"))):
        for axis in range(3):
            ax = axes[row, axis]
            ax.plot(100 * trace[key][:, axis], color="black", lw=1.2, label="taken")
            for colour, (start, hand, part) in zip(colours, shown):
                values = hand if key == "hand" else part
                times = start + trace["interval"] * np.arange(1, len(values) + 1)
                ax.plot(times, 100 * values[:, axis], "o", ms=3, color=colour, label=f"subgoals planned at step {start}")
            ax.set_title(f"{what} {'xyz'[axis]} (cm)", fontsize=9)
            ax.set_xlim(0, len(trace["hand"]) + trace["interval"])
    for ax in axes[1]:
        ax.set_xlabel("env step")
    axes[0, 0].legend(fontsize=6)
    outcome = "solved" if trace["success"] else f"not solved, {trace['phases']} phases"
    fig.suptitle(f"{task} {level}, env seed {seed} ({outcome}): planned subgoals (dots, at their planned times) "
                 "against the path taken", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
