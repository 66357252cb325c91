"""The README's first command: record -> lerobot-train -> lerobot-eval on a Franka assembly task, on CPU.

Every phase runs LeRobot's (or our recorder's) real command line in a subprocess, with its progress
shown as it goes, so the demo exercises exactly what a user would type. A recorded dataset is reused
when it is already complete (never overwritten); each training run gets a fresh, timestamped folder.

    python -m lerobot_hdflow.demo                 # defaults: about 13 minutes on 2 CPU cores
    python -m lerobot_hdflow.demo --steps 10000   # a bigger budget trains longer
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from dataclasses import asdict
from datetime import datetime
from pathlib import Path

from sim_envs.record import RECORDING_INFO, EnvSettings, observation_version_mismatch, recording_mismatch

# Small networks for a CPU run, and what a budget of a few thousand steps needs (each measured in benchmarks/results/):
# - a larger step size than the paper's 1e-4 (tuned for 50k+ steps);
# - no RSSM (the latent is the trained encoders' embedding of the current state observation; the paper's "w/o RSSM"
#   ablation plans on raw DINOv2 embeddings instead): at this budget the RSSM's filtered belief drifts 3-5 cm by
#   step 50 (closed_loop_probe.md) and the IDM cannot follow even the expert's own latents through it, while on the
#   encoder's latent it completes the push and the grasp (idm_tracking.md);
# - an inverse dynamics model that shapes the latents (lambda_idm 1.0) and learns from successful episodes only (the
#   noise bursts of failed ones make it command small random rotations that tilt the gripper; idm_tracking.md), refit
#   in stage 2 on targets towards latents up to 20 steps ahead (idm_lookahead; the planned next latent is never
#   exactly a recorded one, closed_loop_probe.md);
# - subgoals 20 steps apart (the paper's 35 x 20 subgoals outlast these 290-450-step demonstrations, planner_fit.md)
#   and the low level re-planned from the current latent at every step with 4 Euler steps (the hand stays upright);
# - the IDM reading one step towards the planned latent 10 steps ahead (idm_target_offset; the first planned latent
#   alone is mostly sampling noise next to one step's motion): on the same 50 seeds the demo's checkpoint solves 2
#   with it and none reading the next latent (a difference within chance; inference_sweep.md, demo_time.md);
# - the high level re-planned every 10 steps and each per-step segment walked in the steps left until its subgoal's
#   time (segment_clock; a segment sampled j steps after its subgoal was chosen still spans H steps, so without it the
#   hand chases the subgoal at a fraction of the demonstrations' pace): the same checkpoint solves 9 of 50 against 2
#   of 50 without both on the seeds that chose them, 5 of 50 against 3 on 50 fresh seeds (inference_sweep.md).
# - actions from the EMA of that refit IDM (idm_ema), as plans come from the planners' EMA: with training otherwise
#   bit for bit the same, its last-step live weights decided much of which training seeds succeeded
#   (one_leg_low_recording_check.md, session 36).
# Everything else (the high level's sampler, guidance, projection) stays at the paper's values.
CPU_POLICY_FLAGS = {
    "optimizer_lr": 1e-3,
    "use_rssm": False,
    "embed_dim": 64,
    "wm_hidden_dim": 128,
    "lambda_idm": 1.0,
    "idm_episodes": "successful",
    "idm_hidden_dim": 256,
    "idm_lookahead": 20,
    "idm_target_offset": 10,
    "idm_ema": True,
    "subgoal_interval": 20,
    "replan_interval": 10,
    "segment_replan_interval": 1,
    "segment_clock": "subgoal",
    "ode_solver": "euler",
    "ode_steps": 4,
    "planner_num_layers": 2,
    "planner_num_heads": 4,
    "planner_hidden_dim": 128,
    "ebm_num_layers": 2,
    "ebm_num_heads": 4,
    "ebm_hidden_dim": 128,
    "contrastive_projection_dim": 32,
}


def _bin(name: str) -> str:
    """A console script of the running interpreter's environment (the venv the demo runs in)."""
    candidate = Path(sys.executable).with_name(name)
    return str(candidate) if candidate.exists() else name


