"""How well a trained HDFlow world model + inverse dynamics model can execute a plan, with planners left out.

Two measures on a checkpoint (stage 1 is enough):

1. Fit on the training data: R^2 of IDM(z_t, z_{t+1}) per action dimension over the filtered latents of
   the dataset's successful episodes, and the decoder's reconstruction error per observation feature.
2. Oracle-plan tracking in the simulator, a_t = IDM(z_t, z*_{t+1}) with z_t the policy's own filtered latent,
   which is what the MPC loop does along a perfect plan. Four oracles (--plan): "expert": the scripted expert is
   run once on the seed and its filtered latents z*_t are kept, then the seed is replayed following them in time
   (with --expert-offset k the IDM reads one step towards the expert's latent k steps ahead, as the recipe's
   idm_target_offset reads a plan); "nearest": at every step z*_{t+1} is the next latent of the demonstration
   frame (successful episodes of the dataset) nearest to z_t, a perfect planner re-planned at every step from
   wherever the robot is. A third, "expert-subgoals" (needs trained planners), keeps the checkpoint's low level:
   the subgoal is the expert's latent at the next multiple of H (as the MPC loop re-chooses it every H steps),
   the segment is re-planned from z_t at every step and the IDM reads its first latent: a perfect high level, to
   separate the low level + IDM from the high level. "expert-subgoals-mpc" does the same through the policy's own
   MPC loop (`select_action`, with its replanning, segment clock and IDM target as the checkpoint, or
   --inference, sets them): only the high level's sample is replaced, by the expert's latents H, 2H, ... steps
   after the step it plans at. With --low-level line the low level's segment is replaced too, by the straight
   line in latent space from the current latent to the subgoal, to tell whether the learned segments help or
   hurt.
   Reported: phases completed, and (expert oracles) how far the end effector and the first part are from
   the expert's at a few times.

A policy cannot execute better than its IDM tracks a perfect plan, so this separates world-model/IDM
problems from planner problems. Results go to benchmarks/results/idm_tracking.md (appended per run).

Usage: python benchmarks/idm_tracking.py --checkpoint <run>/checkpoints/last/pretrained_model
           --dataset-root <dataset> [--plan expert|nearest|expert-subgoals|expert-subgoals-mpc]
           [--low-level learned|line] [--inference NAME=VALUE] [--expert-offset K] [--seeds 3] [--max-steps 400]
           [--refit-idm first|mean [--refit-target step|ahead] [--refit-steps N]]
           [--train-low-level N [--low-level-batch-size B] [--low-level-from-scratch]] [--label text]
"""

import argparse
import json

import numpy as np
import torch
from closed_loop_probe import add_inference_overrides, load_policy, observation_batch
from sim_bench_utils import RESULTS_DIR, append_result, command_line, header, machine_info, now

from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot_hdflow.configuration_hdflow import VALID_IDM_LOOKAHEAD_LABELS, VALID_IDM_TARGETS
from lerobot_hdflow.inverse_dynamics import InverseDynamics
from lerobot_hdflow.latent_dataset import (
    EpisodeFrames,
    LatentDataset,
    build_latent_dataset,
    episode_success_table,
    training_keys,
)
from lerobot_hdflow.modeling_hdflow import make_low_level_planner
from lerobot_hdflow.weight_average import WeightAverage
from sim_envs.env import POSITION_SCALE, FrankaAssemblyEnv
from sim_envs.experts import make_expert

MD_PATH = RESULTS_DIR / "idm_tracking.md"
REPORT_TIMES = (10, 20, 40, 80, 160, 320, 640)
COMMANDED_TCP = 14  # agent_pos[14:17]: the controller's TCP target, which the position actions move


