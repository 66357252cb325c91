"""The static latent dataset of HDFlow's stage 2 (Algorithm 1, "batch from static dataset").

After stage 1 the world model is frozen; every episode of the training dataset is normalised exactly as
the policy's preprocessor does it (a `NormalizerProcessorStep` with the same statistics and
normalisation mapping) and filtered through the RSSM once, giving one latent [h_t, z_t] per frame. The
planners then train on batches drawn from these latents:

- **High-level plans** (successful episodes): from a random start t0 (so that replanning from any state
  of an episode is in distribution), the plan tokens are the latents at t0 + k * stride, k = 1..P
  (stride H and P = K subgoals; stride 1 and P = K * H for the flat `fd` variant). The paper's
  K = floor(T / H) varies per episode; slots past the episode's end repeat its last latent
  (paper-notes item 2, "repeat the final latent"), so every plan has P slots, which is what the planner
  generates at inference, and every bank sequence covers every query of the manifold projection.
  The context is c = (z_t0, z_G).
- **Low-level segments** (successful episodes, paper Sec. "Construction of training pairs"): the dense
  H latents after a random start s, with context (z_s, z_{s+H}).
- **Energy pairs**: plans of successful episodes (positives) and of failed episodes (negatives).
- **Manifold bank**: plans of successful episodes at random starts (fixed seed), for the projection.
- **Lookahead pairs** (``idm_lookahead`` > 1): (z_t, z_t + (z_{t+k} - z_t) / k) labelled with the recorded
  (normalised) action a_t or the mean of a_t .. a_{t+k-1} (``idm_lookahead_label``), and (z_t, z_{t+k}, k) for a
  multi-step one, for refitting the inverse dynamics model.
- **Goals**: z_G of an episode is `world_model.encode_goal` of its goal observation: the
  ``observation.goal.*`` keys of its first frame when the dataset has them, else its final frame. The
  per-task goal latent (used at inference when the environment gives no goal observation) is the
  medoid of the successful episodes' goal latents of that task. A failed episode's final frame is not a
  goal, so without goal keys its goal (and, to keep the energy model from telling the pairs apart by
  their goals, the energy model's goal for every episode) is its task's goal latent.

Episodes shorter than H + 1 frames give no subgoal and are skipped (the count is logged).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from lerobot.processor import NormalizerProcessorStep, PolicyProcessorPipeline
from lerobot.utils.constants import ACTION

from .configuration_hdflow import VALID_IDM_LOOKAHEAD_LABELS
from .processor_hdflow import normalization_stats

logger = logging.getLogger(__name__)

# Frames read per dataset access: one video decode call per camera for this many frames.
READ_WINDOW = 64


def make_observation_normalizer(config, dataset_stats) -> PolicyProcessorPipeline:
    """The preprocessor's normalisation (same features, statistics and mapping) as a standalone pipeline."""
    step = NormalizerProcessorStep(
        features={**config.input_features, **config.output_features},
        norm_map=config.normalization_mapping,
        stats=normalization_stats(config, dataset_stats),
    )
    return PolicyProcessorPipeline(steps=[step], name="hdflow_latent_normalizer")


def check_success_flags(dataset_meta, success_key: str) -> None:
    if success_key not in dataset_meta.features:
        raise ValueError(
            f"The dataset has no success flag '{success_key}' (its features: {sorted(dataset_meta.features)}). "
            "HDFlow learns from successful and failed episodes: record a per-frame bool feature that is "
            "constant over each episode, or name yours with --policy.success_key=<feature>."
        )


