"""TD-MPC2 recipe: online model-based RL with MPPI planning in a learned latent space.

    tcwm-tdmpc env=dmc/cartpole-swingup steps=100000 seed=1
    tcwm-tdmpc env=mw/reach-v3 obs=state model=5M device=cuda
    tcwm-tdmpc env=dmc/cartpole-swingup output_dir=runs/x eval_only=true
    tcwm-tdmpc -m seed=1,2,3 steps=20000       # a sweep: one run folder per seed

(``python -m tcwm_rl.recipes.tdmpc`` and ``python recipes/tdmpc.py`` are the same command.)
Every setting is in ``tcwm_rl/configs/tdmpc/`` (``--help`` lists them, ``--cfg job`` prints the
composed config); overrides are hydra's ``key=value``. Writes config.yaml, CSV metrics, the
checkpoint (checkpoint-<n>/), learning_curve.png and evaluation videos to the output folder;
``eval_only=true`` evaluates a run's checkpoint into eval_checkpoint.json, or with
``checkpoint=`` an official TD-MPC2 one: single-task, or one task (``env``) of a multi-task
mt30 / mt80 checkpoint (``task_set=``).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, ListConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.envs import EnvBase, RewardSum

from tcwm_rl.convert import from_tdmpc2, load_tdmpc2_state_dict, tdmpc2_target_q
from tcwm_rl.convert.tdmpc2_tasks import MultitaskCheckpoint, TaskAdapter, multitask_checkpoint
from tcwm_rl.data import (
    PrioritySettings,
    TrajectoryReplayBuffer,
    make_replay_buffer,
    update_slice_priorities,
)
from tcwm_rl.envs import get_max_episode_steps, make_batched_env, make_env
from tcwm_rl.envs.factory import OBS_KEYS
from tcwm_rl.envs.multitask import TASK_KEY, is_multitask
from tcwm_rl.loops import OnlineLoop, OnlineLoopConfig, TDMPCUpdater
from tcwm_rl.loops.video import make_video_env
from tcwm_rl.models import LatentWorldModel, TDMPCModelSize, make_tdmpc_world_model
from tcwm_rl.models.tdmpc import DEFAULT_PARTS, EPISODIC_PARTS, RECONSTRUCTION_PARTS
from tcwm_rl.objectives import TDMPCLoss
from tcwm_rl.planners import LatentMPC, LinearSchedule, PlannerSchedule, PolicyPriorActor
from tcwm_rl.recipes.config import (
    build_parts,
    build_proposal,
    check_run_folder,
    config_dir,
    hydra_app,
    loss_check_every,
    resolve_device,
    run_logger,
    with_uncertainty_penalty,
)
from tcwm_rl.recipes.tdmpc_settings import (
    CPU_PIXEL_CONSISTENCY_COEF,
    REFERENCE_CONSISTENCY_COEF,
    agent_steps,
    eval_every,
    frames_per_batch,
    method_name,
    resolve_action_repeat,
    warn_if_not_reference,
)
from tcwm_rl.recipes.validation import ConfigError, validate_config
from tcwm_rl.utils.memory import fits_on_device

CONFIG_DIR = config_dir("tdmpc")


def tdmpc_discount(episode_length: int) -> float:
    """TD-MPC2's discount heuristic for episode length L.

    (L/5 - 1) / (L/5), clipped to [0.95, 0.995].

    Args:
        episode_length: the episode length L.

    Returns:
        The discount.
    """
    frac = episode_length / 5
    return min(max((frac - 1) / frac, 0.95), 0.995)


def auto(value, default):
    return default if value == "auto" else value


@dataclass(frozen=True)
class TaskLayout:
    """A task-conditioned model's tasks: the embedding's width and each task's action size.

    Attributes:
        task_dim: the task embedding's width.
        action_dims: each task's action size, in task order (its action mask's ones).
    """

    task_dim: int
    action_dims: tuple[int, ...]

    @property
    def num_tasks(self) -> int:
        return len(self.action_dims)


def planner_iterations(cfg: DictConfig, action_dim: int) -> int:
    """``planner.iterations``, plus ``extra_iterations_high_dim`` for ``action_dim >= 20``.

    TD-MPC2's heuristic for large action spaces (``tdmpc2.py: TDMPC2.__init__``).

    Args:
        cfg: a ``tdmpc`` config.
        action_dim: the env's action size.

    Returns:
        The planner's iterations.
    """
    extra = cfg.get("extra_iterations_high_dim", 0)  # a run's config from before the key: 0
    return cfg.planner.iterations + extra * (action_dim >= 20)


def tdmpc_model_size(cfg: DictConfig) -> TDMPCModelSize:
    """The widths of ``cfg.model`` (the ``model=`` size file).

    Args:
        cfg: a ``tdmpc`` config.

    Returns:
        The widths.
    """
    skip = ("name", "parts", "dynamics_ensemble")
    return TDMPCModelSize(**{k: v for k, v in cfg.model.items() if k not in skip})


def observation_keys(cfg: DictConfig) -> list[str]:
    """The observation keys of ``cfg.obs`` the encoder reads, in its order.

    Args:
        cfg: a ``tdmpc`` config.

    Returns:
        ``["observation"]`` (state), ``["pixels"]`` or ``["observation", "pixels"]``
        (state+pixels: one encoder per key, fused).
    """
    return list(OBS_KEYS[cfg.obs])


def observation_shapes(cfg: DictConfig, env: EnvBase) -> Sequence[int] | dict[str, Sequence[int]]:
    """The encoder's ``obs_shape`` from ``env.observation_spec``: the one key's shape, or key ->
    shape for several (state+pixels), in ``observation_keys``'s order.

    Args:
        cfg: a ``tdmpc`` config.
        env: the env of ``cfg``.

    Returns:
        The shape or the shapes.
    """
    shapes = {k: tuple(env.observation_spec[k].shape) for k in observation_keys(cfg)}
    return next(iter(shapes.values())) if len(shapes) == 1 else shapes


def encoder_keys(obs_shape: Sequence[int] | Mapping[str, Sequence[int]]) -> list[str]:
    """The keys an encoder of ``obs_shape`` reads: a mapping's keys, else ``observation`` for a
    state vector ``[D]`` and ``pixels`` for frames ``[C, H, W]``."""
    if isinstance(obs_shape, Mapping):
        return list(obs_shape)
    return ["observation" if len(obs_shape) == 1 else "pixels"]


def _shape_arg(obs_shape: Sequence[int] | Mapping[str, Sequence[int]]) -> list | dict:
    """``obs_shape`` as a part builder's argument: a list, or key -> list."""
    if isinstance(obs_shape, Mapping):
        return {k: list(v) for k, v in obs_shape.items()}
    return list(obs_shape)


