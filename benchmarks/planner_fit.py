"""How well a trained HDFlow checkpoint's planners reproduce the demonstrations they were trained on.

Filters the dataset's successful episodes through the checkpoint's world model, draws seeded start
frames t0 and compares, decoded to the TCP position (cm) and in the planners' standardised latent units:

- high level: the sampled subgoals (with the checkpoint's guidance and projection) against the latents the
  demonstration actually reached at t0 + k * stride; baseline: standing still (z_t0 for every subgoal);
- low level: the rectified-flow segment from z_t0 to the demonstration's own z_{t0+H} against the latents
  between them; baseline: the straight line in latent space between the two ends;
- inverse dynamics: the actions the IDM reads off the planned segment, and off the true latents, against
  the recorded actions (RMSE of the position part, in the env's action units: 1 = 2 cm; angle between the commanded
  and the recorded rotation, in rad: the orientation target integrates every step's error), along the
  segment and for its first action.

Errors are reported over whole plans and for their first latent (the first subgoal, the segment's first
step), which is what the MPC loop acts on. A planner that is not better than its baseline has not learned the demonstrations' motion yet; the MPC
loop cannot do better than its plans. Appends one section to benchmarks/results/planner_fit.md.

Usage: python benchmarks/planner_fit.py --checkpoint <run>/checkpoints/last/pretrained_model
           --dataset-root <dataset> [--starts 64] [--seed 0] [--label text] [--without-projection]
"""

import argparse

import torch
from torch import Tensor
from sim_bench_utils import (RESULTS_DIR, TCP, add_projection_switch, append_result, apply_projection_switch,
                             command_line, decoded_tcp, header, machine_info, now)

from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot_hdflow.latent_dataset import EpisodeFrames, episode_success_table, training_keys
from lerobot_hdflow.modeling_hdflow import HDFlowPolicy
from lerobot_hdflow.processor_hdflow import make_hdflow_pre_post_processors, normalization_stats

MD_PATH = RESULTS_DIR / "planner_fit.md"
ACTION_POSITION = slice(0, 3)  # action[:3]: the TCP's position step
ACTION_ROTATION = slice(3, 7)  # action[3:7]: the TCP's delta quaternion (w x y z), normalised by the env


def successful_episodes(policy, meta) -> tuple[list[dict[str, Tensor]], Tensor, Tensor]:
    """Per successful episode: its filtered latents, recorded TCP positions (m) and normalised actions; and the
    state's normalisation std and mean (to decode latents back to metres)."""
    cfg, wm = policy.config, policy.world_model
    frames = EpisodeFrames.load(cfg, meta, meta.stats, training_keys(cfg))
    std = torch.as_tensor(normalization_stats(cfg, meta.stats)["observation.state"]["std"]).float()
    mean = torch.as_tensor(meta.stats["observation.state"]["mean"]).float()
    success = episode_success_table(meta, cfg.success_key)
    keys = list(cfg.world_model_input_features)
    episodes = []
    for ep in torch.nonzero(success).squeeze(1).tolist():
        start, end = int(meta.episodes[ep]["dataset_from_index"]), int(meta.episodes[ep]["dataset_to_index"])
        episode = frames.episode(start, end)
        latents = wm.latent(wm.observe({k: episode[k][None] for k in keys}, episode["action"][None]))[0]
        tcp = episode["observation.state"][:, TCP] * std[TCP] + mean[TCP]
        episodes.append({"latents": latents, "tcp": tcp, "actions": episode["action"]})
    return episodes, std, mean


def rms(x: Tensor) -> Tensor:
    return x.pow(2).mean(dim=-1).sqrt()


def rotation_error_rad(actions: Tensor, recorded: Tensor) -> Tensor:
    """Angle between the rotations two raw actions command (the env normalises their delta quaternions)."""
    q, r = (torch.nn.functional.normalize(a[..., ACTION_ROTATION], dim=-1) for a in (actions, recorded))
    return 2 * (q * r).sum(dim=-1).abs().clamp(max=1.0).acos()