def run_phase(title: str, cmd: list[str], timings: dict[str, float], env: dict[str, str]) -> None:
    print(f"\n=== {title} ===\n$ {shlex.join(cmd)}", flush=True)
    start = time.perf_counter()
    result = subprocess.run(cmd, env=env)
    timings[title] = time.perf_counter() - start
    if result.returncode != 0:
        raise SystemExit(f"{title} failed (exit {result.returncode}); the command is printed above.")
    print(f"--- {title}: {timings[title]:.0f} s", flush=True)


def record_command(task: str, randomness: str, successes: int, failures: int, perturbation: float, root: Path,
                   repo_id: str, seed: int, workers: int, max_episode_steps: int | None = None) -> list[str]:
    """Our recorder's command line for a `state` dataset with successful and failed episodes."""
    limit = ["--max-episode-steps", str(max_episode_steps)] if max_episode_steps else []
    return [sys.executable, "-m", "sim_envs.record", "--task", task, "--randomness", randomness, "--obs-type", "state",
            "--successes", str(successes), "--failures", str(failures), "--root", str(root), "--repo-id", repo_id,
            "--seed", str(seed), "--num-workers", str(workers), "--perturbation-probability", str(perturbation), *limit]


def hdflow_policy_flags(steps: int, world_model_fraction: float) -> list[str]:
    """lerobot-train's --policy flags of the demo's CPU recipe (CPU_POLICY_FLAGS) for a budget of `steps`."""
    return ["--policy.type=hdflow", f"--policy.world_model_steps={int(steps * world_model_fraction)}",
            "--policy.vision_backbone=cnn", *(f"--policy.{k}={v}" for k, v in CPU_POLICY_FLAGS.items())]


def train_command(policy_flags: list[str], repo_id: str, data_root: Path, train_dir: Path, steps: int,
                  batch_size: int, seed: int) -> list[str]:
    """lerobot-train on a local dataset, on the CPU, one checkpoint at the end, nothing pushed to the Hub."""
    return [_bin("lerobot-train"), *policy_flags, f"--dataset.repo_id={repo_id}", f"--dataset.root={data_root}",
            f"--output_dir={train_dir}", f"--steps={steps}", f"--batch_size={batch_size}", "--policy.device=cpu",
            "--policy.push_to_hub=false", f"--save_freq={steps}", "--log_freq=100", "--num_workers=0", f"--seed={seed}"]


def eval_command(checkpoint: Path, task: str, randomness: str, episodes: int, batch_size: int, out: Path, seed: int,
                 episode_length: int | None = None, policy_overrides: list[str] = ()) -> list[str]:
    """lerobot-eval of a checkpoint on our franka_assembly env (`state` observations), on the CPU."""
    limit = [f"--env.episode_length={episode_length}"] if episode_length else []
    return [_bin("lerobot-eval"), f"--policy.path={checkpoint}", "--env.type=franka_assembly", f"--env.task={task}",
            f"--env.randomness={randomness}", "--env.obs_type=state", f"--eval.n_episodes={episodes}",
            f"--eval.batch_size={batch_size}", f"--output_dir={out}", "--policy.device=cpu", f"--seed={seed}",
            *limit, *policy_overrides]