def build_cost(cfg: DictConfig, world_model: LatentWorldModel, discount: float) -> nn.Module:
    """The planner's cost of ``cfg.cost`` (TD-MPC2's ``RewardValueCost`` by default), penalised
    by ``uncertainty_penalty`` (``with_uncertainty_penalty``).

    Args:
        cfg: a ``tdmpc`` config.
        world_model: the world model the cost is called with.
        discount: the discount the cost is called with.

    Returns:
        The cost.
    """
    node = cfg.get("cost") or {"_target_": "tcwm_rl.planners.RewardValueCost"}
    cost = instantiate(node, _partial_=True)(world_model=world_model, discount=discount)
    return with_uncertainty_penalty(cfg, cost, world_model)


def build_updater(
    cfg: DictConfig,
    obs_shape: Sequence[int] | Mapping[str, Sequence[int]],
    action_dim: int,
    discount: float,
    device: torch.device | str = "cpu",
    *,
    tasks: TaskLayout | None = None,
    **parts: nn.Module,
) -> TDMPCUpdater:
    """The world model, its ``TDMPCLoss`` (``cfg.loss``) and optimisers (``cfg.optim``).

    The world model is that of ``cfg.model``, with a termination head for ``episodic=true``
    and an observation decoder for ``loss.latent_objective=reconstruction`` only: the one
    ``model.parts.decoder`` names, by default the encoder's layout's (``told_decoder`` for a
    ``tcwm_rl.models.told`` encoder, else ``tdmpc_decoder``).

    Args:
        cfg: a ``tdmpc`` config.
        obs_shape: the observations' shape: ``[D]`` state or ``[C, H, W]`` pixels; or key ->
            shape for several (``obs=state+pixels``: ``observation_shapes``), which the
            encoder fuses.
        action_dim: the env's action size.
        discount: the loss's discount.
        device: the device of the world model.
        tasks: the model is task-conditioned (a ``tasks.task_dim`` embedding of each of
            ``tasks.num_tasks`` tasks, action masks of ``tasks.action_dims``); None:
            single-task.
        parts: (``encoder=...``, ...) replace the config's parts.

    Returns:
        The updater.

    Raises:
        ConfigError: if ``model.parts.decoder`` is named without
            ``loss.latent_objective=reconstruction``.
    """
    obs_key = encoder_keys(obs_shape)  # the encoder's keys: two for state+pixels
    size = tdmpc_model_size(cfg)
    if tasks is not None:
        size = replace(size, task_dim=tasks.task_dim)
    episodic = bool(cfg.get("episodic", False))
    reconstruction = cfg.loss.get("latent_objective", "consistency") == "reconstruction"
    names = {
        **DEFAULT_PARTS,
        **(EPISODIC_PARTS if episodic else {}),
        **(RECONSTRUCTION_PARTS if reconstruction else {}),
    }
    args = {name: {"action_dim": action_dim, "size": size} for name in names}
    for name in ("encoder", "decoder"):
        if name in names:
            args[name] = {"obs_shape": _shape_arg(obs_shape), "size": size}
    part_nodes = parts_with_decoder(cfg, reconstruction)
    ensemble = {"dynamics": cfg.model.get("dynamics_ensemble", 1)}
    parts = {**build_parts(part_nodes, args, ensemble), **parts}
    task_args = {}
    if tasks is not None:
        task_args = {"num_tasks": tasks.num_tasks, "action_dims": list(tasks.action_dims)}
    world_model = make_tdmpc_world_model(
        obs_key, obs_shape, action_dim, size, episodic, reconstruction, **task_args, **parts
    )
    world_model = world_model.to(device)
    if cfg.get("compile", False):
        world_model.compile_parts()
    coefs = {k: v for k, v in cfg.loss.items() if k not in ("discount", "consistency_coef")}
    cpu_pixels = "pixels" in obs_key and cfg.model.name == "cpu"  # state+pixels too
    default = CPU_PIXEL_CONSISTENCY_COEF if cpu_pixels else REFERENCE_CONSISTENCY_COEF
    consistency = auto(cfg.loss.consistency_coef, default)
    loss = TDMPCLoss(world_model, discount=discount, consistency_coef=consistency, **coefs)
    check = cfg.train.get("check_every", "auto")  # runs saved before the key have none
    check_every = loss_check_every(check, cfg.train.log_every, torch.device(device))
    return TDMPCUpdater(loss, **cfg.optim, check_every=check_every)


