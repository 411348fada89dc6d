"""TCWMLoss: TC-WM's objective (latent dynamics, proprio prediction, InfoNCE alignment of
``z^s`` with proprioception, reconstruction of the frozen embedding) as a TorchRL LossModule."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torch import distributed as dist
from torch.distributed import _functional_collectives as funcol
from torch.nn import functional as F
from torchrl.objectives import LossModule

from tcwm_rl.models.world_model import LatentWorldModel
from tcwm_rl.modules import mlp
from tcwm_rl.modules.projection import TaskCentricProjection, TCWMEncoder

NEGATIVES = ("global", "local")


def _gathered(x: torch.Tensor) -> tuple[torch.Tensor, int]:
    """Every rank's ``x`` stacked in rank order (autograd-aware: its backward hands each rank
    the gradient of its own rows, summed over the ranks' losses, which DDP's averaging turns
    into the gradient of the global loss), and this rank's first row in it."""
    gathered = funcol.all_gather_single(x.contiguous(), 0, dist.group.WORLD)
    return gathered, dist.get_rank() * x.shape[0]


def info_nce(
    a: torch.Tensor, b: torch.Tensor, temperature: float = 0.01, negatives: str = "global"
) -> torch.Tensor:
    """Symmetric InfoNCE of paired rows ``a`` and ``b``.

    The mean of the cross-entropies ``a -> b`` and ``b -> a`` over cosine similarities /
    ``temperature``, row ``i`` of the other side the positive and the other ``N - 1`` rows the
    negatives. Under ``torch.distributed`` with several processes, ``negatives="global"``
    scores this rank's rows against every rank's (all-gathered), so the ranks' mean is the loss
    of the global batch; ``"local"`` against this rank's only.

    Args:
        a: ``[N, D]``.
        b: ``[N, D]``, row ``i`` paired with row ``i`` of ``a``.
        temperature: divides the cosine similarities (> 0).
        negatives: ``global`` or ``local`` (one process: the same).

    Returns:
        The scalar loss (this rank's rows' mean).

    Raises:
        ValueError: if ``a`` and ``b`` are not both ``[N, D]``, ``temperature`` <= 0 or
            ``negatives`` is not one of ``NEGATIVES``.
    """
    if a.dim() != 2 or a.shape != b.shape:
        raise ValueError(
            f"info_nce: a and b must both be [N, D], got {tuple(a.shape)} and {tuple(b.shape)}."
        )
    if temperature <= 0:
        raise ValueError(f"info_nce: temperature must be > 0, got {temperature}.")
    if negatives not in NEGATIVES:
        raise ValueError(f"info_nce: negatives must be one of {NEGATIVES}, got {negatives!r}.")
    a, b = F.normalize(a, dim=-1), F.normalize(b, dim=-1)
    labels = torch.arange(a.shape[0], device=a.device)
    if negatives == "global" and dist.is_available() and dist.is_initialized():
        (all_a, first), (all_b, _) = _gathered(a), _gathered(b)
        labels = labels + first
        return 0.5 * (
            F.cross_entropy(a @ all_b.T / temperature, labels)
            + F.cross_entropy(b @ all_a.T / temperature, labels)
        )
    logits = a @ b.T / temperature
    return 0.5 * (F.cross_entropy(logits, labels) + F.cross_entropy(logits.T, labels))


