"""TDMPCLoss: TD-MPC2's model and policy objectives as a TorchRL LossModule."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from torch.nn import functional as F
from torchrl.objectives import LossModule

from tcwm_rl.models.world_model import LatentWorldModel, reduce_q
from tcwm_rl.modules.ensemble import QEnsemble, pair_logits
from tcwm_rl.objectives.running_scale import RunningScale


class TDMPCLoss(LossModule):
    """TD-MPC2's world-model and policy losses.

    Latent consistency + two-hot reward + two-hot TD value (+ termination) + max-entropy
    policy prior, as the reference's ``TDMPC2._update`` and ``update_pi`` compute them.

    Reads a batch of slices ``[B, T]`` (``T`` = horizon, consecutive steps of one trajectory):
    the observation key(s) of the encoder and their ``("next", ...)`` twins, ``action``,
    ``("next", "reward")`` and ``("next", "terminated")``. ``forward`` returns a TensorDict
    with the weighted terms ``loss_consistency``, ``loss_reward``, ``loss_value``,
    (``loss_termination``,) ``loss_policy`` and detached diagnostics (``td_target``,
    ``q_scale``, ``entropy``, ``scaled_entropy``, ...): every term at the current parameters,
    so a summed backward is the joint variant. ``TDMPCUpdater`` runs the reference's order
    instead: ``model_terms`` stepped first, then ``policy_terms`` on the rolled-out latents
    against the updated Q-nets.

    The TD target is ``r + discount * (1 - terminated) * min Q_target(z', pi(z'))`` over two
    drawn target members (evaluated without dropout); target Q-nets are
    ``target_qnet_params``, updated by TorchRL's ``SoftUpdate(loss, tau=...)``. Reward, value
    and consistency terms are weighted by ``rho ** t`` and averaged over the horizon. The
    policy term is minus (``entropy_coef`` x the reference's scaled entropy, the Gaussian
    log-probability before the tanh times the action dim, + Q / running Q scale). Inside,
    tensors are time-major ``[T, B]`` as in the reference, so the same seed draws the same
    numbers (tests/objectives/test_tdmpc2_parity.py).

    Args:
        world_model: has ``reward``, ``value`` (a TensorDictModule), ``policy`` and ``two_hot``.
        discount: the discount of the TD target.
        rho: the per-step weight ``rho ** t`` of the reward, value and consistency terms.
        consistency_coef: the weight of ``loss_consistency``.
        reward_coef: the weight of ``loss_reward``.
        value_coef: the weight of ``loss_value``.
        termination_coef: the weight of ``loss_termination``.
        policy_coef: the weight of ``loss_policy``.
        entropy_coef: the weight of the scaled entropy in the policy term.
        scale_tau: the rate of the running Q scale (``RunningScale``).

    Raises:
        ValueError: if the world model lacks one of those modules or its ``value`` is not a
            TensorDictModule.
    """

    @dataclass
    class _AcceptedKeys:
        action: NestedKey = "action"
        reward: NestedKey = ("next", "reward")
        terminated: NestedKey = ("next", "terminated")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    qnet: QEnsemble
    qnet_params: TensorDictParams
    target_qnet_params: TensorDictParams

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
    ) -> None:
        super().__init__()
        for name in ("reward", "value", "policy", "two_hot"):
            if getattr(world_model, name) is None:
                raise ValueError(f"TDMPCLoss needs a world model with a '{name}' module.")
        if not isinstance(world_model.value, TensorDictModule):
            raise ValueError("TDMPCLoss: world_model.value must be a TensorDictModule.")
        self.world_model = world_model
        self.convert_to_functional(world_model.value.module, "qnet", create_target_params=True)
        self.discount, self.rho = discount, rho
        self.consistency_coef, self.reward_coef = consistency_coef, reward_coef
        self.value_coef, self.termination_coef = value_coef, termination_coef
        self.policy_coef, self.entropy_coef = policy_coef, entropy_coef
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
        wm, two_hot = self.world_model, self.world_model.two_hot
        time_major = _time_major
        action = time_major(td.get(self.tensor_keys.action))  # [T, B, A]
        reward = time_major(td.get(self.tensor_keys.reward).float())
        terminated = time_major(td.get(self.tensor_keys.terminated).float())
        horizon = action.shape[0]
        rho = self._rho(horizon, action)

        with torch.no_grad():
            next_z = time_major(wm.encode_obs(*self._next_obs(td)))  # [T, B, Z]
            next_q = two_hot.decode(self._target_q(next_z, wm.policy_action(next_z)))
            td_target = reward + self.discount * (1 - terminated) * reduce_q(next_q, "min")

        z = wm.encode_obs(*[td.get(k)[:, 0] for k in self.obs_keys])
        latents, consistency = [z], []
        for t in range(horizon):
            z = wm.next_latent(z, action[t])
            consistency.append(F.mse_loss(z, next_z[t]))
            latents.append(z)
        zs = torch.stack(latents)  # [T + 1, B, Z]
        consistency = (torch.stack(consistency) * rho).mean()
        reward_ce = two_hot.cross_entropy(wm.reward_logits(zs[:-1], action), reward)  # [T, B, 1]
        reward_loss = (reward_ce.squeeze(-1).mean(1) * rho).mean()
        q_logits = self._q(self.qnet_params, zs[:-1], action)  # [T, B, E, bins]
        value_ce = two_hot.cross_entropy(
            q_logits, td_target.unsqueeze(-2).expand(*q_logits.shape[:-1], 1)
        )
        value_loss = (value_ce.squeeze(-1).mean((1, 2)) * rho).mean()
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

    def policy_terms(self, latents: torch.Tensor) -> TensorDict:
        """``loss_policy`` and its diagnostics: the reference's ``update_pi``.

        In training mode it folds the Q values of the first step into the running Q scale first.

        Args:
            latents: ``[T + 1, B, Z]`` (detached).

        Returns:
            A TensorDict with ``loss_policy`` and its diagnostics.
        """
        action, _, _, log_prob, gaussian_log_prob = self.world_model.policy.module(latents)
        logits = self._q(self.qnet_params.detach(), latents, action, pair=True)
        q = reduce_q(self.world_model.two_hot.decode(logits), "avg")  # [T + 1, B, 1]
        if self.training:
            self.q_scale.update(q[0])
        q = self.q_scale(q)
        # the reference's scaled entropy: -log_prob x (action_dim x gaussian) / squashed
        scale = gaussian_log_prob * action.shape[-1] / (log_prob + 1e-8)
        scaled_entropy = -log_prob * scale
        per_step = -(self.entropy_coef * scaled_entropy + q).mean((1, 2))  # [T + 1]
        policy_loss = (per_step * self._rho(latents.shape[0], latents)).mean()
        return TensorDict(
            {
                "loss_policy": self.policy_coef * policy_loss,
                "q_scale": self.q_scale.value.detach().clone(),
                "entropy": -log_prob.mean().detach(),
                "scaled_entropy": scaled_entropy.mean().detach(),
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
