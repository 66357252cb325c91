"""Render one scripted-expert rollout: the front and wrist cameras side by side.

    python -m sim_envs.render --task one_leg --randomness med --out one_leg.mp4
    python -m sim_envs.render --task one_leg --randomness med --out one_leg.png   # key-frame grid

``.mp4`` writes the whole episode at the env's 10 fps (LeRobot's ``write_video``, PyAV/libx264);
``.png`` writes a grid of key frames: the first frame, the frame at which each phase completes, the
last frame, padded with evenly spaced frames up to ``--keyframes``. ``--seed`` is the env seed, the
same numbering as ``python -m sim_envs.evaluate_expert``.
"""

import argparse
from pathlib import Path

import numpy as np

from sim_envs.record import EnvSettings, Rollout, rollout_expert

OUTPUT_FORMATS = (".mp4", ".png")


def side_by_side(rollout: Rollout) -> np.ndarray:
    """(T + 1, S, 2S, 3) uint8, every observation including the final one: front left, wrist right."""
    cameras = []
    for key in ("observation.images.front", "observation.images.wrist"):
        cameras.append(np.concatenate([rollout.frames[key], rollout.final_observation[key][None]]))
    return np.concatenate(cameras, axis=2)


def keyframe_indices(phases: list[int], num_keyframes: int) -> list[int]:
    """First frame, each phase completion, last frame; evenly spaced fill-ins up to ``num_keyframes``."""
    length = len(phases)
    completions = [t for t in range(1, length) if phases[t] > phases[t - 1]]
    chosen = sorted({0, *completions, length - 1})
    for t in np.linspace(0, length - 1, num_keyframes).round().astype(int):
        if len(chosen) >= num_keyframes:
            break
        if int(t) not in chosen:
            chosen = sorted({*chosen, int(t)})
    return chosen


def keyframe_grid(video: np.ndarray, phases: list[int], indices: list[int], num_phases: int,
                  columns: int = 2) -> np.ndarray:
    from PIL import Image, ImageDraw

    tiles = []
    for t in indices:
        tile = Image.fromarray(video[t])
        ImageDraw.Draw(tile).text((4, 4), f"step {t}  phases {phases[t]}/{num_phases}", fill=(255, 255, 0))
        tiles.append(np.asarray(tile))
    blank = np.zeros_like(tiles[0])
    tiles += [blank] * (-len(tiles) % columns)
    rows = [np.concatenate(tiles[i : i + columns], axis=1) for i in range(0, len(tiles), columns)]
    return np.concatenate(rows, axis=0)


def check_output(out: Path, num_keyframes: int) -> None:
    if out.suffix not in OUTPUT_FORMATS:
        raise ValueError(f"--out must end in one of {', '.join(OUTPUT_FORMATS)}, got {out.name!r}")
    if num_keyframes < 2:
        raise ValueError(f"--keyframes must be >= 2, got {num_keyframes}")


def render(settings: EnvSettings, out: Path, seed: int = 0, failure_mode: str | None = None,
           num_keyframes: int = 8) -> dict:
    """Roll out the expert with cameras on and write ``out`` (.mp4 or .png). Returns the episode outcome."""
    from lerobot.utils.io_utils import write_video
    from PIL import Image

    check_output(out, num_keyframes)
    env = settings.make()
    try:
        rollout = rollout_expert(env, seed, failure_mode, seed, record=True)
        fps = env.metadata["render_fps"]
    finally:
        env.close()
    video = side_by_side(rollout)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix == ".mp4":
        write_video(out, list(video), fps=fps)
    else:
        indices = keyframe_indices(rollout.phases, num_keyframes)
        grid = keyframe_grid(video, rollout.phases, indices, rollout.num_phases)
        Image.fromarray(grid).save(out)
    return {"success": rollout.success, "phases_completed": rollout.phases_completed,
            "num_phases": rollout.num_phases, "steps": rollout.length}


def build_parser() -> argparse.ArgumentParser:
    from sim_envs.env import VALID_RANDOMNESS, VALID_TASKS
    from sim_envs.experts import FAILURE_MODES

    p = argparse.ArgumentParser(prog="python -m sim_envs.render", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, choices=VALID_TASKS)
    p.add_argument("--randomness", required=True, choices=VALID_RANDOMNESS)
    p.add_argument("--out", type=Path, required=True, help="output file: .mp4 (video) or .png (key frames)")
    p.add_argument("--seed", type=int, default=0, help="env seed")
    p.add_argument("--failure-mode", choices=FAILURE_MODES, default=None, help="render a failure mode")
    p.add_argument("--image-size", type=int, default=224, help="camera resolution (each camera is square)")
    p.add_argument("--max-episode-steps", type=int, default=None, help="default: the task's own limit")
    p.add_argument("--keyframes", type=int, default=8, help="number of key frames in a .png grid")
    return p


def main(argv: list[str] | None = None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.max_episode_steps is not None and args.max_episode_steps < 1:
        parser.error(f"--max-episode-steps must be >= 1, got {args.max_episode_steps}")
    try:
        check_output(args.out, args.keyframes)
    except ValueError as err:
        parser.error(str(err))
    settings = EnvSettings(args.task, args.randomness, "pixels", image_size=args.image_size,
                           max_episode_steps=args.max_episode_steps)
    outcome = render(settings, args.out, seed=args.seed, failure_mode=args.failure_mode,
                     num_keyframes=args.keyframes)
    print(f"wrote {args.out} ({outcome['steps']} steps, success={outcome['success']}, "
          f"phases {outcome['phases_completed']}/{outcome['num_phases']})")
    return outcome


if __name__ == "__main__":
    main()
