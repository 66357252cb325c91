"""What a trained HDFlow checkpoint does in closed loop, a few seeds at a time and cheaper than lerobot-eval.

Runs the policy's own MPC loop (`select_action`, as lerobot-eval does) on env seeds 10000.. and reports
per episode: phases completed, success, how far the hand has tilted from upright (the swing of its
orientation away from the vertical axis) and turned about it (yaw) at a few times, how far the first
part has moved from where it started, and the filter error: how far the TCP position decoded from the
policy's filtered latent is from the observed one (what the planners and the IDM take as the robot's state).
A hand that tilts or spins leaves the demonstrations' states, where plans and IDM readings are no longer
trained (benchmarks/results/planner_fit.md): these columns show when.
Appends one section to benchmarks/results/closed_loop_probe.md.

Usage: python benchmarks/closed_loop_probe.py --checkpoint <run>/checkpoints/last/pretrained_model
           [--seeds 3] [--task one_leg] [--randomness low] [--max-steps N] [--label text]
           [--inference NAME=VALUE ...]   (an inference setting of HDFlowConfig, e.g. segment_replan_interval=1 or ode_solver='"euler"')
           [--without-projection]         (the high level samples without manifold projection, the paper's ablation)
           [--hold-orientation-steps N]   (diagnostic: for the first N steps the actions' rotation is replaced by the
                                           identity, so the hand cannot turn; it is not what the policy does,
                                           and an action-conditioned filter still sees the policy's own action)
"""

import argparse
import json
import math

import numpy as np
import torch
from sim_bench_utils import (RESULTS_DIR, TCP, add_projection_switch, append_result, apply_projection_switch,
                             command_line, decoded_tcp, header, machine_info, now)

from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import make_pre_post_processors
from lerobot_hdflow.modeling_hdflow import HDFlowPolicy
from sim_envs.env import FrankaAssemblyEnv
from sim_envs.tasks.base import without_twist

MD_PATH = RESULTS_DIR / "closed_loop_probe.md"
REPORT_TIMES = (25, 50, 100, 200, 400)
IDENTITY_ROTATION = (1.0, 0.0, 0.0, 0.0)  # the action's delta quaternion (w, x, y, z) that keeps the orientation
# HDFlowConfig fields that only shape inference (Algorithm 2's MPC loop and the samplers' solvers and guidance),
# not the weights: overriding them needs no retraining.
INFERENCE_SETTINGS = ("replan_interval", "subgoal_reached_distance", "plan_drift_distance", "segment_replan_interval",
                      "segment_clock", "idm_current_latent", "idm_target_offset", "ebm_guidance_scale", "cfg_scale",
                      "ode_solver", "ode_steps", "held_start_noise")


def tilt_and_yaw_deg(quat: np.ndarray) -> tuple[float, float]:
    """Swing (tilt away from the vertical) and twist (yaw) of a unit quaternion w, x, y, z, in degrees."""
    w, _, _, z = quat
    tilt = 2 * math.acos(min(1.0, float(without_twist(quat)[0])))  # the swing's w is |(w, z)|
    yaw = 2 * math.atan2(z, w) if w * w + z * z > 1e-12 else 0.0
    yaw = (yaw + math.pi) % (2 * math.pi) - math.pi
    return math.degrees(tilt), math.degrees(yaw)


def state_statistics(pre, key: str = "observation.state") -> tuple[torch.Tensor, torch.Tensor]:
    """(mean, std) the preprocessor normalises `key` with (floored as the policy floors them)."""
    stats = next(step.stats for step in pre.steps if getattr(step, "stats", None))[key]
    return torch.as_tensor(stats["mean"]).float(), torch.as_tensor(stats["std"]).float()


def add_inference_overrides(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--inference", action="append", default=[], metavar="NAME=VALUE",
                        help="override one of the checkpoint's inference settings (VALUE in JSON, e.g. null or 1)")


def load_policy(checkpoint: str, inference: list[str]):
    """(policy in eval mode, preprocessor, postprocessor) of a checkpoint, with inference settings overridden."""
    config = PreTrainedConfig.from_pretrained(checkpoint)
    for setting in inference:
        name, _, value = setting.partition("=")
        if name not in INFERENCE_SETTINGS:
            raise SystemExit(f"--inference {setting!r}: not an inference setting; valid: {sorted(INFERENCE_SETTINGS)}")
        setattr(config, name, json.loads(value))
    # The config's own checks (e.g. segment_replan_interval < replan_interval) on the overridden values.
    config.__post_init__()
    policy = HDFlowPolicy.from_pretrained(checkpoint, config=config).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=checkpoint)
    return policy, pre, post