@torch.no_grad()
def fit_on_dataset(policy, meta: LeRobotDatasetMetadata, frames: EpisodeFrames) -> dict:
    cfg, wm = policy.config, policy.world_model
    successful = episode_success_table(meta, cfg.success_key)
    obs_keys = list(cfg.world_model_input_features)
    preds, actions, errors, demo_latents = [], [], {k: [] for k in obs_keys}, []
    for ep in range(meta.total_episodes):
        start, end = int(meta.episodes[ep]["dataset_from_index"]), int(meta.episodes[ep]["dataset_to_index"])
        if not successful[ep]:
            continue
        episode = frames.episode(start, end)
        latents = wm.latent(wm.observe({k: episode[k][None] for k in obs_keys}, episode["action"][None]))[0]
        demo_latents.append(latents)
        preds.append(wm.inverse_dynamics(latents[:-1], latents[1:]))
        actions.append(episode["action"][:-1])
        decoded = wm.decode(latents)
        for k in obs_keys:
            errors[k].append((decoded[k] - episode[k]).pow(2).mean(0))
    pred, target = torch.cat(preds), torch.cat(actions)
    r2 = 1 - (pred - target).pow(2).mean(0) / target.var(0).clamp(min=1e-12)
    return {"idm_r2": [round(float(x), 3) for x in r2],
            "recon_mse": {k: round(float(torch.stack(v).mean()), 4) for k, v in errors.items()}}, demo_latents


def refit_idm(policy, data: LatentDataset, label: str, steps: int, target: str = "step", lr: float = 1e-3,
              seed: int = 0) -> list[float]:
    """Refit the checkpoint's IDM head alone, as stage 2 does with idm_lookahead > 1 (same pairs, batch and episodes,
    labels `label`), for `steps` Adam steps; returns the loss every 100 steps. `data`: the latent dataset stage 2
    builds from the recording. `target` "step" starts from the saved weights; "ahead" swaps in a fresh multi-step
    head, IDM(z_t, z_{t+k}, k) as --policy.idm_target=ahead builds it, and makes the policy read its plans that way."""
    cfg, wm, ahead = policy.config, policy.world_model, target == "ahead"
    if ahead:
        torch.manual_seed(seed)
        old = wm.inverse_dynamics
        wm.inverse_dynamics = InverseDynamics(old.latent_dim, old.action_dim, cfg.idm_hidden_dim, cfg.idm_num_layers,
                                              max_offset=cfg.idm_lookahead)
        cfg.idm_target = "ahead"
    idm = wm.inverse_dynamics
    optimizer, generator, losses = torch.optim.Adam(idm.parameters(), lr=lr), torch.Generator().manual_seed(seed), []
    idm.train()
    for step in range(steps):
        pairs = data.sample_lookahead_pairs(cfg.idm_lookahead_batch_size, cfg.idm_lookahead,
                                            cfg.idm_episodes == "successful", generator=generator, label=label)
        loss = idm.squared_error(pairs["z_t"], pairs["z_ahead" if ahead else "z_target"], pairs["action"],
                                 pairs["offset"] if ahead else None).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 100 == 0:
            losses.append(round(loss.item(), 4))
    idm.eval()
    return losses


def train_low_level_more(policy, data: LatentDataset, steps: int, batch_size: int, lr: float = 1e-3,
                         seed: int = 0, from_scratch: bool = False) -> list[float]:
    """Train the checkpoint's low level alone `steps` more Adam steps on stage 2's segments (its EMA, which the
    policy plans with, updated after each as in stage 2); returns the mean loss over each 100 steps.
    `from_scratch`: a freshly initialised low level with an EMA of its own instead, as stage 2 would train it at
    this batch and number of steps (the checkpoint's world model, latents and other planners kept)."""
    torch.manual_seed(seed)
    if from_scratch:
        policy.low_level = make_low_level_planner(policy.config, policy.low_level.latent_dim)
    net, to_planner, generator = policy.low_level, policy.planner_latents, torch.Generator().manual_seed(seed)
    optimizer, losses, window = torch.optim.Adam(net.parameters(), lr=lr), [], []
    ema = policy.planner_ema
    if ema is not None and from_scratch:
        ema = WeightAverage({"low_level": net}, policy.config.planner_ema_decay)
    net.train().requires_grad_(True)
    for _ in range(steps):
        segments = {k: to_planner(v) for k, v in data.sample_segments(batch_size, generator=generator).items()}
        loss = net.loss(segments["segment"], segments["z_start"], segments["z_end"])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if ema is not None:
            ema.update({"low_level": net})
        window.append(loss.item())
        if len(window) == 100:
            losses.append(round(float(np.mean(window)), 4))
            window = []
    net.eval().requires_grad_(False)
    if ema is not None and ema is not policy.planner_ema:
        policy.planner_ema.averaged["low_level"].load_state_dict(ema.averaged["low_level"].state_dict())
    return losses


