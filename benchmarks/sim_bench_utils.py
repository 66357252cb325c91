"""Shared bits of the sim_envs benchmarks: which machine a number comes from, and the results file."""

import datetime
import shlex
import sys
from pathlib import Path

from sim_envs.provenance import machine_info  # noqa: F401  (the benchmarks import it from here)

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def command_line() -> str:
    return " ".join(shlex.quote(a) for a in [Path(sys.executable).name, *sys.argv])


def now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def header(title: str, info: dict, command: str, date: str) -> str:
    """Markdown header naming the command, the machine and the date of a result."""
    load = ", ".join(f"{x:.1f}" for x in info["load_average"])
    return (
        f"# {title}\n\n"
        f"- command: `{command}`\n"
        f"- date: {date}\n"
        f"- machine: `{info['uname']}`; CPU {info['cpu']}, nproc {info['nproc']}; load average at start {load} "
        "(the machine is shared: a high load slows every number here)\n"
        f"- code: {info['code']}; python {info['python']}, mujoco {info['mujoco']}, MUJOCO_GL={info['MUJOCO_GL']}\n\n"
    )


def append_result(path: Path, text: str) -> None:
    """Print a result section and append it to its results file (earlier sections are kept)."""
    print(text)
    with path.open("a") as f:
        f.write(text)
