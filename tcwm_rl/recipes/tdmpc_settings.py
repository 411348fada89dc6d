"""The reference values of the ``tdmpc`` recipe's methods and the counts its config leaves to
rules: TD-MPC2's (``REFERENCE``) and TD-MPC's (``TDMPC_REFERENCE``, ``TDMPC_PIXELS_REFERENCE``)
settings, the check that names a run's deviations from them, TD-MPC's per-task files
(``TDMPC_TASKS``: action repeat, ``${tdmpc_task:...}`` and ``${tdmpc_steps:...}``, resolvers
registered on import) and the step counts of ``env_steps=``, ``train.frames_per_batch=episode``
and ``train.eval_every=auto``."""

from __future__ import annotations

import logging
from collections.abc import Sequence

from omegaconf import DictConfig, OmegaConf

from tcwm_rl.envs.multitask import env_tasks, is_multitask
from tcwm_rl.recipes.validation import ConfigError

LOG = logging.getLogger("tcwm_rl.recipes.tdmpc")

# consistency_coef=auto: TD-MPC2's 20; at model=cpu with pixels TD-MPC1's 2: with 20 the
# pixel encoder learnt nothing from seed-phase cartpole frames (benchmarks/pixel_representation.py)
CPU_PIXEL_CONSISTENCY_COEF = 2.0
REFERENCE_CONSISTENCY_COEF = 20.0
# TD-MPC2's values (tdmpc2/config.yaml, tdmpc2.py) of the settings a paper-size run may change;
# any other value there makes the run "not the reference" (reference_deviations).
REFERENCE = {
    "batch_size": 256,
    "action_repeat": 2,
    "frame_stack": 3,
    "image_size": 64,
    "episodic": False,
    "extra_iterations_high_dim": 2,
    "model.q_dropout": 0.01,
    "model.simnorm_group": 8,
    "model.num_bins": 101,
    "model.shift_pad": 3,
    "model.shift_in_eval": True,
    "model.conv_init": "default",
    "loss.discount": "auto",
    "loss.rho": 0.5,
    "loss.consistency_coef": "auto",
    "loss.reward_coef": 0.1,
    "loss.value_coef": 0.1,
    "loss.termination_coef": 1.0,
    "loss.entropy_coef": 1e-4,
    "optim.lr": 3e-4,
    "optim.enc_lr_scale": 0.3,
    "optim.grad_clip": 20.0,
    "optim.tau": 0.01,
    "planner.horizon": 3,
    "planner.num_samples": 512,
    "planner.num_elites": 64,
    "planner.iterations": 6,
    "planner.num_policy_samples": 24,
    "planner.temperature": 0.5,
    "planner.min_std": 0.05,
    "planner.max_std": 2.0,
    "planner.schedule": "mppi",
    "planner.eval_action": "sample",
    "planner.nan_cost": 0.0,
    "planner.warm_start": True,
    "planner.momentum": 0.0,
    "planner_schedule.min_std": None,
    "planner_schedule.horizon": None,
    "cost.q_reduction": "avg",
    "loss.target_encoder": False,
    "loss.loss_clamp": None,
    "loss.value_member_reduction": "mean",
    "loss.q_scale": True,
    "loss.policy_q": "avg",
    "loss.policy_horizon_reduction": "mean",
    "loss.latent_objective": "consistency",
    "optim.policy_eps": 1e-5,
    "optim.target_update_every": 1,
    "replay.prioritized": False,
    "train.horizon": "auto",
    "train.seed_steps": "auto",
    "train.updates_per_step": 1.0,
}
# TD-MPC's values (nicklashansen/tdmpc f4d85ec: cfgs/default.yaml, src/algorithm/tdmpc.py and
# helper.py) as this recipe's keys: method=tdmpc (method/tdmpc.yaml, model/told.yaml) sets them,
# and tests/recipes/test_tdmpc_method.py checks each against its source line.
TDMPC_REFERENCE = {
    "action_repeat": "auto",
    "batch_size": 512,
    "model.latent_dim": 50,
    "model.enc_dim": 256,
    "model.mlp_dim": 512,
    "model.num_q": 2,
    "model.num_bins": 0,
    "model.parts.policy.noise_std": 0.05,
    "model.parts.policy.noise_clip": 0.3,
    "loss.discount": 0.99,
    "loss.rho": 0.5,
    "loss.consistency_coef": 2.0,
    "loss.reward_coef": 0.5,
    "loss.value_coef": 0.1,
    "loss.entropy_coef": 0.0,
    "loss.target_encoder": True,
    "loss.loss_clamp": 1e4,
    "loss.value_member_reduction": "sum",
    "loss.q_scale": False,
    "loss.policy_q": "min",
    "loss.policy_horizon_reduction": "sum",
    "loss.latent_objective": "consistency",
    "optim.lr": 1e-3,
    "optim.enc_lr_scale": 1.0,
    "optim.grad_clip": 10.0,
    "optim.tau": 0.01,
    "optim.policy_eps": 1e-8,
    "optim.target_update_every": 2,
    "planner.horizon": 5,
    "planner.num_samples": 537,
    "planner.num_elites": 64,
    "planner.iterations": 6,
    "planner.num_policy_samples": 25,
    "planner.temperature": 0.5,
    "planner.min_std": 0.05,
    "planner.max_std": 2.0,
    "planner.momentum": 0.1,
    "planner.schedule": "mppi",
    "planner.eval_action": "sample",
    "planner.nan_cost": 0.0,
    "planner.warm_start": True,
    "planner_schedule.min_std": {"start": 0.5, "end": 0.05, "steps": 25000},
    "planner_schedule.horizon": {"start": 1, "end": 5, "steps": 25000},
    "cost.q_reduction": "min",
    "extra_iterations_high_dim": 0,
    "replay.prioritized": True,
    "replay.alpha": 0.6,
    "replay.beta": 0.4,
    "train.horizon": 5,
    "train.seed_steps": 5000,
    "train.pretrain_updates": 5000,
    "train.updates_per_step": 1.0,
    "train.frames_per_batch": "episode",
    "train.eval_episodes": 10,
    "method.eval_every_env_steps": 20000,
}
REFERENCES = {"tdmpc2": ("TD-MPC2", REFERENCE), "tdmpc": ("TD-MPC", TDMPC_REFERENCE)}


