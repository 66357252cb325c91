"""HDFlow policy: orchestrates the world model, the planners and MPC inference (paper Algorithms 1 and 2).

The components are plain torch modules built from the config: `WorldModel` (RSSM, decoder, contrastive
head, inverse dynamics), `HighLevelPlanner` (subgoals), `LowLevelPlanner` (dense segments, or the whole
trajectory for the flat `fd` variant), `EnergyModel` and `ManifoldProjector`. This class only wires them.

Training (Algorithm 1). `forward` trains the world model on LeRobot's windowed batches in stage 1 and the
planners on batches drawn from the static latent dataset (latent_dataset.py) in stage 2. The stage follows
`config.training_stage` and the persistent optimiser-step counter `training_step` (advanced by `update`,
which lerobot-train calls after each optimiser step), so `--resume=true` continues in the right stage; the
static dataset is (re)built from `dataset_meta` at the first stage-2 forward after a switch or a resume.

Inference (Algorithm 2; paper-notes item 8). `select_action` filters the RSSM with each observation,
replans when needed (see `HDFlowConfig`), and returns a_t = IDM(z_t, z_{t+1}) along the planned segment. The
planners sample with the EMA of their stage-2 weights (`planning_networks`; weight_average.py).
The goal latent comes from the observation's goal keys (``observation.goal.*``) when present, else from the
per-task goal latents stored in the checkpoint (looked up by the batch's ``task`` string).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from contextvars import ContextVar
from importlib.resources import files

import torch
from huggingface_hub import ModelCard, ModelCardData
from safetensors.torch import load_file as load_safetensors_file
from torch import Tensor, nn

from lerobot.policies.pretrained import PreTrainedPolicy, _build_card_context
from lerobot.utils.constants import ACTION
from lerobot.utils.device_utils import resolve_safetensors_device

from .configuration_hdflow import HDFlowConfig
from .energy_model import EnergyModel, energy_contrastive_loss
from .high_level_planner import HighLevelPlanner
from .latent_dataset import (
    EpisodeFrames,
    LatentDataset,
    LatentStandardizer,
    build_latent_dataset,
    check_no_videos,
    check_training_data,
    training_keys,
)
from .low_level_planner import LowLevelPlanner, retime_segment
from .manifold_projection import ManifoldProjector
from .weight_average import WeightAverage
from .world_model import WorldModel

logger = logging.getLogger(__name__)

STAGE_WORLD_MODEL, STAGE_PLANNER = 1, 2
# State-dict entries that stage 2 fits (planners, energy model, latent standardiser, manifold bank, goal latents).
STAGE_2_STATE_PREFIXES = ("high_level.", "low_level.", "energy_model.", "planner_ema.", "planner_latents.", "projector.",
                          "task_goals")
PLANNER_EMA_PREFIX = "planner_ema."
# True while `HDFlowPolicy.from_pretrained` constructs a policy whose weights it loads from a checkpoint next.
_LOADING_CHECKPOINT: ContextVar[bool] = ContextVar("hdflow_loading_checkpoint", default=False)


def make_world_model(config: HDFlowConfig, from_checkpoint: bool = False) -> WorldModel:
    """The world model of `config`. With `from_checkpoint` (weights are loaded next) a DINOv2 backbone is built from
    the stored `config.dinov2_config`; otherwise its pretrained weights are loaded from `config.dinov2_path` (local
    directory or HF cache) and their config is stored in `config.dinov2_config` for the checkpoint."""
    world_model = WorldModel(
        {k: tuple(ft.shape) for k, ft in config.world_model_input_features.items()},
        config.action_feature.shape[0],
        use_rssm=config.use_rssm, action_conditioned=config.action_conditioned,
        stoch_vars=config.stoch_num_vars, stoch_classes=config.stoch_num_classes, deter_dim=config.deter_dim,
        hidden_dim=config.wm_hidden_dim, unimix=config.unimix, embed_dim=config.embed_dim,
        rgb_backbone=config.vision_backbone, dinov2_model=config.dinov2_path,
        dinov2_config=config.dinov2_config if from_checkpoint else None,
        finetune_dinov2=config.finetune_vision_backbone, dinov2_image_size=config.dinov2_image_size,
        cnn_channels=config.cnn_channels, cnn_image_size=config.cnn_image_size,
        decoder_image_size=config.decoder_image_size, recon_reduction=config.recon_reduction,
        free_nats=config.kl_free_nats, kl_dyn_scale=config.kl_dyn_scale, kl_rep_scale=config.kl_rep_scale,
        lambda_wm=config.lambda_wm, lambda_idm=config.lambda_idm, lambda_contrastive=config.contrastive_weight,
        contrastive_dim=config.contrastive_projection_dim, contrastive_temperature=config.contrastive_temperature,
        idm_hidden_dim=config.idm_hidden_dim, idm_num_layers=config.idm_num_layers,
        idm_max_offset=config.idm_lookahead if config.idm_target == "ahead" else None,
        idm_successful_only=config.idm_episodes == "successful",
        goal_warmup_steps=config.goal_warmup_steps,
    )  # fmt: skip
    if world_model.encoder.dinov2 is not None:
        config.dinov2_config = world_model.encoder.dinov2.backbone_config_dict()
    return world_model


def _transformer_sizes(config: HDFlowConfig) -> dict:
    return {"num_layers": config.planner_num_layers, "num_heads": config.planner_num_heads,
            "hidden_dim": config.planner_hidden_dim}


def _schedule(config: HDFlowConfig) -> dict:
    return {"num_train_steps": config.num_train_timesteps, "num_inference_steps": config.num_inference_steps,
            "beta_start": config.beta_start, "beta_end": config.beta_end}


def make_high_level_planner(config: HDFlowConfig, latent_dim: int) -> HighLevelPlanner:
    return HighLevelPlanner(
        latent_dim, config.plan_length, generator=config.high_level_generator, **_transformer_sizes(config),
        **_schedule(config), cfg_dropout=config.cfg_dropout, cfg_scale=config.cfg_scale,
        ebm_scale=config.ebm_guidance_scale, projection_window=tuple(config.projection_window),
        projection_denoiser=config.projection_denoiser, projection_loss_source=config.projection_loss,
        flow_ode_method=config.ode_solver, flow_ode_steps=config.ode_steps, flow_ode_rtol=config.ode_rtol,
        flow_ode_atol=config.ode_atol, flow_ode_max_evals=config.ode_max_evals, prediction_type=config.prediction_type,
    )


def make_low_level_planner(config: HDFlowConfig, latent_dim: int) -> LowLevelPlanner:
    # The flat `fd` variant generates the whole K*H trajectory towards the goal with this same module.
    length = config.subgoal_interval if config.has_high_level else config.plan_length
    return LowLevelPlanner(
        latent_dim, length, generator=config.low_level_generator, **_transformer_sizes(config),
        ode_method=config.ode_solver, ode_steps=config.ode_steps, ode_rtol=config.ode_rtol,
        ode_atol=config.ode_atol, ode_max_evals=config.ode_max_evals, source=config.low_level_source,
        held_start_noise=config.held_start_noise, prediction_type=config.prediction_type,
        flow_prediction=config.low_level_flow_prediction, **_schedule(config),
    )


def rms_distance(a: Tensor, b: Tensor) -> Tensor:
    """Root-mean-square difference per latent dimension, (B, D) x (B, D) -> (B,)."""
    return (a - b).square().mean(dim=-1).sqrt()


class HDFlowPolicy(PreTrainedPolicy):
    """Hierarchical Diffusion-Flow planning policy (see the module docstring and `HDFlowConfig`)."""

    config_class = HDFlowConfig
    name = "hdflow"

    def __init__(self, config: HDFlowConfig, dataset_stats=None, dataset_meta=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.dataset_stats = dataset_stats
        self.dataset_meta = dataset_meta
        # Per-episode success flags of the training dataset (None without one, e.g. in lerobot-eval).
        self._success_table = None if dataset_meta is None else check_training_data(dataset_meta, config)
        if dataset_meta is not None and config.stage1_windows_from_memory and config.training_stage != "planner":
            check_no_videos(dataset_meta, training_keys(config))
        if dataset_meta is not None and config.training_stage == "planner" and config.pretrained_path is None:
            raise ValueError(
                "training_stage='planner' trains the planners on a frozen, already trained world model: give the "
                "stage-1 checkpoint with --policy.path=<run>/checkpoints/<step>/pretrained_model (or train both "
                "stages with --policy.training_stage=both)."
            )

        self.world_model = make_world_model(config, from_checkpoint=_LOADING_CHECKPOINT.get())
        latent_dim = self.world_model.latent_dim
        self.high_level = make_high_level_planner(config, latent_dim) if config.has_high_level else None
        self.low_level = make_low_level_planner(config, latent_dim)
        self.energy_model = None
        if config.use_ebm_guidance:
            self.energy_model = EnergyModel(
                latent_dim, config.ebm_num_layers, config.ebm_num_heads, config.ebm_hidden_dim,
                max_subgoals=config.plan_length,
            )
        # The weights the policy plans with: an EMA of the stage-2 networks (None: their live weights).
        self.planner_ema = None
        if config.planner_ema_decay > 0:
            self.planner_ema = WeightAverage(self.stage2_networks(), config.planner_ema_decay)
        # The planners' coordinates (fitted at stage 2; identity before, or when switched off).
        self.planner_latents = LatentStandardizer(latent_dim)
        self.projector = None
        if config.use_manifold_projection:
            self.projector = ManifoldProjector(config.plan_length, latent_dim, config.manifold_k,
                                               config.manifold_variance)
        # Optimiser steps taken (persistent: a resumed run continues in the right stage).
        self.register_buffer("training_step", torch.zeros((), dtype=torch.long))
        # Goal latent per task of `config.goal_tasks` (medoid of its successful episodes' goal latents).
        self.register_buffer("task_goals", torch.zeros(len(config.goal_tasks), latent_dim))
        if config.training_stage == "planner":
            self._freeze_world_model()
        self._latent_data: LatentDataset | None = None
        self._warned_untrained = False
        self._world_model_terms_logged = False  # this process has logged stage-1 terms (see _enter_planner_stage)
        self._episode_frames: EpisodeFrames | None = None  # stage-1 windows from memory
        self.reset()

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, **kwargs):
        """LeRobot's checkpoint loader. The DINOv2 backbone (if any) is built from the checkpoint's stored
        `dinov2_config` and gets its weights from the checkpoint, so no DINOv2 weights need to be in the HF cache."""
        token = _LOADING_CHECKPOINT.set(True)
        try:
            return super().from_pretrained(pretrained_name_or_path, **kwargs)
        finally:
            _LOADING_CHECKPOINT.reset(token)

    @classmethod
    def _load_as_safetensor(cls, model, model_file, map_location, strict):
        """LeRobot's weight loading, except for two kinds of checkpoint whose state lacks entries of this policy:
        stage 2 on a stage-1 checkpoint, whose planners were never trained (no goal latents yet), takes only the
        world model's weights and the planners stay as this config builds them (stage-2 variants, e.g. another
        subgoal interval or count, then share one world model); a checkpoint saved before the planners' EMA
        existed loads without it and plans with its live weights until stage 2 updates the average."""
        stored = load_safetensors_file(model_file, device=resolve_safetensors_device(map_location))
        if model.config.training_stage == "planner" and not model.planners_trained:
            stored = {k: v for k, v in stored.items() if not k.startswith(STAGE_2_STATE_PREFIXES)}
            may_miss, expected = STAGE_2_STATE_PREFIXES, "a stage-1 checkpoint of this policy's world model"
        elif model.planner_ema is not None and not any(k.startswith(PLANNER_EMA_PREFIX) for k in stored):
            may_miss, expected = (PLANNER_EMA_PREFIX,), "a checkpoint of this policy"
        else:
            return super()._load_as_safetensor(model, model_file, map_location, strict)
        fix = "Stage-1 settings (sizes, inputs, idm_target) must match the checkpoint's."
        own = model.state_dict()  # the world model's shapes are fixed by stage-1 settings (the planners' may vary)
        resized = [k for k, v in stored.items() if k.startswith("world_model.") and k in own and own[k].shape != v.shape]
        if resized:
            raise ValueError(f"{model_file} is not {expected}: other shapes {resized[:5]}. {fix}")
        missing, unexpected = model.load_state_dict(stored, strict=False)
        missing = [k for k in missing if not k.startswith(may_miss)]
        if missing or unexpected:
            raise ValueError(f"{model_file} is not {expected}: missing {missing[:5]}, unexpected {unexpected[:5]}. {fix}")
        return model

    # ------------------------------------------------------------------ LeRobot contract
    def get_optim_params(self) -> list:
        return [p for p in self.parameters() if p.requires_grad]

    def reset(self) -> None:
        """Clear the MPC state (filter state, plan, goal); call at every environment reset."""
        self._filter_state: dict[str, Tensor] | None = None
        self._prev_action: Tensor | None = None
        self._latent: Tensor | None = None
        self._goal: Tensor | None = None
        self._plan_start: Tensor | None = None  # latent the segment starts from (B, D)
        self._segment: Tensor | None = None  # planned latents (B, H, D)
        self._subgoal: Tensor | None = None  # latent the segment leads to (B, D)
        self._steps_done: Tensor | None = None  # actions executed since each row's last high-level plan (B,)
        self._segment_step: Tensor | None = None  # actions executed along each row's current segment (B,)

    def update(self) -> None:
        """Called by lerobot-train after every optimiser step (advances the step counter and, in stage 2, the EMA)."""
        if self.planner_ema is not None and self.stage == STAGE_PLANNER and self._latent_data is not None:
            self.planner_ema.update(self.stage2_networks())
        self.training_step += 1

    def stage2_networks(self) -> dict[str, nn.Module]:
        """The stage-2 networks the planners' EMA averages, by name (the high level and the energy model where the
        variant has them; with idm_ema also the IDM that stage 2 refits)."""
        networks = {"high_level": self.high_level, "low_level": self.low_level, "energy_model": self.energy_model}
        if self.config.idm_ema:
            networks["inverse_dynamics"] = self.world_model.inverse_dynamics
        return {name: net for name, net in networks.items() if net is not None}

    def planning_networks(self) -> dict[str, nn.Module]:
        """The stage-2 networks inference plans with: their EMA once stage 2 has updated it, else the live ones."""
        live = self.stage2_networks()
        return live if self.planner_ema is None else self.planner_ema.networks(live)

    def acting_inverse_dynamics(self) -> nn.Module:
        """The IDM actions come from: its EMA with idm_ema (once stage 2 has updated it), else the world model's."""
        return self.planning_networks().get("inverse_dynamics", self.world_model.inverse_dynamics)

    @property
    def stage(self) -> int:
        if self.config.training_stage == "world_model":
            return STAGE_WORLD_MODEL
        if self.config.training_stage == "planner":
            return STAGE_PLANNER
        return STAGE_WORLD_MODEL if int(self.training_step) < self.config.world_model_steps else STAGE_PLANNER

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """Stage-1 loss on the batch, or stage-2 planner loss on as many static-dataset samples."""
        if self.stage == STAGE_WORLD_MODEL:
            loss, terms = self._world_model_loss(batch)
            self._world_model_terms_logged = True
        else:
            loss, terms = self._planner_loss(self._batch_size(batch))
        terms["stage"] = float(self.stage)
        return loss, terms

    # ------------------------------------------------------------------ stage 1
    def _world_model_loss(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, dict]:
        cfg = self.config
        obs_keys = list(cfg.world_model_input_features)
        steps = cfg.sequence_length
        for key in obs_keys:
            if key not in batch:
                raise KeyError(f"The batch has no '{key}', an input feature of this policy.")
            shape = tuple(cfg.world_model_input_features[key].shape)
            if tuple(batch[key].shape[-len(shape):]) != shape:
                raise ValueError(f"'{key}' has shape {tuple(batch[key].shape)}; this policy's feature is {shape} "
                                 "per frame. Train on a dataset with the features the config names.")
        feature_dims = len(cfg.world_model_input_features[obs_keys[0]].shape)
        if batch[obs_keys[0]].dim() == feature_dims + 1:  # single frames: windows from memory
            obs_seq, actions, pad_mask, goal_obs = self._windows_from_memory(batch)
        else:
            obs_seq, actions, pad_mask, goal_obs = self._windows_from_batch(batch)
        success = self._episode_success(batch)
        return self.world_model.loss(obs_seq, actions, pad_mask, goal_obs, success)

    def _windows_from_batch(self, batch: Mapping[str, Tensor]) -> tuple[dict, Tensor, Tensor, dict]:
        """(obs_seq, actions, pad_mask, goal_obs) of LeRobot's windowed batch (observation_delta_indices)."""
        cfg = self.config
        obs_keys, steps = list(cfg.world_model_input_features), cfg.sequence_length
        for key in obs_keys:
            if batch[key].dim() < 2 or batch[key].shape[1] != steps + 1:
                raise ValueError(
                    f"'{key}' has shape {tuple(batch[key].shape)}; stage 1 expects (B, sequence_length + 1 = "
                    f"{steps + 1}, ...) windows from LeRobot's loader (observation_delta_indices), or single "
                    "frames with their `index` (stage1_windows=memory)."
                )
        obs_seq = {k: batch[k][:, :steps] for k in obs_keys}
        if cfg.goal_features:
            goal_obs = {target: batch[key][:, 0] for key, target in cfg.goal_features.items()}
        else:
            # The extra far-future index, clamped by LeRobot to the episode's final frame.
            goal_obs = {k: batch[k][:, steps] for k in obs_keys}
        actions = batch[ACTION]
        pad_mask = batch.get(f"{obs_keys[0]}_is_pad")
        if pad_mask is None:
            pad_mask = torch.zeros(actions.shape[:2], dtype=torch.bool, device=actions.device)
        else:
            pad_mask = pad_mask[:, :steps].bool()
        return obs_seq, actions, pad_mask, goal_obs

    def _windows_from_memory(self, batch: Mapping[str, Tensor]) -> tuple[dict, Tensor, Tensor, dict]:
        """The stage-1 windows starting at the batch's frames, cut from the dataset held in memory."""
        cfg = self.config
        if "index" not in batch:
            raise KeyError(
                "Stage 1 got single frames without their dataset `index`: windows from memory start at each "
                "sample's index. Pass LeRobot's batches unchanged, or use --policy.stage1_windows=loader."
            )
        if self._episode_frames is None:
            if self.dataset_meta is None:
                raise RuntimeError("Stage-1 windows from memory need the training dataset (`dataset_meta`, "
                                   "which lerobot-train passes through make_policy).")
            self._episode_frames = EpisodeFrames.load(cfg, self.dataset_meta, self.dataset_stats,
                                                      training_keys(cfg))
        device = batch["index"].device
        frames, pad, last = self._episode_frames.windows(batch["index"].reshape(-1), cfg.sequence_length)
        obs_keys = list(cfg.world_model_input_features)
        obs_seq = {k: frames[k].to(device) for k in obs_keys}
        if cfg.goal_features:
            goal_obs = {target: frames[key][:, 0].to(device) for key, target in cfg.goal_features.items()}
        else:
            goal_obs = {k: self._episode_frames.frames[k][last].to(device) for k in obs_keys}
        return obs_seq, frames[ACTION].to(device), pad.to(device), goal_obs

    def _episode_success(self, batch: Mapping[str, Tensor]) -> Tensor:
        """(B,) bool success flags: the batch's own `success_key` when present (raw dataset batches), else
        looked up by `episode_index` (LeRobot's preprocessor drops non-observation features)."""
        key = self.config.success_key
        if key in batch:
            return batch[key].reshape(batch[ACTION].shape[0], -1)[:, 0].bool()
        if "episode_index" not in batch or self._success_table is None:
            raise KeyError(
                f"The batch has no success flag '{key}' (nor an episode_index to look it up in the training "
                "dataset). HDFlow trains on episodes flagged as successful or failed: add that per-frame bool "
                "feature to the dataset, or name yours with --policy.success_key=<feature>."
            )
        device = batch[ACTION].device
        return self._success_table.to(device)[batch["episode_index"].long().reshape(-1).to(device)]

    # ------------------------------------------------------------------ stage 2
    @staticmethod
    def _batch_size(batch: Mapping[str, Tensor]) -> int:
        for value in batch.values():
            if isinstance(value, Tensor) and value.dim() > 0:
                return value.shape[0]
        raise ValueError("Cannot infer the batch size: the batch holds no tensor.")

    def _enter_planner_stage(self) -> None:
        """Freeze the world model and build the static latent dataset, goal latents and manifold bank."""
        if self.dataset_meta is None:
            raise RuntimeError(
                "Stage 2 builds its static latent dataset from the training dataset, but this policy was "
                "constructed without `dataset_meta` (lerobot-train passes it through make_policy)."
            )
        self._freeze_world_model()
        device = self.training_step.device
        logger.info("HDFlow stage 2: world model frozen; building the static latent dataset.")
        if self._world_model_terms_logged:
            logger.info(
                "HDFlow stage 2 logs the planner terms only; lerobot-train's log keeps the meters of the stage-1 "
                "terms (wm, recon, kl, idm, contrastive, ...) it has seen and prints them as 0.000 from here on: "
                "they are not computed in stage 2."
            )
        data = build_latent_dataset(self.world_model, self.config, self.dataset_meta, self.dataset_stats, device,
                                    episode_frames=self._episode_frames)
        tasks = [str(t) for t in self.dataset_meta.tasks.index]
        if len(tasks) < data.task_goals.shape[0]:
            raise ValueError(f"The dataset's task table lists {len(tasks)} tasks but episodes use "
                             f"{data.task_goals.shape[0]}.")
        has_goal = data.task_has_goal.tolist()
        self.config.goal_tasks = [task for task, ok in zip(tasks, has_goal, strict=False) if ok]
        self.task_goals = data.task_goals[data.task_has_goal].clone()
        if self.config.standardize_planner_latents:  # the frozen world model gives the same fit on a resume
            self.planner_latents.fit(data.latents)
        if self.projector is not None:
            self.projector.set_bank(self.planner_latents(data.manifold_bank(self.config.manifold_bank_size)))
        self._latent_data = data

    def _freeze_world_model(self) -> None:
        """Stage 2 trains on frozen latents; the IDM head alone keeps training when it is refit (idm_lookahead > 1)."""
        self.world_model.requires_grad_(False)
        if self.config.idm_lookahead > 1:
            self.world_model.inverse_dynamics.requires_grad_(True)

    def _planner_loss(self, batch_size: int) -> tuple[Tensor, dict]:
        """L_planner and its terms. Only the terms of components this variant has are logged (fd: no hl_loss, no
        projection_loss; without an energy model: no ebm_loss), so the logged keys depend on the config alone
        and are the same at every step and on every rank (LeRobot averages each key over the log window and
        reduces it across processes)."""
        if self._latent_data is None:
            self._enter_planner_stage()
        cfg, data, to_planner = self.config, self._latent_data, self.planner_latents
        weighted: dict[str, tuple[float, Tensor]] = {}  # term -> (lambda, value)
        diagnostics: dict[str, Tensor] = {}
        plans = {k: to_planner(v) for k, v in data.sample_plans(batch_size).items()}
        if self.high_level is None:
            # Flat diffusion: the whole dense trajectory from z_start towards the goal.
            weighted["ll_loss"] = (cfg.lambda_ll, self.low_level.loss(plans["plan"], plans["z_start"], plans["z_goal"]))
        else:
            projector = self.projector if cfg.lambda_proj > 0 else None
            hl_loss, extras = self.high_level.loss(plans["plan"], None, plans["z_start"], plans["z_goal"],
                                                   projector=projector)
            weighted["hl_loss"] = (cfg.lambda_hl, hl_loss)
            segments = {k: to_planner(v) for k, v in data.sample_segments(batch_size).items()}
            weighted["ll_loss"] = (cfg.lambda_ll, self.low_level.loss(segments["segment"], segments["z_start"],
                                                                      segments["z_end"]))
            if "projection_loss" in extras:
                weighted["projection_loss"] = (cfg.lambda_proj, extras["projection_loss"])
        if self.energy_model is not None:
            failed = {k: to_planner(v) for k, v in data.sample_plans(batch_size, successful=False).items()}
            e_pos = self.energy_model(plans["plan"], None, plans["z_start"], plans["energy_goal"])
            e_neg = self.energy_model(failed["plan"], None, failed["z_start"], failed["energy_goal"])
            weighted["ebm_loss"] = (cfg.lambda_ebm, energy_contrastive_loss(e_pos, e_neg))
            diagnostics.update(energy_success=e_pos.mean(), energy_failure=e_neg.mean())
        if cfg.idm_lookahead > 1:
            # Raw latents, as the IDM reads them at inference; no other network sees this term, so it needs no weight.
            pairs = data.sample_lookahead_pairs(cfg.idm_lookahead_batch_size, cfg.idm_lookahead,
                                                cfg.idm_episodes == "successful", label=cfg.idm_lookahead_label)
            ahead = cfg.idm_target == "ahead"
            error = self.world_model.inverse_dynamics.squared_error(
                pairs["z_t"], pairs["z_ahead" if ahead else "z_target"], pairs["action"],
                pairs["offset"] if ahead else None)
            weighted["idm_lookahead_loss"] = (1.0, error.mean())
        loss = sum(weight * value for weight, value in weighted.values())
        logged = {"loss": loss, **{k: v for k, (_, v) in weighted.items()}, **diagnostics}
        values = torch.stack([v.detach().float() for v in logged.values()]).tolist()  # one host sync
        return loss, dict(zip(logged, values, strict=True))

    # ------------------------------------------------------------------ inference (MPC)
    def _observe(self, batch: Mapping[str, Tensor]) -> Tensor:
        """Filter the batch's observation into the RSSM state; returns the current latent (B, D)."""
        # Missing keys are left for the encoder's check, which names them and the keys it expects.
        obs = {k: batch[k] for k in self.config.world_model_input_features if k in batch}
        batch_size = self._batch_size(batch)
        if self._filter_state is None:
            self._filter_state = self.world_model.initial_state(batch_size)
        elif self._latent is not None and self._latent.shape[0] != batch_size:
            raise ValueError(f"Batch size changed from {self._latent.shape[0]} to {batch_size} within an "
                             "episode; call policy.reset() when the environments reset.")
        self._filter_state = self.world_model.observe_step(self._filter_state, obs, self._prev_action)
        self._latent = self.world_model.latent(self._filter_state)
        return self._latent

    def _goal_latent(self, batch: Mapping[str, Tensor], batch_size: int) -> Tensor:
        cfg = self.config
        if cfg.goal_features and all(k in batch for k in cfg.goal_features):
            return self.world_model.encode_goal({target: batch[k] for k, target in cfg.goal_features.items()})
        if not self.planners_trained:
            # Before stage 2 there are no task goal latents; the untrained planners plan towards a zero latent
            # (see _warn_untrained_planners): an evaluation then measures untrained planners, it does not crash.
            return self.task_goals.new_zeros(batch_size, self.task_goals.shape[1])
        tasks = batch.get("task")
        if isinstance(tasks, str):
            tasks = [tasks] * batch_size
        if tasks is None or any(t not in cfg.goal_tasks for t in tasks):
            if len(cfg.goal_tasks) == 1:
                if tasks is not None:
                    logger.warning(f"Task {tasks[0]!r} is not one the policy was trained on; using the goal of "
                                   f"its only training task {cfg.goal_tasks[0]!r}.")
                return self.task_goals[0].expand(batch_size, -1)
            raise ValueError(
                f"Cannot pick a goal: the observation's task {tasks!r} is not one of the policy's training "
                f"tasks {cfg.goal_tasks}, and it carries no goal keys ({cfg.goal_key_prefix}*)."
            )
        index = torch.tensor([cfg.goal_tasks.index(t) for t in tasks], device=self.task_goals.device)
        return self.task_goals[index]

    @property
    def planners_trained(self) -> bool:
        """Whether stage 2 has started: it stores the task goal latents and the manifold bank (both saved in the
        checkpoint). Before that, e.g. in an in-training evaluation during stage 1, the policy still acts."""
        return len(self.config.goal_tasks) > 0

    def _warn_untrained_planners(self) -> None:
        if self._warned_untrained:
            return
        self._warned_untrained = True
        logger.warning(
            f"HDFlow acts before its planners were trained (stage 2 has not run yet; with training_stage=both it "
            f"starts after step {self.config.world_model_steps}, this policy is at step {int(self.training_step)}): the high- and "
            "low-level planners and the energy model are untrained, the goal is a placeholder zero latent unless "
            "the observation carries goal keys, and the manifold projection is skipped (its bank is built at "
            "stage 2). An evaluation now measures untrained planners, not HDFlow."
        )

    def _plan(self, rows: Tensor) -> None:
        """Replan the given rows from their current latent: subgoals, then the segment to the first one."""
        z_start = self._latent[rows]
        start, goal = self.planner_latents(z_start), self.planner_latents(self._goal[rows])
        if not self.planners_trained:
            self._warn_untrained_planners()
        nets = self.planning_networks()
        if self.high_level is None:
            segment = self.planner_latents.inverse(nets["low_level"].sample(start, goal)[:, : self.config.subgoal_interval])
        else:
            projector = self.projector if self.planners_trained else None
            subgoals = nets["high_level"].sample(start, goal, energy_model=nets.get("energy_model"),
                                                 ebm_scale=self.config.ebm_guidance_scale, projector=projector)
            segment = self.planner_latents.inverse(nets["low_level"].sample(start, subgoals[:, 0]))
        if self._segment is None:
            b, (h, d) = self._latent.shape[0], segment.shape[1:]
            self._segment = segment.new_zeros(b, h, d)
            self._plan_start = segment.new_zeros(b, d)
            self._subgoal = segment.new_zeros(b, d)
            self._steps_done = torch.zeros(b, dtype=torch.long, device=segment.device)
            self._segment_step = torch.zeros_like(self._steps_done)
        self._store_segment(rows, z_start, segment)
        if self.high_level is not None:
            self._subgoal[rows] = self.planner_latents.inverse(subgoals[:, 0])
        self._steps_done[rows] = 0

    def _store_segment(self, rows: Tensor, z_start: Tensor, segment: Tensor) -> None:
        self._segment[rows] = segment
        self._plan_start[rows] = z_start
        self._segment_step[rows] = 0

    def _replan_segments(self, rows: Tensor) -> None:
        """Low level only: a new segment from the rows' current latent towards their current first subgoal."""
        z_start, to_planner = self._latent[rows], self.planner_latents
        segment = self.planning_networks()["low_level"].sample(to_planner(z_start), to_planner(self._subgoal[rows]))
        segment = to_planner.inverse(segment)
        if self.config.segment_clock == "subgoal":
            segment = retime_segment(z_start, segment, self.config.subgoal_interval - self._steps_done[rows])
        self._store_segment(rows, z_start, segment)

    def _rows_to_replan_segment(self) -> Tensor:
        interval = self.config.segment_replan_interval
        if interval is None or self._segment is None:
            return torch.zeros(self._latent.shape[0], dtype=torch.bool, device=self._latent.device)
        return self._segment_step >= interval

    def _rows_to_replan(self) -> Tensor:
        cfg = self.config
        b = self._latent.shape[0]
        if self._segment is None:
            return torch.ones(b, dtype=torch.bool, device=self._latent.device)
        replan = self._steps_done >= cfg.effective_replan_interval
        if cfg.subgoal_reached_distance is not None:
            replan |= rms_distance(self._latent, self._segment[:, -1]) < cfg.subgoal_reached_distance
        if cfg.plan_drift_distance is not None:
            step = self._segment_step
            done = step.clamp(min=1) - 1
            expected = torch.where((step > 0)[:, None], self._segment[torch.arange(b), done], self._plan_start)
            replan |= rms_distance(self._latent, expected) > cfg.plan_drift_distance
        return replan

    def _idm_inputs(self, steps: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
        """(z_t, z_{t+1}, None) for the next action of each row, `steps` actions into its segment; with
        idm_target_offset k, z_{t+1} = z_t + (z_{t+k} - z_t) / k, k shortened where the segment ends sooner
        (idm_target "ahead": (z_t, z_{t+k}, k))."""
        if self.config.idm_current_latent == "filtered":
            z_now = self._latent
        else:
            rows = torch.arange(self._segment.shape[0], device=self._segment.device)
            z_now = torch.where((steps > 0)[:, None], self._segment[rows, (steps - 1).clamp(min=0)], self._plan_start)
        return z_now, *self._idm_target(z_now, steps)

    def _idm_target(self, z_now: Tensor, steps: Tensor) -> tuple[Tensor, Tensor | None]:
        """The latent the IDM reads as its target for rows `steps` actions into their segment, and how many steps
        ahead it is where the IDM reads that (idm_target "ahead"; else None; see _idm_inputs)."""
        rows = torch.arange(self._segment.shape[0], device=self._segment.device)
        ahead = (steps + self.config.idm_target_offset - 1).clamp(max=self._segment.shape[1] - 1)
        offset = ahead - steps + 1
        if self.config.idm_target == "ahead":
            return self._segment[rows, ahead], offset
        if self.config.idm_target_offset == 1:
            return self._segment[rows, steps], None
        return z_now + (self._segment[rows, ahead] - z_now) / offset.to(z_now.dtype)[:, None], None

    def _start_step(self, batch: Mapping[str, Tensor]) -> None:
        latent = self._observe(batch)
        if self._goal is None:
            self._goal = self._goal_latent(batch, latent.shape[0])

    @staticmethod
    def _outside_inference_mode(batch: Mapping) -> dict:
        """lerobot-eval calls the policy under torch.inference_mode(), but energy guidance needs autograd:
        the MPC step runs with inference mode off, on ordinary copies of the batch's inference tensors."""
        return {k: v.clone() if isinstance(v, Tensor) and v.is_inference() else v for k, v in batch.items()}

    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """One MPC step: filter, replan where needed, a_t = IDM(z_t, planned z_{t+1}) (B, action_dim)
        (IDM(z_t, planned z_{t+k}, k) with idm_target "ahead")."""
        with torch.inference_mode(False), torch.no_grad():
            self._start_step(self._outside_inference_mode(batch))
            replan = self._rows_to_replan()
            if bool(replan.any()):
                self._plan(torch.nonzero(replan).squeeze(1))
            new_segment = self._rows_to_replan_segment() & ~replan
            if bool(new_segment.any()):
                self._replan_segments(torch.nonzero(new_segment).squeeze(1))
            action = self.acting_inverse_dynamics()(*self._idm_inputs(self._segment_step))
            self._steps_done += 1
            self._segment_step += 1
            self._prev_action = action
            return action

    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """Filter the observation, plan from it and return the whole segment's actions (B, H, action_dim).

        The chunk is open loop after its first action (future filtered latents are unknown): action i
        maps planned latent i-1 (the current latent for i = 0) to planned latent i (or one step towards
        latent i + k - 1 with idm_target_offset k, or to that latent with idm_target "ahead"). The policy assumes the
        whole chunk is executed before the next call.
        """
        with torch.inference_mode(False), torch.no_grad():
            self._start_step(self._outside_inference_mode(batch))
            self._plan(torch.arange(self._latent.shape[0], device=self._latent.device))
            previous = torch.cat([self._latent[:, None], self._segment[:, :-1]], dim=1)
            targets, offsets = zip(*[self._idm_target(previous[:, i], torch.full_like(self._steps_done, i))
                                     for i in range(self._segment.shape[1])], strict=True)
            offset = None if offsets[0] is None else torch.stack(offsets, dim=1)
            actions = self.acting_inverse_dynamics()(previous, torch.stack(targets, dim=1), offset)
            self._steps_done[:] = self._segment.shape[1]
            self._segment_step[:] = self._segment.shape[1]
            self._prev_action = actions[:, -1]
            return actions

    # ------------------------------------------------------------------ Hub
    def _segment_replanning_description(self) -> str:
        c = self.config
        if c.segment_replan_interval is None:
            return "no: each segment is followed until the high level re-plans"
        pace = (f"walked in the steps left until {c.subgoal_interval} steps after its subgoal was chosen"
                if c.segment_clock == "subgoal"
                else f"spanning {c.subgoal_interval} steps")
        return f"every {c.segment_replan_interval} step(s), from the current latent to the same subgoal, {pace}"

    def _planner_weights_description(self) -> str:
        if self.planner_ema is None:
            return "live weights (planner_ema_decay=0)"
        if not self.planner_ema.ready:
            return "live weights (their EMA starts with stage 2)"
        return f"EMA (decay up to {self.config.planner_ema_decay}) over {int(self.planner_ema.num_updates)} stage-2 steps"

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None
                            ) -> ModelCard:
        """LeRobot's model card, with HDFlow's own template (method, variant, stages, goals)."""
        c = self.config
        card_data = ModelCardData(
            license=license or "apache-2.0", library_name="lerobot", pipeline_tag="robotics",
            tags=sorted(set(tags or []) | {"robotics", "lerobot", model_type, "hdflow", "world-model", "planning"}),
            model_name=model_type, datasets=dataset_repo_id,
        )
        context = _build_card_context(cfg, dataset_meta, c.input_features, c.output_features)
        context["policy_repo_id"] = c.repo_id
        generators = {"diffusion": "DDPM diffusion transformer", "flow": "rectified-flow transformer"}
        encoders = "state MLPs" + (f", {c.vision_backbone} image encoder" if c.image_features else "")
        context["hdflow"] = {
            "variant": c.variant, "training_stage": c.training_stage, "world_model_steps": c.world_model_steps,
            "latent": (f"{c.stoch_num_vars}x{c.stoch_num_classes} categorical + {c.deter_dim} deterministic"
                       if c.use_rssm else "encoder features, no RSSM"),
            "encoders": encoders,
            "high_level": generators[c.high_level_generator] if c.has_high_level else "none (flat planner)",
            "low_level": (generators[c.low_level_generator] if c.has_high_level
                          else f"flat DDPM over the whole {c.plan_length}-step trajectory"),
            "num_subgoals": c.num_subgoals, "subgoal_interval": c.subgoal_interval, "cfg_scale": c.cfg_scale,
            "ebm": c.use_ebm_guidance, "ebm_scale": c.ebm_guidance_scale, "projection": c.use_manifold_projection,
            "manifold_k": c.manifold_k, "replan_interval": c.effective_replan_interval,
            "diffusion_steps": f"{c.num_train_timesteps} / {c.num_inference_steps}",
            "ode": f"{c.ode_solver}, {c.ode_steps} steps", "goal_tasks": c.goal_tasks, "success_key": c.success_key,
            "planner_weights": self._planner_weights_description(),
            "idm_targets": ("recorded consecutive latents (stage 1)" if c.idm_lookahead == 1 else
                            f"recorded consecutive latents (stage 1), refit in stage 2 on "
                            + ("targets towards the latent" if c.idm_target == "step" else
                               "the latent and its number of steps (a multi-step IDM),")
                            + f" up to {c.idm_lookahead} steps ahead"
                            + (", labelled with the mean action over those steps"
                               if c.idm_lookahead_label == "mean" else "")
                            + ("; actions come from its EMA" if c.idm_ema else "")),
            "segment_replanning": self._segment_replanning_description(),
            "idm_reads": ("the planned next latent" if c.idm_target_offset == 1 else
                          f"one step towards the planned latent {c.idm_target_offset} steps ahead"
                          if c.idm_target == "step" else f"the planned latent {c.idm_target_offset} steps ahead"),
        }
        template = files("lerobot_hdflow").joinpath("model_card_template.md").read_text(encoding="utf-8")
        # No card.validate(): it asks the Hub to check the metadata (offline runs must work); push_to_hub
        # uploads the card and the Hub validates it there.
        return ModelCard.from_template(card_data, template_str=template, **context)
