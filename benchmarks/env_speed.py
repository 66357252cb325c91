"""Control steps per second of FrankaAssemblyEnv on one CPU core.

For every task and observation setting, the scripted expert drives the env (so the arm moves and the
parts make contact, as in real episodes) for at least --steps control steps over as many seeded
episodes as needed; only ``env.step`` is timed (the expert's own time and ``reset`` are reported
separately). The process is pinned to one core and MuJoCo runs single-threaded. Two clocks: wall time
(what a user waits for) and the process's CPU time (``time.thread_time``), which leaves out the time
the process waited for the core while other jobs ran: on a loaded shared machine the CPU-time rate is
the closer estimate of the rate on an idle core (cache and memory contention still slow it).

Settings: ``state`` (no rendering), ``pixels`` with two 224 px RGB cameras (front + wrist), and the same
with depth (``--depth``).

``--compare REV`` measures the code of git revision REV (checked out into a temporary worktree) and this
checkout in the same invocation, alternating between the two in fresh processes for --rounds rounds, so
that both see the same machine load; the table reports each one's best round and the ratio.

Usage: MUJOCO_GL=egl python benchmarks/env_speed.py [--tasks one_leg lamp] [--steps 1000] [--pixel-steps 200]
       [--depth] [--compare main] [--rounds 2] [--out env_speed]
Writes benchmarks/results/<out>.md and <out>.json.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sim_bench_utils import RESULTS_DIR, command_line, header, machine_info, now

REPO = Path(__file__).resolve().parents[1]


def measure(settings, min_steps: int) -> dict:
    from sim_envs.experts import make_expert

    env = settings.make()
    step_s = step_cpu_s = expert_s = reset_s = 0.0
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
                c1 = time.thread_time()  # outside the wall-clock interval (it costs ~1.5 us)
                t1 = time.perf_counter()
                obs, _, terminated, truncated, _ = env.step(action)
                t2 = time.perf_counter()
                c2 = time.thread_time()
                expert_s += t1 - t0
                step_s += t2 - t1
                step_cpu_s += c2 - c1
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
        "cpu_steps_per_s": steps / step_cpu_s,
        "ms_per_step": 1000 * step_s / steps,
        "expert_ms_per_step": 1000 * expert_s / steps,
        "reset_ms": 1000 * reset_s / episodes,
        "load_average": os.getloadavg(),
    }


def settings_list(args) -> list[tuple[dict, int]]:
    out = []
    for task in args.tasks:
        out.append((dict(task=task, randomness="low", obs_type="state"), args.steps))
        if not args.state_only:
            out.append((dict(task=task, randomness="low", obs_type="pixels", image_size=args.image_size),
                        args.pixel_steps))
            if args.depth:
                out.append((dict(task=task, randomness="low", obs_type="pixels", image_size=args.image_size,
                                 use_depth=True), args.pixel_steps))
    return out


def run_worker(tree: Path, setting: dict, steps: int, core: int) -> dict:
    """Measure one setting in a fresh process importing sim_envs from `tree`."""
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(setting), "--steps", str(steps),
           "--core", str(core)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()


def observation_label(r: dict) -> str:
    if r["image_size"] is None:
        return r["obs_type"]
    return f"{r['obs_type']}: 2 x {r['image_size']} px RGB" + (" + depth" if r["use_depth"] else "")


def main():
    from sim_envs.env import VALID_TASKS

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(VALID_TASKS), choices=VALID_TASKS)
    p.add_argument("--steps", type=int, default=1000, help="control steps per state measurement")
    p.add_argument("--pixel-steps", type=int, default=200, help="control steps per pixel measurement")
    p.add_argument("--image-size", type=int, default=224)
    p.add_argument("--depth", action="store_true", help="also measure pixels with depth cameras")
    p.add_argument("--state-only", action="store_true", help="only the state setting")
    p.add_argument("--core", type=int, default=0, help="CPU core to pin to")
    p.add_argument("--compare", metavar="REV", help="also measure git revision REV, alternating with this checkout")
    p.add_argument("--rounds", type=int, default=2, help="with --compare: measurements per setting and code")
    p.add_argument("--out", default="env_speed", help="results file stem in benchmarks/results/")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    args = p.parse_args()

    os.sched_setaffinity(0, {args.core})
    if args.worker:
        from sim_envs.record import EnvSettings

        print(json.dumps(measure(EnvSettings(**json.loads(args.worker)), args.steps)))
        return

    info, command, date = machine_info(), command_line(), now()
    if args.compare:
        base_commit = git("rev-parse", "--short", args.compare)
        codes = {f"{args.compare} ({base_commit})": None, f"this checkout ({info['code']})": REPO}
        tmp = Path(tempfile.mkdtemp(prefix="env_speed_base_"))
        git("worktree", "add", "--detach", str(tmp / "tree"), base_commit)
        codes[f"{args.compare} ({base_commit})"] = tmp / "tree"
    else:
        codes = {f"this checkout ({info['code']})": REPO}
    rows = []
    try:
        for setting, n in settings_list(args):
            best = {}
            for _ in range(args.rounds if args.compare else 1):
                for label, tree in codes.items():
                    r = run_worker(tree, setting, n, args.core)
                    print(label, json.dumps(r), flush=True)
                    if label not in best or r["cpu_steps_per_s"] > best[label]["cpu_steps_per_s"]:
                        best[label] = r
            rows.extend({**r, "code": label} for label, r in best.items())
    finally:
        if args.compare:
            git("worktree", "remove", "--force", str(tmp / "tree"))
    load_end = os.getloadavg()

    lines = ["| task | observation | code | control steps/s (wall) | control steps/s (CPU time) | ms/step (wall) "
             "| expert ms/step | reset ms | steps (episodes) | load average (1 min) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['task']} | {observation_label(r)} | {r['code']} | {r['steps_per_s']:.1f} | "
                     f"{r['cpu_steps_per_s']:.1f} | {r['ms_per_step']:.2f} | {r['expert_ms_per_step']:.3f} | "
                     f"{r['reset_ms']:.1f} | {r['steps']} ({r['episodes']}) | {r['load_average'][0]:.1f} |")
    text = header("FrankaAssemblyEnv speed, one core", info, command, date) + "\n".join(lines) + "\n"
    if args.compare:
        labels = list(codes)
        text += f"\nRatio this checkout / {labels[0]} (best of {args.rounds} alternating rounds each):\n\n"
        text += "| task | observation | wall | CPU time |\n|---|---|---|---|\n"
        for i in range(0, len(rows), 2):
            a, b = rows[i], rows[i + 1]
            text += (f"| {a['task']} | {observation_label(a)} | {b['steps_per_s'] / a['steps_per_s']:.2f}x | "
                     f"{b['cpu_steps_per_s'] / a['cpu_steps_per_s']:.2f}x |\n")
    text += (f"\nLoad average at the end: {', '.join(f'{x:.1f}' for x in load_end)} (2 cores; other jobs ran meanwhile "
             "when it is above ~1). Randomness `low`, scripted expert actions, episodes seeded 0, 1, ...; only "
             "`env.step` timed. 10 control steps = 1 s of simulated time.\n")
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    (RESULTS_DIR / f"{args.out}.md").write_text(text)
    (RESULTS_DIR / f"{args.out}.json").write_text(json.dumps(
        {"command": command, "date": date, "machine": info, "load_average_end": load_end, "results": rows}, indent=2))
    print(text)


if __name__ == "__main__":
    main()
