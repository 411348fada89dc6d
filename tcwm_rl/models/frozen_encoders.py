"""``make_frozen_encoder``: a frozen visual encoder by backend name (TC-WM).

``make_frozen_encoder(backend, output, input_size, weights_path, feature_stride)`` builds a
``FrozenEncoder``: uint8 frames ``[..., 3, H, W]`` (any leading dims) -> a pooled embedding
``[..., D]`` or a patch grid ``[..., N, C]`` (``N = h * w`` in row-major order, ``grid_hw``).

Backends (``FROZEN_BACKENDS``):

- ``efficientnet_lite0`` (``tcwm_rl.modules.frozen.efficientnet``): ImageNet-supervised, weights
  shipped in a package; default 96 px; ``feature_stride`` 32 (last map), 16 or 8.
- ``dinov2_vits14`` (``tcwm_rl.modules.frozen.dinov2``): from a local
  ``dinov2_vits14_pretrain.pth``; default 224 px.
- ``lewm`` (``tcwm_rl.models.lewm_run``): the ``ImageEncoder`` of a ``recipes/lewm.py`` run
  (its checkpoint folder with its ``config.yaml``); pooled only. It builds a world model, so
  this registry lives in ``models`` rather than next to the backbones in ``modules``.
"""

from __future__ import annotations

from pathlib import Path

from tcwm_rl.models.lewm_run import make_lewm_encoder
from tcwm_rl.modules.frozen import FrozenEncoder, make_dinov2_encoder, make_efficientnet_encoder
from tcwm_rl.modules.frozen.base import OUTPUTS
from tcwm_rl.modules.frozen.dinov2 import DINOV2_INPUT_SIZE, DINOV2_PATCH_SIZE
from tcwm_rl.modules.frozen.efficientnet import EFFICIENTNET_INPUT_SIZE, EFFICIENTNET_STRIDES

FROZEN_BACKENDS = ("efficientnet_lite0", "dinov2_vits14", "lewm")
# Feature strides each backend can give (None: its last map; listed first = the default).
FEATURE_STRIDES = {
    "efficientnet_lite0": EFFICIENTNET_STRIDES,
    "dinov2_vits14": (DINOV2_PATCH_SIZE,),
    "lewm": (None,),
}


def make_frozen_encoder(
    backend: str,
    output: str = "pooled",
    input_size: int | None = None,
    weights_path: str | Path | None = None,
    feature_stride: int | None = None,
) -> FrozenEncoder:
    """The frozen encoder of a backend, by name.

    Args:
        backend: one of ``FROZEN_BACKENDS``.
        output: ``"pooled"`` or ``"grid"``.
        input_size: the input size in px; None: the backend's default.
        weights_path: the weights file (dinov2: ``dinov2_vits14_pretrain.pth``; lewm: a LeWM
            run's folder; efficientnet: None uses the file shipped in its package).
        feature_stride: which feature map, one of ``FEATURE_STRIDES[backend]`` (None: the
            backend's last one).

    Returns:
        The frozen encoder.

    Raises:
        ValueError: if the backend, output, input size or feature stride is not available.
    """
    if backend not in FROZEN_BACKENDS:
        raise ValueError(
            f"unknown frozen encoder backend {backend!r}; choose one of {FROZEN_BACKENDS}."
        )
    if output not in OUTPUTS:
        raise ValueError(f"frozen encoder output must be one of {OUTPUTS}, got {output!r}.")
    if input_size is not None and (int(input_size) != input_size or input_size < 1):
        raise ValueError(f"input_size must be a positive integer, got {input_size!r}.")
    strides = FEATURE_STRIDES[backend]
    if feature_stride is not None and feature_stride not in strides:
        raise ValueError(
            f"frozen encoder {backend}: feature_stride {feature_stride!r} is not available; "
            f"choose one of {[s for s in strides if s is not None] or 'none (leave it null)'}."
        )
    path = None if weights_path is None else Path(weights_path)
    if backend == "efficientnet_lite0":
        size = input_size or EFFICIENTNET_INPUT_SIZE
        return make_efficientnet_encoder(output, size, path, feature_stride or strides[0])
    if backend == "dinov2_vits14":
        return make_dinov2_encoder(output, input_size or DINOV2_INPUT_SIZE, path)
    return make_lewm_encoder(output, input_size, path)
