"""Configuration of the plain behaviour-cloning baseline (`BCMLPPolicy`)."""

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamConfig
from lerobot.utils.constants import ACTION


@PreTrainedConfig.register_subclass("bc_mlp")
@dataclass
class BCMLPConfig(PreTrainedConfig):
    """An MLP from the current frame's state vectors to its action.

    Inputs: the dataset's vector observations (``observation.state``, ``observation.environment_state``),
    concatenated after normalisation; output ``action``. One frame in, one action out: the baseline has no
    history, no action chunks and no goal, which is what "vanilla behaviour cloning" means in the paper.
    """

    hidden_dim: int = 256
    num_layers: int = 3  # hidden layers
    dropout: float = 0.1

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "STATE": NormalizationMode.MEAN_STD,
            "ENV": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )

    optimizer_lr: float = 1e-3
    optimizer_weight_decay: float = 0.0
    optimizer_grad_clip_norm: float = 10.0

    def __post_init__(self):
        super().__post_init__()
        if self.n_obs_steps != 1:
            raise ValueError(f"bc_mlp maps the current frame to its action: n_obs_steps must be 1, got {self.n_obs_steps}.")
        if self.hidden_dim < 1 or self.num_layers < 1:
            raise ValueError(f"`hidden_dim` and `num_layers` must be >= 1, got {self.hidden_dim}, {self.num_layers}.")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"`dropout` must be in [0, 1), got {self.dropout}.")

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamConfig:
        return AdamConfig(lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay,
                          grad_clip_norm=self.optimizer_grad_clip_norm)

    def get_scheduler_preset(self) -> None:
        return None

    @property
    def state_features(self) -> dict:
        """The vector observations the MLP reads, in a fixed order."""
        return {key: ft for key, ft in sorted(self.input_features.items())
                if ft.type in (FeatureType.STATE, FeatureType.ENV)}

    def validate_features(self) -> None:
        others = sorted(key for key, ft in self.input_features.items() if ft.type not in (FeatureType.STATE, FeatureType.ENV))
        if others:
            raise ValueError(f"bc_mlp reads state vectors only, but the inputs include {others}; train it on a `state` "
                             "recording, or use --policy.type=diffusion or act for images.")
        if not self.state_features:
            raise ValueError("bc_mlp needs observation.state or observation.environment_state; the inputs have neither.")
        for key, ft in self.state_features.items():
            if len(ft.shape) != 1:
                raise ValueError(f"State feature `{key}` must be a vector, got shape {tuple(ft.shape)}.")
        action = (self.output_features or {}).get(ACTION)
        if action is None or len(action.shape) != 1:
            raise ValueError(f"bc_mlp needs a vector `action` output feature, got {None if action is None else tuple(action.shape)}.")
