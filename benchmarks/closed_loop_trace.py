"""Step-by-step trace of one closed-loop HDFlow episode: where things are, where the policy believes and plans them.

Runs the policy's own MPC loop (`select_action`) on one env seed and, every few steps, decodes (to metres, with the
world model's decoder) the latents the loop works with: the filtered belief of the current observation, the planned
latent the inverse dynamics model just aimed at, the end of the current segment and the first subgoal (which the
segment is conditioned to end at). Next to them the observed hand (TCP) and first-part positions and the commanded
position step, and the hand's yaw and gripper width, observed and aimed (what screwing turns and regrasps with).
Where closed_loop_probe.py says that an episode fails, this says how: the hand approaching too slowly, a belief
that decodes to a demonstration-like state the robot is not in, a segment that does not end at its subgoal.
With --segment-at, the whole segment planned at those steps too, latent by latent (the hand's decoded position):
whether a plan that the hand does not follow asks for the motion at all.
Appends one section to benchmarks/results/closed_loop_trace.md.

Usage: python benchmarks/closed_loop_trace.py --checkpoint <run>/checkpoints/last/pretrained_model
           [--seed 10000] [--steps 80] [--every 4] [--task one_leg] [--randomness low] [--label text]
           [--segment-at STEP,STEP...]
           [--inference NAME=VALUE ...]   (as in closed_loop_probe.py)
"""

import argparse

import numpy as np
import torch
from closed_loop_probe import (add_inference_overrides, load_policy, observation_batch, state_statistics,
                               tilt_and_yaw_deg)
from sim_bench_utils import RESULTS_DIR, TCP, append_result, command_line, header, machine_info, now

from sim_envs.env import FrankaAssemblyEnv

MD_PATH = RESULTS_DIR / "closed_loop_trace.md"
PART = slice(0, 3)  # observation.environment_state[:3]: the first part's position
ORIENTATION, GRIPPER = slice(3, 7), 13  # observation.state: the TCP's quaternion and the gripper width


def cm(v: np.ndarray, axes: tuple[int, ...]) -> str:
    return "(" + ", ".join(f"{100 * v[a]:.1f}" for a in axes) + ")"