def method_name(cfg: DictConfig) -> str:
    """``cfg``'s method: ``tdmpc2`` (also for a run's config from before ``method=``) or ``tdmpc``.

    Args:
        cfg: a ``tdmpc`` config.

    Returns:
        The method's name.
    """
    return OmegaConf.select(cfg, "method.name", default="tdmpc2")


def method_reference(cfg: DictConfig) -> dict:
    """The reference values of ``cfg``'s method: TD-MPC2's (``REFERENCE``), or TD-MPC's for
    ``cfg``'s env and obs (``tdmpc_reference``).

    Args:
        cfg: a ``tdmpc`` config.

    Returns:
        Recipe key -> the reference's value.
    """
    method = method_name(cfg)
    if method == "tdmpc":
        return tdmpc_reference(cfg.env, cfg.obs)
    return REFERENCES[method][1]


def reference_deviations(cfg: DictConfig) -> list[str]:
    """The settings of ``cfg`` that differ from its method's reference (``method_reference``).

    Args:
        cfg: a ``tdmpc`` config.

    Returns:
        ``key=value (reference R)`` for each differing setting; empty at a paper size run as
        published.
    """
    out = []
    for key, reference in method_reference(cfg).items():
        value = OmegaConf.select(cfg, key, default=reference)
        if isinstance(value, DictConfig):
            value = OmegaConf.to_container(value)
        if value != reference:
            out.append(f"{key}={value} (reference {reference})")
    return out


def warn_if_not_reference(cfg: DictConfig) -> None:
    """One log line naming the deviations when a reference setting runs with any.

    The reference settings are TD-MPC2's paper sizes (``model=1M``, ...) and ``method=tdmpc``
    with its ``model=told``; ``model=cpu`` is not checked.

    Args:
        cfg: a ``tdmpc`` config.
    """
    method = method_name(cfg)
    paper = cfg.model.name == "told" if method == "tdmpc" else cfg.model.name != "cpu"
    deviations = reference_deviations(cfg) if paper else []
    if deviations:
        LOG.warning(
            "method=%s model=%s differs from the %s reference in %s: this run is not the "
            "reference.",
            method,
            cfg.model.name,
            REFERENCES[method][0],
            ", ".join(deviations),
        )


