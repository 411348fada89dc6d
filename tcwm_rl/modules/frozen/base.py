"""``FrozenEncoder`` and the weights-file checks every backend shares."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torch.nn import functional as F

OUTPUTS = ("pooled", "grid")
WEIGHTS_CONFIG_KEY = "frozen.weights_path"


class FrozenEncoder(nn.Module):
    """A pretrained backbone with no gradient and always in eval mode.

    ``forward(pixels)``: uint8 ``[..., 3, H, W]`` -> ``[..., *out_shape]`` (resized
    bilinearly with antialias when ``H, W != input_size``, then ``(x - mean) / std`` in pixel
    units).

    Args:
        backbone: maps normalised float frames ``[N, 3, input_size, input_size]`` to
            ``[N, *out_shape]``.
        backend: the backend's name.
        output: the kind of output (``OUTPUTS``: ``"pooled"`` or ``"grid"``).
        input_size: the side in pixels the frames are resized to.
        out_shape: the backbone's output shape per frame.
        mean: the per-channel mean in pixel units; None passes 0..255 floats, for a backbone
            that scales itself.
        std: the per-channel std in pixel units.
        grid_hw: the backbone's patch grid ``(h, w)`` (None when it has none).
        weights_path: the file the weights came from (the embedding cache keys on it).
        feature_stride: input pixels per grid cell of the feature map (None: no grid).
    """

    def __init__(
        self,
        backbone: nn.Module,
        *,
        backend: str,
        output: str,
        input_size: int,
        out_shape: tuple[int, ...],
        mean: Sequence[float] | None = None,
        std: Sequence[float] | None = None,
        grid_hw: tuple[int, int] | None = None,
        weights_path: Path | None = None,
        feature_stride: int | None = None,
    ) -> None:
        super().__init__()
        self.backbone = backbone.requires_grad_(False)
        self.feature_stride = feature_stride
        self._backend, self._output, self._input_size = backend, output, input_size
        self._out_shape, self.grid_hw, self.weights_path = tuple(out_shape), grid_hw, weights_path
        self.normalize = mean is not None
        if self.normalize:
            self.register_buffer("mean", torch.tensor(mean).view(3, 1, 1), persistent=False)
            self.register_buffer("std", torch.tensor(std).view(3, 1, 1), persistent=False)
        self.train(False)

    @property
    def backend(self) -> str:
        return self._backend

    @property
    def output(self) -> str:
        return self._output

    @property
    def input_size(self) -> int:
        return self._input_size

    @property
    def out_shape(self) -> tuple[int, ...]:
        return self._out_shape

    def train(self, mode: bool = True) -> FrozenEncoder:
        """Stays in eval mode whatever ``mode`` (BatchNorm statistics, dropout stay frozen).

        Args:
            mode: ignored.

        Returns:
            ``self``.
        """
        return super().train(False)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        if pixels.dtype != torch.uint8 or pixels.dim() < 3 or pixels.shape[-3] != 3:
            raise ValueError(
                f"FrozenEncoder({self.backend}): expected uint8 frames [..., 3, H, W], got "
                f"{pixels.dtype} {list(pixels.shape)}."
            )
        lead = pixels.shape[:-3]
        x = pixels.reshape(math.prod(lead), *pixels.shape[-3:]).float()
        size = (self.input_size, self.input_size)
        if x.shape[-2:] != size:
            x = F.interpolate(x, size=size, mode="bilinear", antialias=True, align_corners=False)
        if self.normalize:
            x = (x - self.mean) / self.std
        with torch.no_grad():
            out = self.backbone(x)
        return out.reshape(*lead, *self.out_shape)

    def extra_repr(self) -> str:
        return (
            f"backend={self.backend}, output={self.output}, input_size={self.input_size}, "
            f"feature_stride={self.feature_stride}"
        )


def frozen_encoder_module(
    encoder: FrozenEncoder, in_key: NestedKey = "pixels", out_key: NestedKey = "embedding"
) -> TensorDictModule:
    """``encoder`` as a TensorDictModule: reads uint8 ``in_key``, writes ``out_key``.

    Args:
        encoder: the frozen encoder.
        in_key: the key of the uint8 frames it reads.
        out_key: the key of the embedding it writes.

    Returns:
        The TensorDictModule.
    """
    return TensorDictModule(encoder, in_keys=[in_key], out_keys=[out_key])


def require_weights_file(path: Path | None, what: str) -> Path:
    """``path``, checked to be a file.

    Args:
        path: the weights file, or None.
        what: the file expected, named in the error.

    Returns:
        ``path``.

    Raises:
        FileNotFoundError: if ``path`` is None or not a file, naming ``what`` and the config
            key that sets it.
    """
    if path is None:
        raise FileNotFoundError(
            f"this frozen encoder needs {what}; no weights_path was given (set the config key "
            f"{WEIGHTS_CONFIG_KEY})."
        )
    if not path.is_file():
        raise FileNotFoundError(
            f"weights_path {path} does not exist; expected {what} there (config key "
            f"{WEIGHTS_CONFIG_KEY})."
        )
    return path


def read_state_dict(path: Path, what: str) -> dict[str, torch.Tensor]:
    """The state dict in the weights file ``path``.

    Args:
        path: the weights file.
        what: what the file should hold, named in the error.

    Returns:
        The state dict.

    Raises:
        ValueError: if the file cannot be read or holds no state dict, naming ``what``.
    """
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(f"{path} cannot be read as {what} ({err}).") from err
    if not isinstance(state, Mapping):
        raise ValueError(f"{path} is not a state dict ({what}); it holds a {type(state).__name__}.")
    return dict(state)


def load_checked(module: nn.Module, state: Mapping[str, torch.Tensor], path: Path) -> None:
    """``module.load_state_dict(state)`` after checking every key and shape.

    Args:
        module: the module to load into.
        state: the state dict.
        path: the file the state dict came from, named in the error.

    Raises:
        ValueError: naming the first missing, mis-shaped or unexpected key (and the expected
            shape).
    """
    expected = module.state_dict()
    for key, value in expected.items():
        if key not in state:
            raise ValueError(
                f"{path}: key {key!r} is missing (expected shape {tuple(value.shape)}); the file "
                f"does not hold the weights of {type(module).__name__}."
            )
        found = tuple(getattr(state[key], "shape", ()))
        if found != tuple(value.shape):
            raise ValueError(
                f"{path}: key {key!r} has shape {found}, expected shape {tuple(value.shape)}."
            )
    unexpected = [key for key in state if key not in expected]
    if unexpected:
        raise ValueError(
            f"{path}: unexpected key {unexpected[0]!r} (and {len(unexpected) - 1} more); the file "
            f"does not hold the weights of {type(module).__name__}."
        )
    module.load_state_dict(state)
