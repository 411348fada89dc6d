"""One optimisation step of a TorchRL loss, shared by the online and the offline loop:
the sum of its ``loss_*`` terms (NaN guard), backward, clipping, learning-rate schedule,
the optimisers' steps and the target-network update."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.objectives import LossModule, SoftUpdate, TargetNetUpdater

from tcwm_rl.loops.checkpoint import load_optimizer_state
from tcwm_rl.loops.resume import group_settings, keep_config_settings


class NonFiniteLossError(RuntimeError):
    """A loss term became NaN or inf; the run stops and keeps its last good checkpoint."""


class NonFiniteStateError(NonFiniteLossError):
    """An update with a finite loss left a parameter, buffer or optimiser moment NaN or inf.

    Checked before each save (``Updater.check_finite``), so the checkpoint on disk is the
    last one with finite weights; a ``NonFiniteLossError``, so one ``except`` takes both.
    """


class StaleOptimizerError(RuntimeError):
    """The loss holds trainable parameters that no optimiser steps (a module was swapped in
    after the updater was built): they would get gradients and never change."""


def loss_terms(out: TensorDictBase) -> dict[str, torch.Tensor]:
    """The ``loss_*`` entries of a loss output, by key."""
    return {k: v for k, v in out.items() if k.startswith("loss_")}


class Updater:
    """Trains ``loss`` with ``optimizers``, one ``step(batch)`` at a time.

    Each step: the loss on ``batch``; its ``loss_*`` terms checked finite and summed;
    backward; the gradients of each optimiser's parameters clipped to norm ``grad_clip``
    (0: off) on their own; every group's lr set to its ``initial_lr`` x ``lr_factor(update)``;
    the optimisers stepped; ``target_updater`` (e.g. TorchRL's ``SoftUpdate``) stepped.
    ``check_finite`` (the loops call it before each save) checks the weights and moments the
    steps left. ``load_state_dict`` keeps the optimiser settings that the config changed
    since the checkpoint (``resume.keep_config_settings``) and lists them in
    ``resume_notes``.

    Args:
        loss: a LossModule whose output holds ``loss_*`` scalars.
        optimizers: name -> optimiser; between them they must step every trainable
            parameter of ``loss`` (checked at every step: ``StaleOptimizerError``).
        grad_clip: max gradient norm per optimiser; 0 turns clipping off.
        target_updater: stepped after the optimisers.
        lr_factor: update number (0-based) -> multiplier of the initial lrs; a function of
            the count, so a resumed run continues the schedule exactly.
        forward: the module called on the batch in place of ``loss`` (e.g.
            ``DistributedDataParallel`` over it: ``distributed.wrap_loss``); None: ``loss``.
            The state, the parameter checks and the optimisers stay the loss's own.
        check_every: check the loss terms finite every this many updates (>= 1).

    Returns of ``step``: the loss output's scalars as detached 0-d tensors on the loss's
    device (read them with ``float`` when logging: reading is a host sync), plus ``grad_norm``
    (of the first optimiser's parameters; NaN where not finite) and, with a schedule,
    ``lr_factor``.

    The ``loss_*`` terms are checked finite (``check_losses``: ``NonFiniteLossError`` naming
    the first NaN/inf term and its update) before the backward of every ``check_every``-th
    update; the updates between keep their terms on the device unread, so a step issues no
    host sync (the GPU path; on CPU reading costs nothing, hence 1).

    Raises:
        StaleOptimizerError: if the optimisers do not step every trainable parameter of
            ``loss``.
    """

    def __init__(
        self,
        loss: LossModule,
        optimizers: Mapping[str, torch.optim.Optimizer],
        grad_clip: float = 0.0,
        target_updater: TargetNetUpdater | None = None,
        lr_factor: Callable[[int], float] | None = None,
        forward: nn.Module | None = None,
        check_every: int = 1,
    ) -> None:
        if check_every < 1:
            raise ValueError(f"Updater: check_every must be >= 1, got {check_every}.")
        self.check_every = check_every
        # (update, term names, their stacked values) not yet read on the host
        self._unchecked: list[tuple[int, list[str], torch.Tensor]] = []
        self.loss, self.optimizers = loss, dict(optimizers)
        self.forward = loss if forward is None else forward
        self.grad_clip, self.target_updater, self.lr_factor = grad_clip, target_updater, lr_factor
        self.num_updates = 0
        self._params = {
            name: [p for group in opt.param_groups for p in group["params"]]
            for name, opt in self.optimizers.items()
        }
        if lr_factor is not None:  # the schedule's base, as a torch lr scheduler keeps it
            for opt in self.optimizers.values():
                for group in opt.param_groups:
                    group.setdefault("initial_lr", group["lr"])
        self.resume_notes: list[str] = []
        self._stepped = {id(p) for params in self._params.values() for p in params}
        self.check_parameters()

    def check_parameters(self) -> None:
        """Check that the optimisers hold every trainable parameter of the loss.

        Raises:
            StaleOptimizerError: naming the trainable parameters of the loss that no
                optimiser holds.
        """
        missing = [
            name
            for name, p in self.loss.named_parameters()
            if p.requires_grad and id(p) not in self._stepped
        ]
        if missing:
            shown = ", ".join(missing[:4]) + (
                f" and {len(missing) - 4} more" if len(missing) > 4 else ""
            )
            raise StaleOptimizerError(
                f"the loss holds {len(missing)} trainable parameter(s) that no optimiser steps "
                f"({shown}): a module was swapped in after the updater was built. Build the "
                "updater after swapping modules (or pass the module to the recipe's builder)."
            )

    def step(self, batch: TensorDictBase) -> dict[str, torch.Tensor | float]:
        self.check_parameters()
        self.loss.train()
        out = self.forward(batch)
        norms = self._optimise(loss_terms(out), list(self.optimizers))
        return self._finish(out, norms)

    def check_losses(self) -> None:
        """Read the loss terms kept since the last check (one host sync) and forget them.

        Raises:
            NonFiniteLossError: naming the first NaN/inf term and the update it happened at.
        """
        unchecked, self._unchecked = self._unchecked, []
        if not unchecked or bool(torch.cat([v for *_, v in unchecked]).isfinite().all()):
            return
        for update, names, values in unchecked:
            for name, value in zip(names, values.tolist(), strict=True):
                if not math.isfinite(value):
                    raise NonFiniteLossError(
                        f"{name} became {value} at update {update}; the run stops here and "
                        "keeps its last good checkpoint (try a lower lr or grad_clip)."
                    )

    def _optimise(
        self, terms: dict[str, torch.Tensor], names: list[str]
    ) -> dict[str, torch.Tensor]:
        """Keep ``terms`` for ``check_losses`` (run now on a ``check_every``-th update), the
        backward of their sum, then for each optimiser of ``names``: clip its parameters'
        gradients, set its lrs by the schedule, step. Returns the norms before clipping, by
        optimiser name (0-d tensors)."""
        values = torch.stack([v.detach().float().reshape(()) for v in terms.values()])
        self._unchecked.append((self.num_updates, list(terms), values))
        if (self.num_updates + 1) % self.check_every == 0:
            self.check_losses()
        for name in names:
            self.optimizers[name].zero_grad(set_to_none=True)
        sum(terms.values()).backward()
        clip = self.grad_clip if self.grad_clip > 0 else math.inf
        factor = self._lr_factor()
        norms = {}
        for name in names:
            norms[name] = nn.utils.clip_grad_norm_(self._params[name], clip).detach()
            opt = self.optimizers[name]
            if self.lr_factor is not None:
                for group in opt.param_groups:
                    group["lr"] = group["initial_lr"] * factor
            opt.step()
        return norms

    def _target_due(self) -> bool:
        """Whether this update steps the target updater (every update here)."""
        return True

    def _lr_factor(self) -> float:
        return self.lr_factor(self.num_updates) if self.lr_factor is not None else 1.0

    def _finish(
        self, out: TensorDictBase, norms: dict[str, torch.Tensor]
    ) -> dict[str, torch.Tensor | float]:
        """Target update (when due), count, and the metrics of ``step``."""
        if self.target_updater is not None and self._target_due():
            self.target_updater.step()
        factor = self._lr_factor()
        self.num_updates += 1
        metrics: dict[str, torch.Tensor | float] = {k: v.detach() for k, v in out.items()}
        first = norms[next(iter(self.optimizers))]
        metrics["grad_norm"] = torch.where(first.isfinite(), first, math.nan)
        if self.lr_factor is not None:
            metrics["lr_factor"] = factor
        return metrics

    def state_dict(self) -> dict:
        return {
            "loss": self.loss.state_dict(),
            "optimizers": {name: opt.state_dict() for name, opt in self.optimizers.items()},
            "num_updates": self.num_updates,
        }

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.resume_notes = []
        for name, opt in self.optimizers.items():
            built = [group_settings(group) for group in opt.param_groups]
            load_optimizer_state(opt, state["optimizers"][name])
            self.resume_notes += keep_config_settings(opt, built, name)
        self.num_updates = state["num_updates"]

    def check_finite(self) -> None:
        """Check that the loss's parameters and buffers and the optimisers' state are finite.

        The loss guard (``check_losses``) sees a loss before its step; this sees what the step
        did, so an update with a finite loss that blew up the weights stops the run before a
        checkpoint keeps them.

        Raises:
            NonFiniteLossError: if a loss term not yet checked is NaN or inf (``check_losses``).
            NonFiniteStateError: naming the first tensor with a NaN or inf and the update count.
        """
        self.check_losses()
        names = {id(p): n for n, p in self.loss.named_parameters()}
        tensors = [(f"loss tensor '{k}'", v) for k, v in self.loss.state_dict().items()]
        for opt_name, opt in self.optimizers.items():
            for param, per_param in opt.state.items():
                for key, value in per_param.items():
                    what = f"optimiser '{opt_name}' {key} of '{names.get(id(param), '?')}'"
                    tensors.append((what, value))
        tensors = [(w, t) for w, t in tensors if torch.is_tensor(t) and t.is_floating_point()]
        if not tensors:
            return
        finite = torch.stack([torch.isfinite(t).all() for _, t in tensors])
        if bool(finite.all()):
            return
        what, bad = tensors[int((~finite).nonzero()[0])]
        count = int((~torch.isfinite(bad)).sum())
        raise NonFiniteStateError(
            f"{what} holds {count} NaN/inf value(s) after {self.num_updates} updates (the "
            "last one's loss was finite); the run stops before saving, so its last checkpoint "
            "keeps finite weights (resume from it with a lower lr, e.g. optim.lr=..., or a "
            "grad_clip)."
        )


class TDMPCUpdater(Updater):
    """TD-MPC2's update (``tdmpc2.py: TDMPC2._update``), and TD-MPC's with its settings.

    Adam on the world model (encoder at ``lr * enc_lr_scale``) steps on the model terms
    first; then the policy terms are computed on the detached latent rollout against the
    *updated* Q-nets and a separate Adam on the policy prior (eps ``policy_eps``) steps; each
    clipped to ``grad_clip``; then ``SoftUpdate`` of the target networks at ``tau``, every
    ``target_update_every`` updates (the first update's included). TD-MPC
    (``tdmpc.py: TDMPC.update``) is ``enc_lr_scale=1``, ``policy_eps=1e-8`` (Adam's default),
    ``grad_clip=10``, ``target_update_every=2``. ``step`` also returns ``policy_grad_norm``.

    Args:
        loss: the TD-MPC loss, with ``world_model``, ``model_terms`` and ``policy_terms``.
        lr: the learning rate of both Adams.
        enc_lr_scale: the encoder's lr as a multiple of ``lr``.
        grad_clip: max gradient norm per optimiser.
        tau: the ``SoftUpdate`` rate of the target networks.
        policy_eps: the policy Adam's eps.
        target_update_every: update the target networks every this many updates (>= 1).
        check_every: check the loss terms finite every this many updates (``Updater``'s).

    Raises:
        ValueError: if ``target_update_every`` < 1.
    """

    def __init__(
        self,
        loss: LossModule,
        lr: float = 3e-4,
        enc_lr_scale: float = 0.3,
        grad_clip: float = 20.0,
        tau: float = 0.01,
        policy_eps: float = 1e-5,
        target_update_every: int = 1,
        check_every: int = 1,
    ) -> None:
        if target_update_every < 1:
            raise ValueError(
                f"TDMPCUpdater: target_update_every must be >= 1, got {target_update_every}."
            )
        wm = loss.world_model
        encoder = list(wm.encoder.parameters())
        policy = list(wm.policy.parameters())
        skip = {id(p) for p in encoder + policy}
        model = [p for p in loss.parameters() if id(p) not in skip]
        model_optim = torch.optim.Adam(
            [{"params": encoder, "lr": lr * enc_lr_scale}, {"params": model, "lr": lr}],
            lr=lr,
            fused=True,
        )
        policy_optim = torch.optim.Adam(policy, lr=lr, eps=policy_eps, fused=True)
        self.target_update_every = target_update_every
        super().__init__(
            loss,
            {"model": model_optim, "policy": policy_optim},
            grad_clip=grad_clip,
            target_updater=SoftUpdate(loss, tau=tau),
            check_every=check_every,
        )

    def step(self, batch: TensorDictBase) -> dict[str, torch.Tensor | float]:
        self.check_parameters()
        self.loss.train()
        model_out, latents = self.loss.model_terms(batch)
        norms = self._optimise(loss_terms(model_out), ["model"])
        slice_task = getattr(self.loss, "slice_task", None)  # a user's loss may have none
        task = slice_task(batch) if slice_task is not None else None  # None: single-task
        policy_out = self.loss.policy_terms(latents, *([] if task is None else [task]))
        norms.update(self._optimise(loss_terms(policy_out), ["policy"]))
        metrics = self._finish(model_out.update(policy_out), norms)
        metrics["policy_grad_norm"] = norms["policy"]
        return metrics

    def _target_due(self) -> bool:
        return self.num_updates % self.target_update_every == 0
