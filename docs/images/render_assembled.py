"""Render the README's picture of a task's assembled result: the scripted expert's episode, last frame.

    MUJOCO_GL=egl python docs/images/render_assembled.py --task round_table --out docs/images/round_table_assembled.png

The expert runs with state observations until the env reports success, retreats for 20 more steps,
and a free camera looking at the parts (from the front left, above the table) takes the picture.
"""

import argparse
from pathlib import Path

import mujoco
from PIL import Image

from sim_envs.env import VALID_RANDOMNESS, VALID_TASKS, FrankaAssemblyEnv
from sim_envs.experts import make_expert


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, choices=VALID_TASKS)
    p.add_argument("--randomness", default="low", choices=VALID_RANDOMNESS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=int, default=320, help="picture width and height in pixels")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()

    env = FrankaAssemblyEnv(task=args.task, randomness=args.randomness, render_mode=None)
    expert = make_expert(env, seed=args.seed)
    obs, info = env.reset(seed=args.seed)
    expert.reset()
    for _ in range(env._max_episode_steps):
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        if terminated or truncated:
            break
    if not info["is_success"]:
        raise SystemExit(f"the expert did not succeed on seed {args.seed} ({info}); pick another --seed")
    for _ in range(20):
        obs, *_ = env.step(expert.act(obs))

    camera = mujoco.MjvCamera()
    camera.lookat[:] = env.assembly.part_poses()[:, :3].mean(axis=0)
    camera.distance, camera.azimuth, camera.elevation = 0.55, 200.0, -25.0
    renderer = mujoco.Renderer(env.model, args.size, args.size)
    renderer.update_scene(env.data, camera=camera)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(renderer.render()).save(args.out, optimize=True)
    renderer.close()
    print(f"wrote {args.out} ({args.out.stat().st_size // 1024} KB)")


if __name__ == "__main__":
    main()