def parts_with_decoder(cfg: DictConfig, reconstruction: bool) -> Mapping | None:
    """``cfg.model.parts``, with the decoder of the encoder's layout added when the
    reconstruction objective needs one and the config names none.

    Args:
        cfg: a ``tdmpc`` config.
        reconstruction: ``loss.latent_objective`` is ``reconstruction``.

    Returns:
        The part nodes (None: a config from before parts were named).

    Raises:
        ConfigError: if ``model.parts.decoder`` is named without the reconstruction objective.
    """
    nodes = cfg.model.get("parts")
    named = nodes is not None and "decoder" in nodes
    if named and not reconstruction:
        raise ConfigError(
            "model.parts.decoder is built for loss.latent_objective=reconstruction only, got "
            f"loss.latent_objective={cfg.loss.get('latent_objective', 'consistency')}; set it "
            "to reconstruction or drop model.parts.decoder."
        )
    if not reconstruction or named or nodes is None:
        return nodes
    encoder = str(OmegaConf.select(cfg, "model.parts.encoder._target_", default=""))
    if not encoder.startswith("tcwm_rl.models.told."):
        return nodes  # make_tdmpc_world_model's default, tdmpc_decoder
    return {**nodes, "decoder": {"_target_": "tcwm_rl.models.told.told_decoder"}}


