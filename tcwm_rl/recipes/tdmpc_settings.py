"""The reference values of the ``tdmpc`` recipe's methods and the counts its config leaves to
rules: TD-MPC2's (``REFERENCE``) and TD-MPC's (``TDMPC_REFERENCE``) settings, the check that
names a run's deviations from them, TD-MPC's per-task action repeat and the step counts of
``env_steps=``, ``train.frames_per_batch=episode`` and ``train.eval_every=auto``."""

from __future__ import annotations

import logging

from omegaconf import DictConfig, OmegaConf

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


def reference_deviations(cfg: DictConfig) -> list[str]:
    """The settings of ``cfg`` that differ from its method's reference (``REFERENCES``).

    Args:
        cfg: a ``tdmpc`` config.

    Returns:
        ``key=value (reference R)`` for each differing setting; empty at a paper size run as
        published.
    """
    out = []
    for key, reference in REFERENCES[method_name(cfg)][1].items():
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


# TD-MPC's action repeat per dm_control domain (cfgs/tasks/<domain>.yaml; default.yaml: 4)
TDMPC_ACTION_REPEAT = {"cartpole": 8, "finger": 2, "walker": 2, "dog": 2, "humanoid": 2}
TDMPC_DEFAULT_ACTION_REPEAT = 4


def resolve_action_repeat(cfg: DictConfig) -> int:
    """``cfg.action_repeat``, or with ``auto`` TD-MPC's value for the dm_control domain.

    Args:
        cfg: a ``tdmpc`` config.

    Returns:
        The physics steps per agent step.

    Raises:
        ConfigError: if ``auto`` is asked for an env that is not dm_control's.
    """
    if cfg.action_repeat != "auto":
        return int(cfg.action_repeat)
    if not str(cfg.env).startswith("dmc/"):
        raise ConfigError(
            f"action_repeat=auto is TD-MPC's per-task table of dm_control domains; env={cfg.env} "
            "is not one: set action_repeat=N (TD-MPC2 uses 2)."
        )
    domain = str(cfg.env).removeprefix("dmc/").split("-")[0]
    return TDMPC_ACTION_REPEAT.get(domain, TDMPC_DEFAULT_ACTION_REPEAT)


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
    """``train.frames_per_batch``; ``episode``: one episode, so its updates follow it (TD-MPC)."""
    value = cfg.train.frames_per_batch
    return episode_length if value == "episode" else int(value)