class TCWMLoss(LossModule):
    """TC-WM's four terms on windows ``[B, W]`` (``2 <= W <= history + 1``).

    Reads ``embedding [B, W, E]`` (cached frozen embeddings), ``proprio [B, W, P]`` and
    ``action [B, W, A]``. Projects ``z = project(embedding, proprio) [B, W, Z]`` and predicts
    ``pred = dynamics(z[:, :-1], action[:, :-1])``. Returns

    - ``loss_dyn_z``: ``dyn_z_coef`` x MSE(pred, z[:, 1:]) (target detached with
      ``stop_grad_target``);
    - ``loss_dyn_s``: ``dyn_s_coef`` x MSE(proprio_head(pred), proprio[:, 1:]);
    - ``loss_align``: ``align_coef`` x symmetric InfoNCE (``temperature``) of ``z^s`` and
      ``g(proprio)`` over all ``B x W`` rows (in-batch negatives over batch and time), ``g`` a
      trainable MLP ``P -> target_hidden_dim -> aligned_dim`` held by this loss;
    - ``loss_rec``: ``rec_coef`` x MSE(decoder(z), embedding);

    and the detached diagnostics ``dyn_z_mse``, ``dyn_s_mse``, ``info_nce``, ``rec_mse`` and
    ``aligned_std`` (std of ``z^s`` over rows, mean over dims). A coefficient of 0 (other than
    ``dyn_z_coef``) skips its term: nothing is computed and neither the loss nor its
    diagnostic is returned (``align_coef=0``: no alignment; ``rec_coef=0``: no reconstruction).

    Args:
        world_model: a window-aware world model (history >= 2) with a ``TCWMEncoder``.
        dyn_z_coef: the weight of ``loss_dyn_z`` (>= 0).
        dyn_s_coef: the weight of ``loss_dyn_s`` (>= 0; > 0 needs the model's ``proprio_head``).
        align_coef: the weight of ``loss_align`` (>= 0).
        rec_coef: the weight of ``loss_rec`` (>= 0; > 0 needs the model's ``decoder``).
        temperature: the InfoNCE temperature of ``loss_align`` (> 0).
        stop_grad_target: whether ``loss_dyn_z`` detaches its target ``z[:, 1:]``.
        target_hidden_dim: the hidden width of ``g``.
        negatives: ``loss_align``'s negatives under ``torchrun`` (``info_nce``): ``global``
            every rank's rows, ``local`` this rank's.

    Raises:
        ValueError: if the world model lacks history >= 2, a ``TCWMEncoder`` or a head that a
            term needs, a coefficient is negative, ``temperature`` <= 0 or ``negatives`` is
            not one of ``NEGATIVES``.
    """

    @dataclass
    class _AcceptedKeys:
        embedding: NestedKey = "embedding"
        proprio: NestedKey = "proprio"
        action: NestedKey = "action"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        world_model: LatentWorldModel,
        dyn_z_coef: float = 1.0,
        dyn_s_coef: float = 1.0,
        align_coef: float = 0.1,
        rec_coef: float = 1.0,
        temperature: float = 0.01,
        stop_grad_target: bool = True,
        target_hidden_dim: int = 64,
        negatives: str = "global",
    ) -> None:
        super().__init__()
        if world_model.history < 2:
            raise ValueError(
                "TCWMLoss needs a window-aware world model (history >= 2), got history="
                f"{world_model.history}."
            )
        encoder = world_model.encoder.module
        if not isinstance(encoder, TCWMEncoder):
            raise ValueError(
                f"TCWMLoss: the world model's encoder must be a TCWMEncoder, got "
                f"{type(encoder).__name__}."
            )
        coefs = {
            "dyn_z_coef": dyn_z_coef,
            "dyn_s_coef": dyn_s_coef,
            "align_coef": align_coef,
            "rec_coef": rec_coef,
        }
        for name, value in coefs.items():
            if value < 0:
                raise ValueError(f"TCWMLoss: {name} must be >= 0, got {value}.")
        if temperature <= 0:
            raise ValueError(f"TCWMLoss: temperature must be > 0, got {temperature}.")
        if negatives not in NEGATIVES:
            raise ValueError(f"TCWMLoss: negatives must be one of {NEGATIVES}, got {negatives!r}.")
        if dyn_s_coef > 0 and world_model.proprio_head is None:
            raise ValueError("TCWMLoss: dyn_s_coef > 0 needs the world model's proprio_head.")
        if rec_coef > 0 and world_model.decoder is None:
            raise ValueError("TCWMLoss: rec_coef > 0 needs the world model's decoder.")
        self.world_model = world_model
        self.dyn_z_coef, self.dyn_s_coef = dyn_z_coef, dyn_s_coef
        self.align_coef, self.rec_coef = align_coef, rec_coef
        self.temperature, self.stop_grad_target = temperature, stop_grad_target
        self.negatives = negatives
        self.align_target = (
            mlp(encoder.projection.proprio_dim, [target_hidden_dim], encoder.projection.aligned_dim)
            if align_coef > 0
            else None
        )

    @property
    def projection(self) -> TaskCentricProjection:
        return self.world_model.encoder.module.projection

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        return [keys.embedding, keys.proprio, keys.action]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if td.batch_dims != 2 or td.batch_size[1] < 2:
            raise ValueError(
                f"TCWMLoss expects windows with batch_size [B, W >= 2], got {list(td.batch_size)}."
            )
        wm, keys = self.world_model, self.tensor_keys
        embedding, proprio = td.get(keys.embedding), td.get(keys.proprio)
        z = self.projection(embedding, proprio)  # [B, W, Z]
        pred = wm.next_latent(z[:, :-1], td.get(keys.action)[:, :-1])  # [B, W - 1, Z]
        target = z[:, 1:].detach() if self.stop_grad_target else z[:, 1:]
        dyn_z = F.mse_loss(pred, target)
        z_s = self.projection.aligned(z).flatten(0, 1)  # [B * W, aligned_dim]
        out = {
            "loss_dyn_z": self.dyn_z_coef * dyn_z,
            "dyn_z_mse": dyn_z.detach(),
            "aligned_std": z_s.detach().std(0).mean(),
        }
        if self.dyn_s_coef > 0:
            dyn_s = F.mse_loss(wm.proprio_head.module(pred), proprio[:, 1:])
            out["loss_dyn_s"], out["dyn_s_mse"] = self.dyn_s_coef * dyn_s, dyn_s.detach()
        if self.align_coef > 0:
            target = self.align_target(proprio.flatten(0, 1))
            nce = info_nce(z_s, target, self.temperature, self.negatives)
            out["loss_align"], out["info_nce"] = self.align_coef * nce, nce.detach()
        if self.rec_coef > 0:
            rec = F.mse_loss(wm.decoder.module(z), embedding)
            out["loss_rec"], out["rec_mse"] = self.rec_coef * rec, rec.detach()
        return TensorDict(out, batch_size=[])
