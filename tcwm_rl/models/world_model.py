"""LatentWorldModel: the container of TensorDictModules every recipe, loss and planner uses."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn

from tcwm_rl.modules.ensemble import pair_logits
from tcwm_rl.modules.task import TaskEmbedding
from tcwm_rl.modules.two_hot import ScalarValue, TwoHot

# the TensorDict key of a multi-task model's task index: int64 [..., 1]
TASK_KEY = "task"
# the networks a world model may hold, each a TensorDictModule (or None)
PARTS = (
    "encoder",
    "dynamics",
    "reward",
    "value",
    "policy",
    "decoder",
    "proprio_head",
    "termination",
)


class LatentWorldModel(nn.Module):
    """A world model's TensorDictModules, with tensor-level calls for planners and losses.

    Holds ``encoder`` and ``dynamics`` and optional ``reward``, ``value``, ``policy``,
    ``decoder``, ``proprio_head`` and ``termination`` TensorDictModules.

    Expected keys (the defaults of ``make_tdmpc_world_model``; any keys work as long as the
    modules agree):

    - ``encoder``: reads the observation key(s) (``observation`` or ``pixels``), writes ``latent``.
    - ``dynamics``: reads ``latent``, ``action``; writes ``("next", "latent")``.
    - ``reward``: reads ``latent``, ``action``; writes ``reward_logits`` (two-hot bins).
    - ``value``: reads ``latent``, ``action``; writes ``q_logits`` ``[..., num_q, bins]``.
    - ``policy``: reads ``latent``; writes ``action``, ``action_mean``, ``log_std``, ``log_prob``,
      ``gaussian_log_prob``.
    - ``termination`` (episodic tasks): reads ``latent``; writes ``termination_logit`` ``[..., 1]``.

    Besides the TensorDict interface (``encode``, ``step``) it offers tensor-level calls
    (``encode_obs``, ``next_latent``, ``rollout``, ``predict_reward``, ``q_logits``,
    ``policy_action``) that planners and losses use on their hot paths: they take any
    leading batch dims (env batch x candidates) and loop only over time.
    ``history`` > 1 makes the dynamics window-aware (LeWM, TC-WM): its module is called as
    ``dynamics(latents [..., h, Z], actions [..., h, A]) -> [..., h, Z]``, position ``i``
    predicting the latent after ``i`` from latents and actions ``<= i`` (causal; losses use
    every position, ``rollout`` the last of the last ``history``), and ``rollout`` takes the
    observed past (``past_latents``, ``past_actions``) as context.

    Multi-task (TD-MPC2's ``task_emb``): with a ``task_embedding`` every tensor-level call takes
    ``task``, int64 indices ``[..., 1]`` (the TensorDict key ``"task"``, ``TASK_KEY``) whose
    leading dims broadcast against the input's; the task's embedding row is concatenated to
    the encoder's input and to the latent input of dynamics, reward, Q, policy and termination
    (their first layers are ``task_dim`` wider: ``TDMPCModelSize.task_dim``), and
    ``action_masks`` ``[num_tasks, A]`` zero the policy's unused action dims. ``encode`` and
    ``step`` then read ``"task"`` too. Without one (``task=None``) the model is single-task.
    Composes TensorDictModules instead of subclassing torchrl's ``WorldModel``: that class
    chains modules over one TensorDict and has no tensor-level rollout over candidate batches.

    Args:
        encoder: observation(s) -> ``latent``.
        dynamics: ``latent``, ``action`` -> ``("next", "latent")``.
        reward: the reward head; None: none.
        value: the Q head; None: none.
        policy: the policy; None: none.
        decoder: the decoder; None: none.
        proprio_head: the proprio head; None: none.
        termination: the termination head (episodic tasks); None: none.
        two_hot: the codec that decodes reward and Q head outputs (``TwoHot`` bins or
            ``ScalarValue``, TD-MPC's plain scalars); None: none.
        history: the dynamics' window (>= 1; > 1: window-aware).
        task_embedding: the task embedding of a multi-task model; None: single-task.
        action_masks: ``[num_tasks, A]``, 1 on each task's action dims (given with
            ``task_embedding`` and only with it).

    Raises:
        ValueError: if ``history`` < 1, only one of ``task_embedding`` and ``action_masks``
            is given, the masks have another number of tasks, or a task embedding comes with
            ``history`` > 1.
    """

    def __init__(
        self,
        encoder: TensorDictModule,
        dynamics: TensorDictModule,
        reward: TensorDictModule | None = None,
        value: TensorDictModule | None = None,
        policy: TensorDictModule | None = None,
        decoder: TensorDictModule | None = None,
        proprio_head: TensorDictModule | None = None,
        termination: TensorDictModule | None = None,
        two_hot: TwoHot | ScalarValue | None = None,
        history: int = 1,
        task_embedding: TaskEmbedding | None = None,
        action_masks: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        if history < 1:
            raise ValueError(f"LatentWorldModel: history must be >= 1, got {history}.")
        _check_tasks(task_embedding, action_masks, history)
        self.history = history
        self.encoder, self.dynamics = encoder, dynamics
        self.reward, self.value, self.policy = reward, value, policy
        self.decoder, self.proprio_head = decoder, proprio_head
        self.termination = termination
        self.two_hot = two_hot
        self.task_embedding = task_embedding
        # None for a single-task model: then absent from the state dict, as before
        self.register_buffer("action_masks", action_masks)

    def compile_parts(self, **options: Any) -> None:
        """``torch.compile`` each part's network in place (``nn.Module.compile``: the state
        dict keeps its keys, so checkpoints load compiled or not); ``options`` go to
        ``torch.compile``."""
        for name in PARTS:
            part = getattr(self, name)
            if part is not None:
                getattr(part, "module", part).compile(**options)

    @property
    def task_conditioned(self) -> bool:
        """Whether the model is multi-task (has a task embedding and reads ``"task"``)."""
        return self.task_embedding is not None

    # --- TensorDict interface -------------------------------------------------------------
    def encode(self, td: TensorDictBase) -> TensorDictBase:
        """Write ``latent`` (the encoder's out key) from the observation key(s).

        Args:
            td: holds the observation key(s) (and ``"task"`` for a multi-task model).

        Returns:
            ``td`` with ``latent``.
        """
        if not self.task_conditioned:
            return self.encoder(td)
        obs = [td.get(k) for k in self.encoder.in_keys]
        return td.set(self.encoder.out_keys[0], self.encode_obs(*obs, task=td.get(TASK_KEY)))

    def step(self, td: TensorDictBase) -> TensorDictBase:
        """One latent transition: write ``("next", "latent")`` from ``latent`` and ``action``.

        Args:
            td: holds ``latent`` and ``action`` (and ``"task"`` for a multi-task model).

        Returns:
            ``td`` with ``("next", "latent")``.
        """
        if not self.task_conditioned:
            return self.dynamics(td)
        latent, action = (td.get(k) for k in self.dynamics.in_keys)
        nxt = self.next_latent(latent, action, td.get(TASK_KEY))
        return td.set(self.dynamics.out_keys[0], nxt)

    # --- tensor interface -----------------------------------------------------------------
    def _require(self, name: str) -> nn.Module:
        module = getattr(self, name)
        if module is None:
            raise ValueError(f"LatentWorldModel has no '{name}' module; build it with one.")
        return module.module

    def with_task(self, x: torch.Tensor, task: torch.Tensor | None) -> torch.Tensor:
        """``[x ; embedding(task)]`` ``[..., D + task_dim]``, or ``x`` for a single-task model.

        Args:
            x: an input ``[..., D]`` (observation or latent).
            task: task indices ``[..., 1]`` broadcasting against ``x``'s leading dims (None for
                a single-task model).

        Returns:
            The input the task-conditioned part reads.

        Raises:
            ValueError: if a multi-task model gets no task or a single-task one gets one.
        """
        if task is None and self.task_embedding is None:
            return x
        if self.task_embedding is None:
            raise ValueError(
                "LatentWorldModel: a task was given to a single-task model (no task "
                "embedding); build it with task_dim > 0 and num_tasks, or pass task=None."
            )
        if task is None:
            raise ValueError(
                "LatentWorldModel: this multi-task model needs task indices [..., 1] (the "
                f"'{TASK_KEY}' key, {self.task_embedding.num_tasks} tasks); got task=None."
            )
        emb = self.task_embedding(task)
        return torch.cat([x, emb.expand(*x.shape[:-1], emb.shape[-1])], dim=-1)

    def action_mask(self, task: torch.Tensor) -> torch.Tensor:
        """The action masks ``[..., A]`` (1 on the task's action dims) of ``task`` ``[..., 1]``.

        Args:
            task: task indices ``[..., 1]``.

        Returns:
            The masks, in the dtype of the model's buffers.

        Raises:
            ValueError: if the model is single-task.
        """
        if self.action_masks is None:
            raise ValueError("LatentWorldModel: a single-task model has no action masks.")
        return self.action_masks[task.squeeze(-1).long()]

    def encode_obs(
        self, *observations: torch.Tensor, task: torch.Tensor | None = None
    ) -> torch.Tensor:
        if task is None and self.task_embedding is None:
            return self.encoder.module(*observations)
        if len(observations) != 1:  # the reference embeds the task into one state vector
            raise ValueError(
                f"LatentWorldModel: a multi-task encoder reads one state vector, got "
                f"{len(observations)} observations."
            )
        return self.encoder.module(self.with_task(observations[0], task))

    def next_latent(
        self, latent: torch.Tensor, action: torch.Tensor, task: torch.Tensor | None = None
    ) -> torch.Tensor:
        return self.dynamics.module(self.with_task(latent, task), action)

    def rollout(
        self,
        latent: torch.Tensor,
        actions: torch.Tensor,
        past_latents: torch.Tensor | None = None,
        past_actions: torch.Tensor | None = None,
        task: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Imagine latents from ``latent`` under ``actions``.

        One batched dynamics call per time step. With ``history`` > 1 the past opens the
        window; each prediction sees the last ``history`` latents, imagined ones included. A
        dynamics module with ``rollout_window`` (``ActionConditionedPredictor``: a key/value
        cache) runs that loop itself; the loop below is the reference it matches.

        Args:
            latent: the start latent ``[..., Z]``.
            actions: the actions ``[..., T, A]``.
            past_latents: ``[..., k, Z]``, the ``k`` observed frames before ``latent``
                (``history`` > 1; leading dims that broadcast to the latent's, e.g. one past
                per env for all candidates).
            past_actions: ``[..., k, A]``, the actions taken from those frames.
            task: a multi-task model's task indices ``[..., 1]`` (leading dims broadcasting
                against the latent's; the model is then Markov, ``history`` 1).

        Returns:
            Latents ``[..., T + 1, Z]`` (the first is ``latent``).

        Raises:
            ValueError: if only one of ``past_latents`` and ``past_actions`` is given, or
                their numbers of steps differ.
        """
        if self.history == 1:
            latents = [latent]
            for t in range(actions.shape[-2]):
                latents.append(self.next_latent(latents[-1], actions[..., t, :], task))
            return torch.stack(latents, dim=-2)
        if (past_latents is None) != (past_actions is None) or (
            past_latents is not None and past_latents.shape[-2] != past_actions.shape[-2]
        ):
            shapes = [None if p is None else tuple(p.shape) for p in (past_latents, past_actions)]
            raise ValueError(
                f"rollout: give past_latents and past_actions together, with the same number "
                f"of steps (the action taken from each past frame); got shapes {shapes}."
            )
        rollout_window = getattr(self.dynamics.module, "rollout_window", None)
        if rollout_window is not None:  # the transformer predictor's cached loop, same result
            return rollout_window(latent, actions, past_latents, past_actions, self.history)
        window_z, window_a = [], []
        if past_latents is not None:
            lead = latent.shape[:-1]
            window_z = list(past_latents.expand(*lead, *past_latents.shape[-2:]).unbind(-2))
            window_a = list(past_actions.expand(*lead, *past_actions.shape[-2:]).unbind(-2))
        window_z.append(latent)
        out = [latent]
        for t in range(actions.shape[-2]):
            window_a.append(actions[..., t, :])
            z = self.next_latent(
                torch.stack(window_z[-self.history :], dim=-2),
                torch.stack(window_a[-self.history :], dim=-2),
            )[..., -1, :]
            window_z.append(z)
            out.append(z)
        return torch.stack(out, dim=-2)

    def reward_logits(
        self, latent: torch.Tensor, action: torch.Tensor, task: torch.Tensor | None = None
    ) -> torch.Tensor:
        return self._require("reward")(self.with_task(latent, task), action)

    def predict_reward(
        self, latent: torch.Tensor, action: torch.Tensor, task: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Scalar reward ``[..., 1]`` decoded from the two-hot logits.

        Args:
            latent: the latent ``[..., Z]``.
            action: the action ``[..., A]``.
            task: a multi-task model's task indices ``[..., 1]``.

        Returns:
            The reward ``[..., 1]``.

        Raises:
            ValueError: if the model has no reward head or no two-hot support.
        """
        return self._two_hot().decode(self.reward_logits(latent, action, task))

    def q_logits(
        self, latent: torch.Tensor, action: torch.Tensor, task: torch.Tensor | None = None
    ) -> torch.Tensor:
        return self._require("value")(self.with_task(latent, task), action)

    def predict_q(
        self,
        latent: torch.Tensor,
        action: torch.Tensor,
        reduction: str = "avg",
        task: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Q ``[..., 1]`` from two randomly drawn ensemble members.

        A ``QEnsemble`` runs only the two drawn members.

        Args:
            latent: the latent ``[..., Z]``.
            action: the action ``[..., A]``.
            reduction: ``"min"`` or ``"avg"`` of the two members.
            task: a multi-task model's task indices ``[..., 1]``.

        Returns:
            Q ``[..., 1]``.

        Raises:
            ValueError: if the model has no value head or no two-hot support, or
                ``reduction`` is neither ``"min"`` nor ``"avg"``.
        """
        logits = pair_logits(self._require("value"), self.with_task(latent, task), action)
        return reduce_q(self._two_hot().decode(logits), reduction)

    def termination_logit(
        self, latent: torch.Tensor, task: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Logit ``[..., 1]`` that the episode has ended on reaching ``latent``.

        Args:
            latent: the latent ``[..., Z]``.
            task: a multi-task model's task indices ``[..., 1]``.

        Returns:
            The termination logit ``[..., 1]``.

        Raises:
            ValueError: if the model has no termination head.
        """
        return self._require("termination")(self.with_task(latent, task))

    def policy_outputs(
        self,
        latent: torch.Tensor,
        deterministic: bool = False,
        task: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, ...]:
        """The policy module's outputs (``TanhGaussianPolicy``: action, mean, log_std,
        log_prob, gaussian_log_prob); a multi-task model's with the task's action mask.

        Args:
            latent: the latent ``[..., Z]``.
            deterministic: the squashed mean as the action.
            task: a multi-task model's task indices ``[..., 1]``; its policy must take
                ``action_mask`` (``TanhGaussianPolicy`` does).

        Returns:
            The policy's outputs.
        """
        policy = self._require("policy")
        if task is None and self.task_embedding is None:
            return policy(latent, deterministic)
        latent = self.with_task(latent, task)  # raises for a missing or an unexpected task
        return policy(latent, deterministic, action_mask=self.action_mask(task))

    def policy_action(
        self, latent: torch.Tensor, deterministic: bool = False, task: torch.Tensor | None = None
    ) -> torch.Tensor:
        return self.policy_outputs(latent, deterministic, task)[0]

    def _two_hot(self) -> TwoHot | ScalarValue:
        if self.two_hot is None:
            raise ValueError("LatentWorldModel has no 'two_hot' support; build it with one.")
        return self.two_hot


def _check_tasks(
    task_embedding: TaskEmbedding | None, action_masks: torch.Tensor | None, history: int
) -> None:
    """The multi-task arguments of ``LatentWorldModel`` fit each other."""
    if task_embedding is None:
        if action_masks is not None:
            raise ValueError("LatentWorldModel: action_masks need a task_embedding (multi-task).")
        return
    if history > 1:
        raise ValueError(
            f"LatentWorldModel: a task embedding needs a Markov model (history 1), got {history}."
        )
    if action_masks is None or (
        action_masks.dim() != 2 or action_masks.shape[0] != task_embedding.num_tasks
    ):
        raise ValueError(
            f"LatentWorldModel: action_masks must be [num_tasks={task_embedding.num_tasks}, "
            f"action_dim], got {None if action_masks is None else tuple(action_masks.shape)}."
        )


def reduce_q(q_values: torch.Tensor, reduction: str) -> torch.Tensor:
    """``min`` or ``avg`` of two ensemble members drawn at random, as TD-MPC2 does.

    Args:
        q_values: ``[..., E, 1]``; all members are used when ``E == 2``.
        reduction: ``"min"`` or ``"avg"``.

    Returns:
        ``[..., 1]``.

    Raises:
        ValueError: if ``reduction`` is neither ``"min"`` nor ``"avg"``.
    """
    num_q = q_values.shape[-2]
    if num_q > 2:
        idx = torch.randperm(num_q, device=q_values.device)[:2]
        q_values = q_values.index_select(-2, idx)
    if reduction == "min":
        return q_values.min(dim=-2).values
    if reduction == "avg":
        return q_values.mean(dim=-2)
    raise ValueError(f"reduce_q: reduction must be 'min' or 'avg', got {reduction!r}.")
