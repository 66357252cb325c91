"""Success rate of the scripted expert (or of one of its failure modes) on a task and randomness level.

    python -m sim_envs.evaluate_expert --task one_leg --randomness low --episodes 100 --json out.json

Episode ``i`` is reset with env seed ``--seed + i`` (the expert's own rng uses the same seed), so any
episode can be replayed, e.g. rendered with ``python -m sim_envs.render --seed <seed>``. Success is the
env's ``info["is_success"]`` at the end of the episode.
"""

import argparse
import datetime
import json
import platform
import sys
from functools import partial
from pathlib import Path

import numpy as np

from sim_envs.record import Attempt, EnvSettings, run_attempt, run_in_workers


def evaluate(
    settings: EnvSettings,
    episodes: int,
    seed: int = 0,
    failure_mode: str | None = None,
    num_workers: int = 1,
    progress: bool = True,
) -> dict:
    """Run ``episodes`` expert episodes and return the summary with per-episode results."""
    from tqdm import tqdm

    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    attempts = [Attempt(i, seed + i, seed + i, failure_mode) for i in range(episodes)]
    map_fn, close_fn = run_in_workers(settings, partial(run_attempt, record=False), num_workers)
    results = []
    try:
        bar = tqdm(map_fn(attempts), total=episodes, desc=f"Expert on {settings.task}/{settings.randomness}",
                   unit="ep", disable=not progress)
        for attempt, rollout in bar:
            results.append({"seed": attempt.env_seed, **rollout.outcome()})
            bar.set_postfix(success_rate=f"{np.mean([r['success'] for r in results]):.0%}")
    finally:
        close_fn()
    num_phases = results[0]["num_phases"]
    phases = np.array([r["phases_completed"] for r in results])
    return {
        "task": settings.task,
        "randomness": settings.randomness,
        "failure_mode": failure_mode,
        "max_episode_steps": settings.max_episode_steps,
        "episodes": episodes,
        "seeds": [r["seed"] for r in results],
        "success_rate": float(np.mean([r["success"] for r in results])),
        "num_successes": int(sum(r["success"] for r in results)),
        "mean_phases_completed": float(phases.mean()),
        "num_phases": num_phases,
        # Fraction of episodes that got through at least k phases, k = 1 .. num_phases.
        "phase_reached_rate": [float((phases >= k).mean()) for k in range(1, num_phases + 1)],
        "physics_failures": int(sum(r["physics_failure"] for r in results)),
        "mean_steps": float(np.mean([r["steps"] for r in results])),
        "per_episode": results,
    }


def format_summary(summary: dict) -> str:
    mode = summary["failure_mode"] or "none"
    reached = ", ".join(f"{k}: {rate:.0%}" for k, rate in enumerate(summary["phase_reached_rate"], start=1))
    return (
        f"task={summary['task']} randomness={summary['randomness']} failure_mode={mode} "
        f"episodes={summary['episodes']}\n"
        f"success rate: {summary['success_rate']:.1%} ({summary['num_successes']}/{summary['episodes']})\n"
        f"mean phases completed: {summary['mean_phases_completed']:.2f} / {summary['num_phases']}\n"
        f"episodes reaching phase k: {reached}\n"
        f"physics failures: {summary['physics_failures']}, mean episode length: {summary['mean_steps']:.0f} steps\n"
        f"failed seeds: {[r['seed'] for r in summary['per_episode'] if not r['success']]}"
    )


def build_parser() -> argparse.ArgumentParser:
    from sim_envs.env import VALID_RANDOMNESS, VALID_TASKS
    from sim_envs.experts import FAILURE_MODES

    p = argparse.ArgumentParser(prog="python -m sim_envs.evaluate_expert", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, choices=VALID_TASKS)
    p.add_argument("--randomness", required=True, choices=VALID_RANDOMNESS)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0, help="env seed of the first episode")
    p.add_argument("--failure-mode", choices=FAILURE_MODES, default=None, help="evaluate a failure mode instead")
    p.add_argument("--max-episode-steps", type=int, default=None, help="default: the task's own limit")
    p.add_argument("--num-workers", type=int, default=1, help="simulation processes (1: in-process)")
    p.add_argument("--json", type=Path, default=None, help="also write the summary with per-episode results here")
    return p


def main(argv: list[str] | None = None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.num_workers < 1:
        parser.error(f"--num-workers must be >= 1, got {args.num_workers}")
    if args.max_episode_steps is not None and args.max_episode_steps < 1:
        parser.error(f"--max-episode-steps must be >= 1, got {args.max_episode_steps}")
    settings = EnvSettings(args.task, args.randomness, "state", max_episode_steps=args.max_episode_steps)
    try:
        summary = evaluate(settings, args.episodes, seed=args.seed, failure_mode=args.failure_mode,
                           num_workers=args.num_workers)
    except ValueError as err:
        parser.error(str(err))
    print(format_summary(summary))
    if args.json is not None:
        summary = {
            "command": "python -m sim_envs.evaluate_expert " + " ".join(argv if argv is not None else sys.argv[1:]),
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "machine": platform.platform(),
            **summary,
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2))
        print(f"wrote {args.json}")
    return summary


if __name__ == "__main__":
    main()
