"""The type and range of every config key of every recipe, checked at start.

One table per recipe maps each key (dotted, as on the command line) to a ``Rule``: what its
value must be, in words the error repeats. ``validate_config`` walks a composed config, checks
every key that has a rule and then the checks between keys (``num_elites <= num_samples``, ...),
and raises one ``ConfigError`` that names every bad key, its value and what is valid. A node
with a ``_target_`` (``model.parts.*``, ``proposal``, ``cost``) is user code, called with its
keys: it is not checked here.

A validation pass rather than hydra structured configs: OmegaConf 2.3 types no unions (``auto``
or an int, as ``train.seed_steps``), checks no ranges, and each config group option (``model=cpu``
vs ``model=paper``) would need one dataclass holding every option's keys.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any

from omegaconf import DictConfig, ListConfig
from omegaconf.errors import InterpolationResolutionError

from tcwm_rl.convert.tdmpc2_tasks import TASK_SETS
from tcwm_rl.envs import GOAL_ENVS, OBS_TYPES
from tcwm_rl.envs.multitask import is_multitask
from tcwm_rl.loops import LOGGER_BACKENDS
from tcwm_rl.loops.distributed import BACKENDS
from tcwm_rl.loops.lr_schedule import LR_SCHEDULES
from tcwm_rl.loops.offline import PRECISIONS, SCHEDULE_INTERVALS
from tcwm_rl.models import FROZEN_BACKENDS
from tcwm_rl.models.lewm import ENCODERS
from tcwm_rl.modules.encoders import CONV_INITS
from tcwm_rl.modules.frozen.base import OUTPUTS
from tcwm_rl.modules.predictor import ACTION_EMBEDDERS
from tcwm_rl.modules.projection import PROJECTION_KINDS
from tcwm_rl.modules.vision import PIXEL_NORMALIZATIONS, VIT_INITS
from tcwm_rl.objectives.tcwm import NEGATIVES
from tcwm_rl.objectives.tdmpc import LATENT_OBJECTIVES, POLICY_Q, REDUCTIONS
from tcwm_rl.planners.mpc import AUTOCAST_DTYPES, EVAL_ACTIONS, SCHEDULES

EPOCH_UNITS = ("auto", "env_steps", "model_steps")  # what train.epochs counts windows in
TASK_SOURCES = ("heldout", "dataset")  # eval.task_source: ours | LeWM's reference


class ConfigError(ValueError):
    """A config names an unknown key or option, or a key's value is of the wrong type or range."""


@dataclass(frozen=True)
class Rule:
    """What one config key's value must be.

    Args:
        valid: what is valid, in words (``an integer >= 1``).
        test: True for a valid value.
        whole_node: the rule covers the key's whole node (a free mapping such as
            ``env_options``): the keys inside it have no rules of their own.
    """

    valid: str
    test: Callable[[Any], bool]
    whole_node: bool = False


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and not math.isnan(value)


def integer(low: int | None = None) -> Rule:
    """An integer, at least ``low``.

    Args:
        low: the least valid value; None: no bound.

    Returns:
        The rule.
    """
    words = "an integer" if low is None else f"an integer >= {low}"
    return Rule(words, lambda v: _is_int(v) and (low is None or v >= low))


def number(
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    finite: bool = True,
) -> Rule:
    """A real number (an int is one too) between ``low`` and ``high``; NaN never.

    Args:
        low: the lower bound; None: none.
        high: the upper bound; None: none.
        low_open: ``low`` itself is not valid.
        high_open: ``high`` itself is not valid.
        finite: inf is not valid.

    Returns:
        The rule.
    """
    words = "a number"
    if low is not None:
        words += f" {'>' if low_open else '>='} {low}"
    if high is not None:
        words += f"{' and' if low is not None else ''} {'<' if high_open else '<='} {high}"

    def test(v: Any) -> bool:
        if not _is_number(v) or (finite and math.isinf(v)):
            return False
        above = low is None or (v > low if low_open else v >= low)
        below = high is None or (v < high if high_open else v <= high)
        return above and below

    return Rule(words, test)


