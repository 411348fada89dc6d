"""Image encoders of the JEPA recipes: a small conv net (CPU scale) or a ViT (paper scale),
then LeWM's projector MLP with BatchNorm. ``ViTBlock`` is also the block of the frozen
DINOv2 backbone (``tcwm_rl.modules.frozen.dinov2``).

``ImageEncoder(backbone, projector)``: uint8 frames ``[..., 3, H, W]`` -> embeddings
``[..., latent_dim]`` (any leading dims; frames are scaled to [-1, 1] here, never in the
buffer).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn
from torch.nn import functional as F


class SmallConvNet(nn.Module):
    """Four strided 3x3 convs (GELU) and a Linear: ``[N, 3, H, W]`` -> ``[N, out_dim]``.

    Args:
        image_size: H = W of the frames.
        channels: the first conv's channels (doubled per conv up to 4x).
        out_dim: the output width.
    """

    def __init__(self, image_size: int = 64, channels: int = 32, out_dim: int = 128) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        in_ch = 3
        for i in range(4):
            out_ch = channels * (2 ** min(i, 2))
            layers += [nn.Conv2d(in_ch, out_ch, 3, stride=2, padding=1), nn.GELU()]
            in_ch = out_ch
        self.convs = nn.Sequential(*layers, nn.Flatten())
        with torch.no_grad():
            flat = self.convs(torch.zeros(1, 3, image_size, image_size)).shape[-1]
        self.head = nn.Linear(flat, out_dim)
        self.out_dim = out_dim
        self.convs.to(memory_format=torch.channels_last)  # faster convs (and their backward) on CPU

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.convs(x))


class SelfAttention(nn.Module):
    """Multi-head self-attention, fused QKV projection and SDPA: ``[N, T, dim]`` -> same.

    Args:
        dim: the width (a multiple of ``num_heads``).
        num_heads: the number of heads.

    Raises:
        ValueError: if ``dim`` is not a multiple of ``num_heads``.
    """

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(
                f"SelfAttention: dim ({dim}) must be a multiple of num_heads ({num_heads})."
            )
        self.num_heads = num_heads
        self.qkv, self.proj = nn.Linear(dim, 3 * dim), nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, t, d = x.shape
        q, k, v = self.qkv(x).view(n, t, 3, self.num_heads, -1).permute(2, 0, 3, 1, 4)
        return self.proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(n, t, d))


class Mlp(nn.Module):
    """``fc2(GELU(fc1(x)))``: the transformer block's MLP.

    Args:
        dim: the input and output width.
        hidden: the hidden width.
    """

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1, self.act, self.fc2 = nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    """A learned per-channel scale ``x * gamma``, ``gamma`` starting at ``init``.

    Args:
        dim: the number of channels.
        init: the initial value of ``gamma``.
    """

    def __init__(self, dim: int, init: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


# Keys of a ViTBlock state dict written before the block took DINOv2's module names.
_LEGACY_KEYS = {
    "qkv.": "attn.qkv.",
    "proj.": "attn.proj.",
    "mlp.0.": "mlp.fc1.",
    "mlp.2.": "mlp.fc2.",
}


class ViTBlock(nn.Module):
    """Pre-norm transformer block: ``x + ls1(attn(norm1(x)))``, then ``x + ls2(mlp(norm2(x)))``.

    Self-attention and a GELU MLP, both residual. Module names are DINOv2's (``attn.qkv``,
    ``mlp.fc1``, ``ls1.gamma``, ...), so its checkpoints load as they are; a state dict of
    the earlier layout (``qkv``, ``proj``, ``mlp.0``, ``mlp.2``) loads too.

    Args:
        dim: the width.
        num_heads: the number of attention heads.
        mlp_ratio: the MLP's hidden width as a multiple of ``dim``.
        layer_scale: initial value of the LayerScales ``ls1``/``ls2`` (DINOv2: 1e-5), None
            for none.
        eps: the LayerNorms' epsilon.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        layer_scale: float | None = None,
        eps: float = 1e-5,
    ) -> None:
        super().__init__()
        # Registered as the earlier layout was (norms, attention, MLP): an optimizer state
        # refers to the parameters by this order.
        self.norm1, self.norm2 = nn.LayerNorm(dim, eps=eps), nn.LayerNorm(dim, eps=eps)
        self.attn = SelfAttention(dim, num_heads)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls1 = nn.Identity() if layer_scale is None else LayerScale(dim, layer_scale)
        self.ls2 = nn.Identity() if layer_scale is None else LayerScale(dim, layer_scale)
        self.register_load_state_dict_pre_hook(_rename_legacy_keys)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


def _rename_legacy_keys(
    module: nn.Module, state_dict: dict[str, Any], prefix: str, *args: Any
) -> None:
    """Load-state-dict pre-hook of ViTBlock: renames the earlier layout's keys in place."""
    for key in [k for k in state_dict if k.startswith(prefix)]:
        local = key[len(prefix) :]
        for old, new in _LEGACY_KEYS.items():
            if local.startswith(old):
                state_dict[prefix + new + local[len(old) :]] = state_dict.pop(key)
                break


VIT_INITS = ("default", "hf")


