"""Shared bits of the sim_envs benchmarks: which machine a number comes from, and the results file."""

import argparse
import datetime
import shlex
import sys
from pathlib import Path

from sim_envs.provenance import machine_info  # noqa: F401  (the benchmarks import it from here)

TCP = slice(0, 3)  # observation.state[:3]: the TCP position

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
        f"- code: {info['code']}; python {info['python']}, torch {info['torch']}, lerobot {info['lerobot']}, "
        f"mujoco {info['mujoco']}, MUJOCO_GL={info['MUJOCO_GL']}\n\n"
    )


def append_result(path: Path, text: str) -> None:
    """Print a result section and append it to its results file (earlier sections are kept)."""
    print(text)
    with path.open("a") as f:
        f.write(text)


def add_projection_switch(parser: argparse.ArgumentParser) -> None:
    """--without-projection: sample a checkpoint's high level without manifold projection (the paper's ablation)."""
    parser.add_argument("--without-projection", action="store_true",
                        help="sample the high level without manifold projection (the paper's ablation; same checkpoint)")


def apply_projection_switch(policy, args: argparse.Namespace) -> str:
    """Switch the policy's manifold projection off when asked; returns the results files' wording of the choice."""
    if args.without_projection:
        policy.projector = None
        return "manifold projection off (--without-projection)"
    return "manifold projection as configured"


def decoded_tcp(policy, latents, std, mean):
    """TCP positions (m) decoded from latents (..., D), given observation.state's normalisation std and mean."""
    return policy.world_model.decode(latents)["observation.state"][..., TCP] * std[TCP] + mean[TCP]
