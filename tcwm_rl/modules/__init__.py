"""Neural-network building blocks (plain ``nn.Module``s; the world model wraps them in
TensorDictModules with explicit keys)."""

from tcwm_rl.modules.encoders import ConvEncoder, RandomShift, StateEncoder, shared_shifts
from tcwm_rl.modules.ensemble import (
    DynamicsEnsemble,
    EnsembleLayerNorm,
    EnsembleLinear,
    QEnsemble,
)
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
from tcwm_rl.modules.told import (
    LatentActionNet,
    TOLDPolicy,
    TOLDQPair,
    elu_mlp,
    orthogonal_init_,
)
from tcwm_rl.modules.two_hot import ScalarValue, TwoHot, head_width, make_codec
from tcwm_rl.modules.vision import ImageEncoder, Projector, SmallConvNet, ViT, ViTBlock

__all__ = [
    "ActionConditionedPredictor",
    "AdaLNZeroBlock",
    "ConvEncoder",
    "DynamicsEnsemble",
    "EnsembleLayerNorm",
    "EnsembleLinear",
    "FrozenEncoder",
    "ImageEncoder",
    "LatentActionMLP",
    "LatentActionNet",
    "Mish",
    "NormedLinear",
    "Projector",
    "QEnsemble",
    "RandomShift",
    "shared_shifts",
    "ScalarValue",
    "SimNorm",
    "SmallConvNet",
    "SparseDropout",
    "StateEncoder",
    "TOLDPolicy",
    "TOLDQPair",
    "TanhGaussianPolicy",
    "TwoHot",
    "ViT",
    "ViTBlock",
    "elu_mlp",
    "frozen_encoder_module",
    "head_width",
    "make_codec",
    "mlp",
    "orthogonal_init_",
    "trunc_normal_init_",
    "zero_last_layer_",
]