def one_of(*choices: Any) -> Rule:
    """One of ``choices``.

    Args:
        choices: the valid values.

    Returns:
        The rule.
    """
    words = ", ".join("null" if c is None else repr(c) for c in choices)
    return Rule(f"one of {words}", lambda v: v in choices)


def or_null(rule: Rule) -> Rule:
    """``rule``, or null.

    Args:
        rule: what a value that is not null must be.

    Returns:
        The rule.
    """
    return Rule(f"null or {rule.valid}", lambda v: v is None or rule.test(v), rule.whole_node)


def or_auto(rule: Rule) -> Rule:
    """``rule``, or ``auto`` (the recipe's own rule picks the value).

    Args:
        rule: what a value that is not ``auto`` must be.

    Returns:
        The rule.
    """
    return Rule(f"'auto' or {rule.valid}", lambda v: v == "auto" or rule.test(v))


FLAG = Rule("true or false", lambda v: isinstance(v, bool))
TEXT = Rule("a non-empty string", lambda v: isinstance(v, str) and v != "")
MAPPING = Rule("a mapping of names to values", lambda v: isinstance(v, DictConfig), True)
TEXT_LIST = Rule(
    "a list of strings", lambda v: isinstance(v, ListConfig) and all(isinstance(x, str) for x in v)
)
ENV_OR_TASKS = Rule(  # an env, or several tasks' as one multi-task env (envs/multitask.py)
    "an env name, or a list of two or more env names (a multi-task env)",
    lambda v: TEXT.test(v) or (TEXT_LIST.test(v) and len(v) >= 2 and "" not in v),
)
COUNT = integer(1)  # steps, sizes, episodes: at least one
FRACTION = number(0, 1)  # probabilities and fractions
SEED = integer(0)
DEVICE = Rule(
    "'auto', 'cpu', 'cuda' or 'cuda:N'",
    lambda v: isinstance(v, str) and re.fullmatch(r"auto|cpu|cuda(:\d+)?", v) is not None,
)

TDMPC_METHODS = ("tdmpc2", "tdmpc")


def _linear_schedule(value: Any) -> bool:
    if not isinstance(value, DictConfig) or set(value) != {"start", "end", "steps"}:
        return False
    return _is_number(value.start) and _is_number(value.end) and COUNT.test(value.steps)


LINEAR_SCHEDULE = Rule(
    "a mapping {start: number, end: number, steps: integer >= 1}", _linear_schedule, True
)

# -- the keys every training recipe has ------------------------------------------------------
RUN = {
    "seed": SEED,
    "device": DEVICE,
    "num_threads": COUNT,
    "compile": FLAG,
    "output_dir": TEXT,
    "resume": FLAG,
    "progress": FLAG,
    "batch_size": COUNT,
    "logger.backend": one_of(*LOGGER_BACKENDS),
    "logger.wandb_mode": one_of("offline", "online"),
    "logger.project": TEXT,
}
PLANNER = {
    "planner.schedule": one_of(*SCHEDULES),
    "planner.horizon": COUNT,
    "planner.num_samples": COUNT,
    "planner.num_elites": COUNT,
    "planner.iterations": COUNT,
    "planner.num_policy_samples": integer(0),
    "planner.min_std": number(0, low_open=True),
    "planner.max_std": number(0, low_open=True),
}
GOAL_PLANNER = {  # the goal recipes' CEM
    **PLANNER,
    "planner.warm_start": FLAG,
    "planner.autocast_dtype": one_of(*AUTOCAST_DTYPES),
    "planner.rollout_threads": COUNT,
}
CHECKPOINTS = {
    "train.checkpoint_every": COUNT,
    "train.log_every": COUNT,
    "train.check_every": or_auto(COUNT),
    "train.keep_checkpoints": COUNT,
}

