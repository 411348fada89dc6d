"""Several tasks as one env (``env=[dmc/walker-walk,dmc/cheetah-run]``, ``env=mw/mt10``): each
episode one task's, the tasks in turn, the state zero-padded to the widest task's and the task's
index written as ``"task"``: what a multi-task world model trains and plans on."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import step_mdp

# Named task sets: Meta-World's MT10 (metaworld.MT10's train classes, in their order).
MW_MT10: tuple[str, ...] = tuple(
    f"mw/{t}-v3"
    for t in (
        "reach", "push", "pick-place", "door-open", "drawer-open", "drawer-close",
        "button-press-topdown", "peg-insert-side", "window-open", "window-close",
    )
)  # fmt: skip
TASK_SETS: dict[str, tuple[str, ...]] = {"mw/mt10": MW_MT10}
TASK_KEY = "task"
# The observations a policy reads (state, frames): every task must have the same ones.
OBSERVATION_KEYS: frozenset[str] = frozenset({"observation", "pixels"})
# The observation keys a task may have that the env pads to the widest task's: state vectors.
PADDED_KEYS: tuple[str, ...] = ("observation",)


class MultiTaskError(ValueError):
    """The tasks of a multi-task env cannot share one observation (the message says why)."""


def is_multitask(env: Any) -> bool:
    """Whether ``env`` names several tasks: a list of env names or a named task set."""
    return not isinstance(env, str) or env in TASK_SETS


def env_tasks(env: str | Sequence[str]) -> list[str]:
    """The env names of ``env``: a task set's (``mw/mt10``), a list's, or ``[env]``."""
    if isinstance(env, str):
        return list(TASK_SETS.get(env, (env,)))
    return [str(name) for name in env]


class MultiTaskEnv(EnvBase):
    """Tasks' envs behind one spec: each reset starts the next task's episode, in turn.

    Writes (root after reset, under ``"next"`` after a step) every observation key the tasks
    share, with ``"observation"`` zero-padded to the widest task's ``[D]`` (the reference's
    ``MultitaskWrapper._pad_obs``), ``"task"`` int64 ``[1]`` (the task's index), ``"reward"``
    and the done keys; a key only some tasks have (Meta-World's ``"success"`` beside
    dm_control) is dropped. Reads ``"action"`` ``[A]`` (the widest task's, in [-1, 1]) and
    passes the task its first ``action_dims[task]`` dims (the reference's
    ``action[:env.action_space.shape[0]]``). The tasks taking turns episode by episode give
    each the same number of episodes; ``train.eval_episodes`` per task is the evaluation's.

    Attributes: ``task_names``, ``action_dims``, ``episode_lengths`` (agent steps, per task),
    and as a single env's: ``max_episode_steps`` (the longest), ``action_repeat``,
    ``obs_type``, ``env_name``, ``family`` (``"multi"``), ``episode_success`` (``"final"``
    when every task's is).

    Args:
        envs: the tasks' envs (``make_env``'s), one action repeat and obs type.
        names: their names.
        device: the device of the outputs.

    Raises:
        MultiTaskError: if there are fewer than two tasks, their action repeats differ, or
            their observations differ in keys, dtype or shape (other than the padded width of
            a state vector).
    """

    def __init__(
        self, envs: Sequence[EnvBase], names: Sequence[str], device: str | torch.device = "cpu"
    ) -> None:
        if len(envs) < 2 or len(envs) != len(names):
            raise MultiTaskError(
                f"a multi-task env needs two or more tasks, one name each; got {len(envs)} envs "
                f"and names {list(names)}."
            )
        repeats = {name: int(e.action_repeat) for name, e in zip(names, envs, strict=True)}
        if len(set(repeats.values())) > 1:
            raise MultiTaskError(
                f"multi-task env: the tasks' action repeats differ ({repeats}); one action "
                "repeat for all tasks, so that env steps = agent steps x action_repeat."
            )
        super().__init__(device=device, batch_size=torch.Size([]))
        self.envs, self.task_names = list(envs), tuple(names)
        self.action_dims = tuple(int(e.action_spec.shape[-1]) for e in envs)
        self.episode_lengths = tuple(int(e.max_episode_steps) for e in envs)
        self.max_episode_steps = max(self.episode_lengths)
        self.action_repeat = int(envs[0].action_repeat)
        self.obs_type, self.env_name, self.family = envs[0].obs_type, list(names), "multi"
        final = all(getattr(e, "episode_success", "any") == "final" for e in envs)
        self.episode_success = "final" if final else "any"
        self.obs_keys = self._shared_observation_keys()
        self.observation_spec = self._observation_spec()
        self.action_spec = Bounded(
            -1.0, 1.0, shape=(max(self.action_dims),), dtype=torch.float32, device=self.device
        )
        self.reward_spec = envs[0].reward_spec.clone().to(self.device)
        self.done_spec = envs[0].done_spec.clone().to(self.device)
        self.task = -1  # the task of the current episode; the first reset starts task 0
        self._current: TensorDictBase | None = None  # the task env's root TensorDict

    def _shared_observation_keys(self) -> list[str]:
        """The observation keys of every task, checked to agree in dtype and shape."""
        specs = [e.observation_spec for e in self.envs]
        primary = {
            name: sorted(OBSERVATION_KEYS & set(s.keys()))
            for name, s in zip(self.task_names, specs, strict=True)
        }
        if len({tuple(keys) for keys in primary.values()}) > 1:
            raise MultiTaskError(
                f"multi-task env: the tasks' observations differ in kind ({primary}); every task "
                "needs the same observation keys (one obs type)."
            )
        keys = [k for k in specs[0].keys() if all(k in s.keys() for s in specs)]  # noqa: SIM118 (spec views)
        for key in keys:
            described = {
                name: (str(s[key].dtype), tuple(s[key].shape))
                for name, s in zip(self.task_names, specs, strict=True)
            }
            first_dtype, first_shape = described[self.task_names[0]]
            for dtype, shape in described.values():
                same_rank = len(shape) == len(first_shape) == 1 and key in PADDED_KEYS
                if dtype != first_dtype or (shape != first_shape and not same_rank):
                    raise MultiTaskError(
                        f"multi-task env: the tasks' {key!r} observations differ ({described}); "
                        f"only {list(PADDED_KEYS)} state vectors of different widths are padded, "
                        "everything else must match (one obs type and image size for all tasks)."
                    )
        return keys

    def _observation_spec(self) -> Composite:
        spec = self.envs[0].observation_spec
        entries: dict[str, Any] = {}
        for key in self.obs_keys:
            if key in PADDED_KEYS:
                width = max(int(e.observation_spec[key].shape[-1]) for e in self.envs)
                entries[key] = Unbounded(shape=(width,), dtype=spec[key].dtype, device=self.device)
            else:
                entries[key] = spec[key].clone().to(self.device)
        entries[TASK_KEY] = Categorical(
            len(self.envs), shape=(1,), dtype=torch.int64, device=self.device
        )
        return Composite(entries, device=self.device)

    def _outputs(self, td: TensorDictBase) -> TensorDictBase:
        """The task env's ``td`` in this env's layout (padded, with ``"task"``)."""
        out = TensorDict({}, batch_size=[], device=self.device)
        for key in self.obs_keys:
            value = td.get(key)
            if key in PADDED_KEYS:
                width = self.observation_spec[key].shape[-1]
                value = torch.nn.functional.pad(value, (0, width - value.shape[-1]))
            out.set(key, value.to(self.device))
        for key in self.done_keys:
            out.set(key, td.get(key).to(self.device))
        out.set(TASK_KEY, torch.tensor([self.task], dtype=torch.int64, device=self.device))
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        self.task = (self.task + 1) % len(self.envs)
        self._current = self.envs[self.task].reset()
        return self._outputs(self._current)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        env = self.envs[self.task]
        action = tensordict.get("action")[..., : self.action_dims[self.task]]
        stepped = env.step(self._current.clone(False).set("action", action.to(env.device)))
        self._current = step_mdp(stepped, keep_other=True)
        out = self._outputs(stepped.get("next"))
        for key in self.reward_keys:
            out.set(key, stepped.get(("next", key)).to(self.device))
        return out

    def _set_seed(self, seed: int | None) -> None:
        for i, env in enumerate(self.envs):
            env.set_seed(None if seed is None else seed + i, static_seed=True)

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in self.envs:
            env.close()
        super().close(raise_if_closed=raise_if_closed)


def make_multitask_env(env: str | Sequence[str], *, seed: int = 0, **kwargs: Any) -> TransformedEnv:
    """``make_env`` of each task of ``env`` (task ``i`` seeded ``seed + i``) as one
    ``MultiTaskEnv`` (in a ``TransformedEnv``, as ``make_env``'s envs are).

    Args:
        env: a list of env names or a named task set (``TASK_SETS``: ``mw/mt10``).
        seed: the first task's seed.
        kwargs: ``make_env``'s other arguments (``obs_type``, ``action_repeat``, ...).

    Returns:
        The env.

    Raises:
        MultiTaskError: if a task is itself a task set or is named twice, or the tasks'
            observations cannot be shared (``MultiTaskEnv``).
    """
    from tcwm_rl.envs.factory import make_env

    names = env_tasks(env)
    nested = [n for n in names if n in TASK_SETS]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if nested or repeated:
        raise MultiTaskError(
            f"multi-task env {names}: list each task once, as a single env name "
            f"(task sets {nested} inside a list, tasks named twice: {repeated})."
        )
    envs = [make_env(name, seed=seed + i, **kwargs) for i, name in enumerate(names)]
    multi = MultiTaskEnv(envs, names, device=kwargs.get("device", "cpu"))
    return TransformedEnv(multi)
