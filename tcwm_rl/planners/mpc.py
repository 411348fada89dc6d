"""LatentMPC: one sampling-based planner in latent space (MPPI or CEM refits)."""

from __future__ import annotations

import functools
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type

from tcwm_rl.models.world_model import TASK_KEY, LatentWorldModel
from tcwm_rl.planners.proposals import GaussianProposal

SCHEDULES = ("mppi", "cem")
EVAL_ACTIONS = ("best", "sample", "mean")
AUTOCAST_DTYPES = {None: None, "bfloat16": torch.bfloat16, "float16": torch.float16}


@dataclass(frozen=True)
class MPCConfig:
    """The search settings of :class:`LatentMPC`.

    What each setting does: ``docs/planner.md``.

    Raises:
        ValueError: if a setting is out of range or settings conflict (checked on creation).

    Example:
        >>> MPCConfig(schedule="cem", num_samples=300, num_elites=30, iterations=30).horizon
        3
    """

    horizon: int = 3
    num_samples: int = 512
    num_elites: int = 64
    iterations: int = 6
    temperature: float = 0.5
    min_std: float = 0.05
    max_std: float = 2.0
    num_policy_samples: int = 24
    warm_start: bool = True
    schedule: str = "mppi"
    action_low: float | tuple[float, ...] = -1.0  # one bound, or one per action dimension
    action_high: float | tuple[float, ...] = 1.0
    autocast_dtype: str | None = None
    eval_action: str = "best"
    rollout_threads: int = 1
    nan_cost: float = float("inf")
    # stable-worldmodel's CEMSolver (LeWM's planner) where these are flipped: candidate 0 is
    # the mean itself, the elite std is the unbiased one and unclamped, actions unclamped
    mean_candidate: bool = False
    unbiased_std: bool = False
    clamp_std: bool = True
    clamp_actions: bool = True
    # stable-worldmodel's PlanConfig (LeWM's policy): the blocks of each plan executed before
    # the next solve (CEM's mean, in order) and the observed frames a plan conditions on
    # (None: the world model's history)
    receding_horizon: int = 1
    history: int | None = None
    # TD-MPC's MPPI: each iteration's mean is momentum x the last one + (1 - momentum) x the
    # elites' (0: the elites' alone, TD-MPC2)
    momentum: float = 0.0

    def __post_init__(self) -> None:
        if not 1 <= self.receding_horizon <= self.horizon:
            raise ValueError(
                f"LatentMPC: receding_horizon must be in [1, horizon={self.horizon}], "
                f"got {self.receding_horizon}."
            )
        if self.receding_horizon > 1 and self.schedule != "cem":
            raise ValueError(
                "LatentMPC: receding_horizon > 1 executes the next blocks of CEM's mean; "
                "use schedule='cem'."
            )
        if not 0.0 <= self.momentum < 1.0:
            raise ValueError(f"LatentMPC: momentum must be in [0, 1), got {self.momentum}.")
        if self.history is not None and self.history < 1:
            raise ValueError(f"LatentMPC: history must be >= 1 or None, got {self.history}.")
        if self.rollout_threads < 1:
            raise ValueError(
                f"LatentMPC: rollout_threads must be >= 1 (1: one batched rollout), "
                f"got {self.rollout_threads}."
            )
        if self.eval_action not in EVAL_ACTIONS:
            raise ValueError(
                f"LatentMPC: eval_action must be one of {EVAL_ACTIONS}, got {self.eval_action!r}."
            )
        if self.schedule not in SCHEDULES:
            raise ValueError(
                f"LatentMPC: schedule must be one of {SCHEDULES}, got {self.schedule!r}."
            )
        if self.num_policy_samples >= self.num_samples:
            raise ValueError(
                f"LatentMPC: num_policy_samples ({self.num_policy_samples}) must be below "
                f"num_samples ({self.num_samples}), which counts every candidate."
            )
        if self.num_elites > self.num_samples:
            raise ValueError(
                f"LatentMPC: num_elites ({self.num_elites}) exceeds num_samples "
                f"({self.num_samples})."
            )
        if not 0 < self.min_std <= self.max_std:
            raise ValueError(
                f"LatentMPC: need 0 < min_std <= max_std, got {self.min_std}, {self.max_std}."
            )
        if self.horizon < 1 or self.iterations < 1 or self.num_samples < 1:
            raise ValueError("LatentMPC: horizon, iterations and num_samples must be >= 1.")
        if self.unbiased_std and self.schedule != "cem":
            raise ValueError(
                "LatentMPC: unbiased_std applies to equal elite weights (schedule='cem')."
            )
        if self.mean_candidate and self.num_policy_samples:
            raise ValueError(
                "LatentMPC: mean_candidate replaces a Gaussian candidate; use it without "
                "policy samples."
            )
        if self.autocast_dtype not in AUTOCAST_DTYPES:
            raise ValueError(
                f"LatentMPC: autocast_dtype must be one of {list(AUTOCAST_DTYPES)}, "
                f"got {self.autocast_dtype!r}."
            )