def episode_success_table(dataset_meta, success_key: str) -> Tensor:
    """Success flag of every episode (E,) bool, from the first frame of each (the flag is per episode).

    LeRobot's processor pipelines pass only observations, actions and a fixed set of metadata keys
    through, so stage-1 batches carry `episode_index` but not the success feature; the policy looks the
    flag up here.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    check_success_flags(dataset_meta, success_key)
    columns = LeRobotDataset(dataset_meta.repo_id, root=dataset_meta.root).hf_dataset.select_columns(
        [success_key, "episode_index"]
    ).with_format("torch")[:]
    flags = torch.as_tensor(columns[success_key]).reshape(len(columns["episode_index"]), -1)[:, 0].bool()
    table = torch.zeros(dataset_meta.total_episodes, dtype=torch.bool)
    # Frames are stored in episode order; writing in reverse leaves each episode's first frame.
    table[columns["episode_index"].flip(0)] = flags.flip(0)
    return table


def check_training_data(dataset_meta, config) -> Tensor:
    """Fail early (at policy construction) on data HDFlow cannot learn from; returns the success table."""
    success = episode_success_table(dataset_meta, config.success_key)
    lengths = torch.as_tensor(dataset_meta.episodes["length"])
    long_enough = lengths >= config.subgoal_interval + 1
    if not long_enough.any():
        raise ValueError(
            f"No episode is long enough for subgoal_interval={config.subgoal_interval}: every one of the "
            f"{len(lengths)} episodes has fewer than {config.subgoal_interval + 1} frames (longest: "
            f"{int(lengths.max())}). Lower --policy.subgoal_interval."
        )
    if not (success & long_enough).any():
        raise ValueError(
            f"The dataset has no successful episode (of at least {config.subgoal_interval + 1} frames, success "
            f"flag '{config.success_key}'); HDFlow's planners learn from successful episodes."
        )
    if config.needs_failed_episodes and success.all():
        raise ValueError(
            "The dataset has no failed episode, but the energy model and the contrastive loss learn from "
            "failed episodes. Record failures, or switch both off with --policy.use_ebm_guidance=false "
            "--policy.contrastive_weight=0."
        )
    return success


def check_finite(frames: dict[str, Tensor], where: str) -> None:
    for key, value in frames.items():
        if not torch.isfinite(value).all():
            raise ValueError(f"Feature '{key}' of {where} contains NaN or infinite values: clean or drop those "
                             "frames before training.")


def check_no_videos(dataset_meta, keys: list[str]) -> None:
    videos = [k for k in keys if dataset_meta.features[k]["dtype"] == "video"]
    if videos:
        raise ValueError(
            f"Features {videos} are stored as videos, which stage-1 windows from memory cannot hold (every "
            "frame decoded). Pass --policy.stage1_windows=loader to read windows through LeRobot's loader."
        )


@dataclass
class EpisodeFrames:
    """Every frame of a dataset without videos, normalised as the preprocessor does it, held in memory.

    Stage 1 cuts its training windows from here (`windows`) instead of asking LeRobot's loader for
    `sequence_length + 1` frames per sample, which costs about as much as the update itself; the loader
    then only yields single frames whose `index` says where each window starts. Stage 2 filters the same
    frames through the frozen world model. frames: key -> (N, ...) in dataset index order; episode_from,
    episode_to: (N,) the first and one-past-last index of each frame's episode.
    """

    frames: dict[str, Tensor]
    episode_from: Tensor
    episode_to: Tensor

    @classmethod
    def load(cls, config, dataset_meta, dataset_stats, keys: list[str]) -> "EpisodeFrames":
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        check_no_videos(dataset_meta, keys)
        # Through the dataset's own transform, so images arrive as LeRobot's float CHW tensors in [0, 1].
        columns = LeRobotDataset(dataset_meta.repo_id, root=dataset_meta.root).hf_dataset.select_columns(
            [*keys, "index", "episode_index"])[:]
        index = torch.stack(columns["index"]).long()
        if not torch.equal(index, torch.arange(len(index))):
            raise ValueError("The dataset's `index` column is not 0..N-1 in storage order; re-record or "
                             "re-export it, or use --policy.stage1_windows=loader.")
        normalizer = make_observation_normalizer(config, dataset_stats)
        normalized = normalizer({k: torch.stack(columns[k]).float() for k in keys})
        frames = {k: normalized[k] for k in keys}
        check_finite(frames, "the training dataset")
        episodes = dataset_meta.episodes
        ep_from = torch.as_tensor(episodes["dataset_from_index"]).long()
        ep_to = torch.as_tensor(episodes["dataset_to_index"]).long()
        episode = torch.stack(columns["episode_index"]).long()
        return cls(frames, ep_from[episode], ep_to[episode])

    def episode(self, ep_from: int, ep_to: int) -> dict[str, Tensor]:
        return {k: v[ep_from:ep_to] for k, v in self.frames.items()}

    def windows(self, start: Tensor, steps: int) -> tuple[dict[str, Tensor], Tensor, Tensor]:
        """Frames start .. start + steps - 1 of each start's episode, as LeRobot's loader gives them:
        (frames key -> (B, steps, ...), pad (B, steps) bool for steps past the episode's end (clamped to its
        last frame), last (B,) index of the episode's final frame)."""
        start = start.long().cpu()
        last = self.episode_to[start] - 1
        times = start[:, None] + torch.arange(steps)
        pad = times > last[:, None]
        times = torch.minimum(times, last[:, None])
        return {k: v[times] for k, v in self.frames.items()}, pad, last


