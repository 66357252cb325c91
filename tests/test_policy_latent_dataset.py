"""The static latent dataset of stage 2: episode reading, plan / segment / lookahead-pair indexing, goals."""

import pytest
import torch
from conftest import ACTION_DIM, TINY_POLICY_KWARGS
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy

from lerobot_hdflow.configuration_hdflow import HDFlowConfig
from lerobot_hdflow.latent_dataset import (
    READ_WINDOW,
    LatentDataset,
    _read_episode,
    build_latent_dataset,
    make_observation_normalizer,
    medoid,
)


def test_windowed_video_reads_match_frame_by_frame_reads(dataset_factory):
    lengths = [24, READ_WINDOW + 6, 24]  # one episode spans two read windows
    data = dataset_factory("video", with_image=True, video=True, num_success=2, num_failed=1, episode_length=lengths)
    meta = LeRobotDatasetMetadata(data.repo_id, root=data.root)
    assert meta.video_keys == ["observation.images.front"]
    key = "observation.images.front"
    windowed = LeRobotDataset(data.repo_id, root=data.root,
                              delta_timestamps={key: [i / meta.fps for i in range(READ_WINDOW)]})
    plain = LeRobotDataset(data.repo_id, root=data.root)
    episode = meta.episodes[1]
    start, end = episode["dataset_from_index"], episode["dataset_to_index"]
    frames = _read_episode(windowed, start, end, [key])[key]
    assert frames.shape == (lengths[1], 3, 32, 32)
    assert torch.equal(frames, torch.stack([plain[i][key] for i in range(start, end)]))


def test_plans_segments_and_goals_index_the_filtered_episodes(point_dataset):
    meta = LeRobotDatasetMetadata(point_dataset.repo_id, root=point_dataset.root)
    config = HDFlowConfig(**TINY_POLICY_KWARGS)
    policy = make_policy(config, ds_meta=meta).eval()
    data = build_latent_dataset(policy.world_model, config, meta, meta.stats, "cpu")
    h, k, length = config.subgoal_interval, config.num_subgoals, point_dataset.episode_length
    assert data.latents.shape == (10 * length, policy.world_model.latent_dim)
    assert data.success.tolist() == [True] * 6 + [False] * 4

    # Subgoals at t0 + k H; slots past the episode's end repeat its last latent.
    episode, t0 = torch.tensor([2]), torch.tensor([length - 1 - h - 2])
    plan, z_start = data.plans(episode, t0)
    base = 2 * length
    expected = [min(int(t0) + i * h, length - 1) for i in range(1, k + 1)]
    assert torch.equal(plan[0], data.latents[[base + t for t in expected]])
    assert torch.equal(z_start[0], data.latents[base + int(t0)])

    torch.manual_seed(0)
    segments = data.sample_segments(16)
    assert segments["segment"].shape == (16, h, data.latents.shape[1])
    assert torch.equal(segments["z_end"], segments["segment"][:, -1])
    plans = data.sample_plans(16, successful=False)
    assert plans["plan"].shape == (16, k, data.latents.shape[1])

    # Goal of a successful episode: encode_goal of its final frame; the task goal: their medoid.
    successful_goals = data.goals[data.success]
    assert torch.equal(data.task_goals[0], medoid(successful_goals))
    assert torch.equal(data.goals[~data.success], data.task_goals[0].expand(4, -1))
    assert data.manifold_bank(1000).shape == (6 * (length - h), k, data.latents.shape[1])


def test_latent_dataset_holds_the_normalised_recorded_actions(point_dataset):
    meta = LeRobotDatasetMetadata(point_dataset.repo_id, root=point_dataset.root)
    config = HDFlowConfig(**TINY_POLICY_KWARGS)
    policy = make_policy(config, ds_meta=meta).eval()
    data = build_latent_dataset(policy.world_model, config, meta, meta.stats, "cpu")
    recorded = torch.stack(list(LeRobotDataset(point_dataset.repo_id, root=point_dataset.root).hf_dataset
                                .with_format("torch")["action"]))
    normalizer = make_observation_normalizer(config, meta.stats)
    assert data.actions.shape == (data.latents.shape[0], ACTION_DIM)
    torch.testing.assert_close(data.actions, normalizer({"action": recorded})["action"])


