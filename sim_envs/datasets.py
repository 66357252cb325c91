"""Record the paper's datasets: 100 successful and 50 failed expert episodes for every task and level.

    python -m sim_envs.datasets                  # (make datasets) every cell into datasets/<task>_<level>/
    python -m sim_envs.datasets --tasks lamp --levels low med --successes 10 --failures 5 --root /tmp/ds

A cell is a task at a randomisation level: one_leg, lamp and round_table at low, med and high; cabinet
at low and med (``--cabinet-high`` adds it: the paper could not script it). Each cell is recorded by
``sim_envs.record.record`` with ``state`` observations and seed 0 into ``<root>/<task>_<level>``, repo
id ``local/<task>_<level>``. Cells run in parallel processes (``--jobs``, default one per core), each
with its own recorder workers (``--workers-per-cell``, default the cores left per job), and print a
line when they start and when they end.

Nothing is overwritten. A cell whose dataset is complete (the recorder moves a dataset into place only
once it is finalised, with its ``meta/sim_envs_recording.json``) and was recorded with the same settings
is skipped and reported as such. One recorded under another observation convention (see
``sim_envs.env.OBSERVATION_VERSION``), or any other folder at a cell's path, is an error, raised before
anything is recorded. An interrupted run leaves only the recorder's hidden ``.<name>.partial-<pid>`` folders,
which never look complete: a rerun records those cells again.

Afterwards the expert success table (per cell: plain-expert attempts and their success rate,
failure-mode attempts and how many failed, episodes and frames written, wall seconds) is written to
``<results-dir>/datasets.md`` and ``.json`` with the command, the machine, its load and the commit.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

from sim_envs.provenance import machine_info
from sim_envs.record import RECORDING_INFO, EnvSettings, observation_version_mismatch, record, recording_mismatch
from sim_envs.tasks import TASKS

TASK_LEVELS = {
    "one_leg": ("low", "med", "high"),
    "lamp": ("low", "med", "high"),
    "round_table": ("low", "med", "high"),
    "cabinet": ("low", "med"),
}
SUCCESSES, FAILURES = 100, 50
RESULTS_NAME = "datasets"


@dataclass(frozen=True)
class Cell:
    task: str
    level: str

    @property
    def name(self) -> str:
        return f"{self.task}_{self.level}"

    @property
    def key(self) -> str:
        return f"{self.task}/{self.level}"


@dataclass(frozen=True)
class Plan:
    """What every cell records: quotas, seed, episode limit, and where."""

    root: Path
    successes: int
    failures: int
    seed: int = 0
    max_episode_steps: int | None = None

    def settings(self, cell: Cell) -> EnvSettings:
        return EnvSettings(cell.task, cell.level, "state", max_episode_steps=self.max_episode_steps)

    def path(self, cell: Cell) -> Path:
        return self.root / cell.name

    def repo_id(self, cell: Cell) -> str:
        return f"local/{cell.name}"


def select_cells(tasks, levels, cabinet_high: bool) -> list[Cell]:
    """The cells of `tasks` x `levels` that the paper records (cabinet high only with `cabinet_high`)."""
    cells = []
    for task in tasks:
        allowed = TASK_LEVELS[task] + (("high",) if task == "cabinet" and cabinet_high else ())
        cells += [Cell(task, level) for level in levels if level in allowed]
    if not cells:
        raise ValueError(f"No cell in --tasks {' '.join(tasks)} x --levels {' '.join(levels)} "
                         "(cabinet high needs --cabinet-high).")
    return cells


def existing_recording(plan: Plan, cell: Cell) -> dict | None:
    """The complete recording at the cell's path, or None if there is nothing there.

    Raises FileExistsError for anything else at that path: a folder that is not a complete dataset
    of this recorder, or one recorded with other settings (quotas, seed, episode limit).
    """
    path = plan.path(cell)
    if not path.exists():
        return None
    info_path = path / RECORDING_INFO
    if not info_path.is_file():
        raise FileExistsError(f"{path} exists but is not a complete recording (no {RECORDING_INFO}): "
                              "move it away or delete it, or pick another --root.")
    summary = json.loads(info_path.read_text())
    mismatch = observation_version_mismatch(summary)
    if mismatch:
        raise FileExistsError(f"{path} cannot be reused: {mismatch}. Move it away or delete it, or pick another --root.")
    different = recording_mismatch(summary, {"settings": asdict(plan.settings(cell)), "seed": plan.seed,
                                             "repo_id": plan.repo_id(cell), "successes": plan.successes,
                                             "failures": plan.failures})
    if different or len(summary["episodes"]) != plan.successes + plan.failures:
        raise FileExistsError(f"{path} holds a recording with other settings ({different or 'episode count'}): "
                              "move it away or delete it, or pick another --root.")
    return summary


def record_cell(plan: Plan, cell: Cell, num_workers: int, command: str) -> tuple[dict, float]:
    """Record one cell (in a worker process); returns (the recorder's summary, wall seconds)."""
    start = time.perf_counter()
    summary = record(plan.settings(cell), plan.successes, plan.failures, plan.path(cell), plan.repo_id(cell),
                     seed=plan.seed, num_workers=num_workers, progress=False, command=command)
    return summary, time.perf_counter() - start


def cell_result(plan: Plan, cell: Cell, summary: dict, wall_s: float | None, status: str) -> dict:
    """The table's row for a cell, from the recorder's per-attempt outcomes and the dataset's own info."""
    attempts = summary["episodes"] + summary["discarded_attempts"]
    plain = [a for a in attempts if a["attempted_failure_mode"] is None]
    faulty = [a for a in attempts if a["attempted_failure_mode"] is not None]
    info = json.loads((plan.path(cell) / "meta" / "info.json").read_text())
    episodes = summary["episodes"]
    return {
        "task": cell.task,
        "level": cell.level,
        "status": status,
        "root": str(plan.path(cell)),
        "repo_id": summary["repo_id"],
        "plain_attempts": len(plain),
        "plain_successes": sum(a["success"] for a in plain),
        "plain_success_rate": sum(a["success"] for a in plain) / len(plain) if plain else None,
        "failure_mode_attempts": len(faulty),
        "failure_mode_failed": sum(not a["success"] for a in faulty),
        "failure_mode_attempts_by_mode": {m: sum(a["attempted_failure_mode"] == m for a in faulty)
                                          for m in sorted({a["attempted_failure_mode"] for a in faulty})},
        "physics_failures": sum(a["physics_failure"] for a in attempts),
        "attempts": len(attempts),
        "episodes_written": info["total_episodes"],
        "successful_episodes": sum(e["success"] for e in episodes),
        "failed_episodes": sum(not e["success"] for e in episodes),
        "frames_written": info["total_frames"],
        "wall_s": wall_s,
    }


def skipped_result(plan: Plan, cell: Cell, summary: dict, results_json: Path) -> dict:
    """A skipped cell's row; its wall time comes from the results of the run that recorded it, if they are here."""
    row = cell_result(plan, cell, summary, None, "skipped: complete from an earlier run")
    earlier = json.loads(results_json.read_text())["cells"].get(cell.key) if results_json.is_file() else None
    if earlier and earlier.get("root") == row["root"] and earlier.get("attempts") == row["attempts"]:
        row["wall_s"] = earlier["wall_s"]
    return row


def results_markdown(results: dict) -> str:
    m = results["machine_at_start"]
    load = lambda values: ", ".join(f"{x:.2f}" for x in values)  # noqa: E731
    lines = [
        "# Datasets: scripted-expert recordings and the expert's success rate",
        "",
        f"- command: `{results['command']}`",
        f"- date: {results['date']} (UTC, start); total wall time {results['total_wall_s']:.0f} s "
        f"({results['total_wall_s'] / 60:.1f} min), {results['jobs']} cells at a time, "
        f"{results['workers_per_cell']} recorder worker(s) per cell",
        f"- machine: `{m['uname']}`; CPU {m['cpu']}, nproc {m['nproc']}; load average (1, 5, 15 min) at start "
        f"{load(m['load_average'])}, at the end {load(results['load_average_at_end'])}",
        f"- code: {m['code']}; python {m['python']}, mujoco {m['mujoco']}",
        f"- recorded: {results['successes']} successful + {results['failures']} failed episodes per cell, "
        f"`state` observations, seed {results['seed']}, episode limit "
        f"{results['max_episode_steps'] or 'each task its own'}, into `{results['root']}/<task>_<level>/`",
    ]
    if results.get("note"):
        lines.append(f"- note: {results['note']}")
    lines += [
        "",
        "Plain expert = attempts without a failure mode: its success rate over them is the expert's success "
        "rate at that level. Failure-mode attempts inject one of the realistic faults; 'failed' counts those "
        "that ended unsuccessful. Labels are the env's `info['is_success']`; attempts beyond a filled quota "
        "are discarded. Wall seconds are per cell, with the other cells running beside it.",
        "",
        "| cell | plain-expert attempts | plain-expert success | failure-mode attempts (failed) | "
        "episodes written (ok / failed) | frames | physics failures | wall s | status |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for key, c in results["cells"].items():
        if c["status"] == "error":
            lines.append(f"| {key} | | | | | | | {c['wall_s']:.0f} | error: {c['error']} |")
            continue
        rate = "n/a" if c["plain_success_rate"] is None else f"{c['plain_success_rate']:.1%}"
        wall = "n/a" if c["wall_s"] is None else f"{c['wall_s']:.0f}"
        lines.append(
            f"| {key} | {c['plain_attempts']} | {rate} ({c['plain_successes']}/{c['plain_attempts']}) | "
            f"{c['failure_mode_attempts']} ({c['failure_mode_failed']}) | {c['episodes_written']} "
            f"({c['successful_episodes']} / {c['failed_episodes']}) | {c['frames_written']} | "
            f"{c['physics_failures']} | {wall} | {c['status']} |"
        )
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    from sim_envs.env import VALID_RANDOMNESS

    cores = os.cpu_count() or 1
    p = argparse.ArgumentParser(prog="python -m sim_envs.datasets", description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(TASK_LEVELS), choices=list(TASK_LEVELS))
    p.add_argument("--levels", nargs="+", default=list(VALID_RANDOMNESS), choices=VALID_RANDOMNESS)
    p.add_argument("--cabinet-high", action="store_true", help="also record cabinet at high randomness")
    p.add_argument("--successes", type=int, default=SUCCESSES, help="successful episodes per cell")
    p.add_argument("--failures", type=int, default=FAILURES, help="failed episodes per cell")
    p.add_argument("--root", type=Path, default=Path("datasets"), help="folder of the cells' datasets")
    p.add_argument("--results-dir", type=Path, default=Path("benchmarks/results"),
                   help=f"where {RESULTS_NAME}.md / .json go")
    p.add_argument("--jobs", type=int, default=cores, help=f"cells recorded at a time (default: {cores}, the cores)")
    p.add_argument("--workers-per-cell", type=int, default=None,
                   help="simulation processes per cell (default: cores // jobs, at least 1)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-episode-steps", type=int, default=None, help="default: each task's own limit")
    p.add_argument("--note", default=None, help="a line for the results, e.g. what else ran on the machine")
    return p


def main(argv: list[str] | None = None) -> dict | None:
    parser = build_parser()
    args = parser.parse_args(argv)
    for flag in ("jobs", "workers_per_cell", "max_episode_steps"):
        value = getattr(args, flag)
        if value is not None and value < 1:
            parser.error(f"--{flag.replace('_', '-')} must be >= 1, got {value}")
    if args.successes < 0 or args.failures < 0 or args.successes + args.failures == 0:
        parser.error(f"need --successes >= 0 and --failures >= 0, not both 0 (got {args.successes}, {args.failures})")
    workers = args.workers_per_cell or max(1, (os.cpu_count() or 1) // args.jobs)
    plan = Plan(args.root.resolve(), args.successes, args.failures, args.seed, args.max_episode_steps)
    command = shlex.join(["python", "-m", "sim_envs.datasets", *(sys.argv[1:] if argv is None else argv)])
    try:
        cells = select_cells(args.tasks, args.levels, args.cabinet_high)
        done = {cell: existing_recording(plan, cell) for cell in cells}
    except (ValueError, FileExistsError) as err:
        parser.error(str(err))
    todo = [cell for cell in cells if done[cell] is None]
    for cell in cells:
        if done[cell] is not None:
            print(f"{cell.key}: complete at {plan.path(cell)}, skipped", flush=True)
    if not todo:
        print(f"Every cell is complete; {args.results_dir / RESULTS_NAME}.md left as it is.")
        return None

    machine_at_start, date = machine_info(), datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    start = time.perf_counter()
    json_path, md_path = args.results_dir / f"{RESULTS_NAME}.json", args.results_dir / f"{RESULTS_NAME}.md"
    rows = {cell: skipped_result(plan, cell, done[cell], json_path) for cell in cells if done[cell] is not None}
    # The longest cells first, so the last ones to finish are short.
    todo.sort(key=lambda c: (-TASKS[c.task].max_episode_steps, -("low", "med", "high").index(c.level)))
    print(f"Recording {len(todo)} cell(s) into {plan.root}, {args.jobs} at a time, {workers} worker(s) each "
          f"({plan.successes} successful + {plan.failures} failed episodes per cell).", flush=True)
    # The cell processes (spawned: they read it before importing torch) already fill the cores.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=get_context("spawn")) as pool:
        started = {}
        pending = {}
        queue = list(todo)
        while queue or pending:
            while queue and len(pending) < args.jobs:
                cell = queue.pop(0)
                pending[pool.submit(record_cell, plan, cell, workers, command)] = cell
                started[cell] = time.perf_counter()
                print(f"{cell.key}: started", flush=True)
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in finished:
                cell = pending.pop(future)
                try:
                    summary, wall = future.result()
                except Exception as err:  # noqa: BLE001  (reported in the table, the other cells go on)
                    wall = time.perf_counter() - started[cell]
                    rows[cell] = {"task": cell.task, "level": cell.level, "status": "error",
                                  "error": f"{type(err).__name__}: {err}", "wall_s": wall}
                    print(f"{cell.key}: FAILED after {wall:.0f} s: {err}", flush=True)
                    continue
                rows[cell] = cell_result(plan, cell, summary, wall, "recorded")
                r = rows[cell]
                print(f"{cell.key}: done in {wall:.0f} s: {r['episodes_written']} episodes "
                      f"({r['successful_episodes']} ok / {r['failed_episodes']} failed), {r['frames_written']} frames, "
                      f"from {r['attempts']} attempts; plain expert {r['plain_successes']}/{r['plain_attempts']}",
                      flush=True)
    results = {
        "command": command,
        "date": date,
        "total_wall_s": time.perf_counter() - start,
        "jobs": args.jobs,
        "workers_per_cell": workers,
        "successes": plan.successes,
        "failures": plan.failures,
        "seed": plan.seed,
        "max_episode_steps": plan.max_episode_steps,
        "root": str(args.root),
        "note": args.note,
        "machine_at_start": machine_at_start,
        "load_average_at_end": os.getloadavg(),
        "cells": {cell.key: rows[cell] for cell in cells},
    }
    args.results_dir.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(results, indent=2))
    md_path.write_text(results_markdown(results))
    print(f"Wrote {md_path} and {json_path} (total {results['total_wall_s']:.0f} s).")
    failed = [cell.key for cell in cells if rows[cell]["status"] == "error"]
    if failed:
        parser.exit(1, f"error: {len(failed)} cell(s) failed: {', '.join(failed)} (see {md_path})\n")
    return results


if __name__ == "__main__":
    main()
