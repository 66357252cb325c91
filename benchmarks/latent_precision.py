"""How precisely a trained HDFlow world model's filtered latents carry the state the robot acts on.

Filters every episode of a dataset through the checkpoint's world model (eval mode: posterior modes),
decodes each latent and reports, in centimetres, how far the decoded TCP position, commanded TCP
position (agent_pos[14:17]) and first part position are from the recorded ones: median and 90th
percentile over all frames. An inverse dynamics model cannot place the arm more precisely than this
(benchmarks/results/idm_tracking.md). Appends one section to benchmarks/results/latent_precision.md.

Usage: python benchmarks/latent_precision.py --checkpoint <run>/checkpoints/last/pretrained_model
           --dataset-root <dataset> [--label text]
"""

import argparse

import torch
from torch import Tensor
from sim_bench_utils import RESULTS_DIR, append_result, command_line, header, machine_info, now

from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot_hdflow.latent_dataset import EpisodeFrames, training_keys
from lerobot_hdflow.modeling_hdflow import HDFlowPolicy
from lerobot_hdflow.processor_hdflow import normalization_stats

MD_PATH = RESULTS_DIR / "latent_precision.md"
# (feature, first dim, name): 3-vectors whose decoding error is reported.
POSITIONS = (("observation.state", 0, "TCP position"), ("observation.state", 14, "commanded TCP position"),
             ("observation.environment_state", 0, "first part position"))


@torch.no_grad()
def decode_errors_cm(policy, root: str) -> dict[str, Tensor]:
    cfg, wm = policy.config, policy.world_model
    meta = LeRobotDatasetMetadata("local/latent_precision", root=root)
    frames = EpisodeFrames.load(cfg, meta, meta.stats, training_keys(cfg))
    stats = normalization_stats(cfg, meta.stats)
    keys = list(cfg.world_model_input_features)
    errors = {name: [] for _, _, name in POSITIONS}
    for ep in range(meta.total_episodes):
        start, end = int(meta.episodes[ep]["dataset_from_index"]), int(meta.episodes[ep]["dataset_to_index"])
        episode = frames.episode(start, end)
        latents = wm.latent(wm.observe({k: episode[k][None] for k in keys}, episode["action"][None]))[0]
        decoded = wm.decode(latents)
        for key, first, name in POSITIONS:
            std = torch.as_tensor(stats[key]["std"]).float()[first:first + 3]
            diff = (decoded[key] - episode[key])[:, first:first + 3] * std
            errors[name].append(100 * diff.norm(dim=-1))
    return {name: torch.cat(v) for name, v in errors.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--dataset-root", required=True)
    p.add_argument("--label", default="")
    args = p.parse_args()
    policy = HDFlowPolicy.from_pretrained(args.checkpoint).eval()
    errors = decode_errors_cm(policy, args.dataset_root)
    lines = [header(f"Latent precision: {args.label or args.checkpoint}", machine_info(), command_line(), now()),
             f"- checkpoint: `{args.checkpoint}`; dataset: `{args.dataset_root}`\n\n",
             "| decoded from the filtered latent | median error (cm) | 90th percentile (cm) |\n| --- | --- | --- |\n"]
    for name, values in errors.items():
        lines.append(f"| {name} | {values.median():.2f} | {values.quantile(0.9):.2f} |\n")
    append_result(MD_PATH, "".join(lines) + "\n")


if __name__ == "__main__":
    main()