def build(
    cfg: DictConfig, *, tasks: MultitaskCheckpoint | None = None, **parts: nn.Module
) -> OnlineLoop:
    """Wire env, world model, loss, planner, buffer, logger and loop from ``cfg``.

    Args:
        cfg: a composed ``tdmpc`` config (``compose_config("tdmpc", overrides=[...])``).
        tasks: a multi-task checkpoint's layout with ``env``'s task (``eval_only``): the
            model is task-conditioned at the checkpoint's padded observation and action
            widths, and the planner acts through a ``TaskAdapter`` (the env's observation
            zero-padded, the task's index, the action cut to the env's).
        parts: world-model parts to use instead of the config's: ``encoder``, ``dynamics``,
            ``reward``, ``value``, ``policy`` (``nn.Module`` or TensorDictModule, see
            ``make_tdmpc_world_model``).

    Returns:
        The online loop.

    Raises:
        ConfigError: if ``tasks`` comes with ``obs`` other than state or ``planner=policy``.
        CheckpointMismatchError: if the env is wider than ``tasks``' observation or action.
    """
    warn_if_not_reference(cfg)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.num_threads)
    torch.set_flush_denormal(True)  # denormal Adam moments made CPU updates ~10% slower
    device = resolve_device(cfg.device)
    action_repeat = resolve_action_repeat(cfg)
    steps = agent_steps(cfg, action_repeat)
    env_kwargs = dict(
        obs_type=cfg.obs,
        action_repeat=action_repeat,
        image_size=cfg.image_size,
        frame_stack=cfg.frame_stack,
        camera=cfg.get("camera"),  # a run's config from before the key: the default camera
        device=str(device),
    )
    workers = cfg.get("env_workers", 1)  # runs saved before the key have none: one env
    if steps % workers:
        raise ConfigError(
            f"env_workers={workers} envs collect steps={steps} agent steps together, so steps "
            f"must be a multiple of env_workers; set steps={steps - steps % workers} or "
            f"{steps - steps % workers + workers}."
        )
    env = make_batched_env(
        cfg.env, workers, seed=cfg.seed, num_threads=cfg.num_threads, **env_kwargs
    ).append_transform(RewardSum())
    eval_env = make_env(cfg.env, seed=cfg.seed + 10_000, **env_kwargs)
    video_env = None
    if cfg.train.video_episodes > 0:
        video_env = make_video_env(
            cfg.env, seed=cfg.seed + 20_000, video_size=cfg.video_size, **env_kwargs
        )
    # the single eval env's specs: the training env's carry the workers' batch dim
    episode_length = get_max_episode_steps(eval_env)
    action_dim = env_action_dim = eval_env.action_spec.shape[-1]
    discount = auto(cfg.loss.discount, tdmpc_discount(episode_length))
    obs_shape = observation_shapes(cfg, eval_env)  # key -> shape for state+pixels
    layout = None  # a task-conditioned model's tasks
    if tasks is not None:  # the checkpoint's padded widths
        _check_multitask_config(cfg, "a multi-task TD-MPC2 checkpoint")
        tasks.check_env(obs_shape[0], action_dim)
        obs_shape, action_dim = [tasks.obs_dim], tasks.action_dim
        layout = TaskLayout(tasks.task_dim, tuple(tasks.action_dims(env_action_dim)))
    multitask = tasks is None and is_multitask(cfg.env)
    if multitask:  # the env pads the state and writes the task
        _check_multitask_config(cfg, f"a multi-task env ({len(env.task_names)} tasks)")
        layout = TaskLayout(cfg.task_dim, env.action_dims)
        if cfg.loss.discount == "auto":  # TD-MPC2's rule per task's episode length
            discount = torch.tensor([tdmpc_discount(n) for n in env.episode_lengths])
    updater = build_updater(cfg, obs_shape, action_dim, discount, device, tasks=layout, **parts)
    world_model = updater.loss.world_model
    planner: LatentMPC | PolicyPriorActor
    if cfg.planner.get("mode", "mpc") == "policy":
        planner, hooks = PolicyPriorActor(world_model), []
    else:
        planner = build_planner(cfg, world_model, action_dim, discount)
        hooks = [functools.partial(planner_schedule(cfg), planner)]
    policy = planner
    if tasks is not None:
        policy = TaskAdapter(planner, tasks.index, tasks.obs_dim, env_action_dim)

    out = Path(cfg.output_dir)
    seed_steps = auto(cfg.train.seed_steps, max(1000, 5 * episode_length))  # agent steps
    loop_cfg = OnlineLoopConfig(
        total_steps=steps,
        action_repeat=action_repeat,
        max_episode_steps=episode_length,
        seed_steps=seed_steps,
        pretrain_updates=auto(cfg.train.pretrain_updates, seed_steps),
        updates_per_step=cfg.train.updates_per_step,
        frames_per_batch=frames_per_batch(cfg, episode_length) * workers,
        eval_every=eval_every(cfg, steps, action_repeat),
        # a multi-task env's tasks take turns: eval_episodes of each
        eval_episodes=cfg.train.eval_episodes * (layout.num_tasks if multitask else 1),
        checkpoint_every=cfg.train.checkpoint_every,
        video_episodes=cfg.train.video_episodes,
        log_every=cfg.train.log_every,
        keep_checkpoints=cfg.train.keep_checkpoints,
    )
    # auto: every agent step of the run, at most TD-MPC2's buffer_size (1M)
    capacity = auto(cfg.train.buffer_capacity, min(steps + 1, 1_000_000))
    horizon = auto(cfg.train.get("horizon", "auto"), cfg.planner.horizon)
    replay = cfg.get("replay") or {"prioritized": False}
    priority = PrioritySettings(replay.alpha, replay.beta) if replay["prioritized"] else None
    # on the device when the whole buffer fits beside training (TD-MPC2's rule), else in host
    # memory with each sample moved there (pixels at a paper-size buffer)
    step_bytes = eval_env.fake_tensordict().bytes()
    on_device = fits_on_device(capacity * step_bytes, device)
    buffer = make_replay_buffer(
        capacity,
        slice_len=horizon,
        batch_size=cfg.batch_size,
        storage_device=device if on_device else torch.device("cpu"),
        sample_device=device,
        num_envs=workers,
        priority=priority,
        # one buffer of every task, drawn evenly from each (PER: by priority over all)
        balance_key=TASK_KEY if multitask and priority is None else None,
    )
    meta = {
        "recipe": "tdmpc",
        "method": method_name(cfg),
        "env": cfg.env if isinstance(cfg.env, str) else list(cfg.env),
        "obs": cfg.obs,
        "model": cfg.model.name,
        "action_repeat": action_repeat,
        "horizon": horizon,
        "env_workers": workers,  # the replay buffer's columns
    }
    if cfg.get("camera") is not None:  # only when set: the checkpoints before the key resume
        meta["camera"] = cfg.camera
    # eval_only attaches to the run: it logs no hyperparameters over the run's own
    logger = run_logger(cfg, out, resume=cfg.resume or cfg.eval_only)
    return OnlineLoop(
        env,
        eval_env,
        policy,
        buffer,
        updater,
        logger,
        out,
        loop_cfg,
        meta,
        video_env=video_env,
        progress=cfg.progress,
        step_hooks=hooks,
        after_update=functools.partial(write_priorities, buffer) if priority else None,
    )


