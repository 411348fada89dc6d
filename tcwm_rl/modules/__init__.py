"""Neural-network building blocks (plain ``nn.Module``s; the world model wraps them in
TensorDictModules with explicit keys)."""

from tcwm_rl.modules.encoders import ConvEncoder, RandomShift, StateEncoder
from tcwm_rl.modules.ensemble import EnsembleLayerNorm, EnsembleLinear, QEnsemble
from tcwm_rl.modules.frozen import FrozenEncoder, frozen_encoder_module
from tcwm_rl.modules.init import trunc_normal_init_, zero_last_layer_
from tcwm_rl.modules.mlp import (
    LatentActionMLP,
    Mish,
    NormedLinear,
    SimNorm,
    SparseDropout,
    mlp,
)
from tcwm_rl.modules.policy import TanhGaussianPolicy
from tcwm_rl.modules.predictor import ActionConditionedPredictor, AdaLNZeroBlock
from tcwm_rl.modules.two_hot import TwoHot
from tcwm_rl.modules.vision import ImageEncoder, Projector, SmallConvNet, ViT, ViTBlock

__all__ = [
    "ActionConditionedPredictor",
    "AdaLNZeroBlock",
    "ConvEncoder",
    "EnsembleLayerNorm",
    "EnsembleLinear",
    "FrozenEncoder",
    "ImageEncoder",
    "LatentActionMLP",
    "Mish",
    "NormedLinear",
    "Projector",
    "QEnsemble",
    "RandomShift",
    "SimNorm",
    "SmallConvNet",
    "SparseDropout",
    "StateEncoder",
    "TanhGaussianPolicy",
    "TwoHot",
    "ViT",
    "ViTBlock",
    "frozen_encoder_module",
    "mlp",
    "trunc_normal_init_",
    "zero_last_layer_",
]