@torch.no_grad()
def trace(policy, pre, post, env, seed: int, steps: int, every: int, segment_at: set[int]) -> list[dict]:
    state_stats, env_stats = state_statistics(pre), state_statistics(pre, "observation.environment_state")

    def decode(latent: torch.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(TCP position, first part's position, whole robot state) in the env's units."""
        out = policy.world_model.decode(latent)
        state = (out["observation.state"][0] * state_stats[1] + state_stats[0]).numpy()
        part = out["observation.environment_state"][0, PART] * env_stats[1][PART] + env_stats[0][PART]
        return state[TCP], part.numpy(), state

    obs, _ = env.reset(seed=seed)
    policy.reset()
    torch.manual_seed(seed)
    rows = []
    for step in range(1, steps + 1):
        action = post(policy.select_action(observation_batch(pre, obs, env.task_description)))[0].numpy()
        if step % every == 0 or step == 1:
            aimed = policy._idm_inputs(policy._segment_step - 1)[1]  # the target latent the IDM just read
            row = {"step": step, "hand": obs["agent_pos"][TCP].copy(), "part": obs["environment_state"][PART].copy(),
                   "state": obs["agent_pos"].copy(),
                   "believed": decode(policy._latent), "aimed": decode(aimed),
                   "segment_end": decode(policy._segment[:, -1]), "action": action[TCP].copy()}
            if policy.high_level is not None:
                row["subgoal"] = decode(policy._subgoal)
            rows.append(row)
        if step in segment_at:
            rows.append({"step": step, "hand": obs["agent_pos"][TCP].copy(),
                         "segment": [decode(latent[None])[0] for latent in policy._segment[0]]})
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--task", default="one_leg")
    p.add_argument("--randomness", default="low")
    p.add_argument("--seed", type=int, default=10_000)
    p.add_argument("--steps", type=int, default=80)
    p.add_argument("--every", type=int, default=4, help="report every N steps (and the first)")
    p.add_argument("--label", default="")
    p.add_argument("--segment-at", default="", help="comma-separated steps whose planned segment is listed whole")
    add_inference_overrides(p)
    args = p.parse_args()
    torch.set_num_threads(1)
    policy, pre, post = load_policy(args.checkpoint, args.inference)
    env = FrankaAssemblyEnv(task=args.task, randomness=args.randomness, obs_type="state")
    segment_at = {int(step) for step in args.segment_at.split(",") if step}
    rows = trace(policy, pre, post, env, args.seed, args.steps, args.every, segment_at)
    segments, rows = [r for r in rows if "segment" in r], [r for r in rows if "segment" not in r]
    if len(segments) < len(segment_at):
        print(f"--segment-at: steps {sorted(segment_at - {r['step'] for r in segments})} were not reached (the "
              "trace stops at --steps or where the episode ends)")
    has_subgoal = "subgoal" in rows[0]
    config = policy.config
    read = ("as z_{t+1}" if config.idm_target == "step" else
            f"with its offset, the latent {config.idm_target_offset} steps ahead (multi-step IDM)")
    lines = [header(f"Closed-loop trace: {args.label or args.checkpoint}", machine_info(), command_line(), now()),
             f"- checkpoint: `{args.checkpoint}`; {args.task} / {args.randomness}, seed {args.seed}; inference "
             f"overrides: {', '.join(args.inference) or 'none'}\n",
             "- hand: the TCP's (x, z) in cm; first part: its (x, y) in cm; believed / aimed / segment end / subgoal: "
             f"decoded from the filtered latent, from the planned latent the IDM just read {read}, from the "
             "current segment's last latent and from the first subgoal; action: the commanded (x, z) step in the "
             "env's units (1 = 2 cm); hand yaw (deg) and gripper width (cm): observed / aimed\n\n",
             "| step | hand observed | believed | aimed | segment end |" + (" subgoal |" if has_subgoal else "")
             + " action | first part observed | believed |" + (" subgoal |" if has_subgoal else "")
             + " hand yaw | gripper |\n",
             "| --- " * (10 + 2 * has_subgoal) + "|\n"]
    for r in rows:
        hand = [cm(r["hand"], (0, 2)), cm(r["believed"][0], (0, 2)), cm(r["aimed"][0], (0, 2)),
                cm(r["segment_end"][0], (0, 2))] + ([cm(r["subgoal"][0], (0, 2))] if has_subgoal else [])
        part = [cm(r["part"], (0, 1)), cm(r["believed"][1], (0, 1))] + ([cm(r["subgoal"][1], (0, 1))] if has_subgoal else [])
        action = f"({r['action'][0]:.2f}, {r['action'][2]:.2f})"
        aimed = r["aimed"][2]
        yaw = [tilt_and_yaw_deg(q / np.linalg.norm(q))[1] for q in (r["state"][ORIENTATION], aimed[ORIENTATION])]
        grip = f"{100 * r['state'][GRIPPER]:.1f} / {100 * aimed[GRIPPER]:.1f}"
        lines.append(f"| {r['step']} | " + " | ".join(hand + [action] + part + [f"{yaw[0]:.0f} / {yaw[1]:.0f}", grip])
                     + " |\n")
    if segments:
        lines.append("\nThe segment the loop holds after a step's action, its latents in order, decoded: the hand's "
                     "(x, y, z) in cm (planned at that step where the low level re-plans every step, as the CPU "
                     "recipe does: the first is then the hand's next planned position).\n\n"
                     "| step | hand observed | planned segment |\n| --- | --- | --- |\n")
        lines += [f"| {r['step']} | {cm(r['hand'], (0, 1, 2))} | " + " ".join(cm(h, (0, 1, 2)) for h in r["segment"])
                  + " |\n" for r in segments]
    append_result(MD_PATH, "".join(lines) + "\n")


if __name__ == "__main__":
    main()
