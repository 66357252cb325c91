"""Configuration of the HDFlow policy (Hierarchical Diffusion-Flow planning, ICML 2026).

Every default the paper states is the paper's value (Appendix "Implementation Details"); where the paper
leaves a choice open, or a default departs from it, README.md's "Choices the paper leaves open" says which
and why. Every loss weight and size is a field, so the paper's ablations are command-line flags
(``--policy.variant=hd``, ``--policy.use_ebm_guidance=false``, ...).
"""

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from lerobot_hdflow.diffusion import PREDICTION_TYPES
from lerobot_hdflow.low_level_planner import FLOW_PREDICTIONS
from lerobot_hdflow.ode_solvers import SAMPLE_PREDICTION_METHODS

VALID_VARIANTS = ("hdflow", "hd", "hf", "fd")
VALID_TRAINING_STAGES = ("both", "world_model", "planner")
VALID_ODE_SOLVERS = ("dopri5", "euler", "midpoint", "rk4")
VALID_VISION_BACKBONES = ("dinov2", "cnn")
VALID_LOW_LEVEL_SOURCES = ("gaussian", "held_start")
VALID_PROJECTION_LOSSES = ("tweedie", "sample")
VALID_IDM_CURRENT_LATENTS = ("filtered", "planned")
VALID_PROJECTION_DENOISERS = ("guided_sample", "reverse_step")
VALID_STAGE1_WINDOWS = ("memory", "loader")
VALID_IDM_EPISODES = ("all", "successful")
VALID_SEGMENT_CLOCKS = ("segment", "subgoal")
VALID_IDM_TARGETS = ("step", "ahead")
VALID_IDM_LOOKAHEAD_LABELS = ("first", "mean")

# Subgoal intervals H of the paper's Table "Task-dependent high-level planning subgoal intervals":
# each is the task's maximum episode length divided by K = 20 (paper-notes item 2).
PAPER_SUBGOAL_INTERVALS = {"one_leg": 35, "lamp": 55, "round_table": 75, "cabinet": 75}