# TD-MPC's per-task files (nicklashansen/tdmpc f4d85ec cfgs/tasks/<domain>.yaml) in the
# reference's keys. Its parse_cfg merges the domain's file (a domain without one: default.yaml)
# over cfgs/default.yaml and, for pixels, pixels.yaml; command-line values over all. Here the
# configs read them through ``${tdmpc_task:<key>,<default.yaml's value>}`` (model/told.yaml,
# method/tdmpc*.yaml), ``action_repeat: auto`` and ``${tdmpc_steps:<env steps>}``. train_steps
# is the file's numerator in env steps (train_steps: 5000000/${action_repeat} agent steps).
TDMPC_TASKS: dict[str, dict[str, int | float]] = {
    "default": {"action_repeat": 4},
    "cartpole": {"action_repeat": 8},
    "finger": {"action_repeat": 2},
    "walker": {"action_repeat": 2},
    "dog": {
        "train_steps": 5_000_000,
        "action_repeat": 2,
        "iterations": 8,
        "latent_dim": 100,
        "batch_size": 2048,
        "lr": 3e-4,
    },
    "humanoid": {"train_steps": 3_000_000, "action_repeat": 2, "iterations": 12, "latent_dim": 100},
}
# The recipe's key of each task-file key that ``${tdmpc_task:...}`` sets (and so the task's
# reference of it); action_repeat is ``auto``'s, train_steps ``steps`` through ``tdmpc_steps``.
TDMPC_TASK_KEYS = {
    "iterations": "planner.iterations",
    "latent_dim": "model.latent_dim",
    "batch_size": "batch_size",
    "lr": "optim.lr",
}
# pixels.yaml's values (frame_stack, num_channels, img_size, lr, batch_size) as this recipe's
# keys, and the pixel encoder's as helper.py builds it: RandomShiftsAug's pad int(img_size / 21),
# in updates only, orthogonal convs; method=tdmpc_pixels sets them (train_steps: tdmpc_steps).
TDMPC_PIXELS_REFERENCE = {
    "obs": "pixels",
    "image_size": 84,
    "frame_stack": 3,
    "model.num_channels": 32,
    "model.shift_pad": 4,
    "model.shift_in_eval": False,
    "model.conv_init": "orthogonal",
    "optim.lr": 3e-4,
    "batch_size": 256,
}


def dmc_domain(env: str | None) -> str | None:
    """The dm_control domain of ``env`` (``dmc/<domain>-<task>``); None for another suite's."""
    env = str(env)
    return env.removeprefix("dmc/").split("-")[0] if env.startswith("dmc/") else None


def _task_file(env: str | None) -> dict[str, int | float]:
    """TD-MPC's task file of one env's dm_control domain; {} outside dm_control."""
    domain = dmc_domain(env)
    if domain is None:
        return {}
    return TDMPC_TASKS.get(domain, TDMPC_TASKS["default"])


def tdmpc_task(env: str | Sequence[str] | None) -> dict[str, int | float]:
    """TD-MPC's task file of ``env``'s dm_control domain (``TDMPC_TASKS``); {} outside dm_control.

    A multi-task ``env`` (a list, ``mw/mt10``): the keys every task's file gives one value.

    Args:
        env: the recipe's ``env`` (None: no env, {}).

    Returns:
        The file's keys and values.
    """
    if env is None or not is_multitask(env):
        return _task_file(env)
    files = [_task_file(name) for name in env_tasks(env)]
    return {k: v for k, v in files[0].items() if all(f.get(k, None) == v for f in files)}


def _task_value(env: str | Sequence[str] | None, key: str, default: int | float) -> int | float:
    """The task file's ``key`` of ``env`` (else ``default``): of every task of a multi-task one.

    Raises:
        ConfigError: if the tasks give ``key`` different values.
    """
    names = [None] if env is None else env_tasks(env)
    values = [_task_file(name).get(key, default) for name in names]
    if len(set(values)) > 1:
        named = dict(zip(env_tasks(env), values, strict=True))
        raise ConfigError(
            f"env={list(env_tasks(env))}: TD-MPC's task files give {key} per task {named}; a "
            "multi-task run takes one value: set it on the command line (action_repeat=N, "
            "model.latent_dim=N, ...) or pick tasks that share it."
        )
    return values[0]


def tdmpc_task_value(env: str, key: str, default: int | float) -> int | float:
    """``${tdmpc_task:key,default}``: the task file's ``key`` for ``env``, else ``default``.

    Args:
        env: the recipe's ``env`` (a multi-task one: the value its tasks agree on).
        key: a task-file key (``iterations``, ``latent_dim``, ``batch_size``, ``lr``).
        default: the value without a task file's (cfgs/default.yaml's or pixels.yaml's).

    Returns:
        The value.

    Raises:
        ConfigError: if ``key`` is no task-file key, or a multi-task env's tasks disagree.
    """
    if key not in TDMPC_TASK_KEYS:
        raise ConfigError(
            f"tdmpc_task: {key!r} is not a TD-MPC task-file key; use one of "
            f"{list(TDMPC_TASK_KEYS)}."
        )
    return _task_value(env, key, default)


