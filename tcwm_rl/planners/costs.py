"""Cost modules for ``LatentMPC``: TensorDictModules that score imagined trajectories."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from tcwm_rl.models.world_model import TASK_KEY, LatentWorldModel
from tcwm_rl.modules.ensemble import DynamicsEnsemble


class RewardValueCost(TensorDictModuleBase):
    """TD-MPC's cost: minus (discounted predicted rewards + discounted terminal Q).

    Reads ``latent`` ``[..., S, T + 1, Z]`` and ``action`` ``[..., S, T, A]``; writes ``cost``
    ``[..., S]``. The terminal value is Q(z_T, pi(z_T)), the ``q_reduction`` of two drawn
    ensemble members: ``avg`` (TD-MPC2's ``_estimate_value``) or ``min`` (TD-MPC's
    ``estimate_value``). The reward head runs once per step, over ``[..., S]`` rows: one call
    over all T steps made a whole plan 9% / 7% slower at TD-MPC2's 1M / our cpu size on a 2-core
    Xeon (its activations outgrow the L2 cache). With a ``termination`` head (episodic tasks) a trajectory counts
    neither reward nor value after the first latent predicted terminal (probability > 0.5), as
    the reference's ``TDMPC2._estimate_value``. A multi-task world model also reads ``"task"``
    ``[..., S, 1]`` (the planner passes it as context): every head sees the task, and
    ``discount`` may be one per task (a ``[num_tasks]`` tensor indexed by it).

    Args:
        world_model: the world model whose reward, termination, Q and policy heads score.
        discount: the per-step discount of rewards and the terminal value, in (0, 1]; a
            multi-task model's may be a ``[num_tasks]`` tensor.
        q_reduction: ``avg`` or ``min`` of the two drawn Q-nets for the terminal value.

    Raises:
        ValueError: if ``discount`` is not in (0, 1] (or a per-task one is not one per task of
            a multi-task model), or ``q_reduction`` is neither.
    """

    out_keys = ["cost"]

    def __init__(
        self,
        world_model: LatentWorldModel,
        discount: float | torch.Tensor = 0.99,
        q_reduction: str = "avg",
    ) -> None:
        super().__init__()
        tasks = world_model.task_embedding.num_tasks if world_model.task_conditioned else None
        per_task = torch.is_tensor(discount)
        if per_task and discount.shape != (tasks,):
            raise ValueError(
                f"RewardValueCost: a discount tensor is one per task of a multi-task world "
                f"model ([num_tasks={tasks}]), got shape {tuple(discount.shape)}."
            )
        in_range = ((discount > 0) & (discount <= 1)).all() if per_task else 0 < discount <= 1
        if not in_range:
            raise ValueError(f"RewardValueCost: discount must be in (0, 1], got {discount}.")
        if q_reduction not in ("avg", "min"):
            raise ValueError(
                f"RewardValueCost: q_reduction must be 'avg' or 'min', got {q_reduction!r}."
            )
        self.world_model, self.q_reduction = world_model, q_reduction
        if per_task:  # a buffer that follows the device
            self.register_buffer("discount", discount.detach().float().clone())
        else:
            self.discount = discount
        self.in_keys = ["latent", "action", *([TASK_KEY] if tasks else [])]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        latents, actions = td.get("latent"), td.get("action")
        wm, horizon = self.world_model, actions.shape[-2]
        task = td.get(TASK_KEY) if wm.task_conditioned else None  # [..., S, 1]
        discount = self.discount
        if torch.is_tensor(discount):  # one per task: the candidates' [..., S]
            discount = discount[task.squeeze(-1)]
        value = torch.zeros_like(actions[..., 0, 0])
        alive = torch.ones_like(value)
        for t in range(horizon):  # one call per step: see the class docstring
            reward = wm.predict_reward(latents[..., t, :], actions[..., t, :], task)
            value = value + discount**t * alive * reward.squeeze(-1)
            if wm.termination is not None:
                ended = wm.termination_logit(latents[..., t + 1, :], task).squeeze(-1) > 0
                alive = alive.masked_fill(ended, 0.0)
        terminal = latents[..., -1, :]
        action = wm.policy_action(terminal, task=task)
        q = wm.predict_q(terminal, action, self.q_reduction, task=task)
        value = value + discount**horizon * alive * q.squeeze(-1)
        td.set("cost", -value)
        return td


class GoalLatentCost(TensorDictModuleBase):
    """Squared distance of the predicted latent to a goal latent (LeWM, TC-WM).

    Reads ``latent`` ``[..., S, T + 1, Z]`` and ``goal_key`` ``[..., S, Z]``; writes ``cost``
    ``[..., S]``: ``||z_T - g||^2`` (``every_step=False``) or the mean over ``t = 1..T``.
    With a ``proprio_head`` and ``proprio_weight`` > 0 it adds
    ``proprio_weight * ||proprio_head(z_T) - goal_proprio||^2``, reading ``goal_proprio_key``
    (TC-WM's optional proprio term; the planner must pass that key as context).

    Args:
        goal_key: the key of the goal latent ``[..., S, Z]``.
        every_step: take the mean distance over ``t = 1..T`` instead of the distance at ``z_T``.
        proprio_head: maps a latent to proprio (latent -> proprio); None: no proprio term.
        proprio_weight: the weight of the proprio term (>= 0; > 0 only with a ``proprio_head``).
        goal_proprio_key: the key of the goal proprio that the proprio term reads.

    Raises:
        ValueError: if ``proprio_weight`` < 0, or > 0 without a ``proprio_head``.
    """

    out_keys = ["cost"]

    def __init__(
        self,
        goal_key: str = "goal_latent",
        every_step: bool = False,
        proprio_head: nn.Module | None = None,
        proprio_weight: float = 0.0,
        goal_proprio_key: str = "goal_proprio",
    ) -> None:
        super().__init__()
        if proprio_weight < 0 or (proprio_weight > 0 and proprio_head is None):
            raise ValueError(
                f"GoalLatentCost: proprio_weight must be >= 0 and > 0 only with a proprio_head; "
                f"got {proprio_weight} with proprio_head={proprio_head is not None}."
            )
        self.goal_key, self.every_step = goal_key, every_step
        self.proprio_head, self.proprio_weight = proprio_head, proprio_weight
        self.goal_proprio_key = goal_proprio_key
        self.in_keys = ["latent", goal_key] + ([goal_proprio_key] if proprio_weight > 0 else [])

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        latents, goal = td.get("latent"), td.get(self.goal_key)
        if self.every_step:
            cost = (latents[..., 1:, :] - goal.unsqueeze(-2)).pow(2).sum(-1).mean(-1)
        else:
            cost = (latents[..., -1, :] - goal).pow(2).sum(-1)
        if self.proprio_weight > 0:
            predicted = self.proprio_head(latents[..., -1, :])
            goal_proprio = td.get(self.goal_proprio_key)
            cost = cost + self.proprio_weight * (predicted - goal_proprio).pow(2).sum(-1)
        td.set("cost", cost)
        return td


class UncertaintyPenalty(TensorDictModuleBase):
    """A cost plus ``weight`` x the dynamics ensemble's disagreement along each imagined path
    (``uncertainty_penalty``): plans through what the model does not know cost more.

    Reads the wrapped cost's keys and ``latent`` ``[..., S, T + 1, Z]``, ``action``
    ``[..., S, T, A]``; writes ``cost`` ``[..., S]``: the wrapped cost plus ``weight`` x the sum
    over the path's steps of the members' variance (summed over the latent) of the next latent
    from each imagined step. A window model's members see the imagined path's last
    ``history`` steps (not the real past before it).

    Args:
        cost: the cost to penalise (``GoalLatentCost``, ``RewardValueCost``, ...).
        world_model: a single-task model whose dynamics is a ``DynamicsEnsemble``.
        weight: the penalty's weight (>= 0).

    Raises:
        ValueError: if the dynamics is no ensemble, the model is multi-task, or ``weight`` < 0.
    """

    out_keys = ["cost"]

    def __init__(self, cost: nn.Module, world_model: LatentWorldModel, weight: float) -> None:
        super().__init__()
        ensemble = world_model.dynamics.module
        if not isinstance(ensemble, DynamicsEnsemble) or world_model.task_conditioned:
            raise ValueError(
                "UncertaintyPenalty: the penalty reads a single-task model's dynamics ensemble; "
                "train with model.dynamics_ensemble=K (K >= 2)."
            )
        if not weight >= 0:
            raise ValueError(f"UncertaintyPenalty: weight must be >= 0, got {weight}.")
        self.cost, self.ensemble, self.weight = cost, ensemble, float(weight)
        self.history = world_model.history
        self.in_keys = list(dict.fromkeys([*cost.in_keys, "latent", "action"]))

    def disagreement(self, latents: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The members' variance of each step's next latent, summed over the path ``[..., S]``."""
        total = torch.zeros(actions.shape[:-2], device=actions.device)
        for t in range(actions.shape[-2]):
            if self.history == 1:
                predictions = self.ensemble.members(latents[..., t, :], actions[..., t, :])
            else:
                first = max(0, t + 1 - self.history)
                window = latents[..., first : t + 1, :], actions[..., first : t + 1, :]
                predictions = self.ensemble.members(*window)[..., -1, :]
            total = total + predictions.float().var(0).sum(-1)
        return total

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td = self.cost(td)
        penalty = self.disagreement(td.get("latent"), td.get("action"))
        td.set("cost", td.get("cost") + self.weight * penalty)
        return td