def _read_episode(dataset, ep_from: int, ep_to: int, keys: list[str]) -> dict[str, Tensor]:
    """All frames [ep_from, ep_to) of `keys` as (T, ...) tensors, READ_WINDOW frames per access."""
    chunks: dict[str, list[Tensor]] = {k: [] for k in keys}
    for start in range(ep_from, ep_to, READ_WINDOW):
        item = dataset[start]
        length = min(READ_WINDOW, ep_to - start)
        for k in keys:
            chunks[k].append(item[k][:length])
    return {k: torch.cat(v) for k, v in chunks.items()}


def medoid(points: Tensor) -> Tensor:
    """The point with the smallest summed Euclidean distance to the others."""
    return points[torch.cdist(points, points).sum(dim=1).argmin()]


def mean_actions(actions: Tensor, t: Tensor, k: Tensor) -> Tensor:
    """Mean of actions[t_i : t_i + k_i] for each i: (N, A), (B,), (B,) -> (B, A)."""
    steps = torch.arange(int(k.max()), device=actions.device)
    taken = steps[None] < k[:, None]  # (B, k_max)
    rows = actions[(t[:, None] + steps[None]).clamp(max=len(actions) - 1)]  # (B, k_max, A)
    return (rows * taken[..., None]).sum(1) / k[:, None].to(actions.dtype)


