"""LeWM's action-conditioned causal transformer predictor (AdaLN-zero blocks, as DiT)."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


class AdaLNZeroBlock(nn.Module):
    """Pre-norm causal transformer block whose per-token conditioning ``c`` sets the shift,
    scale and gate of both sublayers:

    ``x += gate_a * attn(LN(x) * (1 + scale_a) + shift_a)``, then the same with the GELU MLP.

    The conditioning Linear (after a SiLU) is zero-initialised, so the gates start at zero and
    the block is exactly the identity at initialisation ("AdaLN-zero"). Attention has
    ``num_heads`` heads of ``head_dim`` (one fused QKV Linear, no bias, as LeWM) and projects
    back to ``dim``. Reads ``x [B, T, dim]`` and ``c [B, T, cond_dim]``, returns ``[B, T, dim]``.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        head_dim: int,
        mlp_dim: int,
        cond_dim: int | None = None,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.num_heads, self.head_dim, self.dropout = num_heads, head_dim, dropout
        inner = num_heads * head_dim
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(dim, 3 * inner, bias=False)
        self.attn_out = nn.Sequential(nn.Linear(inner, dim), nn.Dropout(dropout))
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(
            nn.Linear(dim, mlp_dim),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(mlp_dim, dim),
            nn.Dropout(dropout),
        )
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(cond_dim or dim, 6 * dim))
        nn.init.zeros_(self.modulation[-1].weight)
        nn.init.zeros_(self.modulation[-1].bias)

    def attention(self, h: torch.Tensor) -> torch.Tensor:
        """Causal multi-head self-attention, ``[B, T, dim] -> [B, T, dim]``."""
        b, t, _ = h.shape
        qkv = self.qkv(h).view(b, t, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(
            *qkv.unbind(0), dropout_p=self.dropout if self.training else 0.0, is_causal=True
        )  # [B, H, T, head_dim]
        return self.attn_out(out.transpose(1, 2).reshape(b, t, -1))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift_a, scale_a, gate_a, shift_m, scale_m, gate_m = self.modulation(c).chunk(6, dim=-1)
        x = x + gate_a * self.attention(torch.addcmul(shift_a, self.norm1(x), 1 + scale_a))
        return x + gate_m * self.mlp(torch.addcmul(shift_m, self.norm2(x), 1 + scale_m))


class ActionConditionedPredictor(nn.Module):
    """LeWM predictor: ``latents [..., T, latent_dim]``, ``actions [..., T, action_dim]`` ->
    ``[..., T, latent_dim]``, where position ``t`` predicts the latent at ``t + 1`` from the
    latents and actions at positions ``<= t`` (causal attention over time).

    Latents go through an input Linear to the model width (``model_dim``, by default
    ``num_heads * head_dim``) plus a learned positional embedding (``T <= max_history``);
    actions through an MLP (``action_dim -> cond_dim -> cond_dim``, SiLU; ``cond_dim`` defaults
    to the width) to the per-step AdaLN conditioning of ``depth`` ``AdaLNZeroBlock``s; then a
    LayerNorm and a Linear back to ``latent_dim``. Defaults are LeWM's released sizes; a CPU
    test size is e.g. ``depth=2, num_heads=4, head_dim=32, mlp_dim=256``. LeWM's own residual
    width is its latent size (192; attention is 16 x 64 inside): ``model_dim=latent_dim``.
    """

    def __init__(
        self,
        latent_dim: int,
        action_dim: int,
        depth: int = 6,
        num_heads: int = 16,
        head_dim: int = 64,
        mlp_dim: int = 2048,
        max_history: int = 16,
        dropout: float = 0.0,
        cond_dim: int | None = None,
        model_dim: int | None = None,
    ) -> None:
        super().__init__()
        if max_history < 1:
            raise ValueError(f"max_history must be >= 1, got {max_history}.")
        self.latent_dim, self.action_dim, self.max_history = latent_dim, action_dim, max_history
        width = model_dim or num_heads * head_dim
        cond_dim = cond_dim or width
        self.input_proj = nn.Linear(latent_dim, width)
        self.pos_embedding = nn.Parameter(torch.empty(max_history, width))
        nn.init.trunc_normal_(self.pos_embedding, std=0.02)
        self.action_embed = nn.Sequential(
            nn.Linear(action_dim, cond_dim), nn.SiLU(), nn.Linear(cond_dim, cond_dim)
        )
        self.blocks = nn.ModuleList(
            AdaLNZeroBlock(width, num_heads, head_dim, mlp_dim, cond_dim, dropout)
            for _ in range(depth)
        )
        self.norm = nn.LayerNorm(width)
        self.projector = nn.Linear(width, latent_dim)

    def _trunk(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Validated inputs -> final hidden states ``[B, T, width]`` (leading dims flattened)."""
        if latents.dim() < 2 or latents.shape[-1] != self.latent_dim:
            raise ValueError(
                f"latents must be [..., T, latent_dim={self.latent_dim}], "
                f"got shape {tuple(latents.shape)}."
            )
        if actions.shape[:-1] != latents.shape[:-1] or actions.shape[-1] != self.action_dim:
            raise ValueError(
                f"actions must be [..., T, action_dim={self.action_dim}] with the latents' "
                f"leading dims {tuple(latents.shape[:-1])}, got shape {tuple(actions.shape)}."
            )
        steps = latents.shape[-2]
        if steps > self.max_history:
            raise ValueError(
                f"T={steps} time steps exceed max_history={self.max_history}: pass at most "
                f"{self.max_history} steps (e.g. the last ones) or build with a larger max_history."
            )
        batch = latents.shape[:-2].numel()
        x = latents.reshape(batch, steps, self.latent_dim)
        x = self.input_proj(x) + self.pos_embedding[:steps]
        c = self.action_embed(actions.reshape(batch, steps, self.action_dim))
        for block in self.blocks:
            x = block(x, c)
        return x

    def forward(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``[..., T, latent_dim]``, ``[..., T, action_dim]`` -> ``[..., T, latent_dim]``."""
        out = self.projector(self.norm(self._trunk(latents, actions)))
        return out.view(latents.shape)

    def predict_next(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The last position's prediction only, ``[..., latent_dim]`` (the next latent)."""
        out = self.projector(self.norm(self._trunk(latents, actions)[:, -1]))
        return out.view(*latents.shape[:-2], self.latent_dim)
