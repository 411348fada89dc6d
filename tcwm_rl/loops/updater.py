"""One gradient step of a TorchRL loss: optimisers, clipping, target updates, NaN guard."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.objectives import LossModule, SoftUpdate

from tcwm_rl.loops.checkpoint import load_optimizer_state


class NonFiniteLossError(RuntimeError):
    """A loss term became NaN or inf; the run stops and keeps its last good checkpoint."""


def loss_terms(out: TensorDictBase, update: int) -> dict[str, torch.Tensor]:
    """The ``loss_*`` entries of a loss output; raises ``NonFiniteLossError`` naming the
    first NaN/inf term and the update it happened at."""
    terms = {k: v for k, v in out.items() if k.startswith("loss_")}
    for name, value in terms.items():
        if not torch.isfinite(value):
            raise NonFiniteLossError(
                f"{name} became {value.item()} at update {update}; the run stops "
                "here and keeps its last good checkpoint (try a lower lr or grad_clip)."
            )
    return terms


class TDMPCUpdater:
    """Adam on the world model (encoder at ``lr * enc_lr_scale``) and a separate Adam on the
    policy prior, gradient-norm clipping, then ``SoftUpdate`` of the target Q-nets.

    ``step(batch [B, T])`` sums the loss's ``loss_*`` entries, checks each is finite, steps
    both optimisers and returns the loss TensorDict's scalars as floats.
    """

    def __init__(
        self,
        loss: LossModule,
        lr: float = 3e-4,
        enc_lr_scale: float = 0.3,
        grad_clip: float = 20.0,
        tau: float = 0.01,
    ) -> None:
        wm = loss.world_model
        encoder = list(wm.encoder.parameters())
        policy = list(wm.policy.parameters())
        skip = {id(p) for p in encoder + policy}
        model = [p for p in loss.parameters() if id(p) not in skip]
        self.loss = loss
        self.model_params = encoder + model
        self.policy_params = policy
        self.model_optim = torch.optim.Adam(
            [{"params": encoder, "lr": lr * enc_lr_scale}, {"params": model, "lr": lr}],
            lr=lr,
            fused=True,
        )
        self.policy_optim = torch.optim.Adam(policy, lr=lr, eps=1e-5, fused=True)
        self.target_updater = SoftUpdate(loss, tau=tau)
        self.grad_clip = grad_clip
        self.num_updates = 0

    def step(self, batch: TensorDictBase) -> dict[str, float]:
        self.loss.train()
        out = self.loss(batch)
        terms = loss_terms(out, self.num_updates)
        self.model_optim.zero_grad(set_to_none=True)
        self.policy_optim.zero_grad(set_to_none=True)
        sum(terms.values()).backward()
        grad_norm = nn.utils.clip_grad_norm_(self.model_params, self.grad_clip)
        nn.utils.clip_grad_norm_(self.policy_params, self.grad_clip)
        self.model_optim.step()
        self.policy_optim.step()
        self.target_updater.step()
        self.num_updates += 1
        metrics = {k: float(v.detach()) for k, v in out.items()}
        metrics["grad_norm"] = float(grad_norm) if math.isfinite(float(grad_norm)) else float("nan")
        return metrics

    def state_dict(self) -> dict:
        return {
            "loss": self.loss.state_dict(),
            "model_optim": self.model_optim.state_dict(),
            "policy_optim": self.policy_optim.state_dict(),
            "num_updates": self.num_updates,
        }

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        load_optimizer_state(self.model_optim, state["model_optim"])
        load_optimizer_state(self.policy_optim, state["policy_optim"])
        self.num_updates = state["num_updates"]