@dataclass
class LatentDataset:
    """Latents of all kept episodes, concatenated, with per-episode metadata (all on one device).

    latents (N, D); actions (N, A) the normalised action taken at each frame; starts, lengths, task_index (E,)
    long; success (E,) bool; goals (E, D) the episode's z_G; energy_goals (E, D) the goal the energy model is
    conditioned on; task_goals (num_tasks, D) with task_has_goal (num_tasks,) bool.
    """

    latents: Tensor
    actions: Tensor
    starts: Tensor
    lengths: Tensor
    success: Tensor
    task_index: Tensor
    goals: Tensor
    energy_goals: Tensor
    task_goals: Tensor
    task_has_goal: Tensor
    plan_length: int
    plan_stride: int
    segment_length: int

    @property
    def num_successful(self) -> int:
        return int(self.success.sum())

    @property
    def num_failed(self) -> int:
        return int((~self.success).sum())

    def _episodes(self, successful: bool | None, batch_size: int, generator: torch.Generator | None) -> Tensor:
        """Episodes (successful, failed, or None: any) drawn with probability proportional to their number of
        start states."""
        keep = torch.ones_like(self.success) if successful is None else self.success == successful
        pool = torch.nonzero(keep).squeeze(1)
        weights = (self.lengths[pool] - self.segment_length).float()
        pick = torch.multinomial(weights.cpu(), batch_size, replacement=True, generator=generator)
        return pool[pick.to(pool.device)]

    def _starts(self, episodes: Tensor, generator: torch.Generator | None) -> Tensor:
        """Uniform start t0 in [0, T - 1 - H] of each episode (at least one full segment after it)."""
        num_starts = (self.lengths[episodes] - self.segment_length).cpu()
        u = torch.rand(len(episodes), generator=generator)
        return (u * num_starts).long().clamp(max=num_starts - 1).to(episodes.device)

    def plans(self, episodes: Tensor, t0: Tensor) -> tuple[Tensor, Tensor]:
        """(plan (B, P, D), z_start (B, D)) of `episodes` from start t0, padded with the last latent."""
        offsets = torch.arange(1, self.plan_length + 1, device=t0.device) * self.plan_stride
        times = torch.minimum(t0[:, None] + offsets, self.lengths[episodes][:, None] - 1)
        base = self.starts[episodes]
        return self.latents[base[:, None] + times], self.latents[base + t0]

    def sample_plans(self, batch_size: int, successful: bool = True, generator: torch.Generator | None = None
                     ) -> dict[str, Tensor]:
        episodes = self._episodes(successful, batch_size, generator)
        t0 = self._starts(episodes, generator)
        plan, z_start = self.plans(episodes, t0)
        return {"plan": plan, "z_start": z_start, "z_goal": self.goals[episodes],
                "energy_goal": self.energy_goals[episodes]}

    def sample_segments(self, batch_size: int, generator: torch.Generator | None = None) -> dict[str, Tensor]:
        episodes = self._episodes(True, batch_size, generator)
        s = self.starts[episodes] + self._starts(episodes, generator)
        steps = torch.arange(1, self.segment_length + 1, device=s.device)
        segment = self.latents[s[:, None] + steps]
        return {"segment": segment, "z_start": self.latents[s], "z_end": segment[:, -1]}

    def sample_lookahead_pairs(self, batch_size: int, max_lookahead: int, successful_only: bool,
                               generator: torch.Generator | None = None, label: str = "first") -> dict[str, Tensor]:
        """IDM targets on the straight line towards the latent k ~ U{1..max_lookahead} steps ahead ("z_target"), and
        that latent itself with its k ("z_ahead", "offset") for a multi-step IDM. The label ("action") is a_t with
        `label` "first", or with "mean" the mean of a_t .. a_{t+k-1}: the one action that, repeated k times,
        moves a delta-action controller as far as the recorded k did (the step the target asks for)."""
        if not 1 <= max_lookahead <= self.segment_length:
            raise ValueError(f"max_lookahead must be in [1, {self.segment_length}], got {max_lookahead}.")
        if label not in VALID_IDM_LOOKAHEAD_LABELS:
            raise ValueError(f"label must be one of {VALID_IDM_LOOKAHEAD_LABELS}, got {label!r}.")
        episodes = self._episodes(True if successful_only else None, batch_size, generator)
        t = self.starts[episodes] + self._starts(episodes, generator)
        k = torch.randint(1, max_lookahead + 1, (batch_size,), generator=generator).to(t.device)
        z_t = self.latents[t]
        step = (self.latents[t + k] - z_t) / k[:, None].to(z_t.dtype)
        action = self.actions[t] if label == "first" else mean_actions(self.actions, t, k)
        return {"z_t": z_t, "z_target": z_t + step, "z_ahead": self.latents[t + k], "offset": k, "action": action}

    def manifold_bank(self, size: int, seed: int = 0) -> Tensor:
        """`size` successful plans (at most one per start state) from seeded random starts."""
        generator = torch.Generator().manual_seed(seed)
        pool = torch.nonzero(self.success).squeeze(1)
        num_starts = self.lengths[pool] - self.segment_length
        episodes = torch.repeat_interleave(pool, num_starts)
        t0 = torch.cat([torch.arange(int(n), device=pool.device) for n in num_starts])
        pick = torch.randperm(len(episodes), generator=generator)[:size].to(episodes.device)
        return self.plans(episodes[pick], t0[pick])[0]