def tdmpc_reference(env: str, obs: str) -> dict:
    """TD-MPC's reference values for ``env`` and ``obs`` as its parse_cfg merges them.

    cfgs/default.yaml's (``TDMPC_REFERENCE``), pixels.yaml's for ``obs=pixels``
    (``TDMPC_PIXELS_REFERENCE``), then the domain's task file (``TDMPC_TASK_KEYS``).

    Args:
        env: the recipe's ``env``.
        obs: ``state`` or ``pixels``.

    Returns:
        Recipe key -> the reference's value.
    """
    reference = {**TDMPC_REFERENCE, **(TDMPC_PIXELS_REFERENCE if obs == "pixels" else {})}
    task = tdmpc_task(env)
    reference.update({TDMPC_TASK_KEYS[k]: v for k, v in task.items() if k in TDMPC_TASK_KEYS})
    return reference


def _action_repeat(env: str | Sequence[str], value: int | str) -> int:
    if value != "auto":
        return int(value)
    outside = [
        name for name in ([env] if env is None else env_tasks(env)) if dmc_domain(name) is None
    ]
    if outside:
        raise ConfigError(
            f"action_repeat=auto is TD-MPC's per-task table of dm_control domains; env "
            f"{', '.join(outside)} is not one: set action_repeat=N (TD-MPC2 uses 2)."
        )
    return int(_task_value(env, "action_repeat", 0))


def tdmpc_steps(env: str | Sequence[str], action_repeat: int | str, default_env_steps: int) -> int:
    """``${tdmpc_steps:default}``: TD-MPC's ``train_steps`` in agent steps.

    The task file's ``train_steps`` numerator (else ``default_env_steps``, cfgs/default.yaml's
    500000 or pixels.yaml's 3000000) over the action repeat, as the reference divides it.

    Args:
        env: the recipe's ``env``.
        action_repeat: the recipe's ``action_repeat`` (``auto``: the task file's).
        default_env_steps: the env steps without a task file's.

    Returns:
        The agent steps.

    Raises:
        ConfigError: if ``action_repeat`` is ``auto`` outside dm_control.
    """
    env_steps = _task_value(env, "train_steps", default_env_steps)
    return int(env_steps) // _action_repeat(env, action_repeat)


# The configs' ${tdmpc_task:KEY,DEFAULT} and ${tdmpc_steps:DEFAULT}: of the config's env (and
# action_repeat); a file read alone, without an env, gives the defaults (cfgs/default.yaml's).
OmegaConf.register_new_resolver(
    "tdmpc_task",
    lambda key, default, _root_: tdmpc_task_value(_root_.get("env"), key, default),
    replace=True,
)
OmegaConf.register_new_resolver(
    "tdmpc_steps",
    lambda default, _root_: tdmpc_steps(
        _root_.get("env"), _root_.get("action_repeat", "auto"), default
    ),
    replace=True,
)


def resolve_action_repeat(cfg: DictConfig) -> int:
    """``cfg.action_repeat``, or with ``auto`` TD-MPC's value for the dm_control domain.

    Args:
        cfg: a ``tdmpc`` config.

    Returns:
        The physics steps per agent step.

    Raises:
        ConfigError: if ``auto`` is asked for an env that is not dm_control's.
    """
    return _action_repeat(cfg.env, cfg.action_repeat)


def agent_steps(cfg: DictConfig, action_repeat: int) -> int:
    """The run's agent steps: ``steps``, or ``env_steps / action_repeat`` when that is set.

    Args:
        cfg: a ``tdmpc`` config.
        action_repeat: the resolved action repeat.

    Returns:
        The agent steps.

    Raises:
        ConfigError: if ``env_steps`` is not a multiple of ``action_repeat``.
    """
    env_steps = cfg.get("env_steps")
    if env_steps is None:
        return int(cfg.steps)
    if env_steps % action_repeat:
        raise ConfigError(
            f"env_steps={env_steps} is not a multiple of action_repeat={action_repeat}; give a "
            f"multiple (e.g. {env_steps // action_repeat * action_repeat}) or steps= in agent steps."
        )
    return env_steps // action_repeat


def eval_every(cfg: DictConfig, steps: int, action_repeat: int) -> int:
    """``train.eval_every`` in agent steps; ``auto``: the method's ``eval_every_env_steps`` /
    action repeat (TD-MPC's ``eval_freq``), else ``min(5000, steps // 4)``."""
    if cfg.train.eval_every != "auto":
        return int(cfg.train.eval_every)
    env_steps = OmegaConf.select(cfg, "method.eval_every_env_steps", default=None)
    if env_steps is not None:
        return max(1, env_steps // action_repeat)
    return min(5_000, max(1, steps // 4))


def frames_per_batch(cfg: DictConfig, episode_length: int) -> int:
    """``train.frames_per_batch`` (of each env worker); ``episode``: one episode, so its
    updates follow it (TD-MPC)."""
    value = cfg.train.frames_per_batch
    return episode_length if value == "episode" else int(value)
