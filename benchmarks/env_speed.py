"""Control steps per second of FrankaAssemblyEnv on one CPU core.

For every task and observation setting, the scripted expert drives the env (so the arm moves and the
parts make contact, as in real episodes) for at least --steps control steps over as many seeded
episodes as needed; only ``env.step`` is timed (the expert's own time and ``reset`` are reported
separately). The process is pinned to one core and MuJoCo runs single-threaded.

Settings: ``state`` (no rendering), ``pixels`` with two 224 px RGB cameras (front + wrist), and the same
with depth (``--depth``).

Usage: MUJOCO_GL=egl python benchmarks/env_speed.py [--tasks one_leg lamp] [--steps 1000] [--pixel-steps 200]
Writes benchmarks/results/env_speed.md and env_speed.json.
"""

import argparse
import json
import os
import time

from sim_bench_utils import RESULTS_DIR, command_line, header, machine_info, now

from sim_envs.env import VALID_TASKS
from sim_envs.experts import make_expert
from sim_envs.record import EnvSettings


def measure(settings: EnvSettings, min_steps: int) -> dict:
    env = settings.make()
    step_s = expert_s = reset_s = 0.0
    steps = episodes = 0
    try:
        while steps < min_steps:
            t0 = time.perf_counter()
            obs, _ = env.reset(seed=episodes)
            reset_s += time.perf_counter() - t0
            expert = make_expert(env, seed=episodes)
            expert.reset()
            episodes += 1
            done = False
            while not done and steps < min_steps:
                t0 = time.perf_counter()
                action = expert.act(obs)
                t1 = time.perf_counter()
                obs, _, terminated, truncated, _ = env.step(action)
                t2 = time.perf_counter()
                expert_s += t1 - t0
                step_s += t2 - t1
                steps += 1
                done = terminated or truncated
    finally:
        env.close()
    return {
        "task": settings.task,
        "obs_type": settings.obs_type,
        "image_size": settings.image_size if settings.obs_type != "state" else None,
        "use_depth": settings.use_depth,
        "steps": steps,
        "episodes": episodes,
        "steps_per_s": steps / step_s,
        "ms_per_step": 1000 * step_s / steps,
        "expert_ms_per_step": 1000 * expert_s / steps,
        "reset_ms": 1000 * reset_s / episodes,
    }


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(VALID_TASKS), choices=VALID_TASKS)
    p.add_argument("--steps", type=int, default=1000, help="control steps per state measurement")
    p.add_argument("--pixel-steps", type=int, default=200, help="control steps per pixel measurement")
    p.add_argument("--image-size", type=int, default=224)
    p.add_argument("--depth", action="store_true", help="also measure pixels with depth cameras")
    p.add_argument("--core", type=int, default=0, help="CPU core to pin to")
    args = p.parse_args()

    os.sched_setaffinity(0, {args.core})
    info, command, date = machine_info(), command_line(), now()
    settings = []
    for task in args.tasks:
        settings.append((EnvSettings(task, "low", "state"), args.steps))
        settings.append((EnvSettings(task, "low", "pixels", image_size=args.image_size), args.pixel_steps))
        if args.depth:
            settings.append((EnvSettings(task, "low", "pixels", image_size=args.image_size, use_depth=True),
                             args.pixel_steps))
    rows = []
    for s, n in settings:
        row = measure(s, n)
        rows.append(row)
        print(json.dumps(row))

    lines = ["| task | observation | control steps/s | ms/step (env.step) | expert ms/step | reset ms | steps (episodes) |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        obs = r["obs_type"] if r["image_size"] is None else (
            f"{r['obs_type']}: 2 x {r['image_size']} px RGB" + (" + depth" if r["use_depth"] else ""))
        lines.append(f"| {r['task']} | {obs} | {r['steps_per_s']:.1f} | {r['ms_per_step']:.2f} | "
                     f"{r['expert_ms_per_step']:.3f} | {r['reset_ms']:.1f} | {r['steps']} ({r['episodes']}) |")
    text = header("FrankaAssemblyEnv speed, one core", info, command, date) + "\n".join(lines) + "\n"
    text += ("\nRandomness `low`, scripted expert actions, episodes seeded 0, 1, ...; only `env.step` timed. "
             "10 control steps = 1 s of simulated time.\n")
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    (RESULTS_DIR / "env_speed.md").write_text(text)
    (RESULTS_DIR / "env_speed.json").write_text(
        json.dumps({"command": command, "date": date, "machine": info, "results": rows}, indent=2))
    print(text)


if __name__ == "__main__":
    main()