TDMPC = {
    **RUN,
    **PLANNER,
    **CHECKPOINTS,
    "planner.temperature": number(0, low_open=True),
    "planner.eval_action": one_of(*EVAL_ACTIONS),
    "planner.nan_cost": number(finite=False),  # inf: a NaN-valued candidate is the worst
    "env": ENV_OR_TASKS,
    "env_workers": COUNT,
    "task_dim": COUNT,
    "model.dynamics_ensemble": COUNT,
    "uncertainty_penalty": number(0),
    "obs": one_of(*OBS_TYPES),
    "action_repeat": or_auto(COUNT),
    "env_steps": or_null(COUNT),
    "method.name": one_of(*TDMPC_METHODS),
    "method.eval_every_env_steps": or_null(COUNT),
    "image_size": COUNT,
    "video_size": COUNT,
    "frame_stack": COUNT,
    "camera": or_null(  # dm_control's camera of the pixel observation: a name or an index
        Rule("a camera name or an index >= 0", lambda v: TEXT.test(v) or integer(0).test(v))
    ),
    "steps": COUNT,
    "episodic": FLAG,
    "extra_iterations_high_dim": integer(0),
    "checkpoint": or_null(TEXT),
    "task_set": or_null(  # a multi-task checkpoint's task list
        Rule(
            f"one of {', '.join(map(repr, TASK_SETS))} or a non-empty list of task names",
            lambda v: (isinstance(v, str) and v in TASK_SETS) or (TEXT_LIST.test(v) and len(v) > 0),
        )
    ),
    "eval_only": FLAG,
    "model.name": TEXT,
    "model.latent_dim": COUNT,
    "model.enc_dim": COUNT,
    "model.mlp_dim": COUNT,
    "model.num_enc_layers": COUNT,
    "model.num_q": integer(2),  # two are drawn for the TD targets
    "model.num_bins": Rule(
        "0 (scalar heads) or an integer >= 2 (two-hot bins)",
        lambda v: _is_int(v) and (v == 0 or v >= 2),
    ),
    "model.simnorm_group": COUNT,
    "model.num_channels": COUNT,
    "model.q_dropout": number(0, 1, high_open=True),
    "model.shift_pad": integer(0),
    "model.shift_in_eval": FLAG,
    "model.conv_init": one_of(*CONV_INITS),
    "loss.discount": or_auto(number(0, 1, low_open=True)),
    "loss.rho": number(0, 1, low_open=True),
    "loss.consistency_coef": or_auto(number(0)),
    "loss.termination_coef": number(0),
    "loss.reward_coef": number(0),
    "loss.value_coef": number(0),
    "loss.entropy_coef": number(0),
    "loss.target_encoder": FLAG,
    "loss.loss_clamp": or_null(number(0, low_open=True)),
    "loss.value_member_reduction": one_of(*REDUCTIONS),
    "loss.q_scale": FLAG,
    "loss.policy_q": one_of(*POLICY_Q),
    "loss.policy_horizon_reduction": one_of(*REDUCTIONS),
    "loss.latent_objective": one_of(*LATENT_OBJECTIVES),
    "loss.contrastive_temperature": number(0, low_open=True),
    "optim.lr": number(0, low_open=True),
    "optim.enc_lr_scale": number(0),
    "optim.grad_clip": number(0),
    "optim.tau": number(0, 1, low_open=True),
    "optim.policy_eps": number(0, low_open=True),
    "optim.target_update_every": COUNT,
    "planner.mode": one_of("mpc", "policy"),
    "planner.momentum": number(0, 1, high_open=True),
    "planner.warm_start": FLAG,
    "planner_schedule.min_std": or_null(LINEAR_SCHEDULE),
    "planner_schedule.horizon": or_null(LINEAR_SCHEDULE),
    "replay.prioritized": FLAG,
    "replay.alpha": number(0),
    "replay.beta": number(0, 1),
    "train.horizon": or_auto(COUNT),
    "train.seed_steps": or_auto(COUNT),
    "train.pretrain_updates": or_auto(integer(0)),
    "train.updates_per_step": number(0),
    "train.frames_per_batch": Rule(
        "an integer >= 1 or 'episode'", lambda v: v == "episode" or COUNT.test(v)
    ),
    "train.eval_every": or_auto(COUNT),
    "train.eval_episodes": COUNT,
    "train.video_episodes": integer(0),
    "train.buffer_capacity": or_auto(COUNT),
}