class ViT(nn.Module):
    """Vision transformer returning the final CLS token: ``[N, 3, H, W]`` -> ``[N, dim]``.

    ViT-tiny (LeWM's paper scale): ``image_size=224, patch_size=14, dim=192, depth=12,
    num_heads=3``. LeWM's encoder is HuggingFace's ``ViTModel`` of that size, which is this
    network with ``eps=1e-12`` in every LayerNorm (``tcwm_rl.convert.from_lewm`` maps its
    weights here); ``init="hf"`` initialises as it does (every Linear and the patch conv
    trunc-normal(0.02) with zero bias, CLS token and positions trunc-normal(0.02)),
    ``"default"`` keeps torch's layer init with a zero CLS token and N(0, 0.02^2) positions.

    Args:
        image_size: H = W of the frames (a multiple of ``patch_size``).
        patch_size: the patch size in pixels.
        dim: the width.
        depth: the number of ``ViTBlock``s.
        num_heads: the number of attention heads.
        eps: the LayerNorms' epsilon.
        init: ``"default"`` or ``"hf"``.

    Raises:
        ValueError: if ``image_size`` is not a multiple of ``patch_size`` or ``init`` is not
            one of ``VIT_INITS``.
    """

    def __init__(
        self,
        image_size: int = 224,
        patch_size: int = 14,
        dim: int = 192,
        depth: int = 12,
        num_heads: int = 3,
        eps: float = 1e-5,
        init: str = "default",
    ) -> None:
        super().__init__()
        if image_size % patch_size:
            raise ValueError(
                f"ViT: image_size ({image_size}) must be a multiple of patch_size ({patch_size})."
            )
        if init not in VIT_INITS:
            raise ValueError(f"ViT: init must be one of {VIT_INITS}, got {init!r}.")
        self.patch = nn.Conv2d(3, dim, patch_size, stride=patch_size)
        num_patches = (image_size // patch_size) ** 2
        self.cls = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos = nn.Parameter(torch.randn(1, num_patches + 1, dim) * 0.02)
        self.blocks = nn.Sequential(*[ViTBlock(dim, num_heads, eps=eps) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim, eps=eps)
        self.out_dim = dim
        if init == "hf":
            self._init_as_hf()

    def _init_as_hf(self) -> None:
        """HuggingFace ViT's ``_init_weights`` (initializer_range 0.02)."""
        for module in self.modules():
            if isinstance(module, nn.Linear | nn.Conv2d):
                nn.init.trunc_normal_(module.weight, std=0.02)
                nn.init.zeros_(module.bias)
        nn.init.trunc_normal_(self.cls, std=0.02)
        nn.init.trunc_normal_(self.pos, std=0.02)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        tokens = self.patch(x).flatten(2).transpose(1, 2)
        tokens = torch.cat([self.cls.expand(len(x), -1, -1), tokens], dim=1) + self.pos
        return self.norm(self.blocks(tokens))[:, 0]


class Projector(nn.Module):
    """LeWM's projector: Linear -> BatchNorm1d -> GELU -> Linear, on ``[N, in_dim]``.

    Args:
        in_dim: the input width.
        hidden_dim: the hidden width.
        out_dim: the output width.
    """

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(in_dim, hidden_dim),
            nn.BatchNorm1d(hidden_dim),
            nn.GELU(),
            nn.Linear(hidden_dim, out_dim),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


PIXEL_NORMALIZATIONS = ("symmetric", "imagenet")
IMAGENET_MEAN, IMAGENET_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)


class ImageEncoder(nn.Module):
    """uint8 frames ``[..., 3, H, W]`` -> ``projector(backbone(frames))`` ``[..., latent_dim]``.

    Args:
        backbone: the image backbone, on ``[N, 3, H, W]`` frames.
        projector: the projector of the backbone's output.
        image_size: H = W of the frames.
        pixel_normalization: ``"symmetric"`` scales to [-1, 1]; ``"imagenet"`` to [0, 1] then
            per channel by ImageNet's mean and std (LeWM's ``ToImage`` transform).

    Raises:
        ValueError: if ``pixel_normalization`` is not one of ``PIXEL_NORMALIZATIONS``.
    """

    def __init__(
        self,
        backbone: nn.Module,
        projector: nn.Module,
        image_size: int,
        pixel_normalization: str = "symmetric",
    ) -> None:
        super().__init__()
        if pixel_normalization not in PIXEL_NORMALIZATIONS:
            raise ValueError(
                f"pixel_normalization must be one of {PIXEL_NORMALIZATIONS}, "
                f"got {pixel_normalization!r}."
            )
        self.backbone, self.projector, self.image_size = backbone, projector, image_size
        # frames become x / divisor - offset per channel
        if pixel_normalization == "symmetric":
            divisor, offset = torch.full((3,), 127.5), torch.ones(3)
        else:  # (x / 255 - mean) / std
            std, mean = torch.tensor(IMAGENET_STD), torch.tensor(IMAGENET_MEAN)
            divisor, offset = 255 * std, mean / std
        self.register_buffer("pixel_divisor", divisor.view(3, 1, 1), persistent=False)
        self.register_buffer("pixel_offset", offset.view(3, 1, 1), persistent=False)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        if pixels.shape[-3:] != (3, self.image_size, self.image_size):
            raise ValueError(
                f"ImageEncoder: expected frames [..., 3, {self.image_size}, {self.image_size}], "
                f"got {list(pixels.shape)}."
            )
        lead = pixels.shape[:-3]
        x = pixels.reshape(-1, *pixels.shape[-3:])
        x = x.to(torch.float32, memory_format=torch.channels_last, copy=True)
        x = x.div_(self.pixel_divisor).sub_(self.pixel_offset)
        return self.projector(self.backbone(x)).reshape(*lead, -1)