def dataset_is_complete(root: Path, task: str, randomness: str, seed: int, max_episode_steps: int | None,
                        fix: str = "pass the --seed and --max-episode-steps it was recorded with, or another --out",
                        ) -> bool:
    """A LeRobotDataset the recorder finished (its metadata is written last, atomically), recorded with the
    observations the env reports now. Its folder's name says the task, level, quotas and perturbation; a finished
    one recorded with another seed or episode limit, or an older convention, is an error (`fix`: the caller's flags
    that avoid it), never overwritten."""
    if not ((root / "meta" / "info.json").is_file() and (root / "meta" / "episodes").is_dir()):
        return False
    info = root / RECORDING_INFO
    summary = json.loads(info.read_text()) if info.is_file() else {}
    settings = asdict(EnvSettings(task, randomness, "state", max_episode_steps=max_episode_steps))
    mismatch = observation_version_mismatch(summary) or recording_mismatch(
        summary, {"seed": seed, "settings": settings})
    if mismatch:
        raise SystemExit(f"The dataset {root} cannot be reused: {mismatch}. Move it away or delete it "
                         f"(it is then recorded again), or {fix}.")
    return True


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="one_leg")
    p.add_argument("--randomness", default="low", choices=("low", "med", "high"))
    p.add_argument("--successes", type=int, default=200, help="successful demonstrations to record")
    p.add_argument("--failures", type=int, default=50, help="failed demonstrations to record")
    p.add_argument("--perturbation", type=float, default=0.3,
                   help="chance per step of a coarse motion that the recorded demonstrator's hand is pushed off its "
                        "path and corrects itself (sim_envs.record --perturbation-probability; 0: the plain script)")
    p.add_argument("--steps", type=int, default=5000, help="lerobot-train steps (both stages)")
    p.add_argument("--world-model-fraction", type=float, default=0.6, help="share of --steps for stage 1")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--workers", type=int, default=2, help="processes for recording and evaluation")
    p.add_argument("--max-episode-steps", type=int, default=None, help="recorded episode limit (default: task's)")
    p.add_argument("--eval-episode-length", type=int, default=None, help="eval episode limit (default: task's)")
    p.add_argument("--policy-flag", action="append", default=[], metavar="NAME=VALUE",
                   help="extra --policy.NAME=VALUE for lerobot-train, repeatable (e.g. ode_solver=euler)")
    p.add_argument("--out", type=Path, default=Path("outputs/demo"))
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    timings: dict[str, float] = {}
    repo_id = f"local/{args.task}_{args.randomness}_demo"
    data_root = args.out / "data" / f"{args.task}_{args.randomness}_s{args.successes}_f{args.failures}_p{args.perturbation:g}"
    run_dir = args.out / "runs" / datetime.now().strftime("%Y%m%d-%H%M%S")

    if dataset_is_complete(data_root, args.task, args.randomness, args.seed, args.max_episode_steps):
        print(f"Reusing the dataset recorded earlier at {data_root}")
    else:
        run_phase("record", record_command(args.task, args.randomness, args.successes, args.failures, args.perturbation,
                                           data_root, repo_id, args.seed, args.workers, args.max_episode_steps),
                  timings, env)

    train_dir = run_dir / "train"
    policy_flags = hdflow_policy_flags(args.steps, args.world_model_fraction)
    policy_flags += [f"--policy.{flag}" for flag in args.policy_flag]
    run_phase("train", train_command(policy_flags, repo_id, data_root, train_dir, args.steps, args.batch_size, args.seed),
              timings, env)

    checkpoint = train_dir / "checkpoints" / "last" / "pretrained_model"
    eval_dir = run_dir / "eval"
    run_phase("eval", eval_command(checkpoint, args.task, args.randomness, args.eval_episodes,
                                   min(args.workers, args.eval_episodes), eval_dir, args.seed + 10_000,
                                   args.eval_episode_length),
              timings, env)

    info = json.loads((eval_dir / "eval_info.json").read_text())
    success = info["overall"]["pc_success"]
    # The env rewards each completed phase with 1, so an episode's summed reward is its phases completed.
    phases = info["overall"]["avg_sum_reward"]
    videos = sorted(str(p) for p in (eval_dir / "videos").rglob("*.mp4"))
    summary = {"task": args.task, "randomness": args.randomness, "success_rate_pc": success,
               "mean_phases_completed": phases,
               "eval_episodes": args.eval_episodes, "seconds": timings, "checkpoint": str(checkpoint),
               "eval_info": str(eval_dir / "eval_info.json"), "videos": videos}
    (run_dir / "demo_summary.json").write_text(json.dumps(summary, indent=2))
    print(f"\nHDFlow on {args.task} ({args.randomness}): {success:.1f}% success over {args.eval_episodes} episodes, "
          f"{phases:.2f} phases completed per episode on average")
    print(f"checkpoint:  {checkpoint}\neval_info:   {eval_dir / 'eval_info.json'}")
    print(f"videos:      {eval_dir / 'videos'} ({len(videos)} files)\nsummary:     {run_dir / 'demo_summary.json'}")
    print("time per phase: " + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items()))
    return summary


if __name__ == "__main__":
    main()