# -- the goal recipes (LeWM, TC-WM) ------------------------------------------------------------
GOAL = {
    "model.dynamics_ensemble": COUNT,
    "uncertainty_penalty": number(0),
    "distributed.backend": one_of(*BACKENDS),
    "distributed.timeout_s": number(0, low_open=True),
    **RUN,
    **GOAL_PLANNER,
    **CHECKPOINTS,
    "env": one_of(*GOAL_ENVS),
    "env_options": MAPPING,
    "dataset.path": or_null(TEXT),
    "dataset.episodes": COUNT,
    "dataset.episode_steps": COUNT,
    "dataset.frame_skip": COUNT,
    "dataset.policy": or_null(TEXT),
    "dataset.workers": COUNT,
    "dataset.on_device": one_of("auto", False),
    "dataset.seed": SEED,
    "dataset.holdout": number(0, 1, high_open=True),  # 1 would leave no episode to train on
    "optim.lr": number(0, low_open=True),
    "optim.weight_decay": number(0),
    "train.steps": or_null(COUNT),  # null: counted in train.epochs
    "train.epochs": or_null(COUNT),  # null: counted in train.steps
    "train.epoch_unit": one_of(*EPOCH_UNITS),
    "train.grad_clip": number(0),
    "train.lr_schedule": one_of(*LR_SCHEDULES),
    "train.warmup_steps": integer(0),
    "train.warmup_fraction": number(0, 1, high_open=True),
    "train.schedule_interval": one_of(*SCHEDULE_INTERVALS),
    "train.precision": one_of(*PRECISIONS),
    "eval.episodes": COUNT,
    "eval.goal_offset": COUNT,
    "eval.budget": COUNT,
    "eval.num_envs": COUNT,
    "eval.videos": integer(0),
    "eval.seed": SEED,
    "eval.task_source": one_of(*TASK_SOURCES),
    "eval.receding_horizon": COUNT,
    "eval.history": or_null(COUNT),  # null: the model's window
    "eval.tasks_dataset": or_null(TEXT),
}
WINDOW_PREDICTOR = {
    "model.name": TEXT,
    "model.image_size": COUNT,
    "model.latent_dim": COUNT,
    "model.history": COUNT,
    "model.predictor_depth": COUNT,
    "model.predictor_heads": COUNT,
    "model.predictor_head_dim": COUNT,
    "model.predictor_mlp_dim": COUNT,
}
LEWM = {
    **GOAL,
    **WINDOW_PREDICTOR,
    "recipe": one_of("lewm"),
    "planner.clamp_actions": FLAG,
    "planner.clamp_std": FLAG,
    "planner.mean_candidate": FLAG,
    "planner.unbiased_std": FLAG,
    "checkpoint": or_null(TEXT),
    "eval_only": FLAG,
    "dataset.normalize_actions": FLAG,
    "loss.sigreg_weight": number(0),
    "loss.num_projections": COUNT,
    "loss.num_knots": integer(2),
    "loss.rollout_weight": number(0),
    "model.encoder": one_of(*ENCODERS),
    "model.backbone_dim": COUNT,
    "model.conv_channels": COUNT,
    "model.projector_dim": COUNT,
    "model.predictor_dim": or_null(COUNT),  # null: latent_dim
    "model.predictor_projector_dim": or_null(COUNT),  # null: a Linear head
    "model.predictor_input_proj": FLAG,
    "model.predictor_pos_std": number(0),
    "model.predictor_block_norms": FLAG,
    "model.predictor_dropout": number(0, 1, high_open=True),
    "model.action_embedder": one_of(*ACTION_EMBEDDERS),
    "model.action_smoothed_dim": COUNT,
    "model.action_mlp_scale": COUNT,
    "model.vit_patch": COUNT,
    "model.vit_depth": COUNT,
    "model.vit_heads": COUNT,
    "model.vit_eps": number(0, low_open=True),
    "model.vit_init": one_of(*VIT_INITS),
    "model.pixel_normalization": one_of(*PIXEL_NORMALIZATIONS),
}
TCWM = {
    **GOAL,
    **WINDOW_PREDICTOR,
    "recipe": one_of("tcwm"),
    "optim.projection_lr": or_null(number(0, low_open=True)),  # null: optim.lr
    "loss.dyn_z_coef": number(0),
    "loss.dyn_s_coef": number(0),
    "loss.align_coef": number(0),
    "loss.rec_coef": number(0),
    "loss.temperature": number(0, low_open=True),
    "loss.stop_grad_target": FLAG,
    "loss.negatives": one_of(*NEGATIVES),
    "model.aligned_dim": COUNT,
    "model.proprio_embed_dim": COUNT,
    "model.projection": one_of(*PROJECTION_KINDS),
    "model.proprio_head_dim": COUNT,
    "frozen.backend": one_of(*FROZEN_BACKENDS),
    "frozen.output": one_of(*OUTPUTS),
    "frozen.input_size": COUNT,
    "frozen.weights_path": or_null(TEXT),
    "frozen.feature_stride": or_null(COUNT),  # null: the backend's own
}
COLLECT = {
    "env": one_of(*GOAL_ENVS),
    "env_options": MAPPING,
    "episodes": COUNT,
    "episode_steps": COUNT,
    "frame_skip": COUNT,
    "image_size": COUNT,
    "policy": or_null(TEXT),
    "workers": COUNT,
    "seed": SEED,
    "out": or_null(TEXT),
    "progress": FLAG,
    "import_hdf5": or_null(TEXT),
    "hdf5.resize": FLAG,
    "hdf5.every_phase": FLAG,
    "hdf5.min_episode_steps": COUNT,
    "hdf5.columns": or_null(TEXT_LIST),  # null: proprio and state where the file has them
}