class NearestDemonstration:
    """z*_{t+1} = the next latent of the demonstration frame nearest to z (distance per dimension scaled by
    the frames' spread, so that no latent dimension dominates by its units)."""

    def __init__(self, episodes: list[torch.Tensor]):
        self.frames = torch.cat([e[:-1] for e in episodes])
        self.next = torch.cat([e[1:] for e in episodes])
        self.scale = self.frames.std(0).clamp(min=1e-3)

    def __call__(self, z: torch.Tensor) -> torch.Tensor:
        d = ((self.frames - z) / self.scale).square().sum(-1)
        return self.next[d.argmin()][None]


def filter_step(policy, pre, state, agent_pos: np.ndarray, environment_state: np.ndarray):
    """The world model's filter state after one raw `state` observation."""
    batch = pre({"observation.state": torch.as_tensor(agent_pos, dtype=torch.float32)[None],
                 "observation.environment_state": torch.as_tensor(environment_state, dtype=torch.float32)[None]})
    keys = list(policy.config.world_model_input_features)
    with torch.no_grad():
        return policy.world_model.observe_step(state, {k: batch[k] for k in keys}, None)


def rollout(env, seed, policy, pre, act_fn, max_steps, on_reset=None, visited: list | None = None):
    """One episode with act_fn(obs, latent, step) -> action; returns (latents, final info, trace). With `visited`,
    appends (filter state before the step, observation) of every step to it."""
    wm = policy.world_model
    obs, _ = env.reset(seed=seed)
    if on_reset is not None:
        on_reset()
    state, latents, trace, info = wm.initial_state(1), [], [], {}
    for step in range(max_steps):
        if visited is not None:
            visited.append((state, {k: v.copy() for k, v in obs.items()}))
        state = filter_step(policy, pre, state, obs["agent_pos"], obs["environment_state"])
        with torch.no_grad():
            latents.append(wm.latent(state))
            action = act_fn(obs, latents[-1], step)
        obs, _, terminated, truncated, info = env.step(np.clip(action, -1, 1).astype(np.float32))
        trace.append((obs["agent_pos"][:3].copy(), obs["environment_state"][:3].copy()))
        if terminated or truncated:
            break
    return latents, info, trace


def track_nearest(policy, pre, post, task, randomness, seed, max_steps, nearest: NearestDemonstration) -> dict:
    env = FrankaAssemblyEnv(task=task, randomness=randomness, obs_type="state")

    def idm_towards_nearest(obs, z, t):
        return post(policy.world_model.inverse_dynamics(z, nearest(z))).numpy()[0]

    _, info, _ = rollout(env, seed, policy, pre, idm_towards_nearest, max_steps)
    return {"seed": seed, "phases": int(info["phases_completed"]), "success": bool(info["is_success"])}


