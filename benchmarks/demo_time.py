"""Wall time of the demo per phase (record, stage 1, stage 2, eval) and its success rate.

Runs ``python -m lerobot_hdflow.demo`` (the ``make demo`` driver) in a fresh output folder, so the
dataset is recorded rather than reused, with the demo flags given after ``--``; by default the demo's
own budget and 50 evaluation episodes. Appends one section to benchmarks/results/demo_time.md with
the exact command, the machine, the date, the time per phase and the success rate.

    python benchmarks/demo_time.py                              # the demo's defaults, 50 eval episodes
    python benchmarks/demo_time.py -- --steps 6000 --eval-episodes 50

The demo runs lerobot-train once for both stages; the split between them is the moment the policy
logs its stage switch ("HDFlow stage 2: ..."): stage 1 = train start -> switch (this includes
lerobot-train's start-up), stage 2 = switch -> end of training (building the static latent dataset,
planner training, checkpoint).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sim_bench_utils import RESULTS_DIR, command_line, machine_info  # noqa: E402

STAGE_SWITCH = "HDFlow stage 2:"
PHASE_HEADER = "=== {} ==="


def phase_times(lines: list[tuple[float, str]], demo_seconds: dict[str, float]) -> dict[str, float]:
    """Seconds per phase from the demo's timed output lines (arrival time, text) and its own timings.

    ``demo_seconds`` is the demo summary's ``seconds`` (record, train, eval: each a whole subprocess);
    the train phase is split at the stage-switch line.
    """
    train_start = next(t for t, text in lines if text.strip() == PHASE_HEADER.format("train"))
    switch = next((t for t, text in lines if STAGE_SWITCH in text), None)
    if switch is None:
        raise ValueError(f"The training log has no {STAGE_SWITCH!r} line: did the run reach stage 2?")
    times = {}
    if "record" in demo_seconds:
        times["record"] = demo_seconds["record"]
    times["stage 1 (world model)"] = switch - train_start
    times["stage 2 (planners)"] = demo_seconds["train"] - times["stage 1 (world model)"]
    times["eval"] = demo_seconds["eval"]
    return times


def run_demo(demo_args: list[str], out: Path) -> tuple[list[tuple[float, str]], dict]:
    cmd = [sys.executable, "-u", "-m", "lerobot_hdflow.demo", "--out", str(out), *demo_args]
    print("$", shlex.join(cmd), flush=True)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, bufsize=1)
    lines = []
    for text in proc.stdout:  # the demo's and its subprocesses' output, timed as it arrives
        lines.append((time.perf_counter(), text))
        sys.stdout.write(text)
    if proc.wait() != 0:
        raise SystemExit(f"The demo failed (exit {proc.returncode}).")
    summaries = sorted(out.glob("runs/*/demo_summary.json"))
    return lines, json.loads(summaries[-1].read_text())


def write_result(path: Path, cmd: str, demo_cmd: str, times: dict[str, float], summary: dict) -> None:
    total = sum(times.values())
    rows = "\n".join(f"| {name} | {seconds:.0f} |" for name, seconds in times.items())
    section = f"""
## {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC

- command: `{cmd}`
- demo: `{demo_cmd}`
- machine: `{json.dumps(machine_info())}`
- task: {summary["task"]} ({summary["randomness"]}), success rate **{summary["success_rate_pc"]:.1f}%** over
  {summary["eval_episodes"]} episodes
- checkpoint: `{summary["checkpoint"]}`, eval_info: `{summary["eval_info"]}`

| phase | seconds |
| --- | --- |
{rows}
| total | {total:.0f} |
"""
    if not path.exists():
        path.write_text("# Demo wall time per phase and success rate (benchmarks/demo_time.py)\n")
    with path.open("a") as f:
        f.write(section)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    own, demo_args = (argv[: argv.index("--")], argv[argv.index("--") + 1 :]) if "--" in argv else (argv, [])
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=None, help="fresh demo output folder (default: timestamped)")
    p.add_argument("--results", type=Path, default=RESULTS_DIR / "demo_time.md")
    args = p.parse_args(own)
    if "--eval-episodes" not in demo_args:
        demo_args = [*demo_args, "--eval-episodes", "50"]
    out = args.out or Path("outputs/bench_demo") / datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    if out.exists():
        raise SystemExit(f"{out} exists: the benchmark needs a fresh folder so that the recording is timed.")
    lines, summary = run_demo(demo_args, out)
    times = phase_times(lines, summary["seconds"])
    demo_cmd = shlex.join(["python", "-m", "lerobot_hdflow.demo", "--out", str(out), *demo_args])
    write_result(args.results, command_line(), demo_cmd, times, summary)
    print(f"\nWrote {args.results}:", ", ".join(f"{k} {v:.0f} s" for k, v in times.items()),
          f"| success {summary['success_rate_pc']:.1f}% over {summary['eval_episodes']} episodes")


if __name__ == "__main__":
    main()
