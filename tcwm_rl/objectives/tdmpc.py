"""TDMPCLoss: TD-MPC2's objectives, and TD-MPC's as its settings, as a TorchRL LossModule."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from torch import nn
from torch.nn import functional as F
from torchrl.objectives import LossModule

from tcwm_rl.models.world_model import LatentWorldModel, reduce_q
from tcwm_rl.modules.ensemble import QEnsemble, pair_logits
from tcwm_rl.objectives.running_scale import RunningScale

POLICY_Q = ("avg", "min")  # the policy term's reduction of the two drawn Q-nets
REDUCTIONS = ("mean", "sum")


class TDMPCLoss(LossModule):
    """TD-MPC2's world-model and policy losses, and TD-MPC's (TOLD's) as settings of the same.

    Latent consistency + reward + TD value (+ termination) + policy prior, as the reference's
    ``TDMPC2._update`` and ``update_pi`` compute them (the defaults), or as TD-MPC's
    ``TDMPC.update`` and ``update_pi`` do (``target_encoder=True``, scalar heads, ``loss_clamp``
    1e4, ``value_member_reduction="sum"``, ``entropy_coef=0``, ``q_scale=False``,
    ``policy_q="min"``, ``policy_horizon_reduction="sum"``; ``configs/tdmpc/method/tdmpc.yaml``).

    Reads a batch of slices ``[B, T]`` (``T`` = horizon, consecutive steps of one trajectory):
    the observation key(s) of the encoder and their ``("next", ...)`` twins, ``action``,
    ``("next", "reward")``, ``("next", "terminated")`` and, when present, ``priority_weight``
    (``[B, T]``, a prioritised buffer's importance weights: each slice's terms are weighted by
    it). ``forward`` returns a TensorDict with the weighted terms ``loss_consistency``,
    ``loss_reward``, ``loss_value``, (``loss_termination``,) ``loss_policy`` and detached
    diagnostics (``td_target``, ``q_scale``, ``entropy``, ...): every term at the current
    parameters, so a summed backward is the joint variant. ``TDMPCUpdater`` runs the
    reference's order instead: ``model_terms`` stepped first, then ``policy_terms`` on the
    rolled-out latents against the updated Q-nets. ``model_terms`` also writes ``td_error``
    ``[B, T]`` into a batch that has ``priority_weight`` (each slice's rho-weighted sum over
    steps of ``|Q_i - td_target|`` over the Q-nets, TD-MPC's priority), which the prioritised
    buffer's ``update_slice_priorities`` reads.

    The TD target is ``r + discount * (1 - terminated) * min Q_target(z', pi(z'))`` over two
    drawn target members (evaluated without dropout), ``z'`` the online encoder's; target
    Q-nets are ``target_qnet_params`` (and with ``target_encoder`` the encoder's
    ``target_encoder_params``), updated by TorchRL's ``SoftUpdate(loss, tau=...)``. The
    reward head's and Q-nets' outputs are read through the world model's codec (``two_hot``:
    two-hot cross-entropy, or ``ScalarValue``'s squared error). Reward, value and consistency
    terms are weighted by ``rho ** t``, summed over the horizon per slice (clamped at
    ``loss_clamp``), divided by the horizon and averaged over slices. The policy term is
    minus (``entropy_coef`` x the reference's scaled entropy, the Gaussian log-probability
    before the tanh times the action dim, + Q / running Q scale). Inside, tensors are
    time-major ``[T, B]`` as in the reference, so the same seed draws the same numbers
    (tests/objectives/test_tdmpc2_parity.py).

    Args:
        world_model: has ``reward``, ``value`` (a TensorDictModule), ``policy`` and ``two_hot``.
        discount: the discount of the TD target.
        rho: the per-step weight ``rho ** t`` of the reward, value and consistency terms.
        consistency_coef: the weight of ``loss_consistency``.
        reward_coef: the weight of ``loss_reward``.
        value_coef: the weight of ``loss_value``.
        termination_coef: the weight of ``loss_termination``.
        policy_coef: the weight of ``loss_policy``.
        entropy_coef: the weight of the scaled entropy in the policy term (0: none, and the
            policy need only return its action first).
        scale_tau: the rate of the running Q scale (``RunningScale``).
        target_encoder: the consistency target is an EMA target encoder's latent of the next
            observation (TD-MPC) instead of the online encoder's (TD-MPC2).
        loss_clamp: each slice's consistency, reward and value sums are clamped at this value
            before averaging (TD-MPC's 1e4); None: no clamp.
        value_member_reduction: ``mean`` (TD-MPC2) or ``sum`` (TD-MPC) of the value term over
            the Q-nets.
        q_scale: divide the policy's Q by the running Q scale (TD-MPC2); False: plain Q.
        policy_q: ``avg`` (TD-MPC2) or ``min`` (TD-MPC) of two drawn Q-nets in the policy term.
        policy_horizon_reduction: ``mean`` (TD-MPC2) or ``sum`` (TD-MPC) of the policy term's
            rho-weighted steps.

    Raises:
        ValueError: if the world model lacks one of those modules or its ``value`` is not a
            TensorDictModule, or an option is not one of its values.
    """

    @dataclass
    class _AcceptedKeys:
        action: NestedKey = "action"
        reward: NestedKey = ("next", "reward")
        terminated: NestedKey = ("next", "terminated")
        priority_weight: NestedKey = "priority_weight"
        priority: NestedKey = "td_error"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    qnet: QEnsemble
    qnet_params: TensorDictParams
    target_qnet_params: TensorDictParams
    encoder: nn.Module
    encoder_params: TensorDictParams
    target_encoder_params: TensorDictParams

    def __init__(
        self,
        world_model: LatentWorldModel,
        discount: float = 0.99,
        rho: float = 0.5,
        consistency_coef: float = 20.0,
        reward_coef: float = 0.1,
        value_coef: float = 0.1,
        termination_coef: float = 1.0,
        policy_coef: float = 1.0,
        entropy_coef: float = 1e-4,
        scale_tau: float = 0.01,
        target_encoder: bool = False,
        loss_clamp: float | None = None,
        value_member_reduction: str = "mean",
        q_scale: bool = True,
        policy_q: str = "avg",
        policy_horizon_reduction: str = "mean",
    ) -> None:
        super().__init__()
        for name in ("reward", "value", "policy", "two_hot"):
            if getattr(world_model, name) is None:
                raise ValueError(f"TDMPCLoss needs a world model with a '{name}' module.")
        if not isinstance(world_model.value, TensorDictModule):
            raise ValueError("TDMPCLoss: world_model.value must be a TensorDictModule.")
        for name, value, valid in (
            ("value_member_reduction", value_member_reduction, REDUCTIONS),
            ("policy_q", policy_q, POLICY_Q),
            ("policy_horizon_reduction", policy_horizon_reduction, REDUCTIONS),
        ):
            if value not in valid:
                raise ValueError(f"TDMPCLoss: {name} must be one of {valid}, got {value!r}.")
        if loss_clamp is not None and not loss_clamp > 0:
            raise ValueError(f"TDMPCLoss: loss_clamp must be > 0 or None, got {loss_clamp}.")
        self.world_model = world_model
        self.convert_to_functional(world_model.value.module, "qnet", create_target_params=True)
        self.target_encoder = target_encoder
        if target_encoder:
            self.convert_to_functional(
                world_model.encoder.module, "encoder", create_target_params=True
            )
        self.discount, self.rho = discount, rho
        self.consistency_coef, self.reward_coef = consistency_coef, reward_coef
        self.value_coef, self.termination_coef = value_coef, termination_coef
        self.policy_coef, self.entropy_coef = policy_coef, entropy_coef
        self.loss_clamp, self.value_member_reduction = loss_clamp, value_member_reduction
        self.use_q_scale, self.policy_q = q_scale, policy_q
        self.policy_horizon_reduction = policy_horizon_reduction
        self.q_scale = RunningScale(scale_tau)
        self.obs_keys = list(world_model.encoder.in_keys)

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = [
            *self.obs_keys,
            *[("next", k) if isinstance(k, str) else ("next", *k) for k in self.obs_keys],
        ]
        return [
            *keys,
            self.tensor_keys.action,
            self.tensor_keys.reward,
            self.tensor_keys.terminated,
        ]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def _q(
        self,
        params: TensorDictBase,
        latent: torch.Tensor,
        action: torch.Tensor,
        pair: bool = False,
    ) -> torch.Tensor:
        """All members' logits, or (``pair``) two drawn members' (see ``pair_logits``).

        ``preserve_module_state=False`` swaps ``params`` in as they are: by default
        tensordict re-wraps detached tensors as ``nn.Parameter`` (``requires_grad=True``), and
        the policy loss's backward then computes weight gradients of the Q-net nobody reads
        (10% of an update's FLOPs at TD-MPC2's ``1M`` size)."""
        with params.to_module(self.qnet, preserve_module_state=False):
            return pair_logits(self.qnet, latent, action) if pair else self.qnet(latent, action)

    def _target_q(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Two drawn target members in eval mode (no dropout), as in TD-MPC2."""
        mode = self.qnet.training
        self.qnet.eval()
        try:
            return self._q(self.target_qnet_params, latent, action, pair=True)
        finally:
            self.qnet.train(mode)

    def _next_obs(self, td: TensorDictBase) -> list[torch.Tensor]:
        return [td.get(("next", k) if isinstance(k, str) else ("next", *k)) for k in self.obs_keys]

    def _rho(self, steps: int, like: torch.Tensor) -> torch.Tensor:
        return self.rho ** torch.arange(steps, device=like.device, dtype=like.dtype)

    def model_terms(self, td: TensorDictBase) -> tuple[TensorDict, torch.Tensor]:
        """The world-model terms and diagnostics, and the latent rollout the policy terms read.

        The terms are ``loss_consistency``, ``loss_reward``, ``loss_value`` and, with a termination
        head, ``loss_termination``.

        Args:
            td: a batch of slices with batch size ``[B, T]`` (the keys of the class docstring).

        Returns:
            ``(terms, latents)``: the terms and diagnostics, and the latent rollout
            ``[T + 1, B, Z]`` (detached).

        Raises:
            ValueError: if ``td``'s batch size is not ``[B, T]``.
        """
        if td.batch_dims != 2:
            raise ValueError(
                f"TDMPCLoss expects a batch of slices with batch_size [B, T], got {list(td.batch_size)};"
                " reshape the replay-buffer sample with sample.reshape(-1, T)."
            )
        wm, codec = self.world_model, self.world_model.two_hot
        time_major = _time_major
        action = time_major(td.get(self.tensor_keys.action))  # [T, B, A]
        reward = time_major(td.get(self.tensor_keys.reward).float())
        terminated = time_major(td.get(self.tensor_keys.terminated).float())
        horizon = action.shape[0]
        rho = self._rho(horizon, action)[:, None]  # [T, 1]
        weight = td.get(self.tensor_keys.priority_weight, None)

        with torch.no_grad():
            next_obs = self._next_obs(td)
            next_z = time_major(wm.encode_obs(*next_obs))  # [T, B, Z]
            next_q = codec.decode(self._target_q(next_z, wm.policy_action(next_z)))
            td_target = reward + self.discount * (1 - terminated) * reduce_q(next_q, "min")
            if self.target_encoder:
                with self.target_encoder_params.to_module(self.encoder):
                    next_z = time_major(wm.encode_obs(*next_obs))

        z = wm.encode_obs(*[td.get(k)[:, 0] for k in self.obs_keys])
        latents, consistency = [z], []
        for t in range(horizon):
            z = wm.next_latent(z, action[t])
            consistency.append((z - next_z[t]).pow(2).mean(-1))  # [B]
            latents.append(z)
        zs = torch.stack(latents)  # [T + 1, B, Z]
        consistency = self._per_slice(torch.stack(consistency), rho)  # [B]
        reward_loss = codec.loss(wm.reward_logits(zs[:-1], action), reward).squeeze(-1)
        reward_loss = self._per_slice(reward_loss, rho)
        q_out = self._q(self.qnet_params, zs[:-1], action)  # [T, B, E, out]
        targets = td_target.unsqueeze(-2).expand(*q_out.shape[:-1], 1)
        value = codec.loss(q_out, targets).squeeze(-1)  # [T, B, E]
        value = value.sum(-1) if self.value_member_reduction == "sum" else value.mean(-1)
        value_loss = self._per_slice(value, rho)
        if weight is not None:  # a prioritised sample: weigh each slice, write its priority
            with torch.no_grad():
                td_error = (codec.decode(q_out) - targets).abs().sum((-2, -1))  # [T, B]
                td_error = (td_error * rho).sum(0)
                if self.loss_clamp is not None:
                    td_error = td_error.clamp(max=self.loss_clamp)
            td.set(self.tensor_keys.priority, td_error.unsqueeze(1).expand(td.batch_size))
            w = weight[:, 0].to(consistency.dtype)
            consistency, reward_loss, value_loss = (
                w * x for x in (consistency, reward_loss, value_loss)
            )
        consistency, reward_loss, value_loss = (
            x.mean() for x in (consistency, reward_loss, value_loss)
        )
        out = {
            "loss_consistency": self.consistency_coef * consistency,
            "loss_reward": self.reward_coef * reward_loss,
            "loss_value": self.value_coef * value_loss,
            "consistency": consistency.detach(),
            "reward_ce": reward_loss.detach(),
            "value_ce": value_loss.detach(),
            "td_target": td_target.mean().detach(),
        }
        if wm.termination is not None:  # unweighted over the horizon, as the reference
            logits = wm.termination_logit(zs[1:])
            termination = F.binary_cross_entropy_with_logits(logits, terminated)
            out["loss_termination"] = self.termination_coef * termination
            out["termination_bce"] = termination.detach()
        return TensorDict(out, batch_size=[]), zs.detach()

    def _per_slice(self, per_step: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
        """``[T, B]`` -> ``[B]``: the rho-weighted sum over steps, clamped at ``loss_clamp``,
        over the horizon (the reference's ``1 / horizon`` gradient hook)."""
        total = (per_step * rho).sum(0)
        if self.loss_clamp is not None:
            total = total.clamp(max=self.loss_clamp)
        return total / per_step.shape[0]

    def policy_terms(self, latents: torch.Tensor) -> TensorDict:
        """``loss_policy`` and its diagnostics: the reference's ``update_pi``.

        With ``q_scale``, in training mode it folds the Q values of the first step into the
        running Q scale first.

        Args:
            latents: ``[T + 1, B, Z]`` (detached).

        Returns:
            A TensorDict with ``loss_policy`` and its diagnostics (``entropy`` and
            ``scaled_entropy`` with ``entropy_coef`` > 0).
        """
        out = self.world_model.policy.module(latents)
        action = out[0]
        logits = self._q(self.qnet_params.detach(), latents, action, pair=True)
        q = reduce_q(self.world_model.two_hot.decode(logits), self.policy_q)  # [T + 1, B, 1]
        if self.use_q_scale:
            if self.training:
                self.q_scale.update(q[0])
            q = self.q_scale(q)
        diagnostics = {}
        if self.entropy_coef:
            log_prob, gaussian_log_prob = out[3], out[4]
            # the reference's scaled entropy: -log_prob x (action_dim x gaussian) / squashed
            scale = gaussian_log_prob * action.shape[-1] / (log_prob + 1e-8)
            scaled_entropy = -log_prob * scale
            q = q + self.entropy_coef * scaled_entropy
            diagnostics["entropy"] = -log_prob.mean().detach()
            diagnostics["scaled_entropy"] = scaled_entropy.mean().detach()
        per_step = -q.mean((1, 2)) * self._rho(latents.shape[0], latents)  # [T + 1]
        reduce = per_step.sum if self.policy_horizon_reduction == "sum" else per_step.mean
        return TensorDict(
            {
                "loss_policy": self.policy_coef * reduce(),
                "q_scale": self.q_scale.value.detach().clone(),
                **diagnostics,
            },
            batch_size=[],
        )

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        model, latents = self.model_terms(td)
        return model.update(self.policy_terms(latents))


def _time_major(x: torch.Tensor) -> torch.Tensor:
    """``[B, T, ...]`` -> contiguous ``[T, B, ...]`` (a random draw ``*_like`` it then fills
    the reference's order)."""
    return x.transpose(0, 1).contiguous()
