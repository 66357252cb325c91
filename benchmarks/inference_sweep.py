"""One checkpoint through lerobot-eval under several inference settings, on the same seeds.

Each setting is a list of HDFlowConfig overrides that need no retraining (e.g. ``idm_target_offset=10``;
an empty string is the checkpoint as saved). Every setting runs ``lerobot-eval --policy.path=<checkpoint>
--policy.<name>=<value> ...`` with the same env seeds and episodes, ``--parallel`` settings at a time (default 2:
on a 2-core machine each eval then gets about one core). Appends one section to benchmarks/results/inference_sweep.md
with the commands, the machine, the date and per setting: success, phases completed per episode (the
env rewards each completed phase with 1) and how many episodes reached each phase count.

    python benchmarks/inference_sweep.py --checkpoint <run>/checkpoints/last/pretrained_model \\
        --setting "" --setting idm_target_offset=10 [--episodes 10] [--seed 10000] [--label text]
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sim_bench_utils import RESULTS_DIR, append_result, command_line, header, machine_info, now  # noqa: E402

from lerobot_hdflow.demo import eval_command as demo_eval_command  # noqa: E402


def eval_command(args: argparse.Namespace, setting: str, out: Path) -> list[str]:
    overrides = [f"--policy.{item.strip()}" for item in setting.split(",") if item.strip()]
    return demo_eval_command(args.checkpoint, args.task, args.randomness, args.episodes, args.batch_size, out, args.seed,
                             policy_overrides=overrides)


def run_setting(args: argparse.Namespace, index: int, setting: str) -> dict:
    out = args.out / f"setting{index}"
    cmd = eval_command(args, setting, out)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    start = time.perf_counter()
    with (args.out / f"setting{index}.log").open("w") as log:
        result = subprocess.run(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
    if result.returncode != 0:
        raise SystemExit(f"lerobot-eval failed for setting {setting!r} (exit {result.returncode}); "
                         f"see {args.out / f'setting{index}.log'}")
    info = json.loads((out / "eval_info.json").read_text())
    phases = [int(round(r)) for task in info["per_task"] for r in task["metrics"]["sum_rewards"]]
    return {"setting": setting or "(as saved)", "command": shlex.join(cmd), "seconds": time.perf_counter() - start,
            "success": info["overall"]["pc_success"], "phases": phases}


def format_section(args: argparse.Namespace, rows: list[dict], started: tuple[str, dict]) -> str:
    """`started`: the date and the machine / code info (machine_info) read when the evaluations began."""
    title = f"Inference sweep{': ' + args.label if args.label else ''}"
    text = header(title, started[1], command_line(), started[0])
    text += (f"- checkpoint: `{args.checkpoint}`; {args.task} / {args.randomness}, {args.episodes} episodes per "
             f"setting, lerobot-eval seed {args.seed} (the same env seeds for every setting), batch {args.batch_size}, "
             f"{args.parallel} setting(s) at a time\n\n")
    text += "| setting | success % | phases per episode | episodes by phases completed | eval s |\n| --- | --- | --- | --- | --- |\n"
    most = max(max(r["phases"]) for r in rows)
    for r in rows:
        counts = collections.Counter(r["phases"])
        by_phase = ", ".join(f"{p}: {counts[p]}" for p in range(most + 1))
        text += (f"| `{r['setting']}` | {r['success']:.1f} | {sum(r['phases']) / len(r['phases']):.2f} | {by_phase} "
                 f"| {r['seconds']:.0f} |\n")
    text += "\nlerobot-eval commands:\n\n" + "".join(f"- `{r['command']}`\n" for r in rows) + "\n"
    return text


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--setting", action="append", required=True,
                   help='comma-separated NAME=VALUE overrides of the policy config; "" for the checkpoint as saved')
    p.add_argument("--task", default="one_leg")
    p.add_argument("--randomness", default="low")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--seed", type=int, default=10_000)
    p.add_argument("--parallel", type=int, default=2, help="settings evaluated at once")
    p.add_argument("--out", type=Path, default=None, help="fresh folder for the evals (default: timestamped)")
    p.add_argument("--label", default="")
    p.add_argument("--results", type=Path, default=RESULTS_DIR / "inference_sweep.md")
    args = p.parse_args(argv)
    args.out = args.out or Path("outputs/bench_inference_sweep") / time.strftime("%Y%m%d-%H%M%S")
    if args.out.exists():
        raise SystemExit(f"{args.out} exists: pass a fresh --out (earlier evals are never overwritten).")
    args.out.mkdir(parents=True)
    started = now(), machine_info()  # the code and the load the evaluations start with, not those at the end
    with ThreadPoolExecutor(args.parallel) as pool:
        rows = list(pool.map(lambda item: run_setting(args, *item), enumerate(args.setting)))
    append_result(args.results, format_section(args, rows, started))


if __name__ == "__main__":
    main()
