"""Success rate of the scripted experts: tasks x randomness levels, 100 seeds each.

Each cell runs ``sim_envs.evaluate_expert.evaluate`` on env seeds 0..N-1 (state observations, the
task's own episode limit). Cells can be run separately (``--tasks one_leg --levels low``): results
accumulate in benchmarks/results/expert_success.json and the markdown table is rebuilt from all
cells, each with its own command, date and machine.

Usage: python benchmarks/expert_success.py [--tasks one_leg lamp] [--levels low med high] [--episodes 100]
       [--num-workers 1]
"""

import argparse
import json

from sim_bench_utils import RESULTS_DIR, command_line, header, machine_info, now

from sim_envs.env import VALID_RANDOMNESS, VALID_TASKS
from sim_envs.evaluate_expert import evaluate
from sim_envs.record import EnvSettings

JSON_PATH = RESULTS_DIR / "expert_success.json"
MD_PATH = RESULTS_DIR / "expert_success.md"


def load_cells() -> dict:
    return json.loads(JSON_PATH.read_text())["cells"] if JSON_PATH.exists() else {}


def table(cells: dict) -> str:
    tasks = sorted({c["task"] for c in cells.values()})
    levels = [lvl for lvl in VALID_RANDOMNESS if any(c["randomness"] == lvl for c in cells.values())]
    lines = ["| task | " + " | ".join(levels) + " |", "|---|" + "---|" * len(levels)]
    for task in tasks:
        row = []
        for lvl in levels:
            c = cells.get(f"{task}/{lvl}")
            row.append("not run" if c is None else
                       f"{c['success_rate']:.0%} ({c['num_successes']}/{c['episodes']}), "
                       f"phases {c['mean_phases_completed']:.2f}/{c['num_phases']}")
        lines.append(f"| {task} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(VALID_TASKS), choices=VALID_TASKS)
    p.add_argument("--levels", nargs="+", default=list(VALID_RANDOMNESS), choices=VALID_RANDOMNESS)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--num-workers", type=int, default=1)
    args = p.parse_args()

    command = command_line()
    for task in args.tasks:
        for level in args.levels:
            info, date = machine_info(), now()
            summary = evaluate(EnvSettings(task, level, "state"), args.episodes, seed=0,
                               num_workers=args.num_workers)
            key = f"{task}/{level}"
            cell = {
                **{k: v for k, v in summary.items() if k != "per_episode"},
                "failed_seeds": [e["seed"] for e in summary["per_episode"] if not e["success"]],
                "physics_failure_seeds": [e["seed"] for e in summary["per_episode"] if e["physics_failure"]],
                "command": command, "date": date, "machine": info,
            }
            print(f"{task}/{level}: {summary['success_rate']:.0%} over {args.episodes} seeds")
            RESULTS_DIR.mkdir(parents=True, exist_ok=True)
            # Re-read before writing: other cells may have been run meanwhile by another invocation.
            cells = {**load_cells(), key: cell}
            JSON_PATH.write_text(json.dumps({"cells": cells}, indent=2))

    cells = load_cells()
    latest = cells[f"{args.tasks[-1]}/{args.levels[-1]}"]
    text = header("Scripted expert success rate", latest["machine"], command, latest["date"])
    text += table(cells) + "\n\n"
    text += "Success = the env's `info['is_success']` at the end of the episode; env seeds 0..N-1.\n\n"
    text += ("| cell | command | date | code | load average at start | failed seeds | physics failures |\n"
             "|---|---|---|---|---|---|---|\n")
    for key, c in sorted(cells.items()):
        load = ", ".join(f"{x:.1f}" for x in c["machine"]["load_average"])
        code = c["machine"].get("code", "not recorded")
        text += (f"| {key} | `{c['command']}` | {c['date']} | {code} | {load} | {c['failed_seeds']} | "
                 f"{c['physics_failures']} |\n")
    MD_PATH.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