def test_lookahead_pairs_lie_on_the_line_to_a_later_latent_and_carry_the_recorded_action():
    # Frame i has latent (i, i^2) and action i: a pair tells its frame t, and its target the k it used.
    lengths = torch.tensor([12, 9, 15])
    n = int(lengths.sum())
    frame = torch.arange(n, dtype=torch.float32)
    data = LatentDataset(
        latents=torch.stack([frame, frame**2], dim=1), actions=frame[:, None], starts=torch.tensor([0, 12, 21]),
        lengths=lengths, success=torch.tensor([True, False, True]), task_index=torch.zeros(3, dtype=torch.long),
        goals=torch.zeros(3, 2), energy_goals=torch.zeros(3, 2), task_goals=torch.zeros(1, 2),
        task_has_goal=torch.ones(1, dtype=torch.bool), plan_length=2, plan_stride=4, segment_length=4,
    )
    pairs = data.sample_lookahead_pairs(400, 3, successful_only=True, generator=torch.Generator().manual_seed(0))
    t = pairs["z_t"][:, 0].long()
    episode = torch.searchsorted(data.starts, t, right=True) - 1
    assert data.success[episode].all()
    assert (t - data.starts[episode] <= lengths[episode] - 1 - data.segment_length).all()  # a segment after t
    assert torch.equal(pairs["action"][:, 0], t.float())
    # On the line z_t + (z_{t+k} - z_t) / k: the first coordinate is t + 1 whatever k, the second t^2 + 2 t + k.
    torch.testing.assert_close(pairs["z_target"][:, 0], t + 1.0)
    k = pairs["z_target"][:, 1] - t**2 - 2 * t
    torch.testing.assert_close(k, k.round())
    assert set(k.round().long().tolist()) == {1, 2, 3}
    # For a multi-step IDM: the latent k steps ahead itself, and that k.
    torch.testing.assert_close(pairs["offset"].float(), k.round())
    torch.testing.assert_close(pairs["z_ahead"], data.latents[t + pairs["offset"]])
    everywhere = data.sample_lookahead_pairs(400, 1, successful_only=False, generator=torch.Generator().manual_seed(1))
    from_failed = ~data.success[torch.searchsorted(data.starts, everywhere["z_t"][:, 0].long(), right=True) - 1]
    assert from_failed.any() and not from_failed.all()
    torch.testing.assert_close(everywhere["z_target"], data.latents[everywhere["z_t"][:, 0].long() + 1])
    with pytest.raises(ValueError, match="max_lookahead"):
        data.sample_lookahead_pairs(4, data.segment_length + 1, successful_only=True)
    # label="mean": the mean of a_t .. a_{t+k-1}, here t + (k - 1) / 2, on the same pairs as the default.
    mean = data.sample_lookahead_pairs(400, 3, successful_only=True, generator=torch.Generator().manual_seed(0),
                                       label="mean")
    torch.testing.assert_close(mean["z_target"], pairs["z_target"])
    torch.testing.assert_close(mean["action"][:, 0], t + (pairs["offset"].float() - 1) / 2)
    with pytest.raises(ValueError, match="label"):
        data.sample_lookahead_pairs(4, 3, successful_only=True, label="last")


def test_medoid_is_the_most_central_point():
    points = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.4, 0.1], [5.0, 5.0]])
    assert torch.equal(medoid(points), points[2])


def test_latents_from_frames_in_memory_equal_latents_read_episode_by_episode(point_dataset):
    from lerobot_hdflow.latent_dataset import EpisodeFrames, training_keys

    meta = LeRobotDatasetMetadata(point_dataset.repo_id, root=point_dataset.root)
    config = HDFlowConfig(**TINY_POLICY_KWARGS)
    policy = make_policy(config, ds_meta=meta).eval()
    frames = EpisodeFrames.load(config, meta, meta.stats, training_keys(config))
    streamed = build_latent_dataset(policy.world_model, config, meta, meta.stats, "cpu")
    in_memory = build_latent_dataset(policy.world_model, config, meta, meta.stats, "cpu", episode_frames=frames)
    torch.testing.assert_close(in_memory.latents, streamed.latents)
    torch.testing.assert_close(in_memory.goals, streamed.goals)


def test_video_dataset_needs_loader_windows_with_a_clear_error(dataset_factory):
    import pytest

    data = dataset_factory("video_windows", with_image=True, video=True, num_success=2, num_failed=1)
    meta = LeRobotDatasetMetadata(data.repo_id, root=data.root)
    with pytest.raises(ValueError, match=r"videos.*--policy\.stage1_windows=loader"):
        make_policy(HDFlowConfig(**TINY_POLICY_KWARGS), ds_meta=meta)
    policy = make_policy(HDFlowConfig(**TINY_POLICY_KWARGS, stage1_windows="loader"), ds_meta=meta)
    assert policy.config.observation_delta_indices is not None
