"""TDMPCLoss: TD-MPC2's objectives, and TD-MPC's as its settings, as a TorchRL LossModule."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from torch import nn
from torch.nn import functional as F
from torchrl.objectives import LossModule

from tcwm_rl.models.world_model import TASK_KEY, LatentWorldModel, reduce_q
from tcwm_rl.modules import shared_shifts
from tcwm_rl.modules.ensemble import QEnsemble, pair_logits
from tcwm_rl.objectives.running_scale import RunningScale

POLICY_Q = ("avg", "min")  # the policy term's reduction of the two drawn Q-nets
REDUCTIONS = ("mean", "sum")
# what shapes the latent besides reward, value and policy (TD-MPC's Figure 10 ablation)
LATENT_OBJECTIVES = ("consistency", "reconstruction", "contrastive", "none")


def latent_info_nce(
    predicted: torch.Tensor, target: torch.Tensor, temperature: float
) -> torch.Tensor:
    """InfoNCE of each predicted latent against the batch's targets: ``[..., B, Z] -> [..., B]``.

    Row ``i``'s positive is ``target[i]``, its negatives the other ``B - 1`` rows; the logits are
    cosine similarities over ``temperature``. Cosine, not a dot product: TOLD's latent has no
    norm, so a dot product's InfoNCE could fall by growing the predictions' norm, not by
    matching them. One-directional (predictions query the targets), unlike ``tcwm.info_nce``,
    and per row, so the term is rho-weighted and clamped per slice as the others.

    Args:
        predicted: the queries ``[..., B, Z]``.
        target: the keys ``[..., B, Z]`` (row ``i`` is query ``i``'s positive).
        temperature: divides the cosine similarities (> 0).

    Returns:
        ``-log softmax(logits)[i, i]`` per row ``[..., B]``.
    """
    logits = F.normalize(predicted, dim=-1) @ F.normalize(target, dim=-1).transpose(-1, -2)
    logits = logits / temperature
    return logits.logsumexp(-1) - logits.diagonal(dim1=-2, dim2=-1)


class TDMPCLoss(LossModule):
    """TD-MPC2's world-model and policy losses, and TD-MPC's (TOLD's) as settings of the same.

    A latent term + reward + TD value (+ termination) + policy prior, as the reference's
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

    The latent term (``latent_objective``, TD-MPC's Figure 10 ablation), per step ``t`` of the
    latent rollout ``z_{t+1} = d(z_t, a_t)`` against the step's next observation ``o_{t+1}``,
    rho-weighted, clamped and PER-weighted as the reward and value terms:

    - ``consistency`` (both methods' own): ``mean((z_{t+1} - sg(e(o_{t+1})))^2)``, ``e`` the
      online or (``target_encoder``) the EMA target encoder; ``loss_consistency``.
    - ``reconstruction``: ``mean((decoder(z_{t+1}) - o_{t+1})^2)`` with the world model's
      ``decoder`` (a decoder of the state, as in the ablation; which latents it decodes is chosen
      here: the rollout's steps, not the encoder's ``z_0``, so it differs from consistency only
      in its target); ``loss_reconstruction``.
    - ``contrastive``: ``latent_info_nce`` of ``z_{t+1}`` against the targets of consistency,
      the other slices of the batch at that step the negatives (``contrastive_temperature``);
      ``loss_contrastive``.
    - ``none``: no latent term; the latent is shaped by reward, value (and termination) alone.

    Each is weighted by ``consistency_coef``; with an objective other than consistency the
    consistency error is still reported, detached, as ``consistency``.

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

    A multi-task world model (``world_model.task_conditioned``) also reads ``"task"``
    ``[B, T, 1]`` (int64; one task per slice, its first step's is used): every part sees the
    task's embedding, the policy's actions (TD target and policy term) are masked to the
    task's action dims and the scaled entropy counts those dims only (the reference's
    ``pi`` with ``_action_masks``); ``discount`` may then be one per task, a ``[num_tasks]``
    tensor indexed by the task (the reference's per-task ``_get_discount``). The batch's
    actions are used as stored, as the reference does.

    Args:
        world_model: has ``reward``, ``value`` (a TensorDictModule), ``policy`` and ``two_hot``.
        discount: the discount of the TD target; a multi-task model's may be a
            ``[num_tasks]`` tensor, one per task.
        rho: the per-step weight ``rho ** t`` of the reward, value and latent terms.
        consistency_coef: the weight of the latent term, whichever ``latent_objective``.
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
        latent_objective: ``consistency`` (both methods), ``reconstruction`` (needs the world
            model's ``decoder``, latent -> observation), ``contrastive`` or ``none``.
        contrastive_temperature: the InfoNCE temperature of ``contrastive`` (> 0).

    Raises:
        ValueError: if the world model lacks one of those modules (or the decoder that
            ``reconstruction`` needs) or its ``value`` is not a TensorDictModule, an option
            is not one of its values, or a per-task discount does not fit the model's tasks.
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
        discount: float | torch.Tensor = 0.99,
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
        latent_objective: str = "consistency",
        contrastive_temperature: float = 0.1,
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
            ("latent_objective", latent_objective, LATENT_OBJECTIVES),
        ):
            if value not in valid:
                raise ValueError(f"TDMPCLoss: {name} must be one of {valid}, got {value!r}.")
        if latent_objective == "reconstruction" and world_model.decoder is None:
            raise ValueError(
                "TDMPCLoss: latent_objective='reconstruction' needs a world model with a "
                "'decoder' module (latent -> observation): make_tdmpc_world_model(..., "
                "reconstruction=True) builds one."
            )
        if latent_objective == "reconstruction" and len(world_model.encoder.in_keys) != 1:
            raise ValueError(
                "TDMPCLoss: latent_objective='reconstruction' decodes one observation; the "
                f"encoder reads {list(world_model.encoder.in_keys)}."
            )
        if not contrastive_temperature > 0:
            raise ValueError(
                f"TDMPCLoss: contrastive_temperature must be > 0, got {contrastive_temperature}."
            )
        if loss_clamp is not None and not loss_clamp > 0:
            raise ValueError(f"TDMPCLoss: loss_clamp must be > 0 or None, got {loss_clamp}.")
        self.world_model = world_model
        self.convert_to_functional(world_model.value.module, "qnet", create_target_params=True)
        self.target_encoder = target_encoder
        if target_encoder:
            self.convert_to_functional(
                world_model.encoder.module, "encoder", create_target_params=True
            )
        if torch.is_tensor(discount):  # one per task, a buffer that follows the device
            _check_task_discount(discount, world_model)
            self.register_buffer("discount", discount.detach().float().clone())
        else:
            self.discount = discount
        self.rho = rho
        self.consistency_coef, self.reward_coef = consistency_coef, reward_coef
        self.value_coef, self.termination_coef = value_coef, termination_coef
        self.policy_coef, self.entropy_coef = policy_coef, entropy_coef
        self.loss_clamp, self.value_member_reduction = loss_clamp, value_member_reduction
        self.use_q_scale, self.policy_q = q_scale, policy_q
        self.policy_horizon_reduction = policy_horizon_reduction
        self.latent_objective = latent_objective
        self.contrastive_temperature = contrastive_temperature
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
            *([TASK_KEY] if self.world_model.task_conditioned else []),
        ]

    def slice_task(self, td: TensorDictBase) -> torch.Tensor | None:
        """Each slice's task ``[B, 1]`` (its first step's ``"task"``); None for a single-task
        model. ``policy_terms`` takes it.

        Args:
            td: a batch of slices ``[B, T]``.

        Returns:
            The tasks ``[B, 1]``, or None.
        """
        if not self.world_model.task_conditioned:
            return None
        return td.get(TASK_KEY)[:, 0].reshape(td.batch_size[0], 1)

    def _discount(self, task: torch.Tensor | None) -> float | torch.Tensor:
        """The TD target's discount: the one, or (per task) the slices' ``[B, 1]``."""
        if not torch.is_tensor(self.discount):
            return self.discount
        return self.discount[task.squeeze(-1)].unsqueeze(-1)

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

        The terms are the latent objective's (``loss_consistency``, ``loss_reconstruction``,
        ``loss_contrastive``; none for ``none``), ``loss_reward``, ``loss_value`` and, with a
        termination head, ``loss_termination``.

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
        task = self.slice_task(td)  # [B, 1]: broadcasts over time-major [T, B]
        task_bt = None if task is None else task[:, None]  # over [B, T]

        # one random shift of the next frames for the TD target's and the target encoder's
        # encodings (the reference's one aug of next_obs)
        with torch.no_grad(), shared_shifts():
            next_obs = self._next_obs(td)
            next_z = time_major(wm.encode_obs(*next_obs, task=task_bt))  # [T, B, Z]
            next_action = wm.policy_action(next_z, task=task)
            next_q = codec.decode(self._target_q(wm.with_task(next_z, task), next_action))
            discount = self._discount(task)
            td_target = reward + discount * (1 - terminated) * reduce_q(next_q, "min")
            if self.target_encoder:
                with self.target_encoder_params.to_module(self.encoder):
                    next_z = time_major(wm.encode_obs(*next_obs, task=task_bt))

        objective = self.latent_objective
        # reconstruction's targets: the next observations, time-major [T, B, D]
        next_obs_t = time_major(next_obs[0]) if objective == "reconstruction" else None
        z = wm.encode_obs(*[td.get(k)[:, 0] for k in self.obs_keys], task=task)
        latents, latent_steps = [z], []
        for t in range(horizon):
            z = wm.next_latent(z, action[t], task)
            if objective != "none":
                target = next_obs_t[t] if next_obs_t is not None else next_z[t]
                latent_steps.append(self._latent_step(z, target))  # [B]
            latents.append(z)
        zs = torch.stack(latents)  # [T + 1, B, Z]
        latent = self._per_slice(torch.stack(latent_steps), rho) if latent_steps else None  # [B]
        reward_loss = codec.loss(wm.reward_logits(zs[:-1], action, task), reward).squeeze(-1)
        reward_loss = self._per_slice(reward_loss, rho)
        q_out = self._q(self.qnet_params, wm.with_task(zs[:-1], task), action)  # [T, B, E, out]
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
            w = weight[:, 0].to(reward_loss.dtype)
            reward_loss, value_loss = w * reward_loss, w * value_loss
            latent = None if latent is None else w * latent
        reward_loss, value_loss = reward_loss.mean(), value_loss.mean()
        out = {}  # the latent term first: the updater sums the terms in this order
        if latent is not None:
            latent = latent.mean()
            out[f"loss_{objective}"] = self.consistency_coef * latent
        out["loss_reward"] = self.reward_coef * reward_loss
        out["loss_value"] = self.value_coef * value_loss
        if latent is not None:
            out[objective] = latent.detach()
        if objective != "consistency":  # the latent's prediction error, a diagnostic only
            with torch.no_grad():
                error = (zs[1:] - next_z).pow(2).mean(-1)  # [T, B]
                out["consistency"] = self._per_slice(error, rho).mean()
        out["reward_ce"] = reward_loss.detach()
        out["value_ce"] = value_loss.detach()
        out["td_target"] = td_target.mean().detach()
        if wm.termination is not None:  # unweighted over the horizon, as the reference
            logits = wm.termination_logit(zs[1:], task)
            termination = F.binary_cross_entropy_with_logits(logits, terminated)
            out["loss_termination"] = self.termination_coef * termination
            out["termination_bce"] = termination.detach()
        return TensorDict(out, batch_size=[]), zs.detach()

    def _latent_step(self, z: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """One rollout step's latent term per slice ``[B]``: ``z`` ``[B, Z]`` (the predicted
        latent) against ``target``, the encoded next latent ``[B, Z]`` or (reconstruction) the
        next observation ``[B, D]``."""
        if self.latent_objective == "consistency":
            return (z - target).pow(2).mean(-1)
        if self.latent_objective == "contrastive":
            return latent_info_nce(z, target, self.contrastive_temperature)
        predicted = self.world_model.decoder.module(z)
        return (predicted - target.to(predicted.dtype)).pow(2).mean(-1)

    def _per_slice(self, per_step: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
        """``[T, B]`` -> ``[B]``: the rho-weighted sum over steps, clamped at ``loss_clamp``,
        over the horizon (the reference's ``1 / horizon`` gradient hook)."""
        total = (per_step * rho).sum(0)
        if self.loss_clamp is not None:
            total = total.clamp(max=self.loss_clamp)
        return total / per_step.shape[0]

    def policy_terms(self, latents: torch.Tensor, task: torch.Tensor | None = None) -> TensorDict:
        """``loss_policy`` and its diagnostics: the reference's ``update_pi``.

        With ``q_scale``, in training mode it folds the Q values of the first step into the
        running Q scale first.

        Args:
            latents: ``[T + 1, B, Z]`` (detached).
            task: a multi-task model's slice tasks ``[B, 1]`` (``slice_task(batch)``).

        Returns:
            A TensorDict with ``loss_policy`` and its diagnostics (``entropy`` and
            ``scaled_entropy`` with ``entropy_coef`` > 0).
        """
        wm = self.world_model
        out = wm.policy_outputs(latents, task=task)
        action = out[0]
        logits = self._q(self.qnet_params.detach(), wm.with_task(latents, task), action, pair=True)
        q = reduce_q(self.world_model.two_hot.decode(logits), self.policy_q)  # [T + 1, B, 1]
        if self.use_q_scale:
            if self.training:
                self.q_scale.update(q[0])
            q = self.q_scale(q)
        diagnostics = {}
        if self.entropy_coef:
            log_prob, gaussian_log_prob = out[3], out[4]
            # the reference's scaled entropy: -log_prob x (action_dim x gaussian) / squashed,
            # a multi-task model's action dim the task's
            dims = action.shape[-1] if task is None else wm.action_mask(task).sum(-1, keepdim=True)
            scale = gaussian_log_prob * dims / (log_prob + 1e-8)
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
        return model.update(self.policy_terms(latents, self.slice_task(td)))


def _check_task_discount(discount: torch.Tensor, world_model: LatentWorldModel) -> None:
    """A per-task discount is one per task of a multi-task model, in (0, 1]."""
    tasks = world_model.task_embedding.num_tasks if world_model.task_conditioned else None
    if discount.shape != (tasks,) or not bool(((discount > 0) & (discount <= 1)).all()):
        raise ValueError(
            f"TDMPCLoss: a discount tensor is one discount in (0, 1] per task of a multi-task "
            f"world model ([num_tasks={tasks}]), got shape {tuple(discount.shape)}; a "
            "single-task model takes a float."
        )


def _time_major(x: torch.Tensor) -> torch.Tensor:
    """``[B, T, ...]`` -> contiguous ``[T, B, ...]`` (a random draw ``*_like`` it then fills
    the reference's order)."""
    return x.transpose(0, 1).contiguous()
