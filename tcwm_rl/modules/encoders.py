"""Observation encoders: an MLP for state vectors, a conv net for stacked 64x64 frames, and
the sum of one encoder per modality (state + pixels)."""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from contextvars import ContextVar

import torch
from torch import nn

from tcwm_rl.modules.mlp import SimNorm, mlp


class StateEncoder(nn.Module):
    """State vector ``[..., obs_dim]`` -> SimNorm latent ``[..., latent_dim]``.

    Args:
        obs_dim: the width of the state vector.
        latent_dim: the latent width.
        hidden: the hidden layer widths of the MLP.
        simnorm_group: SimNorm group size.
    """

    def __init__(
        self, obs_dim: int, latent_dim: int, hidden: Sequence[int], simnorm_group: int = 8
    ) -> None:
        super().__init__()
        self.net = mlp(obs_dim, hidden, latent_dim, out_activation=SimNorm(simnorm_group))

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.net(observation)


# (RandomShift, batch size) -> the offsets its first call drew, inside ``shared_shifts()``
_SHARED_SHIFTS: ContextVar[dict[tuple[int, int], torch.Tensor] | None] = ContextVar(
    "shared_shifts", default=None
)


@contextmanager
def shared_shifts() -> Iterator[None]:
    """Within it, each :class:`RandomShift` reuses the offsets its first call drew for a batch
    of the same size: one augmentation of a batch encoded twice (TD-MPC's online and EMA target
    encoders read the same shifted next frames, ``tdmpc.py: update``'s one ``aug``)."""
    token = _SHARED_SHIFTS.set({})
    try:
        yield
    finally:
        _SHARED_SHIFTS.reset(token)


class RandomShift(nn.Module):
    """Random-shift augmentation (DrQ, TD-MPC2's ``ShiftAug``).

    Pads by ``pad`` (replicate) and crops back at a random integer offset in ``[-pad, pad]``
    per image and axis. Input ``[N, C, H, W]`` of any dtype (uint8 frames shift before they
    become floats); the images must be square.

    TD-MPC2 (``common/layers.py: ShiftAug``, pad 3) crops with ``grid_sample`` at pixel
    centres: the same crops up to float rounding of the bilinear weights (within 0.002 on the
    0-255 scale; rounded, equal), and on CPU from the same torch seed the same offsets. Here one
    gather of each image's pixels at clamped indices (the replicate padding) skips the
    bilinear sampling and the padded copy, several times faster on CPU.

    Inside :func:`shared_shifts` a second call on a batch of the same size reuses the first
    call's offsets.

    Args:
        pad: the largest shift in pixels; 0 is the identity.
        in_eval: shift in eval mode too. ``True`` is TD-MPC2's: its ``ShiftAug`` has no
            train/eval switch, so every encoding shifts (acting, planning, evaluation
            episodes, TD targets). ``False`` (DrQ's use) shifts in training mode only.

    Raises:
        ValueError: if ``pad`` is not a non-negative integer.
    """

    def __init__(self, pad: int = 3, in_eval: bool = True) -> None:
        super().__init__()
        if int(pad) != pad or pad < 0:
            raise ValueError(f"RandomShift pad must be a non-negative integer, got {pad!r}.")
        self.pad, self.in_eval = int(pad), bool(in_eval)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.pad == 0 or not (self.training or self.in_eval):
            return x
        n, c, h, w = x.shape
        if h != w:
            raise ValueError(f"RandomShift expects square images, got {h}x{w}.")
        shared, key = _SHARED_SHIFTS.get(), (id(self), n)
        shift = None if shared is None else shared.get(key)
        if shift is None:
            # one draw of [N, 2] integers in [0, 2 pad], as ShiftAug's: (x, y) offset + pad
            shift = torch.randint(0, 2 * self.pad + 1, (n, 2), device=x.device) - self.pad
            if shared is not None:
                shared[key] = shift
        pixels = torch.arange(h, device=x.device)
        cols = (pixels + shift[:, :1]).clamp_(0, w - 1)  # [N, W]
        rows = (pixels + shift[:, 1:]).clamp_(0, h - 1)  # [N, H]
        index = (rows[:, :, None] * w + cols[:, None, :]).reshape(n, 1, h * w)
        return x.reshape(n, c, h * w).gather(2, index.expand(n, c, h * w)).reshape(n, c, h, w)

    def extra_repr(self) -> str:
        return f"pad={self.pad}, in_eval={self.in_eval}"