class LatentMPC(TensorDictModuleBase):
    """Sampling-based model-predictive control over a ``LatentWorldModel``.

    Scored by a pluggable ``cost`` module (lower is better): MPPI (TD-MPC / TD-MPC2) or CEM
    (LeWM, TC-WM). Reads the encoder's observation key(s), ``context_keys``, the goal observation
    keys of ``goal_keys`` and, if present, ``is_init``; writes ``action``. Plans for a batch of
    envs in one call, each time step one batched dynamics call over envs x candidates. Written
    instead of torchrl's ``MPPIPlanner``/``CEMPlanner``: those copy the whole input TensorDict
    per candidate, skip the max-subtraction (NaN with large rewards) and never warm-start.
    ``docs/planner.md`` describes each step and setting.

    The ``cost`` module reads ``latent [B, S, T+1, Z]``, ``action [B, S, T, A]`` (+ context)
    and writes ``cost [B, S]``. With ``goal_keys`` the goal is encoded once per episode and
    given to the cost as ``goal_latent``. The ``proposal`` draws each iteration's candidates
    around the mean and std (``tcwm_rl.planners.proposals``).

    A multi-task world model (``task_conditioned``) also reads ``"task"`` ``[B, 1]`` (int64),
    a context key the cost gets too: the encoder, rollouts and policy samples see the task,
    and every candidate and refitted mean and std are zeroed on the task's unused action dims
    (the reference's ``_plan`` with ``_action_masks``).

    Args:
        world_model: encodes observations and rolls candidates out.
        cost: scores the candidates (keys and shapes above; lower is better).
        action_dim: size of one action.
        config: the search settings (None: the defaults, which ``settings`` then replace).
        context_keys: input keys broadcast over candidates to the cost.
        goal_keys: encoder in key -> goal observation key (``{"pixels": "goal_pixels"}``).
        proposal: draws each iteration's candidates; None: ``GaussianProposal``.
        **settings: keyword arguments (``num_samples=256``, ...) replacing fields of ``config``.

    Raises:
        ValueError: if the settings do not fit the world model, ``action_dim`` or ``goal_keys``.

    Example:
        >>> planner = LatentMPC(world_model, cost, action_dim=2, num_samples=64, num_elites=8)
        >>> planner(td)["action"]  # doctest: +SKIP
    """

    def __init__(
        self,
        world_model: LatentWorldModel,
        cost: TensorDictModuleBase,
        action_dim: int,
        config: MPCConfig | None = None,
        *,
        context_keys: tuple[str, ...] = (),
        goal_keys: dict[str, str] | None = None,
        proposal: nn.Module | None = None,
        **settings: Any,
    ) -> None:
        super().__init__()
        self.proposal = proposal if proposal is not None else GaussianProposal()
        config = replace(config or MPCConfig(), **settings)
        if config.num_policy_samples and world_model.policy is None:
            raise ValueError("LatentMPC: num_policy_samples > 0 needs a world model with a policy.")
        if config.num_policy_samples and world_model.history > 1:
            raise ValueError("LatentMPC: policy samples need a history-1 (Markov) world model.")
        if config.history is not None and config.history > world_model.history:
            raise ValueError(
                f"LatentMPC: history {config.history} exceeds the world model's window "
                f"({world_model.history} frames)."
            )
        for name in ("action_low", "action_high"):
            bound = getattr(config, name)
            if not isinstance(bound, float | int) and len(bound) != action_dim:
                raise ValueError(
                    f"LatentMPC: {name} has {len(bound)} bounds for actions of {action_dim}."
                )
        goal_keys = dict(goal_keys or {})
        missing = [k for k in world_model.encoder.in_keys if k not in goal_keys]
        if goal_keys and missing:
            raise ValueError(
                f"LatentMPC: goal_keys must map every encoder in key {world_model.encoder.in_keys}"
                f" to a goal observation key; missing {missing}."
            )
        self.world_model, self.cost, self.action_dim, self.config = (
            world_model,
            cost,
            action_dim,
            config,
        )
        self.context_keys = tuple(context_keys)
        if world_model.task_conditioned and TASK_KEY not in self.context_keys:
            self.context_keys += (TASK_KEY,)
        self.goal_keys = goal_keys
        self.in_keys = [*world_model.encoder.in_keys, *self.context_keys, *goal_keys.values()]
        self.out_keys = ["action"]
        self.register_buffer(
            "_prev_mean", torch.zeros(0, config.horizon, action_dim), persistent=False
        )
        self._goal_latent: torch.Tensor | None = None
        self._past_latents: list[torch.Tensor] = []
        self._past_actions: list[torch.Tensor] = []
        self._window = config.history or world_model.history  # observed frames per plan
        self._pending: torch.Tensor | None = None  # [B, k, A]: the last plan's blocks to execute
        self.num_solves = 0  # solves since the last reset()

    @property
    def warm_start_mean(self) -> torch.Tensor:
        """The last plan's mean action sequence ``[B, T, A]``.

        The next plan starts from it shifted by ``receding_horizon`` steps.

        Returns:
            The mean ``[B, T, A]``; empty before the first plan.
        """
        return self._prev_mean

    def set_search(self, **settings: Any) -> None:
        """Replace search settings between plans (``horizon=4``, ``min_std=0.3``).

        A schedule's hook (``tcwm_rl.planners.PlannerSchedule``). A new horizon drops the warm
        start (its length changed), as TD-MPC's plan at an episode's first step does.

        Args:
            **settings: fields of ``MPCConfig``.

        Raises:
            ValueError: if the new settings are invalid (``MPCConfig``'s checks).
        """
        config = replace(self.config, **settings)
        if config.horizon != self.config.horizon:
            self._prev_mean = self._prev_mean.new_zeros(0, config.horizon, self.action_dim)
            self._pending = None
        self.config = config

    def reset(self) -> None:
        """Forget the warm start, goal, history and pending blocks of every env.

        Also zeroes ``num_solves``; call at the start of an evaluation.
        """
        self._prev_mean = self._prev_mean.new_zeros(0, self.config.horizon, self.action_dim)
        self._goal_latent = None
        self._past_latents, self._past_actions = [], []
        self._pending, self.num_solves = None, 0

    def _episode_context(
        self, td: TensorDictBase, batch: int, is_init: torch.Tensor | None
    ) -> TensorDict:
        """Goal latent (encoded once per episode) and the past window, as cost/rollout
        context; restarts them (and drops pending blocks) when the envs reset or the batch
        changes."""
        restart = self._prev_mean.shape[0] != batch
        if is_init is not None and (self._window > 1 or self.config.receding_horizon > 1):
            flags = is_init.reshape(batch)
            if flags.any() and not flags.all():
                raise ValueError(
                    "LatentMPC: with a window of past frames (history > 1) or a receding "
                    "horizon > 1 the envs of a batch must reset together (is_init all True or "
                    "all False)."
                )
            restart = restart or bool(flags.all())
        if restart:
            self._past_latents, self._past_actions = [], []
            self._pending = None
        context = td.select(*self.context_keys)
        if self.goal_keys:
            if restart or self._goal_latent is None or is_init is not None and is_init.any():
                goal = self.world_model.encode_obs(
                    *[td.get(self.goal_keys[k]) for k in self.world_model.encoder.in_keys]
                )
                if self._goal_latent is not None and self._goal_latent.shape == goal.shape:
                    mask = is_init.reshape(batch, 1) if is_init is not None else True
                    goal = torch.where(mask, goal, self._goal_latent)
                self._goal_latent = goal
            context.set("goal_latent", self._goal_latent)
        return context

    def _remember(self, latent: torch.Tensor, action: torch.Tensor) -> None:
        """Append this step to the window context (windows of more than one frame only)."""
        if self._window == 1:
            return
        keep = self._window - 1
        self._past_latents = [*self._past_latents, latent][-keep:]
        self._past_actions = [*self._past_actions, action][-keep:]

    def _past(self) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        if not self._past_latents:
            return None, None
        return torch.stack(self._past_latents, 1), torch.stack(self._past_actions, 1)

    def _initial_mean(self, batch: int, is_init: torch.Tensor | None, device) -> torch.Tensor:
        if not self.config.warm_start or self._prev_mean.shape[0] != batch:
            return torch.zeros(batch, self.config.horizon, self.action_dim, device=device)
        shift = self.config.receding_horizon  # the blocks executed since that plan
        prev = self._prev_mean
        mean = torch.cat([prev[:, shift:], torch.zeros_like(prev[:, :shift])], 1)
        if is_init is not None:
            mean = mean.masked_fill(is_init.reshape(batch, 1, 1), 0.0)
        return mean

    def _policy_rollouts(
        self, latent: torch.Tensor, task: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``latent [B, Z]`` (a multi-task model's ``task [B, 1]``) -> policy-prior action
        sequences ``[B, P, T, A]``."""
        z = latent.unsqueeze(1).expand(-1, self.config.num_policy_samples, -1)
        task = None if task is None else task.unsqueeze(1)  # [B, 1, 1]: over the P samples
        actions = []
        for t in range(self.config.horizon):
            actions.append(self.world_model.policy_action(z, task=task))
            if t + 1 < self.config.horizon:
                z = self.world_model.next_latent(z, actions[-1], task)
        return torch.stack(actions, dim=-2)

    def _score(
        self, latent: torch.Tensor, actions: torch.Tensor, context: TensorDict
    ) -> torch.Tensor:
        """Costs ``[B, S]`` of candidates ``actions [B, S, T, A]``, over ``rollout_threads``
        chunks of the candidates in parallel when that is > 1."""
        chunks = actions.tensor_split(min(self.config.rollout_threads, actions.shape[1]), dim=1)
        if len(chunks) == 1:
            return self._score_chunk(latent, actions, context)

        def score(chunk: torch.Tensor) -> torch.Tensor:
            with torch.no_grad(), self._autocast(latent.device.type):  # both are per thread
                return self._score_chunk(latent, chunk, context)

        return torch.cat(list(_thread_pool(len(chunks)).map(score, chunks)), dim=1)

    def _score_chunk(
        self, latent: torch.Tensor, actions: torch.Tensor, context: TensorDict
    ) -> torch.Tensor:
        num = actions.shape[1]
        past_z, past_a = (None if p is None else p.unsqueeze(1) for p in self._past())
        # a task only for a task-conditioned model: a single-task rollout keeps its signature
        task = (
            {"task": context.get(TASK_KEY).unsqueeze(1)}
            if self.world_model.task_conditioned
            else {}
        )
        latents = self.world_model.rollout(
            latent.unsqueeze(1).expand(-1, num, -1), actions, past_z, past_a, **task
        )
        td = TensorDict({"latent": latents, "action": actions}, batch_size=actions.shape[:2])
        for key, value in context.items():
            td.set(key, value.unsqueeze(1).expand(-1, actions.shape[1], *value.shape[1:]))
        cost = self.cost(td).get("cost").float()
        nan = self.config.nan_cost
        return torch.nan_to_num(cost, nan=nan, posinf=float("inf") if nan == float("inf") else None)

    @torch.no_grad()
    def plan(self, td: TensorDictBase) -> torch.Tensor:
        """Plan a batch of envs and return their first actions.

        Updates the warm start.

        Args:
            td: the input, with batch ``[B]``.

        Returns:
            The first actions ``[B, A]``.
        """
        mode, threads = self.world_model.training, torch.get_num_threads()
        self.world_model.eval()
        device_type = next(self.world_model.parameters(), torch.empty(0)).device.type
        if self.config.rollout_threads > 1:
            torch.set_num_threads(1)
        try:
            with self._autocast(device_type):
                return self._plan(td)
        finally:
            self.world_model.train(mode)
            if self.config.rollout_threads > 1:
                torch.set_num_threads(threads)

    def _autocast(self, device_type: str) -> torch.autocast:
        dtype = AUTOCAST_DTYPES[self.config.autocast_dtype]
        return torch.autocast(device_type, dtype=dtype, enabled=dtype is not None)

    def _clamp(self, actions: torch.Tensor) -> torch.Tensor:
        """``actions`` within ``[action_low, action_high]`` (per dimension where given so)."""
        low, high = (
            torch.as_tensor(b, dtype=actions.dtype, device=actions.device)
            for b in (self.config.action_low, self.config.action_high)
        )
        return torch.clamp(actions, low, high)

    def _encode(self, td: TensorDictBase) -> torch.Tensor:
        keys = [*self.world_model.encoder.in_keys]
        if self.world_model.task_conditioned:
            keys.append(TASK_KEY)
        return self.world_model.encode(td.select(*keys)).get("latent")

    def _next_pending(self, td: TensorDictBase) -> torch.Tensor:
        """The last plan's next block, executed without a solve (``receding_horizon`` > 1);
        the frame is encoded only when the window keeps it."""
        action, self._pending = self._pending[:, 0], self._pending[:, 1:]
        if self._window > 1:
            self._remember(self._encode(td), action)
        return action

    def _plan(self, td: TensorDictBase) -> torch.Tensor:
        c = self.config
        is_init = td.get("is_init", None)
        context = self._episode_context(td, td.batch_size[0], is_init)
        if self._pending is not None and self._pending.shape[1]:
            return self._next_pending(td)
        latent = self._encode(td)
        batch, device = latent.shape[0], latent.device
        task = td.get(TASK_KEY) if self.world_model.task_conditioned else None
        # [B, 1, A]: 1 on the task's action dims (multi-task), zeroing the others
        mask = None if task is None else self.world_model.action_mask(task).unsqueeze(1)
        mean = self._initial_mean(batch, is_init, device)
        std = torch.full_like(mean, c.max_std)
        policy_actions = self._policy_rollouts(latent, task) if c.num_policy_samples else None
        for _ in range(c.iterations):
            num = c.num_samples - c.num_policy_samples
            actions = self.proposal(mean, std, num, c.schedule)
            if c.clamp_actions:
                actions = self._clamp(actions)
            if c.mean_candidate:
                actions[:, 0] = mean
            if policy_actions is not None:  # first, as TD-MPC2 orders its candidates
                actions = torch.cat([policy_actions, actions], dim=1)
            if mask is not None:
                actions = actions * mask.unsqueeze(1)
            cost = self._score(latent, actions, context)
            elite_cost, elite_idx = cost.topk(c.num_elites, dim=1, largest=False)
            elites = actions.gather(
                1, elite_idx[..., None, None].expand(-1, -1, c.horizon, self.action_dim)
            )
            if c.schedule == "mppi":
                weights = torch.softmax(-c.temperature * (elite_cost - elite_cost[:, :1]), dim=1)
            else:
                weights = torch.full_like(elite_cost, 1.0 / c.num_elites)
            w = weights[..., None, None]
            # equal weights: the plain mean, as stable-worldmodel's CEMSolver computes it
            elite_mean = (w * elites).sum(1) if c.schedule == "mppi" else elites.mean(1)
            if c.unbiased_std:  # equal weights only (checked): torch.std's n - 1
                std = elites.std(1)
            else:
                std = (w * (elites - elite_mean.unsqueeze(1)).pow(2)).sum(1).sqrt()
            mean = elite_mean if not c.momentum else torch.lerp(elite_mean, mean, c.momentum)
            if c.clamp_std:
                std = std.clamp(c.min_std, c.max_std)
            if mask is not None:
                mean, std = mean * mask, std * mask
        self._prev_mean = mean
        explore = exploration_type() in (None, ExplorationType.RANDOM)
        if c.schedule == "cem" or not explore and c.eval_action == "mean":
            action = mean[:, 0]
        elif explore or c.eval_action == "sample":
            choice = gumbel_sample(weights)
            action = elites[torch.arange(batch, device=device), choice, 0]
            if explore:
                action = action + std[:, 0] * torch.randn_like(action)
        else:
            action = elites[:, 0, 0]  # topk sorts: the lowest-cost elite
        self._pending = mean[:, 1 : c.receding_horizon]  # CEM (checked): executed in order next
        if c.clamp_actions:
            action, self._pending = self._clamp(action), self._clamp(self._pending)
        self.num_solves += 1
        self._remember(latent, action)
        return action

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        flat = td.reshape(-1) if td.batch_dims else td.unsqueeze(0)
        action = self.plan(flat)
        td.set("action", action.reshape(*td.batch_size, self.action_dim))
        return td


def gumbel_sample(weights: torch.Tensor) -> torch.Tensor:
    """Draw one index per row of ``weights``, with probability ``weights``.

    The arg-max of ``log w - log e`` with ``e ~ Exp(1)`` (the Gumbel-max trick, the reference's
    ``math.gumbel_softmax_sample``, which draws the same ``e``).

    Args:
        weights: ``[B, K]``, each row summing to 1.

    Returns:
        One drawn index per row of ``weights``.
    """
    exponential = torch.empty_like(weights).exponential_()
    return (weights.log() - exponential.log()).argmax(-1)


@functools.cache
def _thread_pool(workers: int) -> ThreadPoolExecutor:
    """One pool per size for the process (a pool cannot live on the module: it does not pickle)."""
    return ThreadPoolExecutor(workers, thread_name_prefix="tcwm-rollout")
