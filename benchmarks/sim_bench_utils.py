"""Shared bits of the sim_envs benchmarks: which machine a number comes from, and the results file."""

import datetime
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def code_version() -> str:
    """Commit of the checkout the benchmark ran from (``+dirty`` when sim_envs/ had local changes)."""
    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                                text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "sim_envs"], cwd=root, capture_output=True,
                               text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return commit + ("+dirty" if dirty else "")


def machine_info() -> dict:
    import mujoco

    return {
        "code": code_version(),
        "uname": " ".join(platform.uname()),
        "cpu": cpu_model(),
        "nproc": os.cpu_count(),
        "load_average": os.getloadavg(),
        "python": platform.python_version(),
        "mujoco": mujoco.__version__,
        "MUJOCO_GL": os.environ.get("MUJOCO_GL"),
    }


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
