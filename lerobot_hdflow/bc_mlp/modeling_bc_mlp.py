"""The plain behaviour-cloning baseline: action = MLP(normalised state observations)."""

import torch
import torch.nn.functional as F
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from torch import Tensor, nn

from lerobot_hdflow.encoders import mlp

from .configuration_bc_mlp import BCMLPConfig


class BCMLPPolicy(PreTrainedPolicy):
    """Vanilla behaviour cloning (see `BCMLPConfig`)."""

    config_class = BCMLPConfig
    name = "bc_mlp"

    def __init__(self, config: BCMLPConfig, dataset_stats=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        in_dim = sum(ft.shape[0] for ft in config.state_features.values())
        self.net = mlp(in_dim, config.hidden_dim, config.output_features[ACTION].shape[0], config.num_layers)
        self.dropout = nn.Dropout(config.dropout)

    def get_optim_params(self):
        return self.parameters()

    def reset(self) -> None:
        pass  # no history, no action queue

    def _predict(self, batch: dict[str, Tensor]) -> Tensor:
        inputs = torch.cat([batch[key] for key in self.config.state_features], dim=-1)
        return self.net(self.dropout(inputs))

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        loss = F.mse_loss(self._predict(batch), batch[ACTION])
        return loss, {"mse": loss.item()}

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """(B, 1, action_dim): the action of the current frame."""
        return self._predict(batch).unsqueeze(1)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return self._predict(batch)
