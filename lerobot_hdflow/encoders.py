"""Observation encoders of the HDFlow world model: one encoder per modality, concatenated into e_t.

The paper (Appendix "Implementation Details") encodes RGB images with a pretrained DINOv2, depth
images with a separate CNN and the proprioceptive state with an MLP, and concatenates the three
embeddings into the observation embedding e_t = Enc(o_t). This module implements exactly that, plus a
small CNN as the RGB backbone of the vision-encoder ablation ("CNN" row).

Features are described by a dict ``key -> shape`` (LeRobot's feature names and shapes):
- 1-D shapes ``(D,)`` are state vectors (``observation.state``, ``observation.environment_state`` ...),
  each encoded by its own MLP;
- ``(1, H, W)`` shapes whose key contains ``"depth"`` are depth images, encoded by a depth CNN;
- other ``(3, H, W)`` shapes are RGB images, encoded by the chosen RGB backbone.

Input conventions: RGB images are float tensors in [0, 1] (LeRobot's dataset format; the processor
must leave visual features un-normalised, i.e. ``NormalizationMode.IDENTITY``), because DINOv2 applies
its own ImageNet normalisation. Depth images and states are used as given (already normalised by the
processor). Every forward checks that inputs are finite and that RGB images are in [0, 1], and names
the offending key otherwise, since a silent NaN would only surface as a NaN loss many steps later.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

RGB_BACKBONES = ("dinov2", "cnn")
# DINOv2 was pretrained on ImageNet-normalised images.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# Slack for interpolation/augmentation overshoot when checking that RGB images are in [0, 1].
_RGB_RANGE_SLACK = 0.01


def feature_kind(key: str, shape: Sequence[int]) -> str:
    """Return "state", "depth" or "rgb" for a feature, or raise a ValueError explaining the layout."""
    shape = tuple(shape)
    if len(shape) == 1:
        return "state"
    if len(shape) == 3:
        if "depth" in key:
            if shape[0] != 1:
                raise ValueError(f"Depth feature '{key}' must have 1 channel (1, H, W), got shape {shape}.")
            return "depth"
        if shape[0] != 3:
            raise ValueError(
                f"Image feature '{key}' must be RGB (3, H, W), got shape {shape}. Name depth images with "
                "'depth' in the key (1 channel)."
            )
        return "rgb"
    raise ValueError(
        f"Feature '{key}' has shape {shape}; expected a state vector (D,) or an image (C, H, W)."
    )


def resize_images(images: Tensor, size: int) -> Tensor:
    """Resize (N, C, H, W) images to (N, C, size, size) (anti-aliased bilinear); no-op when already there."""
    if images.shape[-2:] == (size, size):
        return images
    return F.interpolate(images, size=(size, size), mode="bilinear", antialias=True, align_corners=False)


def num_conv_stages(image_size: int) -> int:
    """Number of stride-2 stages taking image_size down to 4x4 (image_size must be a power of 2 >= 8)."""
    stages = int(round(math.log2(image_size))) - 2
    if image_size < 8 or 2 ** (stages + 2) != image_size:
        raise ValueError(f"CNN image size must be a power of 2 >= 8, got {image_size}.")
    return stages


def mlp(in_dim: int, hidden_dim: int, out_dim: int, num_layers: int) -> nn.Sequential:
    """`num_layers` hidden layers of Linear -> LayerNorm -> SiLU (DreamerV3 style), then a Linear output."""
    layers: list[nn.Module] = []
    dim = in_dim
    for _ in range(num_layers):
        layers += [nn.Linear(dim, hidden_dim), nn.LayerNorm(hidden_dim), nn.SiLU()]
        dim = hidden_dim
    layers.append(nn.Linear(dim, out_dim))
    return nn.Sequential(*layers)


class ConvEncoder(nn.Module):
    """Small CNN: resize to `image_size`, stride-2 convs down to 4x4, then a linear projection.

    Used for depth images and as the "cnn" RGB backbone.
    """

    def __init__(self, in_channels: int, out_dim: int, channels: int = 32, image_size: int = 64):
        super().__init__()
        self.image_size = image_size
        layers: list[nn.Module] = []
        ch_in, ch_out = in_channels, channels
        for _ in range(num_conv_stages(image_size)):
            layers += [nn.Conv2d(ch_in, ch_out, 4, stride=2, padding=1), nn.GroupNorm(1, ch_out), nn.SiLU()]
            ch_in, ch_out = ch_out, ch_out * 2
        self.convs = nn.Sequential(*layers)
        self.out = nn.Linear(ch_in * 4 * 4, out_dim)

    def forward(self, images: Tensor) -> Tensor:
        return self.out(self.convs(resize_images(images, self.image_size)).flatten(1))


def load_dinov2(model_name_or_path: str) -> nn.Module:
    """Load a DINOv2 backbone from a local directory or the local HF Hub cache, never from the network."""
    from transformers import AutoModel

    try:
        return AutoModel.from_pretrained(model_name_or_path, local_files_only=True)
    except (OSError, ValueError) as err:
        raise FileNotFoundError(
            f"DINOv2 weights '{model_name_or_path}' were not found locally (HDFlow never downloads weights "
            "at run time). Pre-download them once with `hf download facebook/dinov2-small` (huggingface_hub "
            "< 1.0: `huggingface-cli download facebook/dinov2-small`; or another facebook/dinov2-* model) so "
            "they sit in the HF Hub cache, or pass the path of a "
            "directory saved with `save_pretrained` (containing config.json and the weights). Use "
            f"--policy.vision_backbone=cnn to train without DINOv2. Original error: {err}"
        ) from err


def build_dinov2(backbone_config: Mapping) -> nn.Module:
    """A DINOv2 backbone with the architecture of a stored ``transformers`` config dict (``config.to_dict()``)
    and freshly initialised weights: the weights of a checkpoint are loaded into it next, so loading a
    checkpoint needs no DINOv2 weights in the HF cache."""
    from transformers import AutoConfig, AutoModel

    config = dict(backbone_config)
    model_type = config.pop("model_type", None)
    if not model_type:
        raise ValueError(
            "The stored DINOv2 config has no 'model_type' (expected a transformers config.to_dict(), e.g. "
            f"model_type='dinov2'); got keys {sorted(config)}."
        )
    return AutoModel.from_config(AutoConfig.for_model(model_type, **config))


class Dinov2Encoder(nn.Module):
    """DINOv2 backbone shared by all RGB cameras; embedding = [CLS, mean patch token] of the last layer.

    The backbone comes from `model_name_or_path` (pretrained weights from a local directory or the local HF
    Hub cache, never downloaded) or, with `backbone_config` (a transformers config dict, as
    `backbone_config_dict()` returns it and a checkpoint stores it), is built from that config with fresh
    weights that the caller overwrites with a checkpoint's (see `build_dinov2`).

    Images in [0, 1] are resized to `image_size` (a multiple of the patch size; 224 is the resolution
    DINOv2 was trained at) and ImageNet-normalised, as the DINOv2 image processor does (it resizes
    and centre-crops; we resize the full frame so no part of the workspace is cropped away).
    With `finetune=False` the backbone is frozen: no gradients, always in eval mode, and images go
    through it in chunks of at most `frozen_chunk_size` (same result, bounded memory when a whole
    episode is encoded at once).
    """

    def __init__(self, model_name_or_path: str = "facebook/dinov2-small", finetune: bool = False,
                 image_size: int = 224, frozen_chunk_size: int = 512, backbone_config: Mapping | None = None):
        super().__init__()
        self.frozen_chunk_size = frozen_chunk_size
        self.backbone = load_dinov2(model_name_or_path) if backbone_config is None else build_dinov2(backbone_config)
        patch = self.backbone.config.patch_size
        if image_size % patch != 0:
            raise ValueError(f"DINOv2 image size must be a multiple of its patch size {patch}, got {image_size}.")
        self.image_size = image_size
        self.num_patches = (image_size // patch) ** 2
        self.finetune = finetune
        self.out_dim = 2 * self.backbone.config.hidden_size
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        if not finetune:
            self.backbone.requires_grad_(False)
            self.backbone.eval()

    def backbone_config_dict(self) -> dict:
        """The backbone's transformers config as a JSON-serialisable dict (what `backbone_config` takes)."""
        return self.backbone.config.to_dict()

    def train(self, mode: bool = True) -> Dinov2Encoder:
        super().train(mode)
        if not self.finetune:
            self.backbone.eval()
        return self

    def forward(self, images: Tensor) -> Tensor:
        if self.finetune:
            return self._embed(images)
        with torch.no_grad():
            return torch.cat([self._embed(chunk) for chunk in images.split(self.frozen_chunk_size)])

    def _embed(self, images: Tensor) -> Tensor:
        pixels = (resize_images(images, self.image_size) - self.mean) / self.std
        tokens = self.backbone(pixel_values=pixels).last_hidden_state
        # Patch tokens are the last num_patches tokens (models with registers put those after CLS).
        cls, patches = tokens[:, 0], tokens[:, -self.num_patches:]
        return torch.cat([cls, patches.mean(dim=1)], dim=-1)