# -- checks between keys: each returns the problem in words, or None -------------------------
Check = Callable[[DictConfig], str | None]


def _planner_counts(cfg: DictConfig) -> str | None:
    p = cfg.planner
    if p.num_elites > p.num_samples:
        return f"planner.num_elites={p.num_elites} exceeds planner.num_samples={p.num_samples}."
    if p.num_policy_samples >= p.num_samples:
        return (
            f"planner.num_policy_samples={p.num_policy_samples} must be below "
            f"planner.num_samples={p.num_samples} (which counts every candidate)."
        )
    return None


def _planner_stds(cfg: DictConfig) -> str | None:
    p = cfg.planner
    if p.min_std > p.max_std:
        return f"planner.min_std={p.min_std} must be <= planner.max_std={p.max_std}."
    if p.get("unbiased_std") and p.schedule != "cem":
        return (
            "planner.unbiased_std=true applies to CEM's equal elite weights: planner.schedule=cem."
        )
    return None


def _task_set(cfg: DictConfig) -> str | None:
    if cfg.get("task_set") is not None and not cfg.get("checkpoint"):
        return (
            "task_set names the task list of a multi-task TD-MPC2 checkpoint: give "
            "checkpoint=<mt30 / mt80 .pt> eval_only=true, or drop task_set."
        )
    return None


def _env_workers(cfg: DictConfig) -> str | None:
    workers = cfg.get("env_workers", 1)  # runs saved before the key have none
    if workers > 1 and is_multitask(cfg.env):
        return (
            f"env_workers={workers} batches copies of one task, but env={cfg.env} names "
            "several tasks (they take turns in one env); set env_workers=1."
        )
    return None


def _simnorm_groups(cfg: DictConfig) -> str | None:
    m = cfg.model
    parts = m.get("parts") or {}
    targets = [str((parts.get(k) or {}).get("_target_", "")) for k in ("encoder", "dynamics")]
    simnorm = not parts or any(t.startswith("tcwm_rl.models.tdmpc.") for t in targets)
    if simnorm and m.latent_dim % m.simnorm_group:
        return (
            f"model.latent_dim={m.latent_dim} must be a multiple of "
            f"model.simnorm_group={m.simnorm_group} (SimNorm's groups)."
        )
    return None


def _steps_or_epochs(cfg: DictConfig) -> str | None:
    t = cfg.train
    if (t.steps is None) == (t.epochs is None):
        return (
            f"exactly one of train.steps ({t.steps}) and train.epochs ({t.epochs}) must be set; "
            "set the other to null."
        )
    return None