@torch.no_grad()
def fit_errors(policy, episodes: list[dict], std: Tensor, mean: Tensor, starts: int, seed: int,
               unnormalize_action) -> dict:
    cfg, to_planner = policy.config, policy.planner_latents
    h, stride, k = cfg.subgoal_interval, cfg.plan_stride, cfg.plan_length
    generator = torch.Generator().manual_seed(seed)
    long_enough = [e for e in episodes if len(e["latents"]) > h + 1]
    pick = torch.randint(len(long_enough), (starts,), generator=generator).tolist()
    z0, seg_true, seg_tcp, seg_act, sub_true, sub_tcp = [], [], [], [], [], []
    for i in pick:
        e = long_enough[i]
        t0 = int(torch.randint(len(e["latents"]) - h - 1, (1,), generator=generator))
        times = torch.clamp(t0 + stride * torch.arange(1, k + 1), max=len(e["latents"]) - 1)
        z0.append(e["latents"][t0])
        seg_true.append(e["latents"][t0 + 1:t0 + h + 1])
        seg_tcp.append(e["tcp"][t0 + 1:t0 + h + 1])
        seg_act.append(e["actions"][t0:t0 + h])
        sub_true.append(e["latents"][times])
        sub_tcp.append(e["tcp"][times])
    z0, seg_true, seg_tcp, seg_act = map(torch.stack, (z0, seg_true, seg_tcp, seg_act))
    sub_true, sub_tcp = torch.stack(sub_true), torch.stack(sub_tcp)
    goal = policy.task_goals[0].expand(starts, -1)
    torch.manual_seed(seed)
    out = {}

    def report(name: str, planned: Tensor, true_latents: Tensor, true_tcp: Tensor) -> None:
        tcp_error = 100 * (decoded_tcp(policy, planned, std, mean) - true_tcp).norm(dim=-1)
        out[name] = {
            "TCP error (cm)": tcp_error,
            # What the MPC loop acts on. Over the whole plan the easy tail dominates: subgoals past the
            # episode's end repeat its final latent, and a segment's last latents sit next to its given end.
            "TCP error of the first planned latent (cm)": tcp_error[:, 0],
            "latent RMS error (standardised units)": rms(to_planner(planned) - to_planner(true_latents)),
        }

    nets = policy.planning_networks()  # what inference plans with (the EMA weights where the checkpoint has them)
    if policy.high_level is not None:
        subgoals = to_planner.inverse(nets["high_level"].sample(
            to_planner(z0), to_planner(goal), energy_model=nets.get("energy_model"),
            ebm_scale=cfg.ebm_guidance_scale, projector=policy.projector))
        report("high level: sampled subgoals", subgoals, sub_true, sub_tcp)
        report("high level baseline: z_t0 held", z0[:, None].expand_as(sub_true), sub_true, sub_tcp)
    segment = to_planner.inverse(nets["low_level"].sample(to_planner(z0), to_planner(seg_true[:, -1])))
    report("low level: segment to the true z_{t0+H}", segment, seg_true, seg_tcp)
    u = torch.arange(1, h + 1, dtype=z0.dtype)[None, :, None] / h
    report("low level baseline: straight line", z0[:, None] + u * (seg_true[:, -1:] - z0[:, None]), seg_true, seg_tcp)
    idm = policy.world_model.inverse_dynamics
    recorded = unnormalize_action(seg_act)
    for name, latents in (("IDM on the planned segment", segment), ("IDM on the true latents", seg_true)):
        actions = unnormalize_action(idm(torch.cat([z0[:, None], latents[:, :-1]], dim=1), latents))
        error = rms(actions[..., ACTION_POSITION] - recorded[..., ACTION_POSITION])
        rotation = rotation_error_rad(actions, recorded)
        # The first action is the one the MPC loop executes right after planning from z_t0.
        out[name] = {"position action rmse": error, "first action's position rmse": error[:, 0],
                     "rotation error (rad per step)": rotation, "first action's rotation error (rad)": rotation[:, 0]}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--dataset-root", required=True)
    p.add_argument("--starts", type=int, default=64, help="start frames drawn from successful episodes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--label", default="")
    add_projection_switch(p)
    args = p.parse_args()
    torch.set_num_threads(1)
    policy = HDFlowPolicy.from_pretrained(args.checkpoint).eval()
    if not policy.planners_trained:
        raise SystemExit(f"{args.checkpoint} has no trained planners (stage 2 never ran); give a stage-2 checkpoint.")
    projection = apply_projection_switch(policy, args)
    meta = LeRobotDatasetMetadata("local/planner_fit", root=args.dataset_root)
    with torch.no_grad():
        episodes, std, mean = successful_episodes(policy, meta)
    _, postprocessor = make_hdflow_pre_post_processors(policy.config, meta.stats)
    errors = fit_errors(policy, episodes, std, mean, args.starts, args.seed, postprocessor)
    lines = [header(f"Planner fit: {args.label or args.checkpoint}", machine_info(), command_line(), now()),
             (f"- checkpoint: `{args.checkpoint}`; dataset: `{args.dataset_root}`; {args.starts} start frames "
              f"(seed {args.seed}) of {len(episodes)} successful episodes; H={policy.config.subgoal_interval}, "
              f"K={policy.config.plan_length}; {projection}\n\n"),
             "| plan | measure | median | 90th percentile |\n| --- | --- | --- | --- |\n"]
    for name, measures in errors.items():
        for measure, values in measures.items():
            lines.append(f"| {name} | {measure} | {values.median():.3f} | {values.quantile(0.9):.3f} |\n")
    append_result(MD_PATH, "".join(lines) + "\n")


if __name__ == "__main__":
    main()