def _check_multitask_config(cfg: DictConfig, what: str) -> None:
    """A multi-task model embeds its task into a state vector and acts by the planner."""
    if cfg.obs != "state" or cfg.planner.get("mode", "mpc") != "mpc":
        raise ConfigError(
            f"{what} embeds the task into a state vector and acts by the planner: obs=state "
            f"planner=mpc, got obs={cfg.obs} planner.mode={cfg.planner.get('mode', 'mpc')}."
        )


def build_planner(
    cfg: DictConfig,
    world_model: LatentWorldModel,
    action_dim: int,
    discount: float | torch.Tensor,
) -> LatentMPC:
    """The run's MPC planner: ``cfg.planner``'s search over ``build_cost``'s cost.

    Args:
        cfg: a ``tdmpc`` config.
        world_model: the world model planned with.
        action_dim: the action width.
        discount: the cost's discount (one per task for a multi-task model).

    Returns:
        The planner (its schedule, ``planner_schedule``, is the caller's).
    """
    search = {k: v for k, v in cfg.planner.items() if k != "mode"}
    return LatentMPC(
        world_model,
        build_cost(cfg, world_model, discount),
        action_dim,
        proposal=build_proposal(cfg),
        **{**search, "iterations": planner_iterations(cfg, action_dim)},
    )