class LatentStandardizer(nn.Module):
    """Per-dimension standardisation of latents for the planners and the energy model.

    The combined latent [h_t, z_t] mixes GRU features with one-hot codes whose per-dimension spread differs
    by orders of magnitude; a diffusion or flow model with unit-variance noise then spends its capacity on
    the widest dimensions and leaves sample errors far larger than one step's motion in the narrow ones.
    The planners therefore see (z - mean) / std, with the statistics of the static latent dataset (stored in
    the checkpoint); everything outside them (filtering, IDM, replanning distances) stays in latent units.
    Identity until `fit` is called.
    """

    def __init__(self, latent_dim: int, min_std: float = 1e-3):
        super().__init__()
        self.min_std = min_std
        self.register_buffer("mean", torch.zeros(latent_dim))
        self.register_buffer("std", torch.ones(latent_dim))

    @torch.no_grad()
    def fit(self, latents: Tensor) -> None:
        self.mean.copy_(latents.mean(0))
        self.std.copy_(latents.std(0).clamp(min=self.min_std))  # a code never used in the data has no spread

    def forward(self, latents: Tensor) -> Tensor:
        return (latents - self.mean) / self.std

    def inverse(self, standardized: Tensor) -> Tensor:
        return standardized * self.std + self.mean


def training_keys(config) -> list[str]:
    """The features stage 1 and stage 2 read from the dataset: observations, goal observations, action."""
    return list(config.world_model_input_features) + list(config.goal_features) + [ACTION]