CONV_INITS: tuple[str, ...] = ("default", "orthogonal")


class ConvEncoder(nn.Module):
    """Stacked uint8 frames ``[..., C, 64, 64]`` -> SimNorm latent ``[..., latent_dim]``.

    TD-MPC2's pixel encoder (``common/layers.py: conv``): random shift (pad 3), x / 255 - 0.5,
    Conv2d(C, 32, 7, s2) ReLU, Conv2d(32, 32, 5, s2) ReLU, Conv2d(32, 32, 3, s2) ReLU,
    Conv2d(32, 32, 3, s1), Flatten, SimNorm, at torch's default conv init (TD-MPC2's
    ``weight_init`` touches only Linear and Embedding layers); the flat conv output (512 for
    64x64 frames and 32 channels) is the latent. The defaults are TD-MPC2's. The frames are
    converted to float here, never in the replay buffer.

    Extensions and deviations (named options; the ``cpu`` model size uses them):

    - ``latent_dim != conv_dim`` adds Linear -> LayerNorm before SimNorm (TD-MPC2 cannot run at
      such a latent: its pixel latent is the conv output). The norm as the state encoder ends:
      without it the projection's outputs grew to ~20 during pretraining, saturating every
      SimNorm group (latent std across frames 2e-9, effective rank 3.2; with it 8e-4 and 13.3).
    - ``conv_init="orthogonal"``: the convs start orthogonal with ReLU gain, zero bias (TD-MPC1,
      DrQ-v2). Torch's default shrinks a small object's signal through the four convs: conv
      features of cartpole frames differ by 0.002 across frames at the default and 0.05
      orthogonal (benchmarks/pixel_representation.py).
    - ``shift_pad``, ``shift_in_eval``: see :class:`RandomShift` (TD-MPC2: 3, True).
    - ``out_norm=False``: the frames' branch of a :class:`SumFusedEncoder`: a plain Linear
      projection to ``latent_dim`` (at any conv width) and no norm, the fused encoder's norm
      following the sum.

    Args:
        in_channels: C (3 x stacked frames).
        latent_dim: the latent width; the conv output's width (512 at 64x64, 32 channels)
            needs no projection.
        image_size: H = W of the frames.
        channels: conv channels (TD-MPC2's ``num_channels``).
        shift_pad: random shift in pixels (0: none).
        shift_in_eval: shift in eval mode too (TD-MPC2), or in training mode only.
        conv_init: ``"default"`` (torch's, TD-MPC2) or ``"orthogonal"``.
        simnorm_group: SimNorm group size.
        out_norm: end in SimNorm (after LayerNorm when projecting); False: a plain Linear
            projection to ``latent_dim``, no norm.

    Raises:
        ValueError: if ``conv_init`` is not one of ``CONV_INITS``.
    """

    def __init__(
        self,
        in_channels: int,
        latent_dim: int,
        image_size: int = 64,
        channels: int = 32,
        shift_pad: int = 3,
        shift_in_eval: bool = True,
        conv_init: str = "default",
        simnorm_group: int = 8,
        out_norm: bool = True,
    ) -> None:
        super().__init__()
        if conv_init not in CONV_INITS:
            raise ValueError(
                f"ConvEncoder conv_init must be one of {list(CONV_INITS)}, got {conv_init!r}."
            )
        self.augment = RandomShift(shift_pad, in_eval=shift_in_eval)
        self.convs = nn.Sequential(
            nn.Conv2d(in_channels, channels, 7, stride=2),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 5, stride=2),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, stride=2),
            nn.ReLU(inplace=True),
            nn.Conv2d(channels, channels, 3, stride=1),
            nn.Flatten(),
        )
        if conv_init == "orthogonal":
            for conv in self.convs:
                if isinstance(conv, nn.Conv2d):
                    nn.init.orthogonal_(conv.weight, nn.init.calculate_gain("relu"))
                    nn.init.zeros_(conv.bias)
        with torch.no_grad():
            conv_dim = self.convs(torch.zeros(1, in_channels, image_size, image_size)).shape[-1]
        if not out_norm:
            self.project: nn.Module = nn.Linear(conv_dim, latent_dim)
        elif conv_dim == latent_dim:
            self.project = nn.Identity()
        else:
            self.project = nn.Sequential(nn.Linear(conv_dim, latent_dim), nn.LayerNorm(latent_dim))
        self.simnorm = SimNorm(simnorm_group) if out_norm else nn.Identity()
        self.in_channels, self.image_size, self.conv_dim = in_channels, image_size, conv_dim
        self.conv_init = conv_init
        self.convs.to(memory_format=torch.channels_last)  # ~1.5x faster convs on CPU

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        if pixels.shape[-3:] != (self.in_channels, self.image_size, self.image_size):
            raise ValueError(
                f"ConvEncoder expects pixels [..., {self.in_channels}, {self.image_size}, "
                f"{self.image_size}], got {tuple(pixels.shape)}."
            )
        lead = pixels.shape[:-3]
        z = self.simnorm(self.project(self.conv_features(pixels.reshape(-1, *pixels.shape[-3:]))))
        return z.reshape(*lead, -1)

    def conv_features(self, pixels: torch.Tensor) -> torch.Tensor:
        """Frames ``[N, C, H, W]`` -> flat conv features ``[N, conv_dim]``.

        The frames are shifted as :attr:`augment` says; the features are what the projection
        reads.

        Args:
            pixels: frames ``[N, C, H, W]``, uint8 or float in [0, 255].

        Returns:
            The flat conv features ``[N, conv_dim]``.
        """
        x = self.augment(pixels)
        x = x.to(torch.float32, memory_format=torch.channels_last, copy=True)
        return self.convs(x.div_(255.0).sub_(0.5))

    def extra_repr(self) -> str:
        return f"conv_init={self.conv_init!r}"


