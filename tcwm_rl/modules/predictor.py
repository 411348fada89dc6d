"""LeWM's action-conditioned causal transformer predictor (AdaLN-zero blocks, as DiT)."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from tcwm_rl.modules.vision import Projector

SMALL_KEYS = 4  # up to this many keys, attention runs elementwise (below)


def causal_attention(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, dropout_p: float = 0.0
) -> torch.Tensor:
    """Causal multi-head attention of queries at the last ``nq`` of the ``nk`` key positions.

    Up to ``SMALL_KEYS`` keys without dropout it runs as ``nk`` multiply-sums and a softmax
    over them (one key: the values themselves); torch's CPU SDPA kernel spends most of its
    time on fixed costs at LeWM's 1-3 keys (benchmarks/lewm_planning.py). Otherwise it calls
    ``F.scaled_dot_product_attention``.

    Args:
        q: the queries ``[B, nq, heads, d]``.
        k: the keys ``[B, nk, heads, d]``.
        v: the values ``[B, nk, heads, d]``.
        dropout_p: the attention dropout probability.

    Returns:
        The attention output ``[B, nq, heads, d]``.
    """
    queries, keys = q.shape[1], k.shape[1]
    if keys > SMALL_KEYS or dropout_p > 0:
        mask = None  # one query at the last position, or a square causal window: no mask
        if 1 < queries < keys:  # queries at positions keys - queries ... keys - 1
            mask = torch.ones(queries, keys, dtype=torch.bool, device=q.device).tril(keys - queries)
        out = F.scaled_dot_product_attention(
            q.transpose(1, 2),
            k.transpose(1, 2),
            v.transpose(1, 2),
            attn_mask=mask,
            dropout_p=dropout_p,
            is_causal=queries == keys and queries > 1,
        )
        return out.transpose(1, 2)
    if keys == 1:  # then one query too, and its softmax weight is 1
        return v
    q = q * q.shape[-1] ** -0.5
    scores = torch.stack([(q * k[:, j : j + 1]).sum(-1) for j in range(keys)], dim=-1)
    if queries > 1:  # query i sees keys <= keys - queries + i
        future = torch.ones(queries, keys, dtype=torch.bool, device=q.device).triu(
            keys - queries + 1
        )
        scores = scores.masked_fill(future[:, None], float("-inf"))
    weights = scores.softmax(-1).unsqueeze(-1)  # [B, nq, heads, nk, 1]
    out = weights[..., 0, :] * v[:, :1]
    for j in range(1, keys):
        out = torch.addcmul(out, weights[..., j, :], v[:, j : j + 1])
    return out


class AdaLNZeroBlock(nn.Module):
    """Pre-norm causal transformer block with AdaLN-zero conditioning.

    The per-token conditioning ``c`` sets the shift, scale and gate of both sublayers:

    ``x += gate_a * attn(LN(x) * (1 + scale_a) + shift_a)``, then the same with the GELU MLP.

    The conditioning Linear (after a SiLU) is zero-initialised, so the gates start at zero and
    the block is exactly the identity at initialisation ("AdaLN-zero"). Attention has
    ``num_heads`` heads of ``head_dim`` (one fused QKV Linear, no bias, as LeWM) and projects
    back to ``dim``. Reads ``x [B, T, dim]`` and ``c [B, T, cond_dim]``, returns ``[B, T, dim]``.
    ``extend`` takes the conditioning's ``modulation(c)`` instead, so a caller that runs one
    action at several window positions computes it once. ``inner_norms`` adds LeWM's own
    affine LayerNorm at the start of each sublayer (after the modulation: its ``Attention``
    and ``FeedForward`` each normalise their input first).

    Args:
        dim: the block's width.
        num_heads: the number of attention heads.
        head_dim: the width of each head.
        mlp_dim: the hidden width of the GELU MLP.
        cond_dim: the width of ``c``; None: ``dim``.
        dropout: the dropout on attention weights and sublayer outputs.
        inner_norms: add LeWM's affine LayerNorm at the start of each sublayer.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        head_dim: int,
        mlp_dim: int,
        cond_dim: int | None = None,
        dropout: float = 0.0,
        inner_norms: bool = False,
    ) -> None:
        super().__init__()
        self.num_heads, self.head_dim, self.dropout = num_heads, head_dim, dropout
        inner = num_heads * head_dim
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn_norm = nn.LayerNorm(dim) if inner_norms else nn.Identity()
        self.qkv = nn.Linear(dim, 3 * inner, bias=False)
        self.attn_out = nn.Sequential(nn.Linear(inner, dim), nn.Dropout(dropout))
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(
            *([nn.LayerNorm(dim)] if inner_norms else []),
            nn.Linear(dim, mlp_dim),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(mlp_dim, dim),
            nn.Dropout(dropout),
        )
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(cond_dim or dim, 6 * dim))
        nn.init.zeros_(self.modulation[-1].weight)
        nn.init.zeros_(self.modulation[-1].bias)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        return self.extend(x, self.modulation(c))[0]

    def extend(
        self,
        x: torch.Tensor,
        modulation: torch.Tensor,
        past: tuple[torch.Tensor, torch.Tensor] | None = None,
        last_only: bool = False,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """The block on ``n`` positions that follow ``past``, with a key/value cache.

        Args:
            x: the ``n`` positions ``[B, n, dim]``.
            modulation: their conditioning's ``modulation(c) [B, n, 6 * dim]``.
            past: this block's keys and values of the ``m`` earlier positions,
                ``[B, m, heads, head_dim]`` each, or None.
            last_only: return the last position's output only.

        Returns:
            The outputs ``[B, n, dim]`` (``[B, 1, dim]``, the last position's, with
            ``last_only``) and the keys and values of all ``m + n`` positions (a cache that
            lets the next call process only a new position).
        """
        shift_a, scale_a, gate_a, shift_m, scale_m, gate_m = modulation.chunk(6, dim=-1)
        b, n, _ = x.shape
        h = self.attn_norm(torch.addcmul(shift_a, self.norm1(x), 1 + scale_a))
        qkv = self.qkv(h).view(b, n, 3, self.num_heads, self.head_dim)
        q, k, v = qkv.unbind(2)  # [B, n, heads, head_dim]
        if past is not None:
            k, v = torch.cat([past[0], k], dim=1), torch.cat([past[1], v], dim=1)
        if last_only:
            q, x, gate_a, shift_m, scale_m, gate_m = (
                t[:, -1:] for t in (q, x, gate_a, shift_m, scale_m, gate_m)
            )
        out = causal_attention(q, k, v, self.dropout if self.training else 0.0)
        x = x + gate_a * self.attn_out(out.flatten(2))
        x = x + gate_m * self.mlp(torch.addcmul(shift_m, self.norm2(x), 1 + scale_m))
        return x, (k, v)


ACTION_EMBEDDERS = ("mlp", "lewm")


class LeWMActionEmbedder(nn.Module):
    """LeWM's action encoder (its ``module.Embedder``): ``[..., A]`` -> ``[..., out_dim]``.

    A per-step linear map of the action block to ``smoothed_dim`` (LeWM's ``Conv1d`` with
    kernel 1 over time, held as the equivalent Linear), then ``Linear -> SiLU -> Linear``
    through ``mlp_scale * out_dim``.

    Args:
        action_dim: A, the width of the action block.
        out_dim: the output width.
        smoothed_dim: the width of the per-step linear map.
        mlp_scale: the MLP's hidden width as a multiple of ``out_dim``.
    """

    def __init__(self, action_dim: int, out_dim: int, smoothed_dim: int = 10, mlp_scale: int = 4):
        super().__init__()
        self.smooth = nn.Linear(action_dim, smoothed_dim)
        self.mlp = nn.Sequential(
            nn.Linear(smoothed_dim, mlp_scale * out_dim),
            nn.SiLU(),
            nn.Linear(mlp_scale * out_dim, out_dim),
        )

    def forward(self, actions: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.smooth(actions))


def make_action_embedder(
    kind: str, action_dim: int, out_dim: int, smoothed_dim: int = 10, mlp_scale: int = 4
) -> nn.Module:
    """The predictor's action embedding.

    Args:
        kind: ``"mlp"`` (``Linear -> SiLU -> Linear`` at ``out_dim``) or ``"lewm"``
            (``LeWMActionEmbedder``).
        action_dim: the action width.
        out_dim: the output width.
        smoothed_dim: ``LeWMActionEmbedder``'s ``smoothed_dim`` (``"lewm"`` only).
        mlp_scale: ``LeWMActionEmbedder``'s ``mlp_scale`` (``"lewm"`` only).

    Returns:
        The action embedding module.

    Raises:
        ValueError: if ``kind`` is not one of ``ACTION_EMBEDDERS``.
    """
    if kind == "mlp":
        return nn.Sequential(nn.Linear(action_dim, out_dim), nn.SiLU(), nn.Linear(out_dim, out_dim))
    if kind == "lewm":
        return LeWMActionEmbedder(action_dim, out_dim, smoothed_dim, mlp_scale)
    raise ValueError(f"action_embedder must be one of {ACTION_EMBEDDERS}, got {kind!r}.")


class ActionConditionedPredictor(nn.Module):
    """LeWM predictor: ``latents [..., T, latent_dim]``, ``actions [..., T, action_dim]``.

    Returns ``[..., T, latent_dim]``, where position ``t`` predicts the latent at ``t + 1``
    from the latents and actions at positions ``<= t`` (causal attention over time).

    Latents go through an input Linear to the model width (``model_dim``, by default
    ``num_heads * head_dim``; ``input_proj=False``: none, as LeWM, whose width is the latent
    size) plus a learned positional embedding (``T <= max_history``, initialised
    ``N(0, pos_std^2)``; LeWM: std 1); actions through ``make_action_embedder(action_embedder)``
    (``"mlp"``: ``action_dim -> cond_dim -> cond_dim``, SiLU; ``"lewm"``: LeWM's ``Embedder``;
    ``cond_dim`` defaults to the width) to the per-step AdaLN conditioning of ``depth``
    ``AdaLNZeroBlock``s (``block_norms``: LeWM's LayerNorms inside each sublayer; ``dropout``:
    on attention weights and sublayer outputs, LeWM 0.1); then a LayerNorm and a head back to
    ``latent_dim``: a Linear, or with ``projector_dim`` LeWM's ``pred_proj`` (``Projector``:
    Linear -> BatchNorm1d -> GELU -> Linear through ``projector_dim``; its BatchNorm pools all
    positions in train mode). Defaults are LeWM's released sizes but for the head and the
    layout options (``tcwm_rl.convert.from_lewm`` maps LeWM's weights onto the layout
    ``input_proj=False, block_norms=True, action_embedder="lewm"``); a CPU test size is e.g.
    ``depth=2, num_heads=4, head_dim=32, mlp_dim=256``. LeWM's own residual width is its
    latent size (192; attention is 16 x 64 inside): ``model_dim=latent_dim``.

    Args:
        latent_dim: the latent width.
        action_dim: the action width.
        depth: the number of ``AdaLNZeroBlock``s.
        num_heads: the number of attention heads.
        head_dim: the width of each head.
        mlp_dim: the blocks' MLP hidden width.
        max_history: the most time steps ``T`` (>= 1).
        dropout: on attention weights and sublayer outputs (LeWM 0.1).
        cond_dim: the conditioning width; None: the model width.
        model_dim: the model width; None: ``num_heads * head_dim``.
        projector_dim: the hidden width of LeWM's ``pred_proj`` head; None: a Linear head.
        input_proj: the input Linear to the model width (False: none, as LeWM).
        pos_std: the std of the positional embedding's init (LeWM: 1).
        block_norms: LeWM's LayerNorms inside each sublayer.
        action_embedder: ``"mlp"`` or ``"lewm"`` (see ``make_action_embedder``).
        action_smoothed_dim: ``LeWMActionEmbedder``'s ``smoothed_dim``.
        action_mlp_scale: ``LeWMActionEmbedder``'s ``mlp_scale``.

    Raises:
        ValueError: if ``max_history`` < 1, or ``input_proj=False`` with a model width other
            than ``latent_dim``.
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
        projector_dim: int | None = None,
        input_proj: bool = True,
        pos_std: float = 0.02,
        block_norms: bool = False,
        action_embedder: str = "mlp",
        action_smoothed_dim: int = 10,
        action_mlp_scale: int = 4,
    ) -> None:
        super().__init__()
        if max_history < 1:
            raise ValueError(f"max_history must be >= 1, got {max_history}.")
        self.latent_dim, self.action_dim, self.max_history = latent_dim, action_dim, max_history
        width = model_dim or num_heads * head_dim
        cond_dim = cond_dim or width
        if not input_proj and width != latent_dim:
            raise ValueError(
                f"input_proj=False needs the model width ({width}) to equal latent_dim "
                f"({latent_dim}): set model_dim={latent_dim} or keep input_proj=True."
            )
        self.input_proj = nn.Linear(latent_dim, width) if input_proj else nn.Identity()
        self.pos_embedding = nn.Parameter(torch.empty(max_history, width))
        nn.init.normal_(self.pos_embedding, std=pos_std)
        self.action_embed = make_action_embedder(
            action_embedder, action_dim, cond_dim, action_smoothed_dim, action_mlp_scale
        )
        self.blocks = nn.ModuleList(
            AdaLNZeroBlock(width, num_heads, head_dim, mlp_dim, cond_dim, dropout, block_norms)
            for _ in range(depth)
        )
        self.norm = nn.LayerNorm(width)
        self.projector = (
            nn.Linear(width, latent_dim)
            if projector_dim is None
            else Projector(width, projector_dim, latent_dim)
        )

    def _check(self, latents: torch.Tensor, actions: torch.Tensor, steps: int) -> None:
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
        if steps > self.max_history:
            raise ValueError(
                f"T={steps} time steps exceed max_history={self.max_history}: pass at most "
                f"{self.max_history} steps (e.g. the last ones) or build with a larger max_history."
            )

    def _modulations(self, actions: torch.Tensor) -> list[torch.Tensor]:
        """``actions [B, n, A]`` -> each block's AdaLN ``modulation [B, n, 6 * width]``."""
        c = self.action_embed(actions)
        return [block.modulation(c) for block in self.blocks]

    def _hidden(
        self,
        latents: torch.Tensor,
        modulations: list[torch.Tensor],
        first: int = 0,
        cache: list | None = None,
        last_only: bool = False,
    ) -> tuple[torch.Tensor, list]:
        """``latents [B, n, Z]`` and their actions' ``_modulations`` at window positions
        ``first ...`` (after the ``cache`` of the earlier ones, or None) -> final hidden states
        ``[B, n or 1, width]`` and the per-block key/value cache of the whole window."""
        x = self.input_proj(latents) + self.pos_embedding[first : first + latents.shape[1]]
        new_cache = []
        for i, (block, modulation) in enumerate(zip(self.blocks, modulations, strict=True)):
            last = last_only and i == len(self.blocks) - 1
            past = None if cache is None else cache[i]
            x, kv = block.extend(x, modulation, past, last_only=last)
            new_cache.append(kv)
        return x, new_cache

    def _head(self, hidden: torch.Tensor) -> torch.Tensor:
        """Final hidden states ``[..., width]`` -> latents ``[..., latent_dim]``."""
        flat = self.norm(hidden).reshape(-1, hidden.shape[-1])  # BatchNorm1d wants [N, C]
        return self.projector(flat).view(*hidden.shape[:-1], self.latent_dim)

    def _window_hidden(
        self, latents: torch.Tensor, actions: torch.Tensor, last_only: bool = False
    ) -> torch.Tensor:
        """Checked ``[..., T, *]`` inputs -> final hidden states ``[B, T or 1, width]``."""
        steps = latents.shape[-2] if latents.dim() >= 2 else 0
        self._check(latents, actions, steps)
        batch = latents.shape[:-2].numel()
        return self._hidden(
            latents.reshape(batch, steps, self.latent_dim),
            self._modulations(actions.reshape(batch, steps, self.action_dim)),
            last_only=last_only,
        )[0]

    def forward(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``[..., T, latent_dim]``, ``[..., T, action_dim]`` -> ``[..., T, latent_dim]``.

        Args:
            latents: the latents ``[..., T, latent_dim]``.
            actions: the actions ``[..., T, action_dim]``.

        Returns:
            The predictions ``[..., T, latent_dim]``.

        Raises:
            ValueError: if the shapes do not match or ``T`` exceeds ``max_history``.
        """
        return self._head(self._window_hidden(latents, actions)).view(latents.shape)

    def predict_next(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The last position's prediction only, ``[..., latent_dim]`` (the next latent).

        Args:
            latents: the latents ``[..., T, latent_dim]``.
            actions: the actions ``[..., T, action_dim]``.

        Returns:
            The next latent ``[..., latent_dim]``.

        Raises:
            ValueError: if the shapes do not match or ``T`` exceeds ``max_history``.
        """
        hidden = self._window_hidden(latents, actions, last_only=True)
        return self._head(hidden[:, -1]).view(*latents.shape[:-2], self.latent_dim)

    def rollout_window(
        self,
        latent: torch.Tensor,
        actions: torch.Tensor,
        past_latents: torch.Tensor | None,
        past_actions: torch.Tensor | None,
        history: int,
    ) -> torch.Tensor:
        """``LatentWorldModel.rollout`` over windows of the last ``history`` latents.

        The same result as calling ``predict_next`` on each window, but cheaper: past frames
        at a window's start run once at the past's own batch, while the window still grows
        (it starts at the first frame) each step runs only the new position against the
        blocks' cached keys and values, the last block runs only the position whose
        prediction is kept, and each action's AdaLN modulation is computed once, not at each
        window position it takes.

        Args:
            latent: the first latent ``[..., Z]``.
            actions: the actions ``[..., T, A]``.
            past_latents: the observed past latents ``[..., k, Z]`` (leading dims that
                broadcast to the latent's, e.g. one past per env for all its candidates) or
                None.
            past_actions: the observed past actions ``[..., k, A]`` (as ``past_latents``) or
                None.
            history: the window length.

        Returns:
            The latents ``[..., T + 1, Z]``.

        Raises:
            ValueError: if the shapes do not match, the past's leading dims do not broadcast
                to the latent's, or ``history`` exceeds ``max_history``.
        """
        lead, steps = latent.shape[:-1], actions.shape[-2]
        self._check(latent.unsqueeze(-2), actions[..., -1:, :], history)
        batch, past = lead.numel(), 0
        if past_latents is not None:
            self._check(past_latents, past_actions, 0)
            past_lead, past = past_latents.shape[:-2], past_latents.shape[-2]
            if not _broadcasts(past_lead, lead):
                raise ValueError(
                    f"past_latents must be [..., k, latent_dim] with leading dims that broadcast "
                    f"to the latent's {tuple(lead)}, got shape {tuple(past_latents.shape)}."
                )
            past_z = past_latents.reshape(-1, past, self.latent_dim)
            past_mods = self._modulations(past_actions.reshape(-1, past, self.action_dim))
        taken_mods = self._modulations(actions.reshape(batch, steps, self.action_dim))
        latents = [latent.reshape(batch, self.latent_dim)]  # frame past + i
        cache = None
        for t in range(steps):
            seen = past + 1 + t
            first = max(0, seen - history)
            if cache is not None:  # a cache means the window grew: it starts at frame 0
                new = seen - 1
            else:
                shared = max(0, past - first)  # observed frames, the same for every candidate
                if shared:
                    _, kv = self._hidden(
                        past_z[:, first:past], [m[:, first:past] for m in past_mods], last_only=True
                    )
                    cache = [tuple(_broadcast(x, past_lead, lead) for x in pair) for pair in kv]
                new = first + shared
            hidden, kv = self._hidden(
                torch.stack(latents[new - past :], dim=1),
                [m[:, new - past : t + 1] for m in taken_mods],
                first=new - first,
                cache=cache,
                last_only=True,
            )
            cache = kv if seen < history else None  # the next window starts at frame 0 too
            latents.append(self._head(hidden[:, -1]))
        return torch.stack(latents, dim=1).view(*lead, steps + 1, self.latent_dim)


def _broadcast(x: torch.Tensor, lead: torch.Size, target: torch.Size) -> torch.Tensor:
    """``x [lead.numel(), *rest]`` -> ``[target.numel(), *rest]``, broadcasting ``lead``."""
    rest = x.shape[1:]
    return x.view(*lead, *rest).expand(*target, *rest).reshape(-1, *rest)


def _broadcasts(shape: torch.Size, target: torch.Size) -> bool:
    return len(shape) <= len(target) and all(
        a in (1, b) for a, b in zip(reversed(shape), reversed(target), strict=False)
    )
