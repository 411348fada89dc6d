"""Frozen visual foundation encoders (TC-WM): a pretrained backbone that never trains.

``FrozenEncoder`` (``base``) wraps a backbone: uint8 frames ``[..., 3, H, W]`` (any leading
dims) -> a pooled embedding ``[..., D]`` or a patch grid ``[..., N, C]``. One module per
backbone builds it: ``efficientnet`` (EfficientNet-Lite0, weights shipped in a package) and
``dinov2`` (DINOv2 ViT-S/14 from a local weights file). The registry that picks a backend by
name, the LeWM-run encoder included, is ``tcwm_rl.models.make_frozen_encoder``.
"""

from tcwm_rl.modules.frozen.base import FrozenEncoder, frozen_encoder_module
from tcwm_rl.modules.frozen.dinov2 import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    DINOv2ViT,
    make_dinov2_encoder,
)
from tcwm_rl.modules.frozen.efficientnet import efficientnet_weights_file, make_efficientnet_encoder

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "DINOv2ViT",
    "FrozenEncoder",
    "efficientnet_weights_file",
    "frozen_encoder_module",
    "make_dinov2_encoder",
    "make_efficientnet_encoder",
]