class SumFusedEncoder(nn.Module):
    """One encoder per modality, their outputs summed, then ``out``: ``[..., latent_dim]``.

    TD-MPC's fusion of modalities (its author's answer, nicklashansen/tdmpc issue #10, and
    facebookresearch/modem ``algorithm/tdmpc.py``): each modality's features are projected to
    the latent width and the projections summed. Each of ``encoders`` ends in that projection
    (no norm of its own); ``out`` is the method's output norm after the sum (TD-MPC2:
    LayerNorm -> SimNorm; TOLD: none). The model's ``in_keys`` are :attr:`keys`, in order.

    Args:
        encoders: observation key -> its encoder (``[..., *shape] -> [..., latent_dim]``); the
            keys' order is the order ``forward`` takes the observations in.
        out: applied to the sum; None: the sum is the latent.

    Raises:
        ValueError: if ``encoders`` is empty.
    """

    def __init__(self, encoders: Mapping[str, nn.Module], out: nn.Module | None = None) -> None:
        super().__init__()
        if not encoders:
            raise ValueError("SumFusedEncoder needs at least one encoder, got none.")
        self.keys = list(encoders)
        self.encoders = nn.ModuleDict(encoders)
        self.out = nn.Identity() if out is None else out

    def forward(self, *observations: torch.Tensor) -> torch.Tensor:
        if len(observations) != len(self.keys):
            raise ValueError(
                f"SumFusedEncoder reads {len(self.keys)} observations ({self.keys}, in that "
                f"order), got {len(observations)}."
            )
        projections = [self.encoders[k](x) for k, x in zip(self.keys, observations, strict=True)]
        return self.out(torch.stack(projections).sum(0))