def offset_response(policy, pre, post, visited: list, latents: list[torch.Tensor], every: int = 10,
                    offset_m: float = 0.015, k: int = 1) -> float:
    """How much of a position correction the IDM commands: the expert's hand at step t (its TCP and the commanded
    TCP together) is moved `offset_m` along x or y, and IDM(z', z*_{t+1}) - IDM(z*_t, z*_{t+1}) in that axis is
    divided by the action that undoes the move in one step (-offset_m / POSITION_SCALE). 1: the IDM steers back to
    its target from there; 0: it ignores where its current state is. A multi-step IDM (idm_target "ahead") is aimed
    at z*_{t+k} k steps ahead instead and measured against the action that undoes the move over those k steps.
    Median over every `every`-th step and both axes."""
    ahead, idm, ratios = policy.config.idm_target == "ahead", policy.world_model.inverse_dynamics, []
    k = k if ahead else 1

    def aim(z, target):
        return post(idm(z, target, k if ahead else None))[0]

    with torch.no_grad():
        for t in range(0, len(latents) - k, every):
            state, obs = visited[t]
            base = aim(latents[t], latents[t + k])
            for axis in (0, 1):
                moved = obs["agent_pos"].copy()
                moved[[axis, COMMANDED_TCP + axis]] += offset_m
                z_moved = policy.world_model.latent(filter_step(policy, pre, state, moved, obs["environment_state"]))
                action = aim(z_moved, latents[t + k])
                ratios.append(float(action[axis] - base[axis]) / (-offset_m / (POSITION_SCALE * k)))
    return round(float(np.median(ratios)), 3)


class ExpertSubgoals:
    """Stands in for the high level's sampler: subgoal j of a plan made at step `step` is the expert's latent
    (j + 1) * H steps later (its last latent past its end)."""

    def __init__(self, expert_latents: list[torch.Tensor], to_planner, subgoal_interval: int, num_subgoals: int):
        self.latents, self.to_planner = torch.cat(expert_latents), to_planner
        self.offsets = subgoal_interval * torch.arange(1, num_subgoals + 1)
        self.step = 0

    def sample(self, z_start: torch.Tensor, z_goal: torch.Tensor, **guidance) -> torch.Tensor:
        at = (self.step + self.offsets).clamp(max=len(self.latents) - 1)
        return self.to_planner(self.latents[at])[None].expand(z_start.shape[0], -1, -1)


class StraightSegments:
    """Stands in for the low level's sampler: the straight line from z_start to z_end in H steps."""

    def __init__(self, length: int):
        self.fractions = torch.arange(1, length + 1, dtype=torch.float32)[None, :, None] / length

    def sample(self, z_start: torch.Tensor, z_end: torch.Tensor, **_) -> torch.Tensor:
        return z_start[:, None] + self.fractions * (z_end - z_start)[:, None]