def observation_batch(pre, obs: dict, task: str) -> dict:
    """The env's observation as the policy's preprocessed batch of one."""
    return pre({"observation.state": torch.as_tensor(obs["agent_pos"], dtype=torch.float32)[None],
                "observation.environment_state": torch.as_tensor(obs["environment_state"], dtype=torch.float32)[None],
                "task": [task]})


@torch.no_grad()
def run_episode(policy, pre, post, env, seed: int, max_steps: int, hold_orientation_steps: int = 0) -> dict:
    obs, _ = env.reset(seed=seed)
    policy.reset()
    torch.manual_seed(seed)
    part_start = obs["environment_state"][:3].copy()
    rows, info, tilts, filter_errors = {}, {}, [], {}
    mean, std = state_statistics(pre)
    for step in range(1, max_steps + 1):
        action = post(policy.select_action(observation_batch(pre, obs, env.task_description)))[0].numpy()
        if step in REPORT_TIMES:
            believed = decoded_tcp(policy, policy._latent, std, mean)[0].numpy()
            filter_errors[step] = round(100 * float(np.linalg.norm(believed - obs["agent_pos"][TCP])), 1)
        if step <= hold_orientation_steps:
            action[3:7] = IDENTITY_ROTATION
        obs, _, terminated, truncated, info = env.step(action)
        tilt, yaw = tilt_and_yaw_deg(obs["agent_pos"][3:7])
        tilts.append(tilt)
        if step in REPORT_TIMES:
            rows[step] = (round(tilt), round(yaw))
        if terminated or truncated:
            break
    moved = 100 * float(np.linalg.norm(obs["environment_state"][:3] - part_start))
    return {"seed": seed, "steps": step, "phases": int(info.get("phases_completed", 0)),
            "success": bool(info.get("is_success", False)), "max_tilt_deg": round(max(tilts)),
            "tilt_yaw_deg": rows, "part_moved_cm": round(moved, 1), "filter_error_cm": filter_errors}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--task", default="one_leg")
    p.add_argument("--randomness", default="low")
    p.add_argument("--seeds", type=int, default=3, help="env seeds 10000.. (not the dataset's)")
    p.add_argument("--max-steps", type=int, default=None, help="default: the task's episode limit")
    p.add_argument("--label", default="")
    p.add_argument("--hold-orientation-steps", type=int, default=0,
                   help="diagnostic: the first N actions keep the hand's orientation (their rotation is the identity)")
    add_inference_overrides(p)
    add_projection_switch(p)
    args = p.parse_args()
    torch.set_num_threads(1)
    policy, pre, post = load_policy(args.checkpoint, args.inference)
    projection = apply_projection_switch(policy, args)
    env = FrankaAssemblyEnv(task=args.task, randomness=args.randomness, obs_type="state")
    max_steps = args.max_steps or env.assembly.max_episode_steps
    episodes = [run_episode(policy, pre, post, env, 10_000 + i, max_steps, args.hold_orientation_steps)
                for i in range(args.seeds)]
    held = (f"; diagnostic: the rotation of the first {args.hold_orientation_steps} actions replaced by the identity"
            if args.hold_orientation_steps else "")
    lines = [header(f"Closed-loop probe: {args.label or args.checkpoint}", machine_info(), command_line(), now()),
             f"- checkpoint: `{args.checkpoint}`; {args.task} / {args.randomness}, up to {max_steps} steps; "
             f"inference overrides: {', '.join(args.inference) or 'none'}; {projection}{held}\n\n",
             ("| seed | phases | success | max tilt (deg) | tilt / yaw (deg) at step | first part moved (cm) "
              "| filter error (cm) at step |\n| --- | --- | --- | --- | --- | --- | --- |\n")]
    for e in episodes:
        at = ", ".join(f"{t}: {tilt}/{yaw}" for t, (tilt, yaw) in e["tilt_yaw_deg"].items())
        errors = ", ".join(f"{t}: {err}" for t, err in e["filter_error_cm"].items())
        lines.append(f"| {e['seed']} | {e['phases']} | {e['success']} | {e['max_tilt_deg']} | {at} | "
                     f"{e['part_moved_cm']} | {errors} |\n")
    append_result(MD_PATH, "".join(lines) + "\n")


if __name__ == "__main__":
    main()
