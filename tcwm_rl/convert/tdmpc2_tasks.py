"""TD-MPC2's multi-task checkpoints on one task: their task lists, the task index of an env,
and the policy adapter that pads the env's observation and cuts the checkpoint's action."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch.nn import functional as F

from tcwm_rl.convert.common import CheckpointMismatchError, StateDict
from tcwm_rl.convert.tdmpc2 import tdmpc2_current_layout, tdmpc2_model_size, tdmpc2_num_tasks
from tcwm_rl.models.world_model import TASK_KEY, LatentWorldModel

_DMC = (  # the 19 original dm_control tasks, then the 11 custom ones
    "walker-stand", "walker-walk", "walker-run", "cheetah-run", "reacher-easy",
    "reacher-hard", "acrobot-swingup", "pendulum-swingup", "cartpole-balance",
    "cartpole-balance-sparse", "cartpole-swingup", "cartpole-swingup-sparse", "cup-catch",
    "finger-spin", "finger-turn-easy", "finger-turn-hard", "fish-swim", "hopper-stand",
    "hopper-hop",
    "walker-walk-backwards", "walker-run-backwards", "cheetah-run-backwards",
    "cheetah-run-front", "cheetah-run-back", "cheetah-jump", "hopper-hop-backwards",
    "reacher-three-easy", "reacher-three-hard", "cup-spin", "pendulum-spin",
)  # fmt: skip
_MW50 = (  # Meta-World MT50
    "mw-assembly", "mw-basketball", "mw-button-press-topdown", "mw-button-press-topdown-wall",
    "mw-button-press", "mw-button-press-wall", "mw-coffee-button", "mw-coffee-pull",
    "mw-coffee-push", "mw-dial-turn", "mw-disassemble", "mw-door-open", "mw-door-close",
    "mw-drawer-close", "mw-drawer-open", "mw-faucet-open", "mw-faucet-close", "mw-hammer",
    "mw-handle-press-side", "mw-handle-press", "mw-handle-pull-side", "mw-handle-pull",
    "mw-lever-pull", "mw-peg-insert-side", "mw-peg-unplug-side", "mw-pick-out-of-hole",
    "mw-pick-place", "mw-pick-place-wall", "mw-plate-slide", "mw-plate-slide-side",
    "mw-plate-slide-back", "mw-plate-slide-back-side", "mw-push-back", "mw-push",
    "mw-push-wall", "mw-reach", "mw-reach-wall", "mw-shelf-place", "mw-soccer",
    "mw-stick-push", "mw-stick-pull", "mw-sweep-into", "mw-sweep", "mw-window-open",
    "mw-window-close", "mw-bin-picking", "mw-box-close", "mw-door-lock", "mw-door-unlock",
    "mw-hand-insert",
)  # fmt: skip
# nicklashansen/tdmpc2 (commit e9f5932) tdmpc2/common/__init__.py: TASK_SET; the order is the
# checkpoints' task index
TASK_SETS: dict[str, tuple[str, ...]] = {"mt30": _DMC, "mt80": _DMC + _MW50}


class UnknownTaskError(ValueError):
    """The env is not a task of the multi-task checkpoint's task list (the message lists them)."""


def reference_task_name(env: str) -> str:
    """The reference's name of one of our env ids.

    ``dmc/walker-walk`` -> ``walker-walk``, ``dmc/cartpole-swingup_sparse`` ->
    ``cartpole-swingup-sparse``, ``mw/assembly-v3`` -> ``mw-assembly``; any other id as it is.

    Args:
        env: our env id (the config's ``env``).

    Returns:
        The reference's task name.
    """
    if env.startswith("dmc/"):
        return env[len("dmc/") :].replace("_", "-")
    if env.startswith("mw/"):
        name = env[len("mw/") :]
        for suffix in ("-v3", "-v2"):
            name = name.removesuffix(suffix)
        return "mw-" + name
    return env


@dataclass(frozen=True)
class MultitaskCheckpoint:
    """A multi-task TD-MPC2 checkpoint's layout and one task of it.

    Attributes:
        tasks: the checkpoint's task names, in its order.
        index: the evaluated task's index (its embedding row and action mask).
        task_dim: the task embedding's width.
        obs_dim: the padded observation's width (the widest task's).
        action_dim: the widest task's action size.
    """

    tasks: tuple[str, ...]
    index: int
    task_dim: int
    obs_dim: int
    action_dim: int

    @property
    def num_tasks(self) -> int:
        return len(self.tasks)

    def action_dims(self, env_action_dim: int) -> list[int]:
        """Each task's action size as far as known: the env's for the evaluated task, the
        widest for the others (the checkpoint's ``_action_masks`` replace them)."""
        dims = [self.action_dim] * len(self.tasks)
        dims[self.index] = env_action_dim
        return dims

    def check_env(self, obs_dim: int, action_dim: int) -> None:
        """Raise ``CheckpointMismatchError`` if the env's observation or action is wider than
        the checkpoint's."""
        if obs_dim > self.obs_dim or action_dim > self.action_dim:
            raise CheckpointMismatchError(
                f"task {self.tasks[self.index]!r}: the env's observation ({obs_dim}) or action "
                f"({action_dim}) is wider than the multi-task checkpoint's ({self.obs_dim}, "
                f"{self.action_dim}); the env is not the checkpoint's task."
            )

    def check_mask(self, world_model: LatentWorldModel, env_action_dim: int) -> None:
        """Raise ``CheckpointMismatchError`` if the loaded action mask of the task is not the
        env's first ``env_action_dim`` dims (another task, or another env)."""
        row = world_model.action_masks[self.index].cpu()
        expected = (torch.arange(self.action_dim) < env_action_dim).to(row.dtype)
        if not torch.equal(row, expected):
            raise CheckpointMismatchError(
                f"_action_masks row {self.index} ({self.tasks[self.index]!r}) keeps "
                f"{int(row.sum())} action dims {row.tolist()}; the env has {env_action_dim}: "
                "the task list (task_set) or the env does not match the checkpoint."
            )