def track(policy, pre, post, task, randomness, seed, max_steps, plan: str = "expert", low_level: str = "learned",
          expert_offset: int = 1) -> dict:
    env = FrankaAssemblyEnv(task=task, randomness=randomness, obs_type="state")
    expert = make_expert(env, seed=seed)
    visited = []
    expert_latents, expert_info, expert_trace = rollout(env, seed, policy, pre, lambda obs, z, t: expert.act(obs),
                                                        max_steps, on_reset=expert.reset, visited=visited)
    last = len(expert_latents) - 1
    low_level_net, to_planner = policy.planning_networks()["low_level"], policy.planner_latents
    h, generator = policy.config.subgoal_interval, torch.Generator().manual_seed(seed)

    ahead = policy.config.idm_target == "ahead"  # a multi-step IDM (--refit-target ahead, or the checkpoint's)

    def expert_ahead(t):
        """z*_{t+k} and k, k shortened where the expert's episode ends sooner."""
        k = max(1, min(expert_offset, last - t))
        return expert_latents[min(t + k, last)], k

    def next_latent(z, t):
        if plan == "expert":  # z + (z*_{t+k} - z) / k
            target, k = expert_ahead(t)
            return z + (target - z) / k
        subgoal = expert_latents[min((t // h + 1) * h, last)]
        return to_planner.inverse(low_level_net.sample(to_planner(z), to_planner(subgoal), generator=generator))[:, 0]

    def idm_towards_expert(obs, z, t):
        if ahead and plan == "expert":  # a multi-step IDM reads z*_{t+k} itself and k
            return post(policy.world_model.inverse_dynamics(z, *expert_ahead(t))).numpy()[0]
        return post(policy.world_model.inverse_dynamics(z, next_latent(z, t))).numpy()[0]

    act, on_reset = idm_towards_expert, None
    if plan == "expert-subgoals-mpc":
        subgoals = ExpertSubgoals(expert_latents, to_planner, h, policy.config.num_subgoals)
        networks = policy.planning_networks()
        replaced = {"high_level": subgoals} | ({"low_level": StraightSegments(h)} if low_level == "line" else {})
        policy.planning_networks = lambda: networks | replaced

        def act(obs, z, t):
            subgoals.step = t
            return post(policy.select_action(observation_batch(pre, obs, env.task_description))).numpy()[0]

        def on_reset():
            policy.reset()
            torch.manual_seed(seed)

    _, info, trace = rollout(env, seed, policy, pre, act, max_steps, on_reset=on_reset)
    if plan == "expert-subgoals-mpc":
        del policy.planning_networks  # back to the class's method
    deviation = {}
    for t in REPORT_TIMES:
        if t < min(len(trace), len(expert_trace)):
            deviation[t] = (round(100 * float(np.linalg.norm(trace[t][0] - expert_trace[t][0])), 1),
                            round(100 * float(np.linalg.norm(trace[t][1] - expert_trace[t][1])), 1))
    return {"seed": seed, "expert_phases": int(expert_info["phases_completed"]),
            "phases": int(info["phases_completed"]), "success": bool(info["is_success"]),
            "deviation_cm": deviation, "offset_response": offset_response(policy, pre, post, visited, expert_latents,
                                                                    k=expert_offset if plan == "expert"
                                                                    else policy.config.idm_target_offset)}


def markdown(result: dict, info: dict) -> str:
    lines = [header(f"IDM tracking of an oracle plan: {result['label']}", info, result["command"], result["date"])]
    lines.append(f"- checkpoint: `{result['checkpoint']}`; dataset: `{result['dataset']}`; "
                 f"{result['task']} / {result['randomness']}\n")
    if "refit" in result:
        refit = result["refit"]
        head = ("the IDM head alone from the checkpoint's weights" if refit["target"] == "step" else
                "a fresh multi-step IDM head, IDM(z_t, z_(t+k), k) (`--refit-target ahead`; the policy reads its "
                "plans that way too)")
        lines.append(f"- IDM refit first (`--refit-idm {refit['label']}`): {refit['steps']} Adam steps (lr 1e-3) of "
                     f"{head}; loss every 100 steps: {refit['loss']}\n")
    if "low_level_more" in result:
        more = result["low_level_more"]
        start = ("from a fresh initialisation with an EMA of its own (`--low-level-from-scratch`)"
                 if more.get("from_scratch") else "from the checkpoint's weights, its EMA updated")
        lines.append(f"- low level trained alone (`--train-low-level`) {more['steps']} Adam steps (lr 1e-3, batch "
                     f"{more['batch_size']}) {start}; mean loss per 100 steps: {more['loss']}\n")
    lines.append(f"- IDM R^2 per action dim (successful episodes of the dataset): {result['fit']['idm_r2']}\n")
    lines.append(f"- decoder MSE per feature (normalised units): {result['fit']['recon_mse']}\n\n")
    if result["plan"] == "nearest":
        lines.append("Oracle: the next latent of the nearest demonstration frame, chosen again at every step "
                     f"(episodes of up to {result['max_steps']} steps).\n\n| seed | phases | success |\n| --- | --- | --- |\n")
        lines += [f"| {row['seed']} | {row['phases']} | {row['success']} |\n" for row in result["tracking"]]
        return "".join(lines) + "\n"
    low_level = "the low level trained above" if "low_level_more" in result else "the checkpoint's low level"
    if result["plan"] == "expert-subgoals":
        lines.append(f"Oracle: the expert's latent every H = {result['subgoal_interval']} steps as the subgoal, "
                     f"{low_level} re-planned at every step, the IDM on its first latent.\n\n")
    if result["plan"] == "expert" and result["expert_offset"] > 1:
        k = result["expert_offset"]
        reading = (f"z*_(t+{k}) itself and {k} (a multi-step IDM)" if result["idm_target"] == "ahead" else
                   f"z_t + (z*_(t+{k}) - z_t) / {k} (as the recipe's idm_target_offset reads its plans)")
        lines.append(f"Oracle: the expert's latents, the IDM reading {reading}.\n\n")
    if result["plan"] == "expert-subgoals-mpc":
        segments = ("the straight line from the current latent to the subgoal (--low-level line)"
                    if result["low_level"] == "line" else low_level)
        overrides = ", ".join(result["inference"]) or "none"
        lines.append("Oracle: the policy's own MPC loop (`select_action`) with the high level's subgoals replaced by "
                     f"the expert's latents H, 2H, ... steps after each planning step "
                     f"(H = {result['subgoal_interval']}); "
                     f"segments: {segments}; inference overrides: {overrides}.\n\n")
    lines.append("IDM offset response: the share of a 1.5 cm displacement of the expert's hand that the IDM, aimed at "
                 "the expert's next latent, commands back in one step (1: all of it, 0: none; median over every 10th "
                 "step of the expert's episode, x and y)"
                 + (". This multi-step IDM is aimed at the expert's latent k steps ahead (k: the offset it reads) and "
                    "measured against undoing the displacement over those k steps" if result["idm_target"] == "ahead"
                    else "") + ".\n\n")
    lines.append("| seed | expert phases | IDM-tracking phases | success | EE / first-part deviation from the "
                 "expert at t (cm) | IDM offset response |\n| --- | --- | --- | --- | --- | --- |\n")
    for row in result["tracking"]:
        dev = ", ".join(f"t={t}: {ee}/{part}" for t, (ee, part) in row["deviation_cm"].items())
        lines.append(f"| {row['seed']} | {row['expert_phases']} | {row['phases']} | {row['success']} | {dev} | "
                     f"{row['offset_response']} |\n")
    return "".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--dataset-root", required=True)
    p.add_argument("--task", default="one_leg")
    p.add_argument("--randomness", default="low")
    p.add_argument("--seeds", type=int, default=3, help="env seeds 10000.. (not the dataset's)")
    p.add_argument("--max-steps", type=int, default=400)
    p.add_argument("--plan", choices=("expert", "nearest", "expert-subgoals", "expert-subgoals-mpc"),
                   default="expert",
                   help="the oracle plan: the expert's latents in time, the nearest demonstration frame's next latent, "
                        "the checkpoint's low level towards the expert's latents every H steps, or the policy's MPC "
                        "loop with the expert's latents as its subgoals")
    p.add_argument("--low-level", choices=("learned", "line"), default="learned",
                   help="expert-subgoals-mpc: the checkpoint's segments or straight lines to the subgoal")
    p.add_argument("--expert-offset", type=int, default=1,
                   help="expert: the IDM reads z_t + (z*_{t+k} - z_t) / k (1: the expert's next latent itself; the "
                        "recipe's idm_target_offset reads its plans this way)")
    p.add_argument("--refit-idm", choices=VALID_IDM_LOOKAHEAD_LABELS, default=None,
                   help="first refit the checkpoint's IDM head alone for --refit-steps with these labels (as "
                        "--policy.idm_lookahead_label does in stage 2), from its saved weights: an A/B of the labels "
                        "on one checkpoint, without retraining the planners")
    p.add_argument("--refit-target", choices=VALID_IDM_TARGETS, default="step",
                   help="with --refit-idm: 'ahead' fits a fresh multi-step head, IDM(z_t, z_{t+k}, k), instead (as "
                        "--policy.idm_target=ahead), on the checkpoint's frozen latents")
    p.add_argument("--refit-steps", type=int, default=2000)
    p.add_argument("--train-low-level", type=int, default=0, metavar="STEPS",
                   help="first train the checkpoint's low level alone this many more steps (lr 1e-3, its EMA updated): "
                        "whether a better-fit low level is what the plans lack")
    p.add_argument("--low-level-batch-size", type=int, default=32)
    p.add_argument("--low-level-from-scratch", action="store_true",
                   help="with --train-low-level: a freshly initialised low level (and EMA) instead of the "
                        "checkpoint's, as stage 2 would train it at that batch and number of steps")
    add_inference_overrides(p)
    p.add_argument("--label", default="")
    args = p.parse_args()
    if (args.low_level != "learned" or args.inference) and args.plan != "expert-subgoals-mpc":
        raise SystemExit("--low-level and --inference change the policy's MPC loop: they need "
                         "--plan expert-subgoals-mpc.")
    if args.expert_offset < 1 or (args.expert_offset > 1 and args.plan != "expert"):
        raise SystemExit(f"--expert-offset must be >= 1 and goes with --plan expert, got {args.expert_offset}.")
    if args.refit_target != "step" and args.refit_idm is None:
        raise SystemExit("--refit-target chooses the head --refit-idm fits: give --refit-idm first|mean too.")
    torch.manual_seed(0)
    policy, pre, post = load_policy(args.checkpoint, args.inference)
    if args.low_level_from_scratch and not args.train_low_level:
        raise SystemExit("--low-level-from-scratch re-initialises the low level that --train-low-level N trains.")
    if args.train_low_level and not args.plan.startswith("expert-subgoals"):
        raise SystemExit("--train-low-level changes the low level: it goes with --plan expert-subgoals[-mpc].")
    if args.plan.startswith("expert-subgoals") and not policy.planners_trained:
        raise SystemExit(f"--plan {args.plan} runs the checkpoint's low level: give a checkpoint after stage 2.")
    info = machine_info()
    result = {"label": args.label or args.checkpoint, "command": command_line(), "date": now(),
              "checkpoint": args.checkpoint, "dataset": args.dataset_root, "task": args.task,
              "randomness": args.randomness, "plan": args.plan, "max_steps": args.max_steps,
              "low_level": args.low_level, "inference": args.inference, "expert_offset": args.expert_offset,
              "subgoal_interval": policy.config.subgoal_interval}
    meta = LeRobotDatasetMetadata("local/idm_tracking", root=args.dataset_root)
    frames = EpisodeFrames.load(policy.config, meta, meta.stats, training_keys(policy.config))
    if args.refit_idm is not None or args.train_low_level:
        data = build_latent_dataset(policy.world_model, policy.config, meta, meta.stats, "cpu", episode_frames=frames)
    if args.refit_idm is not None:
        if policy.config.idm_lookahead == 1 or policy.config.idm_target != "step":
            raise SystemExit("--refit-idm refits a one-step-target IDM on k-step pairs: the checkpoint needs "
                             "idm_lookahead > 1 and idm_target='step'.")
        result["refit"] = {"label": args.refit_idm, "steps": args.refit_steps, "target": args.refit_target,
                           "loss": refit_idm(policy, data, args.refit_idm, args.refit_steps, args.refit_target)}
        print("refit:", json.dumps(result["refit"]), flush=True)
    if args.train_low_level:
        result["low_level_more"] = {"steps": args.train_low_level, "batch_size": args.low_level_batch_size,
                                    "from_scratch": args.low_level_from_scratch,
                                    "loss": train_low_level_more(policy, data, args.train_low_level,
                                                                 args.low_level_batch_size,
                                                                 from_scratch=args.low_level_from_scratch)}
        print("low level:", json.dumps(result["low_level_more"]), flush=True)
    result["idm_target"] = policy.config.idm_target
    result["fit"], demo_latents = fit_on_dataset(policy, meta, frames)
    nearest = NearestDemonstration(demo_latents) if args.plan == "nearest" else None
    print("fit:", json.dumps(result["fit"]), flush=True)
    result["tracking"] = []
    for seed in range(10_000, 10_000 + args.seeds):
        if args.plan == "nearest":
            row = track_nearest(policy, pre, post, args.task, args.randomness, seed, args.max_steps, nearest)
        else:
            row = track(policy, pre, post, args.task, args.randomness, seed, args.max_steps, args.plan, args.low_level,
                        args.expert_offset)
        print(json.dumps(row), flush=True)
        result["tracking"].append(row)
    append_result(MD_PATH, markdown(result, info))


if __name__ == "__main__":
    main()
