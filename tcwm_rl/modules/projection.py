"""TC-WM's task-centric projection: a frozen visual embedding and a proprio embedding mapped
by one linear map to a compact latent ``z = [z^s ; z^c]``, and the linear decoder back."""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from tcwm_rl.modules.mlp import mlp

PROJECTION_KINDS = ("linear", "random", "mlp")


class _FixedLinear(nn.Module):
    """``x @ W^T`` with a fixed Gaussian ``W [out, in]`` (std ``1/sqrt(in)``) held as a
    buffer: it moves with the module and is saved, but is no parameter and gets no grad."""

    def __init__(self, in_features: int, out_features: int) -> None:
        super().__init__()
        self.register_buffer(
            "weight", torch.randn(out_features, in_features) / math.sqrt(in_features)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.weight)


def _positive(name: str, value: int) -> None:
    if value < 1:
        raise ValueError(f"TaskCentricProjection: {name} must be >= 1, got {value}.")


class TaskCentricProjection(nn.Module):
    """``z = W [e ; p]`` with ``p = MLP(proprio)``.

    ``embedding [..., E]``, ``proprio [..., P]`` -> ``z [..., latent_dim]``.
    ``z[..., :aligned_dim]`` is ``z^s`` (aligned with proprioception by the loss), the rest
    ``z^c``. ``kind``: ``"linear"`` (trainable ``W``, no bias: TC-WM), ``"random"`` (a fixed
    random ``W``, a buffer) or ``"mlp"`` (Linear -> GELU -> Linear, hidden ``2 * latent_dim``,
    in place of ``W``); the two last are ablations. The proprio MLP
    (``P -> proprio_embed_dim -> proprio_embed_dim``) is trainable in every kind.

    Args:
        embed_dim: E, the width of the frozen embedding (>= 1).
        proprio_dim: P, the width of the proprio vector (>= 1).
        latent_dim: the width of ``z`` (>= 1).
        aligned_dim: the width of ``z^s`` (>= 1, < ``latent_dim`` so ``z^c`` is not empty).
        proprio_embed_dim: the width of the proprio MLP (>= 1).
        kind: ``"linear"``, ``"random"`` or ``"mlp"``.

    Raises:
        ValueError: if a width is below 1, ``aligned_dim`` >= ``latent_dim`` or ``kind`` is
            not one of ``PROJECTION_KINDS``.
    """

    def __init__(
        self,
        embed_dim: int,
        proprio_dim: int,
        latent_dim: int,
        aligned_dim: int = 64,
        proprio_embed_dim: int = 64,
        kind: str = "linear",
    ) -> None:
        super().__init__()
        for name, value in [
            ("embed_dim", embed_dim),
            ("proprio_dim", proprio_dim),
            ("latent_dim", latent_dim),
            ("aligned_dim", aligned_dim),
            ("proprio_embed_dim", proprio_embed_dim),
        ]:
            _positive(name, value)
        if aligned_dim >= latent_dim:
            raise ValueError(
                f"TaskCentricProjection: aligned_dim ({aligned_dim}) must be < latent_dim "
                f"({latent_dim}) so that the context part z^c is not empty."
            )
        if kind not in PROJECTION_KINDS:
            raise ValueError(
                f"TaskCentricProjection: kind must be one of {PROJECTION_KINDS}, got {kind!r}."
            )
        self.embed_dim, self.proprio_dim = embed_dim, proprio_dim
        self.latent_dim, self.aligned_dim, self.kind = latent_dim, aligned_dim, kind
        self.proprio_embed = mlp(proprio_dim, [proprio_embed_dim], proprio_embed_dim)
        in_dim = embed_dim + proprio_embed_dim
        if kind == "linear":
            self.map: nn.Module = nn.Linear(in_dim, latent_dim, bias=False)
        elif kind == "random":
            self.map = _FixedLinear(in_dim, latent_dim)
        else:
            self.map = nn.Sequential(
                nn.Linear(in_dim, 2 * latent_dim), nn.GELU(), nn.Linear(2 * latent_dim, latent_dim)
            )

    @property
    def aligned_slice(self) -> slice:
        return slice(0, self.aligned_dim)

    @property
    def context_slice(self) -> slice:
        return slice(self.aligned_dim, self.latent_dim)

    def aligned(self, z: torch.Tensor) -> torch.Tensor:
        """``z^s [..., aligned_dim]``.

        Args:
            z: the latent ``[..., latent_dim]``.

        Returns:
            ``z^s [..., aligned_dim]``.
        """
        return z[..., self.aligned_slice]

    def context(self, z: torch.Tensor) -> torch.Tensor:
        """``z^c [..., latent_dim - aligned_dim]``.

        Args:
            z: the latent ``[..., latent_dim]``.

        Returns:
            ``z^c [..., latent_dim - aligned_dim]``.
        """
        return z[..., self.context_slice]

    def project_x(self, x: torch.Tensor) -> torch.Tensor:
        """The map alone: ``x`` -> ``z [..., Z]``.

        Args:
            x: ``[e ; p] [..., E + proprio_embed_dim]``.

        Returns:
            ``z [..., Z]``.
        """
        return self.map(x)

    def forward(self, embedding: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        if embedding.shape[-1] != self.embed_dim:
            raise ValueError(
                f"TaskCentricProjection: embedding must be [..., embed_dim={self.embed_dim}], "
                f"got shape {tuple(embedding.shape)}."
            )
        if proprio.shape[-1] != self.proprio_dim:
            raise ValueError(
                f"TaskCentricProjection: proprio must be [..., proprio_dim={self.proprio_dim}], "
                f"got shape {tuple(proprio.shape)}."
            )
        x = torch.cat([embedding, self.proprio_embed(proprio)], dim=-1)
        return self.project_x(x)


class LinearDecoder(nn.Module):
    """``z [..., latent_dim]`` -> reconstructed frozen embedding ``[..., embed_dim]``.

    One Linear: TC-WM's reconstruction keeps the whole embedding recoverable from ``z``.

    Args:
        latent_dim: the width of ``z``.
        embed_dim: the width of the frozen embedding.
    """

    def __init__(self, latent_dim: int, embed_dim: int) -> None:
        super().__init__()
        self.linear = nn.Linear(latent_dim, embed_dim)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.linear(z)


class TCWMEncoder(nn.Module):
    """Frozen visual encoder + ``TaskCentricProjection``.

    ``forward(pixels [..., 3, H, W] uint8, proprio [..., P]) -> z [..., Z]`` (the planner's
    encoder call); ``project(embedding [..., E], proprio) -> z`` (the loss, on cached
    embeddings). ``frozen`` maps pixels to ``[..., E]`` or a patch grid ``[..., N, C]``, which
    is flattened to ``[..., N * C]``. It runs under ``no_grad`` and stays in eval mode; its
    parameters keep the ``requires_grad`` they came with (False for a frozen backbone).

    Args:
        frozen: the frozen visual encoder.
        projection: the projection of its embedding and the proprio.
    """

    def __init__(self, frozen: nn.Module, projection: TaskCentricProjection) -> None:
        super().__init__()
        self.frozen, self.projection = frozen, projection
        self.frozen.eval()

    def train(self, mode: bool = True) -> TCWMEncoder:
        super().train(mode)
        self.frozen.eval()
        return self

    def embed(self, pixels: torch.Tensor) -> torch.Tensor:
        """``pixels [..., 3, H, W]`` -> flattened frozen embedding ``[..., E]``.

        Args:
            pixels: the frames ``[..., 3, H, W]``.

        Returns:
            The flattened frozen embedding ``[..., E]``.

        Raises:
            ValueError: if the frozen encoder does not keep the pixels' leading dims.
        """
        lead = pixels.dim() - 3
        with torch.no_grad():
            out = self.frozen(pixels)
        if out.dim() < lead + 1 or out.shape[:lead] != pixels.shape[:lead]:
            raise ValueError(
                f"TCWMEncoder: the frozen encoder must keep the pixels' leading dims "
                f"{tuple(pixels.shape[:lead])}, got output shape {tuple(out.shape)}."
            )
        return out.flatten(lead)

    def project(self, embedding: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        return self.projection(embedding, proprio)

    def forward(self, pixels: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        return self.project(self.embed(pixels), proprio)