def multitask_checkpoint(
    state_dict: StateDict, env: str, task_set: str | Sequence[str] | None = None
) -> MultitaskCheckpoint | None:
    """The layout of a multi-task reference state dict and ``env``'s task in it.

    Args:
        state_dict: a reference ``WorldModel`` state dict.
        env: our env id (``dmc/walker-walk``), looked up by ``reference_task_name``.
        task_set: ``mt30`` / ``mt80`` (``TASK_SETS``), the checkpoint's own task names in its
            order, or None: by its number of tasks (30: mt30, 80: mt80).

    Returns:
        The layout, or None for a single-task state dict.

    Raises:
        UnknownTaskError: if the task list is unknown, its length is not the checkpoint's, or
            it lacks ``env`` (listing the tasks).
    """
    sd = tdmpc2_current_layout(state_dict)
    num_tasks = tdmpc2_num_tasks(sd)
    if not num_tasks:
        return None
    tasks = _task_list(task_set, num_tasks)
    name = reference_task_name(env)
    if name not in tasks:
        raise UnknownTaskError(
            f"env={env} (the reference's task {name!r}) is not a task of the multi-task "
            f"checkpoint ({task_set or f'{num_tasks} tasks'}); its tasks: {', '.join(tasks)}."
        )
    size, obs_shape, action_dim, _ = tdmpc2_model_size(sd)
    return MultitaskCheckpoint(tasks, tasks.index(name), size.task_dim, obs_shape[0], action_dim)


def _task_list(task_set: str | Sequence[str] | None, num_tasks: int) -> tuple[str, ...]:
    """The task names of ``task_set`` for a checkpoint of ``num_tasks`` tasks."""
    if task_set is None:
        by_size = {len(v): k for k, v in TASK_SETS.items()}
        if num_tasks not in by_size:
            raise UnknownTaskError(
                f"a multi-task checkpoint of {num_tasks} tasks is neither mt30 nor mt80: give "
                "its task names in its order (task_set=[name, ...])."
            )
        task_set = by_size[num_tasks]
    if isinstance(task_set, str):
        if task_set not in TASK_SETS:
            raise UnknownTaskError(
                f"task_set={task_set!r}: known task sets are {', '.join(TASK_SETS)}, or give "
                "the checkpoint's task names in its order."
            )
        tasks = TASK_SETS[task_set]
    else:
        tasks = tuple(str(t) for t in task_set)
    if len(tasks) != num_tasks:
        raise UnknownTaskError(
            f"task_set has {len(tasks)} tasks, the checkpoint's task embedding {num_tasks} rows."
        )
    return tasks


class TaskAdapter(TensorDictModuleBase):
    """An env's step as a multi-task checkpoint's task: pads, adds the task, cuts the action.

    Reads ``obs_key`` ``[B, D_env]``; calls ``policy`` on a shallow copy with ``obs_key``
    zero-padded to ``obs_dim`` and ``"task"`` ``[B, 1]`` = ``task``, and writes its ``action``
    cut to the env's ``action_dim`` (the reference's ``MultitaskWrapper``: ``_pad_obs`` and
    ``action[:env.action_space.shape[0]]``). The env's own TensorDict keeps its observation.

    Args:
        policy: the multi-task planner (reads ``obs_key`` and ``"task"``, writes ``action``).
        task: the task's index.
        obs_dim: the checkpoint's (padded) observation width.
        action_dim: the env's action size.
        obs_key: the observation key.
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        task: int,
        obs_dim: int,
        action_dim: int,
        obs_key: str = "observation",
    ) -> None:
        super().__init__()
        self.policy, self.task, self.obs_dim, self.action_dim = policy, task, obs_dim, action_dim
        self.obs_key = obs_key
        self.in_keys = [k for k in policy.in_keys if k != TASK_KEY]
        self.out_keys = ["action"]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        inner = td.copy()  # shallow: setting keys leaves td's as they are
        obs = td.get(self.obs_key)
        inner.set(self.obs_key, F.pad(obs, (0, self.obs_dim - obs.shape[-1])))
        task = torch.full((*td.batch_size, 1), self.task, dtype=torch.long, device=obs.device)
        inner.set(TASK_KEY, task)
        action = self.policy(inner).get("action")
        return td.set("action", action[..., : self.action_dim])

    def reset(self) -> None:
        if hasattr(self.policy, "reset"):
            self.policy.reset()
