"""JEPALoss: LeWorldModel's objective as a TorchRL LossModule."""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import NestedKey, TensorDict, TensorDictBase
from torch.nn import functional as F
from torchrl.objectives import LossModule

from tcwm_rl.models.world_model import LatentWorldModel
from tcwm_rl.objectives.sigreg import SIGReg
from tcwm_rl.objectives.statistics import effective_rank


class JEPALoss(LossModule):
    """Next-embedding prediction + ``sigreg_weight`` x SIGReg, trained end to end.

    Reads windows ``[B, W]`` of consecutive model steps: the encoder's observation key(s)
    (``pixels``) and ``action`` (the action block taken from each frame). Encodes all ``W``
    frames (``z [B, W, Z]``), predicts with the window dynamics from the first ``W - 1``
    latents and actions, and returns ``loss_pred`` (MSE of the predictions to ``z[:, 1:]``,
    gradients into encoder *and* predictor: no stop-gradient, no EMA target),
    ``loss_sigreg`` (SIGReg of ``z`` per time step over the batch, weighted) and detached
    diagnostics ``pred_mse``, ``sigreg``, ``latent_std`` and, while ``report_diagnostics`` is True
    (the default; ``OfflineLoop`` sets it for the updates it logs), ``effective_rank`` (of
    the first frame's embeddings: an SVD, whose convergence check is a host sync on a GPU).

    With ``rollout_weight > 0`` (not in LeWM, which trains one step ahead only) it also
    rolls the predictor out from the first latent alone, feeding back its own predictions
    as planning does, and adds ``loss_rollout``: ``rollout_weight`` x the MSE of the
    predictions at steps ``2 ... W - 1`` (step 1 is ``loss_pred``'s) to the detached
    embeddings, so this term trains the predictor (and the encoder through the first
    latent) to stay on track without pulling the targets; ``rollout_mse`` is its detached
    value. Needs windows of ``W >= 3``.

    Args:
        world_model: a window-aware world model (history >= 2).
        sigreg_weight: the weight of ``loss_sigreg`` (>= 0).
        sigreg: the SIGReg statistic; None: ``SIGReg()``.
        rollout_weight: the weight of ``loss_rollout`` (>= 0; 0 turns the rollout term off).

    Raises:
        ValueError: if the world model's history is below 2 or a weight is negative.
    """

    @dataclass
    class _AcceptedKeys:
        action: NestedKey = "action"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        world_model: LatentWorldModel,
        sigreg_weight: float = 0.09,  # LeWM's loss.sigreg.weight
        sigreg: SIGReg | None = None,
        rollout_weight: float = 0.0,
    ) -> None:
        super().__init__()
        if world_model.history < 2:
            raise ValueError(
                "JEPALoss needs a window-aware world model (history >= 2), got history="
                f"{world_model.history}."
            )
        if sigreg_weight < 0:
            raise ValueError(f"JEPALoss: sigreg_weight must be >= 0, got {sigreg_weight}.")
        if rollout_weight < 0:
            raise ValueError(
                f"JEPALoss: rollout_weight must be >= 0 (0 turns the rollout term off), "
                f"got {rollout_weight}."
            )
        self.world_model = world_model
        self.rollout_weight = rollout_weight
        self.sigreg = sigreg if sigreg is not None else SIGReg()
        self.sigreg_weight = sigreg_weight
        self.obs_keys = list(world_model.encoder.in_keys)
        self.report_diagnostics = True

    @property
    def in_keys(self) -> list[NestedKey]:
        return [*self.obs_keys, self.tensor_keys.action]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        if td.batch_dims != 2 or td.batch_size[1] < 2:
            raise ValueError(
                f"JEPALoss expects windows with batch_size [B, W >= 2], got {list(td.batch_size)}."
            )
        wm = self.world_model
        z = wm.encode_obs(*[td.get(k) for k in self.obs_keys])  # [B, W, Z]
        actions = td.get(self.tensor_keys.action)
        pred = wm.next_latent(z[:, :-1], actions[:, :-1])  # [B, W - 1, Z]
        pred_mse = F.mse_loss(pred, z[:, 1:])
        sigreg = self.sigreg(z)
        out = TensorDict(
            {
                "loss_pred": pred_mse,
                "loss_sigreg": self.sigreg_weight * sigreg,
                "pred_mse": pred_mse.detach(),
                "sigreg": sigreg.detach(),
                "latent_std": z.detach().std(0).mean(),
            },
            batch_size=[],
        )
        if self.report_diagnostics:
            out.set("effective_rank", effective_rank(z[:, 0]))
        if self.rollout_weight > 0:
            if z.shape[1] < 3:
                raise ValueError(
                    f"JEPALoss: rollout_weight > 0 needs windows of W >= 3 frames (a rollout "
                    f"of 2 or more steps), got W={z.shape[1]}."
                )
            rolled = wm.rollout(z[:, 0], actions[:, :-1])[:, 2:]  # steps 2 ... W - 1
            rollout_mse = F.mse_loss(rolled, z[:, 2:].detach())
            out["loss_rollout"] = self.rollout_weight * rollout_mse
            out["rollout_mse"] = rollout_mse.detach()
        return out