@PreTrainedConfig.register_subclass("hdflow")
@dataclass
class HDFlowConfig(PreTrainedConfig):
    """Configuration of `HDFlowPolicy`.

    Inputs: any of ``observation.state``, ``observation.environment_state`` and
    ``observation.images.<camera>`` (RGB, or 1-channel depth images whose key ends in ``depth``);
    output ``action``. Keys starting with ``goal_key_prefix`` (default ``observation.goal.``) are goal
    observations, not inputs of the world model: ``observation.goal.state`` is the goal's
    ``observation.state`` and so on. The dataset needs a per-frame success flag (``success_key``, a bool
    feature constant over each episode).

    Training (Algorithm 1). ``training_stage="both"`` trains the world model for the first
    ``world_model_steps`` optimiser steps of ``lerobot-train``, then freezes it, builds the static latent
    dataset and trains the planners and the energy model for the remaining steps.
    ``"world_model"`` / ``"planner"`` train one stage only (the latter on a stage-1 checkpoint given with
    ``--policy.path``; its batches come from the static latent dataset, so LeRobot then loads single frames
    instead of stage-1 windows; from a checkpoint whose planners were never trained only the world model is
    loaded, so the planner settings, e.g. ``subgoal_interval`` and ``num_subgoals``, may differ from it).
    Stage-1 windows are ``sequence_length`` frames plus one far-future frame (``goal_offset``, clamped by
    LeRobot to the episode's last frame: the goal observation). The static
    dataset is built from all episodes of the training dataset (``--dataset.episodes`` is not seen by the
    policy). ``goal_tasks`` is filled in by stage 2 (the tasks whose goal latents the checkpoint holds).

    Variants (the paper's ablations): ``hdflow`` (diffusion subgoals, rectified-flow segments), ``hd``
    (diffusion at both levels), ``hf`` (flow at both levels), ``fd`` (flat diffusion over the whole
    dense K*H-step latent trajectory conditioned on (z_0, z_G), no hierarchy). Energy guidance and
    manifold projection act on the DDPM high level, so they default to on for hdflow/hd and off for
    hf/fd (asking for them with hf/fd is an error).

    Planner data (paper-notes items 2 and 6; see latent_dataset.py): subgoals every ``subgoal_interval``
    (H) steps, ``num_subgoals`` (K) slots; an episode (or the rest of it after a random start offset)
    with fewer subgoals fills the remaining slots with its last latent, so a plan always has K slots.
    The low-level planner's source distribution is ``low_level_source``: "gaussian" (standard rectified
    flow) or "held_start" (the literal reading: the segment held at its start latent, plus
    ``held_start_noise``; the default for a rectified-flow low level).

    Inference (Algorithm 2, paper-notes item 8): the high-level planner is re-run from the current
    filtered latent every ``replan_interval`` steps (default H), and earlier when the filtered latent is
    within ``subgoal_reached_distance`` of the first subgoal or farther than ``plan_drift_distance``
    from the planned latent (RMS distances per latent dimension; ``None`` switches a trigger off, which
    is the paper's plain Algorithm 2). ``segment_replan_interval`` (off by default) adds a cheap inner
    loop: every that many steps the low level alone re-plans the segment from the current filtered latent
    towards the same first subgoal (no high-level call), so the latents the IDM tracks start from where the
    robot really is. Such a segment still spans H steps, although the subgoal was H steps away only
    when the high level chose it; ``segment_clock="subgoal"`` (off by default: "segment") walks a segment
    re-planned j steps after its subgoal was chosen in the H - j steps the demonstrations took to get
    there (linear interpolation along the planned path, `retime_segment`). ``idm_current_latent`` says
    which latent is z_t in a_t = IDM(z_t, z_{t+1}): "filtered" (closed loop: the current filtered latent,
    z_{t+1} the planned next latent) or "planned" (open loop along the planned segment).
    ``idm_target_offset`` k > 1 (off by default) makes z_{t+1} the planned latent k steps ahead brought
    back to one step, z_t + (z_{t+k} - z_t) / k (the targets an IDM refit with ``idm_lookahead`` >= k
    was trained on); with ``idm_target="ahead"`` the IDM reads that latent itself and k, a_t = IDM(z_t, z_{t+k}, k).
    """

    # ----- Inputs / outputs -----
    n_obs_steps: int = 1
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,  # images stay in [0, 1]; the encoders normalise them
            "STATE": NormalizationMode.MEAN_STD,
            "ENV": NormalizationMode.MEAN_STD,
            # Standardised, not min-max: the IDM's MSE then weighs each action dimension by its own spread. Under
            # min-max the rotation parts span ~0.04 of the [-1, 1] range, the IDM fits them no better than noise
            # and the orientation target integrates every step's error (benchmarks/results/planner_fit.md:
            # 0.10 -> 0.05 rad per step along planned segments; closed_loop_probe.md: far less tilt).
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )
    # Lower bound on the standard deviations that MEAN_STD state/environment features are divided by, in the
    # dataset's units (see processor_hdflow.normalization_stats); 0 turns it off.
    state_std_floor: float = 0.01
    success_key: str = "episode_success"
    goal_key_prefix: str = "observation.goal."
    variant: str = "hdflow"
    training_stage: str = "both"
    world_model_steps: int = 50_000

    # ----- Stage 1: world model (RSSM, DreamerV3 layout; paper-notes item 1; see world_model.py) -----
    use_rssm: bool = True
    # False follows the paper's action-free recurrence h_{t+1} = f(h_t, z_t); True is Dreamer's f(h_t, z_t, a_t).
    action_conditioned: bool = False
    stoch_num_vars: int = 32
    stoch_num_classes: int = 32
    deter_dim: int = 1024
    wm_hidden_dim: int = 512
    embed_dim: int = 256  # per observation feature; e_t concatenates them
    unimix: float = 0.01
    vision_backbone: str = "dinov2"
    # Local directory or Hub repo id, loaded from the local Hub cache only (never downloaded at run time).
    dinov2_path: str = "facebook/dinov2-small"
    finetune_vision_backbone: bool = False
    # The DINOv2 backbone's transformers config (config.to_dict()), filled in when its pretrained weights are loaded
    # and saved in config.json: loading the checkpoint (--policy.path, --resume) builds the backbone from it and takes
    # the weights from model.safetensors, so that machine needs no DINOv2 weights in its HF cache.
    dinov2_config: dict | None = None
    dinov2_image_size: int = 224
    cnn_channels: int = 32
    cnn_image_size: int = 64
    decoder_image_size: int = 64
    recon_reduction: str = "sum"
    kl_free_nats: float = 1.0
    kl_dyn_scale: float = 0.5
    kl_rep_scale: float = 0.1
    goal_warmup_steps: int = 4
    sequence_length: int = 32
    # A far-future observation index: LeRobot clamps it to the episode's last frame, which is the goal.
    goal_offset: int = 100_000
    # Where stage-1 windows come from: "memory" (cut by the policy from the normalised dataset held in
    # memory, from each sample's `index`; several times faster; datasets without videos) or "loader"
    # (LeRobot's loader, through observation_delta_indices; needed for video datasets). Chosen by flag,
    # not by the dataset: lerobot-train asks for the delta indices before the policy sees any feature.
    stage1_windows: str = "memory"
    contrastive_projection_dim: int = 128
    contrastive_temperature: float = 0.1
    idm_hidden_dim: int = 512
    idm_num_layers: int = 2
    # "all" transitions (the literal L_IDM) or those of "successful" episodes only (see world_model.py).
    idm_episodes: str = "all"
    # Stage 2 refits the inverse dynamics model on the frozen latents when > 1: besides the recorded pair
    # (z_t, z_{t+1}) its targets are points on the straight line to the latent k steps ahead,
    # z_t + (z_{t+k} - z_t) / k with k ~ U{1..idm_lookahead}, labelled with the recorded a_t (pairs drawn from the
    # episodes `idm_episodes` names). The low level's planned z_{t+1} is never exactly a recorded next latent; an IDM
    # fit on recorded pairs alone reads such targets badly (benchmarks/results/closed_loop_probe.md); with
    # idm_target="ahead" the targets are z_{t+k} itself and k. 1: no refit,
    # the paper's L_IDM in stage 1 only. At most subgoal_interval (each training start has that many steps after it).
    idm_lookahead: int = 1
    # Pairs per stage-2 step for that refit: the IDM is a small MLP, so a batch many times the planners' costs little,
    # and at the planners' 32 it stays under-fit in a CPU budget of a few thousand steps (closed_loop_probe.md).
    idm_lookahead_batch_size: int = 1024
    # What that refit's IDM reads as its target: "step", the point one step along the line above (an MLP on the
    # pair, as the paper's); "ahead", the latent k steps ahead itself and k (a multi-step inverse dynamics model).
    # A "step" target cannot tell a one-step move from the first step of a k-step path, whose first action may
    # differ (a back-off before a lift: benchmarks/results/closed_loop_trace.md, lamp).
    idm_target: str = "step"
    # The refit's label: "first", the recorded a_t; "mean", the mean of a_t .. a_{t+k-1}, the action that repeated k
    # times covers what the recorded k did. With "first" the target explains little of a_t beyond what z_t's context
    # does, and the fitted IDM barely reacts to where its target is: moving the current state 1.5 cm off the target
    # changed its command by about 4% of the correction. "mean" raises that to about 17% with a "step" target and to
    # about 60% (of the correction over the k steps) with idm_target="ahead", which then follows the expert's own
    # latents read 2 steps ahead through 6 of lamp's 7 phases. Read 10 ahead it runs ahead of the expert's path (4
    # cm off by step 10) and completes none, and 2 ahead the low level's segments are not precise enough yet: no
    # phase in the MPC loop with the expert's subgoals (benchmarks/results/idm_tracking.md, sessions 26-27). So it
    # is off.
    idm_lookahead_label: str = "first"
    # Actions come from the EMA (planner_ema_decay) of the IDM that refit trains, as plans come from the planners'
    # EMA; false: its live weights at the last step, which at a constant learning rate vary from step to step.
    idm_ema: bool = False
    lambda_wm: float = 1.0
    lambda_idm: float = 0.1
    contrastive_weight: float = 0.1  # lambda_contrastive

    # ----- Stage 2: planners -----
    num_subgoals: int = 20
    subgoal_interval: int = PAPER_SUBGOAL_INTERVALS["one_leg"]
    planner_num_layers: int = 4
    planner_num_heads: int = 8
    planner_hidden_dim: int = 512
    num_train_timesteps: int = 1000
    num_inference_steps: int = 100
    beta_start: float = 1e-4
    beta_end: float = 2e-2
    cfg_dropout: float = 0.1
    cfg_scale: float = 2.0
    # What the DDPM denoisers (the high level; the low level of hd and fd) predict, named as in LeRobot's
    # Diffusion Policy: "sample", the clean latents, or "epsilon", the noise (the paper's L_HL). Default
    # "sample": each token is a whole latent read through a narrower hidden layer (planner_hidden_dim < latent
    # size, as with the paper's 512 and 2048), so the output has rank <= planner_hidden_dim. The noise is full
    # rank: an eps-predictor's MSE cannot go below 1 - hidden / latent (0.67 at the demo's 128 / 384, where its
    # loss sat at every timestep and unprojected samples diverged), while clean latents lie near a
    # low-dimensional set: first subgoals 4.2 cm (median) from the demonstrations' against 11.3 cm with
    # "epsilon" (standing still: 13.4; benchmarks/results/planner_fit.md). Guidance and projection use the
    # noise estimate either way (diffusion.noise_from_prediction).
    prediction_type: str = "sample"
    ebm_num_layers: int = 4
    ebm_num_heads: int = 8
    ebm_hidden_dim: int = 512
    # None = on where the variant has a DDPM high level (hdflow, hd), off otherwise (hf, fd): Step 1 shifts
    # the DDPM reverse mean by its covariance, and the projection acts on DDPM steps.
    use_ebm_guidance: bool | None = None
    ebm_guidance_scale: float = 0.1
    use_manifold_projection: bool | None = None
    manifold_k: int = 10
    manifold_variance: float = 0.99
    projection_window: tuple[float, float] = (1 / 3, 2 / 3)
    manifold_bank_size: int = 512
    projection_loss: str = "tweedie"
    # Tweedie estimate that picks the projection's neighbours: "reverse_step" reuses the step's own noise prediction
    # (default: free; the estimate only selects neighbours), "guided_sample" is the printed formula (one extra
    # network call per projected step). See high_level_planner.py.
    projection_denoiser: str = "reverse_step"
    ode_solver: str = "dopri5"
    ode_steps: int = 20
    ode_rtol: float = 1e-3
    ode_atol: float = 1e-4
    ode_max_evals: int = 1000  # dopri5 raises beyond this many evaluations (no silent truncation)
    # None: "held_start" where the low level is a rectified flow (hdflow, hf), "gaussian" for a DDPM one (hd, fd).
    # held_start, the literal reading, fits the demonstrations better: its segments' first latents decode 1.4 cm
    # (median) from the recorded TCP against 3.0 cm from a Gaussian source (benchmarks/results/planner_fit.md).
    low_level_source: str | None = None
    # What the low level's rectified flow predicts: "velocity", the paper's v_theta (flow-matching loss), or "sample",
    # the clean segment (its MSE, as the DDPM low level of hd predicts it), read as the velocity towards it by an
    # ode_solver that never evaluates at u = 1 (euler or midpoint).
    low_level_flow_prediction: str = "velocity"
    held_start_noise: float = 0.05
    # The planners and the energy model work on latents standardised per dimension with the static latent
    # dataset's statistics (latent_dataset.LatentStandardizer; the paper does not say); false: raw latents.
    standardize_planner_latents: bool = True
    # Inference plans with an exponential moving average of the stage-2 networks' weights, updated after every stage-2
    # step with decay min(planner_ema_decay, n / (n + 10)) at its n-th update (weight_average.py); 0: the live
    # weights. The paper does not say; diffusion planners usually sample with an EMA (Diffuser: 0.995).
    planner_ema_decay: float = 0.999
    lambda_hl: float = 1.0
    lambda_ll: float = 1.0
    lambda_ebm: float = 0.1
    lambda_proj: float = 0.05

    # ----- Inference (MPC) -----
    replan_interval: int | None = None  # None: every subgoal_interval steps (Algorithm 2)
    subgoal_reached_distance: float | None = None
    plan_drift_distance: float | None = None
    segment_replan_interval: int | None = None  # None: follow each segment until the next high-level replan
    segment_clock: str = "segment"  # "subgoal": re-planned segments reach the subgoal H steps after it was chosen
    idm_current_latent: str = "filtered"
    idm_target_offset: int = 1  # 1: the paper's planned next latent; k: one step towards the latent k steps ahead

    # ----- Optimiser (paper: AdamW-style, lr 1e-4, batch 64 via --batch_size=64) -----
    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.9, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-6
    optimizer_grad_clip_norm: float = 100.0

    # Filled in by training (stored in config.json so that inference needs only --policy.path):
    # the task strings whose goal latents the checkpoint holds, in the order of its goal buffer.
    goal_tasks: list[str] = field(default_factory=list)

    def __post_init__(self):
        super().__post_init__()
        if self.low_level_source is None and self.variant in VALID_VARIANTS:
            self.low_level_source = "held_start" if self.low_level_generator == "flow" else "gaussian"
        choices = {
            "variant": (self.variant, VALID_VARIANTS),
            "training_stage": (self.training_stage, VALID_TRAINING_STAGES),
            "ode_solver": (self.ode_solver, VALID_ODE_SOLVERS),
            "vision_backbone": (self.vision_backbone, VALID_VISION_BACKBONES),
            "low_level_source": (self.low_level_source, VALID_LOW_LEVEL_SOURCES),
            "low_level_flow_prediction": (self.low_level_flow_prediction, FLOW_PREDICTIONS),
            "projection_loss": (self.projection_loss, VALID_PROJECTION_LOSSES),
            "idm_current_latent": (self.idm_current_latent, VALID_IDM_CURRENT_LATENTS),
            "projection_denoiser": (self.projection_denoiser, VALID_PROJECTION_DENOISERS),
            "prediction_type": (self.prediction_type, PREDICTION_TYPES),
            "stage1_windows": (self.stage1_windows, VALID_STAGE1_WINDOWS),
            "idm_episodes": (self.idm_episodes, VALID_IDM_EPISODES),
            "segment_clock": (self.segment_clock, VALID_SEGMENT_CLOCKS),
            "idm_target": (self.idm_target, VALID_IDM_TARGETS),
            "idm_lookahead_label": (self.idm_lookahead_label, VALID_IDM_LOOKAHEAD_LABELS),
        }
        for name, (value, valid) in choices.items():
            if value not in valid:
                raise ValueError(f"`{name}` must be one of {valid}, got {value!r} (--policy.{name}=...).")
        positive_ints = (
            "stoch_num_vars", "stoch_num_classes", "deter_dim", "wm_hidden_dim", "embed_dim", "cnn_channels",
            "dinov2_image_size", "cnn_image_size", "decoder_image_size", "goal_warmup_steps", "sequence_length", "goal_offset", "contrastive_projection_dim", "idm_hidden_dim", "idm_num_layers", "idm_lookahead",
            "idm_lookahead_batch_size", "idm_target_offset",
            "num_subgoals", "subgoal_interval", "planner_num_layers", "planner_num_heads", "planner_hidden_dim",
            "num_train_timesteps", "num_inference_steps", "ebm_num_layers", "ebm_num_heads", "ebm_hidden_dim",
            "manifold_k", "manifold_bank_size", "ode_steps", "ode_max_evals",
        )  # fmt: skip
        for name in positive_ints:
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"`{name}` must be a positive integer, got {value!r}.")
        non_negative = (
            "world_model_steps", "kl_free_nats", "kl_dyn_scale", "kl_rep_scale", "lambda_wm", "lambda_idm", "contrastive_weight", "cfg_dropout",
            "cfg_scale", "ebm_guidance_scale", "held_start_noise", "lambda_hl", "lambda_ll", "lambda_ebm",
            "lambda_proj",
        )  # fmt: skip
        for name in non_negative:
            if getattr(self, name) < 0:
                raise ValueError(f"`{name}` must be >= 0, got {getattr(self, name)!r}.")
        if self.sequence_length < 2:
            raise ValueError(
                f"`sequence_length` must be >= 2 (inverse dynamics needs consecutive frames), "
                f"got {self.sequence_length}."
            )
        if self.goal_offset < self.sequence_length:
            raise ValueError(
                f"`goal_offset` ({self.goal_offset}) must be at least `sequence_length` "
                f"({self.sequence_length}): it indexes a far-future frame that LeRobot clamps to the "
                "episode's last frame."
            )
        if self.idm_lookahead > self.subgoal_interval:
            raise ValueError(
                f"`idm_lookahead` ({self.idm_lookahead}) cannot exceed `subgoal_interval` ({self.subgoal_interval}): "
                "stage 2 draws its IDM targets at most one segment ahead."
            )
        if self.idm_target == "ahead" and not 1 < self.idm_lookahead >= self.idm_target_offset:
            raise ValueError(
                f"`idm_target='ahead'` trains the IDM on latents up to `idm_lookahead` steps ahead in stage 2 and "
                f"reads the one `idm_target_offset` steps ahead: it needs idm_lookahead > 1 and >= idm_target_offset, "
                f"got {self.idm_lookahead} and {self.idm_target_offset} "
                f"(e.g. --policy.idm_lookahead={max(2, self.idm_target_offset)})."
            )
        if self.idm_lookahead_label != "first" and self.idm_lookahead == 1:
            raise ValueError(
                f"`idm_lookahead_label={self.idm_lookahead_label!r}` labels the stage-2 refit's targets towards a "
                f"latent up to idm_lookahead steps ahead: it needs idm_lookahead > 1, got {self.idm_lookahead} "
                f"(e.g. --policy.idm_lookahead=20)."
            )
        if self.idm_target_offset > self.subgoal_interval:
            raise ValueError(
                f"`idm_target_offset` ({self.idm_target_offset}) cannot exceed `subgoal_interval` "
                f"({self.subgoal_interval}): the IDM reads its target from the current segment."
            )
        if not 0 <= self.cfg_dropout < 1:
            raise ValueError(f"`cfg_dropout` must be in [0, 1), got {self.cfg_dropout}.")
        if not 0 <= self.planner_ema_decay < 1:
            raise ValueError(f"`planner_ema_decay` must be in [0, 1) (0: plan with the live weights), got "
                             f"{self.planner_ema_decay}.")
        if self.idm_ema and (self.idm_lookahead < 2 or self.planner_ema_decay == 0):
            raise ValueError(
                f"`idm_ema` averages the IDM that stage 2 refits with the planners' EMA: it needs idm_lookahead > 1 "
                f"and planner_ema_decay > 0, got {self.idm_lookahead} and {self.planner_ema_decay} "
                f"(e.g. --policy.idm_lookahead=20, or drop --policy.idm_ema)."
            )
        if not 0 < self.manifold_variance <= 1:
            raise ValueError(f"`manifold_variance` must be in (0, 1], got {self.manifold_variance}.")
        if not 0 <= self.unimix < 1:
            raise ValueError(f"`unimix` must be in [0, 1), got {self.unimix}.")
        if self.recon_reduction not in ("sum", "mean"):
            raise ValueError(f"`recon_reduction` must be 'sum' or 'mean', got {self.recon_reduction!r}.")
        if not 0 < self.contrastive_temperature:
            raise ValueError(f"`contrastive_temperature` must be > 0, got {self.contrastive_temperature}.")
        lo, hi = self.projection_window
        if not 0 <= lo <= hi <= 1:
            raise ValueError(
                f"`projection_window` must be (start, end) fractions with 0 <= start <= end <= 1, "
                f"got {self.projection_window}."
            )
        if self.num_inference_steps > self.num_train_timesteps:
            raise ValueError(
                f"`num_inference_steps` ({self.num_inference_steps}) cannot exceed `num_train_timesteps` "
                f"({self.num_train_timesteps})."
            )
        if self.manifold_k < 2 and self.use_manifold_projection:
            raise ValueError("`manifold_k` must be >= 2 for a local PCA (or set use_manifold_projection=false).")
        if self.beta_start <= 0 or self.beta_end >= 1 or self.beta_start >= self.beta_end:
            raise ValueError(
                f"Linear betas need 0 < beta_start < beta_end < 1, got ({self.beta_start}, {self.beta_end})."
            )
        if not self.state_std_floor >= 0:
            raise ValueError(f"`state_std_floor` must be >= 0 (0 disables it), got {self.state_std_floor}.")
        if self.replan_interval is not None and not 0 < self.replan_interval <= self.subgoal_interval:
            raise ValueError(
                f"`replan_interval` must be in [1, subgoal_interval={self.subgoal_interval}] (a planned segment "
                f"is subgoal_interval steps long) or None, got {self.replan_interval}."
            )
        if self.segment_replan_interval is not None:
            if self.variant == "fd":
                raise ValueError("`segment_replan_interval` re-plans the low level towards the current subgoal; "
                                 "variant 'fd' has no subgoals (its replan_interval re-plans the whole trajectory).")
            if not 0 < self.segment_replan_interval < self.effective_replan_interval:
                raise ValueError(
                    f"`segment_replan_interval` must be in [1, replan_interval={self.effective_replan_interval}) "
                    f"(the high level re-plans every replan_interval steps) or None, got {self.segment_replan_interval}."
                )
        if self.segment_clock == "subgoal" and self.segment_replan_interval is None:
            raise ValueError("`segment_clock=subgoal` retimes the segments the low level re-plans between high-level "
                             "plans; set `segment_replan_interval` too (e.g. --policy.segment_replan_interval=1).")
        ddpm_high_level = self.variant in ("hdflow", "hd")
        for name in ("use_ebm_guidance", "use_manifold_projection"):
            if getattr(self, name) is None:
                setattr(self, name, ddpm_high_level)
            elif getattr(self, name) and not ddpm_high_level:
                raise ValueError(
                    f"`{name}` needs a diffusion high-level planner (variant hdflow or hd); variant "
                    f"{self.variant!r} has none. Drop --policy.{name} or set it to false."
                )
        if self.low_level_source == "held_start" and self.low_level_generator != "flow":
            raise ValueError(
                "`low_level_source='held_start'` is a rectified-flow source; variant "
                f"{self.variant!r} has a diffusion low level. Use low_level_source='gaussian'."
            )
        if self.low_level_flow_prediction != "velocity" and self.low_level_generator != "flow":
            raise ValueError(
                "`low_level_flow_prediction` is a rectified-flow option; variant "
                f"{self.variant!r} has a diffusion low level, whose target `prediction_type` sets."
            )
        if self.low_level_flow_prediction == "sample" and self.ode_solver not in SAMPLE_PREDICTION_METHODS:
            raise ValueError(
                f"`low_level_flow_prediction='sample'` needs an ODE solver that never evaluates at u = 1 (where its "
                f"velocity is 0 / 0): one of {SAMPLE_PREDICTION_METHODS}, not ode_solver={self.ode_solver!r}. Add "
                "--policy.ode_solver=euler."
            )
        for name in ("subgoal_reached_distance", "plan_drift_distance"):
            value = getattr(self, name)
            if value is not None and value <= 0:
                raise ValueError(f"`{name}` must be > 0 or None (off), got {value}.")
        if self.planner_hidden_dim % self.planner_num_heads or self.ebm_hidden_dim % self.ebm_num_heads:
            raise ValueError("Transformer hidden sizes must be divisible by their number of heads.")
        if not self.goal_key_prefix.startswith("observation.") or not self.goal_key_prefix.endswith("."):
            raise ValueError(
                f"`goal_key_prefix` must look like 'observation.<name>.', got {self.goal_key_prefix!r}."
            )

    # ----- Derived sizes -----
    @property
    def stoch_dim(self) -> int:
        return self.stoch_num_vars * self.stoch_num_classes

    @property
    def needs_failed_episodes(self) -> bool:
        """The energy model and the contrastive loss both learn from failed episodes."""
        return self.use_ebm_guidance or self.contrastive_weight > 0

    @property
    def high_level_generator(self) -> str:
        return "flow" if self.variant == "hf" else "diffusion"

    @property
    def has_high_level(self) -> bool:
        return self.variant != "fd"

    @property
    def low_level_generator(self) -> str:
        """Generator of the dense latent trajectory: an H-step segment, or the whole K*H plan for `fd`."""
        return {"hdflow": "flow", "hd": "diffusion", "hf": "flow", "fd": "diffusion"}[self.variant]

    @property
    def plan_length(self) -> int:
        """Tokens of the top-level plan: K subgoals, or the dense K*H trajectory of the flat `fd` planner."""
        if self.variant == "fd":
            return self.num_subgoals * self.subgoal_interval
        return self.num_subgoals

    @property
    def plan_stride(self) -> int:
        """Environment steps between consecutive high-level plan tokens."""
        return 1 if self.variant == "fd" else self.subgoal_interval

    @property
    def effective_replan_interval(self) -> int:
        return self.replan_interval if self.replan_interval is not None else self.subgoal_interval

    @property
    def world_model_input_features(self) -> dict:
        return {k: ft for k, ft in (self.input_features or {}).items() if not k.startswith(self.goal_key_prefix)}

    @property
    def goal_features(self) -> dict:
        """Goal observation keys mapped to the world-model key they stand for."""
        return {
            k: "observation." + k.removeprefix(self.goal_key_prefix)
            for k in (self.input_features or {})
            if k.startswith(self.goal_key_prefix)
        }

    # ----- LeRobot contract -----
    @property
    def stage1_windows_from_memory(self) -> bool:
        return self.stage1_windows == "memory"

    @property
    def observation_delta_indices(self) -> list | None:
        # A window of `sequence_length` frames for the RSSM, plus one far-future index that LeRobot clamps
        # to the episode's final frame: the goal observation of stage 1's contrastive loss. Stage 2 draws
        # its batches from the static latent dataset, and windows from memory need only each sample's
        # `index`, so those runs load single frames (cheap).
        if self.training_stage == "planner" or self.stage1_windows_from_memory:
            return None
        return list(range(self.sequence_length)) + [self.goal_offset]

    @property
    def action_delta_indices(self) -> list | None:
        if self.training_stage == "planner" or self.stage1_windows_from_memory:
            return None
        return list(range(self.sequence_length))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> None:
        # The paper trains both stages at a constant learning rate of 1e-4.
        return None

    def validate_features(self) -> None:
        features = self.world_model_input_features
        if not features:
            raise ValueError(
                "HDFlow needs at least one observation input (observation.state, "
                "observation.environment_state or observation.images.<camera>); none was given."
            )
        for key, ft in features.items():
            if ft.type is FeatureType.VISUAL:
                if not key.startswith(OBS_IMAGES + ".") or len(ft.shape) != 3 or ft.shape[0] not in (1, 3):
                    raise ValueError(
                        f"Image feature `{key}` must be named observation.images.<camera> with shape "
                        f"(C, H, W), C = 3 (RGB) or 1 (depth); got shape {tuple(ft.shape)}."
                    )
            elif ft.type in (FeatureType.STATE, FeatureType.ENV):
                if len(ft.shape) != 1:
                    raise ValueError(f"State feature `{key}` must be a vector, got shape {tuple(ft.shape)}.")
            else:
                raise ValueError(f"Unsupported input feature `{key}` of type {ft.type}.")
        if OBS_STATE not in features and OBS_ENV_STATE not in features and not self.image_features:
            raise ValueError("HDFlow needs observation.state, observation.environment_state or an image.")
        action = (self.output_features or {}).get(ACTION)
        if action is None or len(action.shape) != 1:
            shape = None if action is None else tuple(action.shape)
            raise ValueError(f"HDFlow needs a vector `action` output feature, got {shape}.")
        goal_targets = set(self.goal_features.values())
        if goal_targets and goal_targets != set(features):
            missing = sorted(self.goal_key_prefix + k.removeprefix("observation.") for k in set(features) - goal_targets)
            raise ValueError(
                f"Goal observations must cover every observation feature (the goal is encoded like an "
                f"observation); missing {missing}."
            )
        for goal_key, target in self.goal_features.items():
            if target not in features:
                raise ValueError(
                    f"Goal feature `{goal_key}` stands for `{target}`, which is not an input feature."
                )
            if tuple(self.input_features[goal_key].shape) != tuple(features[target].shape):
                raise ValueError(
                    f"Goal feature `{goal_key}` has shape {tuple(self.input_features[goal_key].shape)} but "
                    f"`{target}` has {tuple(features[target].shape)}."
                )
