"""TD-MPC2's weight initialisation (``tdmpc2/common/init.py: weight_init``)."""

from __future__ import annotations

from torch import nn

from tcwm_rl.modules.ensemble import EnsembleLinear


def trunc_normal_init_(module: nn.Module, std: float = 0.02) -> nn.Module:
    """Truncated-normal weights and zero biases for every linear layer in ``module``.

    Every ``nn.Linear`` and ``EnsembleLinear`` weight in ``module`` is drawn from a normal of
    ``std`` truncated at +-2 (absolute, torch's default bounds), every bias zero; LayerNorms,
    convs and other layers keep their own init, as in the reference.

    Args:
        module: the module to initialise in place.
        std: the standard deviation of the normal.

    Returns:
        ``module``.
    """
    for layer in module.modules():
        if isinstance(layer, nn.Linear | EnsembleLinear):
            nn.init.trunc_normal_(layer.weight, std=std)
            if layer.bias is not None:
                nn.init.zeros_(layer.bias)
    return module


def zero_last_layer_(module: nn.Module) -> nn.Module:
    """Zero the weight and bias of the last ``nn.Linear`` / ``EnsembleLinear`` in ``module``.

    TD-MPC2 starts the reward and Q heads this way, so their first predictions are 0.

    Args:
        module: the module to change in place.

    Returns:
        ``module``.

    Raises:
        ValueError: if the module holds no linear layer.
    """
    last = [m for m in module.modules() if isinstance(m, nn.Linear | EnsembleLinear)]
    if not last:
        raise ValueError("zero_last_layer_: the module holds no linear layer.")
    nn.init.zeros_(last[-1].weight)
    if last[-1].bias is not None:
        nn.init.zeros_(last[-1].bias)
    return module