def planner_schedule(cfg: DictConfig) -> PlannerSchedule:
    """The schedules of ``cfg.planner_schedule`` (TD-MPC's std and horizon; none by default).

    Args:
        cfg: a ``tdmpc`` config.

    Returns:
        The schedule (it sets nothing when both are null).
    """
    node = cfg.get("planner_schedule") or {}
    made = {k: LinearSchedule(**node[k]) if node.get(k) else None for k in ("min_std", "horizon")}
    return PlannerSchedule(**made, max_horizon=cfg.planner.horizon)


def write_priorities(buffer: TrajectoryReplayBuffer, batch: TensorDictBase) -> None:
    """Each slice's priority from the ``td_error`` ``TDMPCLoss`` wrote into its sample."""
    update_slice_priorities(buffer, batch, batch.get("td_error")[:, 0])


def evaluate_run(cfg: DictConfig, **parts: nn.Module) -> dict:
    """Evaluate a checkpoint's planner and a random policy (``eval_only=true``).

    The planner of ``output_dir``'s checkpoint (or of the official TD-MPC2 checkpoint file
    ``checkpoint=``) and a random policy, ``train.eval_episodes`` episodes each; writes
    ``eval_checkpoint.json`` to ``output_dir``. A multi-task checkpoint (mt30 / mt80) is
    evaluated on ``env``'s task: its index in ``task_set`` (by default the list of the
    checkpoint's size), the model task-conditioned at the checkpoint's widths
    (``build(tasks=...)``); the report then names ``task`` and ``task_index``.

    Args:
        cfg: a ``tdmpc`` config.
        parts: as in ``build``.

    Returns:
        The evaluation report.

    Raises:
        UnknownTaskError: if a multi-task checkpoint's task list lacks ``env`` (listing them).
    """
    validate_config(cfg, "tdmpc")
    check_run_folder(cfg)
    out = Path(cfg.output_dir)
    if cfg.get("checkpoint") and is_multitask(cfg.env):
        raise ConfigError(
            f"checkpoint= evaluates one task of an official TD-MPC2 checkpoint: env must be one "
            f"task (e.g. env=dmc/walker-walk), got the multi-task env={cfg.env}."
        )
    state = load_tdmpc2_state_dict(cfg.checkpoint) if cfg.get("checkpoint") else None
    task_set = cfg.get("task_set")
    if isinstance(task_set, ListConfig):
        task_set = list(task_set)
    tasks = None if state is None else multitask_checkpoint(state, cfg.env, task_set)
    loop = build(cfg, tasks=tasks, **parts)
    if state is not None:
        load_reference_state(loop.updater.loss, state)
        source = {"checkpoint": str(cfg.checkpoint)}
        if tasks is not None:
            tasks.check_mask(loop.updater.loss.world_model, loop.eval_env.action_spec.shape[-1])
            source.update(task=tasks.tasks[tasks.index], task_index=tasks.index)
        report = loop.evaluate_models(loop.cfg.eval_episodes, source)
        what = f"TD-MPC2 checkpoint {cfg.checkpoint}"
    else:
        report = loop.evaluate_checkpoint(loop.cfg.eval_episodes)  # of each task, multi-task
        what = (
            f"checkpoint at {report['agent_steps']} agent steps ({report['env_steps']} "
            "physics steps)"
        )
    planner, rand = report["planner"], report["random"]
    print(
        f"[tdmpc] {cfg.env} {what}: eval return "
        f"{planner['mean_return']:.1f} +- {planner['std_return']:.1f} over {report['episodes']} "
        f"episodes; random policy {rand['mean_return']:.1f}. Written to "
        f"{out / 'eval_checkpoint.json'}"
    )
    return report