def _protocol(cfg: DictConfig) -> str | None:
    e, horizon = cfg.eval, cfg.planner.horizon
    if e.history is not None and e.history > cfg.model.history:
        return (
            f"eval.history={e.history} exceeds the model's window (model.history="
            f"{cfg.model.history}); use at most that, or null for all of it."
        )
    if e.receding_horizon > horizon:
        return (
            f"eval.receding_horizon must be in [1, planner.horizon={horizon}], "
            f"got {e.receding_horizon}."
        )
    if e.receding_horizon > 1 and cfg.planner.schedule != "cem":
        return (
            f"eval.receding_horizon={e.receding_horizon} executes the next blocks of CEM's mean: "
            "planner.schedule=cem."
        )
    return None


def _aligned_slice(cfg: DictConfig) -> str | None:
    m = cfg.model
    if m.aligned_dim > m.latent_dim:
        return f"model.aligned_dim={m.aligned_dim} exceeds model.latent_dim={m.latent_dim}."
    return None


GOAL_CHECKS: tuple[Check, ...] = (_planner_counts, _planner_stds, _steps_or_epochs, _protocol)
RULES: dict[str, tuple[Mapping[str, Rule], tuple[Check, ...]]] = {
    "tdmpc": (TDMPC, (_planner_counts, _planner_stds, _simnorm_groups, _task_set, _env_workers)),
    "lewm": (LEWM, GOAL_CHECKS),
    "tcwm": (TCWM, (*GOAL_CHECKS, _aligned_slice)),
    "collect": (COLLECT, ()),
}


def leaf_keys(cfg: DictConfig, rules: Mapping[str, Rule], prefix: str = "") -> Iterator[str]:
    """The dotted keys of ``cfg`` that a rule checks: its leaves and the nodes a whole-node rule
    covers, but no part of a ``_target_`` node (user code).

    Args:
        cfg: a config (node).
        rules: the recipe's rules (for the nodes they cover whole).
        prefix: the dotted path of ``cfg`` in the whole config.

    Yields:
        The dotted keys.
    """
    for key in cfg:
        path, node = f"{prefix}{key}", cfg._get_node(key)
        if isinstance(node, DictConfig) and not (path in rules and rules[path].whole_node):
            if "_target_" not in node:
                yield from leaf_keys(node, rules, f"{path}.")
        else:
            yield path


def recipe_rules(recipe: str) -> tuple[Mapping[str, Rule], tuple[Check, ...]]:
    """The rules of ``recipe``'s keys and its checks between keys.

    Args:
        recipe: ``tdmpc``, ``lewm``, ``tcwm`` or ``collect``.

    Returns:
        ``(key -> rule, checks between keys)``.

    Raises:
        ConfigError: for a recipe without rules, naming the ones with.
    """
    if recipe not in RULES:
        raise ConfigError(
            f"no config rules for recipe {recipe!r}; rules exist for {', '.join(RULES)}."
        )
    return RULES[recipe]


def validate_config(cfg: DictConfig, recipe: str) -> None:
    """Check the type and range of every key of ``cfg`` that has a rule, then the checks
    between keys.

    A key without a rule (e.g. one a run saved before the key was retired) is not checked; the
    tests hold every key of the package's configs to have one.

    Args:
        cfg: the composed config of ``recipe``.
        recipe: ``tdmpc``, ``lewm``, ``tcwm`` or ``collect``.

    Raises:
        ConfigError: naming every bad key, its value and what is valid.
    """
    rules, checks = recipe_rules(recipe)
    problems = []
    for key in leaf_keys(cfg, rules):
        rule = rules.get(key)
        if rule is None:
            continue
        value = _value(cfg, key)
        if not rule.test(value):
            problems.append(f"{key} must be {rule.valid}, got {value!r}.")
    if not problems:  # the checks between keys need the types right
        problems = [p for p in (check(cfg) for check in checks) if p is not None]
    if problems:
        raise ConfigError(" ".join(problems))


def _value(cfg: DictConfig, key: str) -> Any:
    """``cfg``'s value at the dotted ``key``; a ``ConfigError`` a resolver raised, as it is."""
    node = cfg
    try:
        for part in key.split("."):
            node = node[part]
    except InterpolationResolutionError as error:
        cause = error.__cause__ or error.__context__  # omegaconf hides the cause by default
        while cause is not None and not isinstance(cause, ConfigError):
            cause = cause.__cause__ or cause.__context__
        if cause is not None:
            raise cause from None
        raise
    return node
