"""Wall time of recording a dataset with ``sim_envs.record`` (default: one_leg, low, state, 100 + 50).

Runs the recorder exactly as the CLI does (same seed scheme, same LeRobotDataset writing) into a
temporary directory that is deleted afterwards (unless --keep DIR), and reports the wall time, the
number of attempts it took to fill both quotas, recorded frames and the dataset's size on disk.

Usage: python benchmarks/record_time.py [--task one_leg] [--randomness low] [--obs-type state]
       [--successes 100] [--failures 50] [--num-workers 1] [--keep DIR]
Writes benchmarks/results/record_time.md and record_time.json.
"""

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

from sim_bench_utils import RESULTS_DIR, command_line, header, machine_info, now

from sim_envs.env import VALID_OBS_TYPES, VALID_RANDOMNESS, VALID_TASKS
from sim_envs.record import EnvSettings, record


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="one_leg", choices=VALID_TASKS)
    p.add_argument("--randomness", default="low", choices=VALID_RANDOMNESS)
    p.add_argument("--obs-type", default="state", choices=VALID_OBS_TYPES)
    p.add_argument("--successes", type=int, default=100)
    p.add_argument("--failures", type=int, default=50)
    p.add_argument("--num-workers", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--keep", type=Path, default=None, help="write the dataset here and keep it")
    args = p.parse_args()

    info, command, date = machine_info(), command_line(), now()
    tmp = Path(tempfile.mkdtemp(prefix="record_time_"))
    root = args.keep if args.keep is not None else tmp / "dataset"
    settings = EnvSettings(args.task, args.randomness, args.obs_type)
    try:
        t0 = time.perf_counter()
        summary = record(settings, args.successes, args.failures, root, f"local/{args.task}_{args.randomness}",
                         seed=args.seed, num_workers=args.num_workers, overwrite=args.keep is not None)
        wall = time.perf_counter() - t0
        size_mb = sum(f.stat().st_size for f in root.rglob("*") if f.is_file()) / 1e6
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    frames = sum(e["steps"] for e in summary["episodes"])
    result = {
        "settings": {**vars(args), "keep": str(args.keep) if args.keep else None},
        "wall_s": wall,
        "episodes": len(summary["episodes"]),
        "attempts": summary["attempts"],
        "frames": frames,
        "frames_per_s": frames / wall,
        "dataset_mb": size_mb,
        "mean_success_length": sum(e["steps"] for e in summary["episodes"] if e["success"]) / max(1, args.successes),
        "mean_failure_length": sum(e["steps"] for e in summary["episodes"] if not e["success"]) / max(1, args.failures),
    }
    text = header("Recording time", info, command, date)
    text += (
        "| task | randomness | obs | episodes kept (succ + fail) | attempts | frames | workers | wall time | "
        "frames/s | dataset size |\n|---|---|---|---|---|---|---|---|---|---|\n"
        f"| {args.task} | {args.randomness} | {args.obs_type} | {args.successes} + {args.failures} | "
        f"{result['attempts']} | {frames} | {args.num_workers} | {wall:.0f} s ({wall / 60:.1f} min) | "
        f"{result['frames_per_s']:.0f} | {size_mb:.1f} MB |\n\n"
        f"Mean episode length: successes {result['mean_success_length']:.0f} steps, "
        f"failures {result['mean_failure_length']:.0f} steps.\n"
    )
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    (RESULTS_DIR / "record_time.md").write_text(text)
    (RESULTS_DIR / "record_time.json").write_text(
        json.dumps({"command": command, "date": date, "machine": info, **result}, indent=2))
    print(text)


if __name__ == "__main__":
    main()