@torch.no_grad()
def build_latent_dataset(world_model, config, dataset_meta, dataset_stats, device,
                         episode_frames: EpisodeFrames | None = None) -> LatentDataset:
    """Filter every episode of the dataset through the frozen `world_model` (see the module docstring).

    The episodes come from `episode_frames` when stage 1 already holds them in memory, else they are read
    (and normalised) episode by episode, which also works for video datasets."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    check_success_flags(dataset_meta, config.success_key)
    obs_keys = list(config.world_model_input_features)
    goal_keys = config.goal_features  # goal key -> world-model key
    read_keys = training_keys(config)
    window = [i / dataset_meta.fps for i in range(READ_WINDOW)]
    dataset = LeRobotDataset(
        dataset_meta.repo_id,
        root=dataset_meta.root,
        delta_timestamps=None if episode_frames is not None else {k: window for k in read_keys},
    )
    normalizer = make_observation_normalizer(config, dataset_stats)
    segment_length = config.subgoal_interval
    was_training = world_model.training
    world_model.eval()

    episodes = dataset_meta.episodes
    flags = dataset.hf_dataset.select_columns([config.success_key, "task_index"]).with_format("torch")
    latents, actions, starts, lengths, success, tasks, goals = [], [], [], [], [], [], []
    num_frames, skipped = 0, 0
    for ep in range(dataset_meta.total_episodes):
        ep_from, ep_to = int(episodes[ep]["dataset_from_index"]), int(episodes[ep]["dataset_to_index"])
        length = ep_to - ep_from
        if length < segment_length + 1:
            skipped += 1
            continue
        first = flags[ep_from]
        if episode_frames is not None:
            frames = episode_frames.episode(ep_from, ep_to)
        else:
            normalized = normalizer(_read_episode(dataset, ep_from, ep_to, read_keys))
            frames = {k: normalized[k] for k in read_keys}
            check_finite(frames, f"episode {ep}")
        obs = {k: frames[k][None].to(device) for k in obs_keys}
        states = world_model.observe(obs, frames[ACTION][None].to(device))
        latents.append(world_model.latent(states)[0])
        actions.append(frames[ACTION].to(device))
        if goal_keys:
            goal_obs = {target: frames[key][:1].to(device) for key, target in goal_keys.items()}
        else:
            goal_obs = {k: v[0, -1:] for k, v in obs.items()}
        goals.append(world_model.encode_goal(goal_obs)[0])
        starts.append(num_frames)
        lengths.append(length)
        success.append(bool(torch.as_tensor(first[config.success_key]).reshape(-1)[0]))
        tasks.append(int(first["task_index"]))
        num_frames += length
    world_model.train(was_training)

    if skipped:
        logger.warning(
            f"Skipped {skipped} of {dataset_meta.total_episodes} episodes shorter than subgoal_interval + 1 = "
            f"{segment_length + 1} frames (they give no subgoal)."
        )
    if not latents:
        raise ValueError(
            f"No episode is long enough for subgoal_interval={segment_length}: every one of the "
            f"{dataset_meta.total_episodes} episodes has fewer than {segment_length + 1} frames. Lower "
            "--policy.subgoal_interval."
        )
    success_t = torch.tensor(success, device=device)
    if not success_t.any():
        raise ValueError("The dataset has no successful episode (long enough to plan over); HDFlow's planners "
                         f"learn from successful episodes (success flag '{config.success_key}').")
    if config.use_ebm_guidance and success_t.all():
        raise ValueError(
            f"No failed episode has at least subgoal_interval + 1 = {segment_length + 1} frames, but the energy "
            "model learns from failed plans. Record longer failures, lower --policy.subgoal_interval, or "
            "switch the energy model off with --policy.use_ebm_guidance=false."
        )
    task_t = torch.tensor(tasks, device=device)
    goals_t = torch.stack(goals)
    num_tasks = max(int(dataset_meta.total_tasks), int(task_t.max()) + 1)
    task_goals = torch.zeros(num_tasks, goals_t.shape[1], device=device)
    task_has_goal = torch.zeros(num_tasks, dtype=torch.bool, device=device)
    for task in range(num_tasks):
        successful = (task_t == task) & success_t
        if successful.any():
            task_goals[task] = medoid(goals_t[successful])
            task_has_goal[task] = True
    if not goal_keys:
        # A failed episode's final frame is not a goal: use its task's goal latent instead.
        goals_t = torch.where(success_t[:, None], goals_t, task_goals[task_t])
    energy_goals = goals_t if goal_keys else task_goals[task_t]
    keep = task_has_goal[task_t]
    if not keep.all():
        logger.warning(f"Dropped {int((~keep).sum())} failed episodes of tasks without any successful episode "
                       "(their goal latent is unknown).")
    data = LatentDataset(
        latents=torch.cat(latents), actions=torch.cat(actions), starts=torch.tensor(starts, device=device),
        lengths=torch.tensor(lengths, device=device), success=success_t, task_index=task_t, goals=goals_t,
        energy_goals=energy_goals, task_goals=task_goals, task_has_goal=task_has_goal,
        plan_length=config.plan_length, plan_stride=config.plan_stride, segment_length=segment_length,
    )
    if not keep.all():
        data = _select_episodes(data, keep)
    logger.info(
        f"Static latent dataset: {len(data.lengths)} episodes ({data.num_successful} successful, "
        f"{data.num_failed} failed), {data.latents.shape[0]} latents of size {data.latents.shape[1]}."
    )
    return data


def _select_episodes(data: LatentDataset, keep: Tensor) -> LatentDataset:
    """The dataset restricted to the episodes where `keep` is True (latents are left in place)."""
    return LatentDataset(
        latents=data.latents, actions=data.actions, starts=data.starts[keep], lengths=data.lengths[keep],
        success=data.success[keep], task_index=data.task_index[keep], goals=data.goals[keep],
        energy_goals=data.energy_goals[keep],
        task_goals=data.task_goals, task_has_goal=data.task_has_goal, plan_length=data.plan_length,
        plan_stride=data.plan_stride, segment_length=data.segment_length,
    )