class ObservationEncoder(nn.Module):
    """e_t = concat over features (sorted by key) of per-modality embeddings, each `embed_dim` wide.

    Args:
        feature_shapes: key -> shape of every observation feature the world model sees.
        embed_dim: width of each feature's embedding; `out_dim = embed_dim * len(feature_shapes)`.
        rgb_backbone: "dinov2" (paper) or "cnn" (vision-encoder ablation).
        dinov2_model: HF Hub id (must be in the local cache) or local directory of a DINOv2 model.
        dinov2_config: a stored transformers config dict of the backbone; when given, the backbone is built
            from it with fresh weights (to be overwritten by a checkpoint's) and `dinov2_model` is not read.
        finetune_dinov2: train the DINOv2 weights too (default frozen).
        dinov2_image_size: resolution fed to DINOv2.
        state_hidden_dim, state_num_layers: state MLP size.
        cnn_channels, cnn_image_size: first-stage width and input resolution of the depth / RGB CNNs.
    """

    def __init__(
        self,
        feature_shapes: Mapping[str, Sequence[int]],
        embed_dim: int = 256,
        rgb_backbone: str = "dinov2",
        dinov2_model: str = "facebook/dinov2-small",
        finetune_dinov2: bool = False,
        dinov2_image_size: int = 224,
        dinov2_config: Mapping | None = None,
        state_hidden_dim: int = 512,
        state_num_layers: int = 2,
        cnn_channels: int = 32,
        cnn_image_size: int = 64,
    ):
        super().__init__()
        if not feature_shapes:
            raise ValueError("ObservationEncoder needs at least one observation feature.")
        if rgb_backbone not in RGB_BACKBONES:
            raise ValueError(f"Unknown rgb_backbone '{rgb_backbone}'; valid: {RGB_BACKBONES}.")
        self.feature_shapes = {k: tuple(feature_shapes[k]) for k in sorted(feature_shapes)}
        self.kinds = {k: feature_kind(k, s) for k, s in self.feature_shapes.items()}
        self.rgb_keys = [k for k, kind in self.kinds.items() if kind == "rgb"]
        self.rgb_backbone = rgb_backbone
        self.embed_dim = embed_dim
        self.out_dim = embed_dim * len(self.feature_shapes)

        # ModuleDict keys may not contain ".", hence the index-based names.
        self.encoders = nn.ModuleDict()
        self.dinov2 = None
        if self.rgb_keys and rgb_backbone == "dinov2":
            self.dinov2 = Dinov2Encoder(dinov2_model, finetune_dinov2, dinov2_image_size,
                                        backbone_config=dinov2_config)
        for i, (key, shape) in enumerate(self.feature_shapes.items()):
            kind = self.kinds[key]
            if kind == "state":
                module = mlp(shape[0], state_hidden_dim, embed_dim, state_num_layers)
            elif kind == "rgb" and self.dinov2 is not None:
                module = nn.Sequential(nn.Linear(self.dinov2.out_dim, embed_dim), nn.LayerNorm(embed_dim))
            else:
                module = ConvEncoder(shape[0], embed_dim, cnn_channels, cnn_image_size)
            self.encoders[str(i)] = module
        self._module_names = {key: str(i) for i, key in enumerate(self.feature_shapes)}

    def validate(self, obs: Mapping[str, Tensor], batch_dims: int) -> None:
        """Raise a ValueError naming the key for missing, mis-shaped, non-finite or out-of-range inputs."""
        missing = [k for k in self.feature_shapes if k not in obs]
        if missing:
            raise ValueError(f"Observation is missing features {missing}; expected {list(self.feature_shapes)}.")
        checks = []
        batch_shape = None
        for key, shape in self.feature_shapes.items():
            x = obs[key]
            if tuple(x.shape[batch_dims:]) != shape or x.dim() != batch_dims + len(shape):
                raise ValueError(
                    f"Feature '{key}' has shape {tuple(x.shape)}; expected {batch_dims} batch dim(s) + {shape}."
                )
            batch_shape = batch_shape or tuple(x.shape[:batch_dims])
            if tuple(x.shape[:batch_dims]) != batch_shape:
                raise ValueError(f"Feature '{key}' has batch dims {tuple(x.shape[:batch_dims])}, others {batch_shape}.")
            if not x.is_floating_point():
                raise ValueError(f"Feature '{key}' has dtype {x.dtype}; expected a float tensor (images in [0, 1]).")
            checks.append(torch.isfinite(x).all())
            if self.kinds[key] == "rgb":
                checks.append(((x >= -_RGB_RANGE_SLACK) & (x <= 1 + _RGB_RANGE_SLACK)).all())
        flags = torch.stack(checks).tolist()  # one device sync for all checks
        if all(flags):
            return
        it = iter(flags)
        for key in self.feature_shapes:
            if not next(it):
                raise ValueError(f"Feature '{key}' contains NaN or infinite values.")
            if self.kinds[key] == "rgb" and not next(it):
                raise ValueError(
                    f"RGB feature '{key}' has values outside [0, 1]. HDFlow's encoders expect LeRobot's "
                    "float images in [0, 1]: map VISUAL features to NormalizationMode.IDENTITY."
                )

    def forward(self, obs: Mapping[str, Tensor]) -> Tensor:
        """obs: key -> (N, *shape) -> e (N, out_dim). Validates the inputs first."""
        self.validate(obs, batch_dims=1)
        return self.embed(obs)

    def embed(self, obs: Mapping[str, Tensor]) -> Tensor:
        """`forward` without validation, for callers that validated already (key -> (N, *shape))."""
        dinov2_feats = {}
        if self.dinov2 is not None:
            # One backbone call for all cameras.
            images = torch.cat([obs[k] for k in self.rgb_keys], dim=0)
            dinov2_feats = dict(zip(self.rgb_keys, self.dinov2(images).chunk(len(self.rgb_keys)), strict=True))
        embeds = []
        for key in self.feature_shapes:
            module = self.encoders[self._module_names[key]]
            embeds.append(module(dinov2_feats[key] if key in dinov2_feats else obs[key]))
        return torch.cat(embeds, dim=-1)