def load_reference_checkpoint(loss: TDMPCLoss, path: str | Path) -> None:
    """Load the official TD-MPC2 checkpoint file at ``path`` into ``loss``.

    It is loaded with ``load_reference_state``.

    Args:
        loss: the loss whose world model and target Q-nets are loaded.
        path: the checkpoint file.
    """
    load_reference_state(loss, load_tdmpc2_state_dict(path))


def load_reference_state(loss: TDMPCLoss, state: Mapping[str, torch.Tensor]) -> None:
    """Load an official TD-MPC2 ``WorldModel`` state dict into ``loss``.

    It goes into ``loss``'s world model and target Q-nets.

    Args:
        loss: the loss whose world model and target Q-nets are loaded.
        state: the TD-MPC2 ``WorldModel`` state dict.

    Raises:
        CheckpointMismatchError: naming every key that does not fit the config's model (another
            size, obs or action dim, a multi-task checkpoint).
    """
    from_tdmpc2(state, loss.world_model)
    target = tdmpc2_target_q(state, loss.world_model.value.module)
    loss.target_qnet_params.data.update_(TensorDict(target, []).unflatten_keys("."))


def run(cfg: DictConfig, **parts: nn.Module) -> list[dict[str, float]]:
    """Train (or with ``resume=true`` continue) the run of ``cfg``.

    Args:
        cfg: a ``tdmpc`` config.
        parts: as in ``build``.

    Returns:
        The evaluation rows.
    """
    validate_config(cfg, "tdmpc")
    check_run_folder(cfg)
    out = Path(cfg.output_dir)
    loop = build(cfg, **parts)
    out.mkdir(parents=True, exist_ok=True)
    if not cfg.resume:
        (out / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    evals = loop.run(resume=cfg.resume)
    final = evals[-1]
    print(
        f"[tdmpc] {cfg.env} ({cfg.obs}, model={cfg.model.name}): eval return {final['return']:.1f} "
        f"after {final['agent_steps']} agent steps ({final['env_steps']} physics steps); random "
        f"policy {loop.random_return:.1f}. "
        f"Outputs in {out}"
    )
    return evals


def train_or_evaluate(cfg: DictConfig) -> list[dict[str, float]] | dict:
    """``run(cfg)``, or ``evaluate_run(cfg)`` with ``eval_only=true``.

    Args:
        cfg: a ``tdmpc`` config.

    Returns:
        The result of ``run`` or ``evaluate_run``.
    """
    return evaluate_run(cfg) if cfg.eval_only else run(cfg)


main = hydra_app("tdmpc", train_or_evaluate, check=check_run_folder)


if __name__ == "__main__":
    main()
