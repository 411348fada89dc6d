"""Pieces shared by the goal-reaching recipes (``tcwm_rl.recipes.lewm``, ``.tcwm`` and
``.evaluate``): the dataset folder of a config, the world model of a config
(``cfg.recipe``: lewm or tcwm), the CEM goal planner and the evaluation protocol run."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import TensorDictReplayBuffer
from torchrl.objectives import LossModule

from tcwm_rl.data import (
    ENV_OPTIONS,
    ActionNormalizer,
    DatasetError,
    DatasetMeta,
    OfflineDataset,
    collect_dataset,
    default_dataset_dir,
    load_dataset,
    read_meta,
)
from tcwm_rl.envs import make_goal_gym_env
from tcwm_rl.loops import (
    GoalTask,
    OfflineLoop,
    OfflineLoopConfig,
    RandomBlockPolicy,
    run_goal_evaluation,
    sample_dataset_tasks,
    sample_goal_tasks,
)
from tcwm_rl.loops.distributed import SINGLE, Ranks, rank_device, start_distributed
from tcwm_rl.models import (
    LatentWorldModel,
    LeWMModelSize,
    TCWMModelSize,
    make_frozen_encoder,
    make_lewm_world_model,
    make_tcwm_world_model,
)
from tcwm_rl.modules import FrozenEncoder
from tcwm_rl.planners import LatentMPC, MPCConfig
from tcwm_rl.recipes.config import (
    ConfigError,
    build_parts,
    build_proposal,
    check_run_folder,
    loss_check_every,
    resolve_device,
    run_logger,
    with_uncertainty_penalty,
)
from tcwm_rl.recipes.validation import EPOCH_UNITS, TASK_SOURCES, validate_config
from tcwm_rl.utils import write_json_atomic
from tcwm_rl.utils.memory import fits_on_device

GOAL_RECIPES = ("lewm", "tcwm")
NORMALIZER_META = "action_normalizer"  # the checkpoint meta field holding the statistics


def dataset_dir(cfg: DictConfig) -> Path:
    """The dataset folder of a config.

    Args:
        cfg: the recipe's config.

    Returns:
        ``cfg.dataset.path``, or the default folder named after the dataset settings.
    """
    if cfg.dataset.path is not None:
        return Path(cfg.dataset.path)
    d = cfg.dataset
    return default_dataset_dir(
        cfg.env, cfg.model.image_size, d.frame_skip, d.episodes, d.seed, d.policy
    )


def env_options(cfg: DictConfig) -> dict:
    """The keyword arguments of the goal env's constructor (``cfg.env_options``).

    For collecting and evaluating alike (``model=paper``: the reference envs' rendering and
    action scale, ``configs/lewm/env_model/<env>_paper.yaml``).

    Args:
        cfg: the recipe's config.

    Returns:
        ``cfg.env_options``; none in configs without the key.
    """
    return dict(cfg.get("env_options") or {})


def prepare_dataset(cfg: DictConfig, collect: bool = True) -> OfflineDataset:
    """Load the config's dataset, collecting it first when needed.

    The dataset is collected first when the folder does not hold a complete one and
    ``collect``; it is checked against the env, image size, frame skip and the training window /
    goal offset.

    Args:
        cfg: the recipe's config.
        collect: whether to collect the dataset when its folder does not hold a complete one.

    Returns:
        The checked dataset.
    """
    path = dataset_dir(cfg)
    if collect and (not (path / "meta.json").exists() or not read_meta(path).complete):
        d = cfg.dataset
        collect_dataset(
            path,
            cfg.env,
            episodes=d.episodes,
            episode_steps=d.episode_steps,
            frame_skip=d.frame_skip,
            image_size=cfg.model.image_size,
            seed=d.seed,
            policy=d.policy,
            progress=cfg.progress,
            env_options=env_options(cfg),
            workers=d.workers,
        )
    return load_checked_dataset(cfg, path)


def load_checked_dataset(cfg: DictConfig, path: Path) -> OfflineDataset:
    """The dataset at ``path``, checked against the config.

    It is checked against the config's env, image size and frame skip and long enough for the
    training window and the goal offset.

    Args:
        cfg: the recipe's config.
        path: the dataset folder.

    Returns:
        The dataset.

    Raises:
        DatasetError: if the dataset was recorded with other ``env_options`` than the config's.
    """
    offset_steps = cfg.eval.goal_offset // cfg.dataset.frame_skip
    dataset = load_dataset(
        path,
        expect={
            "env": cfg.env,
            "image_size": cfg.model.image_size,
            "frame_skip": cfg.dataset.frame_skip,
        },
        min_episode_steps=max(cfg.model.history + 1, offset_steps + 1),
    )
    recorded, wanted = dataset.meta.extra.get(ENV_OPTIONS, {}), env_options(cfg)
    if recorded != wanted:
        raise DatasetError(
            f"dataset {path} was recorded with env_options={recorded}; this config evaluates "
            f"with env_options={wanted}: set env_options to the dataset's or use another dataset."
        )
    return dataset


def block_dim(dataset: OfflineDataset) -> int:
    """Size of one model step's action: ``frame_skip`` env actions, concatenated.

    Args:
        dataset: the offline dataset.

    Returns:
        ``action_dim`` x ``frame_skip`` of the dataset's meta.
    """
    return dataset.meta.action_dim * dataset.meta.frame_skip


def action_normalizer(cfg: DictConfig, dataset: OfflineDataset) -> ActionNormalizer | None:
    """The z-scoring statistics of the dataset's actions, with ``dataset.normalize_actions``.

    With ``dataset.normalize_actions`` (LeWM's reference): the z-scoring statistics of every
    action block of ``dataset`` (the whole file, as the reference fits them; for a dataset
    imported from a reference file, that file's action column, kept at import). A config
    without the key (TC-WM's) trains on raw actions.

    Args:
        cfg: the recipe's config.
        dataset: the offline dataset.

    Returns:
        The statistics; else None (raw actions).
    """
    if not cfg.dataset.get("normalize_actions", False):
        return None
    frame_skip = dataset.meta.frame_skip
    stats = dataset.meta.extra.get("import", {}).get("action_stats")
    if stats is not None:
        return ActionNormalizer(torch.tensor(stats["mean"]), torch.tensor(stats["std"]), frame_skip)
    return ActionNormalizer.fit(dataset.steps["action"], frame_skip)


def normalizer_from_meta(meta: dict) -> ActionNormalizer | None:
    """The statistics a run's checkpoint meta carries.

    Args:
        meta: the checkpoint meta.

    Returns:
        The statistics; None: trained on raw actions.
    """
    values = meta.get(NORMALIZER_META)
    return None if values is None else ActionNormalizer.from_dict(values)


def build_frozen_encoder(cfg: DictConfig) -> FrozenEncoder:
    f = cfg.frozen
    stride = f.get("feature_stride")  # runs from before the option have none
    return make_frozen_encoder(f.backend, f.output, f.input_size, f.weights_path, stride)


def lewm_model_size(cfg: DictConfig) -> LeWMModelSize:
    """A LeWM config's widths (``tcwm_rl/configs/lewm/model/``, plus its env_model/ file).

    Args:
        cfg: a LeWM config.

    Returns:
        The widths.
    """
    skip = ("name", "parts", "dynamics_ensemble")
    return LeWMModelSize(**{k: v for k, v in cfg.model.items() if k not in skip})


def tcwm_model_size(cfg: DictConfig) -> TCWMModelSize:
    """A TC-WM config's widths (``tcwm_rl/configs/tcwm/model/``).

    Args:
        cfg: a TC-WM config.

    Returns:
        The widths.
    """
    skip = ("name", "image_size", "parts", "dynamics_ensemble")
    return TCWMModelSize(**{k: v for k, v in cfg.model.items() if k not in skip})


def build_world_model(
    cfg: DictConfig,
    dataset: OfflineDataset,
    frozen: FrozenEncoder | None = None,
    **parts: nn.Module,
) -> LatentWorldModel:
    """The world model of ``cfg.recipe`` for ``dataset``.

    ``lewm``: trained encoder; ``tcwm``: ``frozen``, or the config's frozen encoder, under the
    task-centric projection.

    Args:
        cfg: the recipe's config.
        dataset: the dataset the world model is built for.
        frozen: TC-WM's frozen encoder; None: the config's.
        parts: replace the parts of ``cfg.model.parts`` (LeWM: ``encoder``, ``predictor``;
            TC-WM: ``projection``, ``predictor``, ``decoder``, ``proprio_head``).

    Returns:
        The world model.

    Raises:
        ValueError: if ``cfg.recipe`` is not one of ``GOAL_RECIPES``.
    """
    recipe = cfg.get("recipe", "lewm")
    action_dim = block_dim(dataset)
    if recipe == "lewm":
        size = lewm_model_size(cfg)
        args = {"encoder": {"size": size}, "predictor": {"action_dim": action_dim, "size": size}}
        ensemble = {"predictor": cfg.model.get("dynamics_ensemble", 1)}
        parts = {**build_parts(cfg.model.get("parts"), args, ensemble), **parts}
        return _compiled(cfg, make_lewm_world_model(action_dim, size, **parts))
    if recipe == "tcwm":
        size = tcwm_model_size(cfg)
        frozen = frozen if frozen is not None else build_frozen_encoder(cfg)
        proprio_dim = dataset.steps["proprio"].shape[-1]
        embed_dim = int(torch.Size(frozen.out_shape).numel())
        args = {
            "projection": {"embed_dim": embed_dim, "proprio_dim": proprio_dim, "size": size},
            "predictor": {"action_dim": action_dim, "size": size},
            "decoder": {"embed_dim": embed_dim, "size": size},
            "proprio_head": {"proprio_dim": proprio_dim, "size": size},
        }
        ensemble = {"predictor": cfg.model.get("dynamics_ensemble", 1)}
        parts = {**build_parts(cfg.model.get("parts"), args, ensemble), **parts}
        world_model = make_tcwm_world_model(
            frozen, embed_dim, proprio_dim, action_dim, size, **parts
        )
        return _compiled(cfg, world_model)
    raise ValueError(f"recipe must be one of {GOAL_RECIPES}, got {recipe!r}.")


def rows_on_device(
    rows: TensorDictBase, device: torch.device, setting: str | bool, free_bytes: int | None = None
) -> TensorDictBase:
    """The training rows where their window buffer keeps them: ``dataset.on_device=auto`` puts
    them on a CUDA ``device`` when they fit (``utils.memory.fits_on_device``: at most 40% of
    its free memory, ``free_bytes``), so no batch is copied from the host; otherwise
    (``false``, CPU, too large) they stay where they are (host memory, memory-mapped)."""
    if setting is False or not fits_on_device(rows.bytes(), device, free_bytes):
        return rows
    return rows.to(device)


def _compiled(cfg: DictConfig, world_model: LatentWorldModel) -> LatentWorldModel:
    """``world_model``, its parts compiled with ``compile=true`` (``compile_parts``)."""
    if cfg.get("compile", False):  # configs from before the key have none
        world_model.compile_parts()
    return world_model


def build_goal_cost(cfg: DictConfig, world_model: LatentWorldModel) -> nn.Module:
    """The goal cost of ``cfg.cost``.

    ``GoalLatentCost`` by default, for configs from before the key; called with the node's keys
    plus the world model's proprio head when ``cost.proprio_weight`` > 0 (TC-WM's
    predicted-proprio term); penalised by ``uncertainty_penalty`` (``with_uncertainty_penalty``).

    Args:
        cfg: the recipe's config.
        world_model: the world model whose proprio head the cost may use.

    Returns:
        The goal cost.
    """
    node = dict(cfg.cost)
    node.setdefault("_target_", "tcwm_rl.planners.GoalLatentCost")
    make = instantiate(node, _partial_=True)
    if float(node.get("proprio_weight", 0.0)) > 0:
        cost = make(proprio_head=world_model.proprio_head.module)
    else:
        cost = make()
    return with_uncertainty_penalty(cfg, cost, world_model)


def build_goal_planner(
    cfg: DictConfig,
    world_model: LatentWorldModel,
    action_dim: int,
    action_normalizer: ActionNormalizer | None = None,
) -> LatentMPC:
    """``cfg.planner`` (CEM by default) with the cost of ``cfg.cost`` toward the goal's latent.

    The goal latent is encoded once per episode from the goal observation of every encoder key
    (``pixels`` -> ``goal_pixels``, ...); ``cfg.cost.every_step`` scores the whole predicted
    path, ``cfg.cost.proprio_weight`` > 0 adds the predicted-proprio term (TC-WM).
    ``cfg.eval.receding_horizon`` blocks of each plan are executed before the next solve, from
    ``cfg.eval.history`` observed frames (null: the model's window).

    Args:
        cfg: the recipe's config.
        world_model: the world model planned with.
        action_dim: the size of one action block.
        action_normalizer: given, the planner searches z-scored actions; ``planner.clamp_actions``
            then keeps them within the env's bounds mapped into that space.

    Returns:
        The planner.
    """
    weight = float(cfg.cost.get("proprio_weight", 0.0))
    settings = dict(cfg.planner)
    if action_normalizer is not None and settings.get("clamp_actions", True):
        for name, default in (("action_low", -1.0), ("action_high", 1.0)):
            bound = torch.as_tensor(settings.get(name, default), dtype=torch.float32)
            settings[name] = tuple(action_normalizer.normalize(bound.expand(action_dim)).tolist())
    return LatentMPC(
        world_model,
        build_goal_cost(cfg, world_model),
        action_dim,
        goal_keys={k: f"goal_{k}" for k in world_model.encoder.in_keys},
        context_keys=("goal_proprio",) if weight > 0 else (),
        receding_horizon=cfg.eval.receding_horizon,
        history=cfg.eval.history,
        proposal=build_proposal(cfg),
        **settings,
    )


def check_protocol(cfg: DictConfig) -> None:
    """Check ``cfg.eval``'s task source, cadence and history with ``cfg.planner``.

    A bad value raises here, not after training.

    Args:
        cfg: the recipe's config.

    Raises:
        ConfigError: if a value is bad.
    """
    e = cfg.eval
    if e.task_source not in TASK_SOURCES:
        raise ConfigError(f"eval.task_source must be one of {TASK_SOURCES}, got {e.task_source!r}.")
    if e.history is not None and e.history > cfg.model.history:
        raise ConfigError(
            f"eval.history={e.history} exceeds the model's window (model.history="
            f"{cfg.model.history}); use at most that, or null for all of it."
        )
    try:
        MPCConfig(**cfg.planner, receding_horizon=e.receding_horizon, history=e.history)
    except ValueError as err:
        raise ConfigError(f"eval / planner settings: {err}") from err


def goal_tasks(cfg: DictConfig, dataset: OfflineDataset) -> list[GoalTask]:
    """``cfg.eval.episodes`` tasks of ``cfg.eval.task_source``, seeded by ``cfg.eval.seed``.

    ``heldout`` (ours: random states of the held-out episodes) or ``dataset`` (LeWM's
    reference: random rows of the whole dataset, ``sample_dataset_tasks``).

    Args:
        cfg: the recipe's config.
        dataset: the dataset the tasks are drawn from.

    Returns:
        The tasks.

    Raises:
        ConfigError: as ``check_protocol``.
    """
    e = cfg.eval
    check_protocol(cfg)
    if e.task_source == "heldout":
        _, held_out = dataset.split(cfg.dataset.holdout)
        return sample_goal_tasks(dataset, held_out, e.episodes, e.goal_offset, seed=e.seed)
    return sample_dataset_tasks(dataset, e.episodes, e.goal_offset, seed=e.seed)


def evaluate_planner(
    cfg: DictConfig,
    world_model: LatentWorldModel,
    dataset: OfflineDataset,
    out_dir: Path,
    train_history: list[dict[str, float]] | None = None,
    action_normalizer: ActionNormalizer | None = None,
) -> dict:
    """LeWM's protocol for the planner and a random policy.

    On tasks of the dataset (or of ``cfg.eval.tasks_dataset`` when set) by
    ``cfg.eval.task_source``; writes eval.json, summary.png and videos under ``out_dir``.

    Args:
        cfg: the recipe's config.
        world_model: the world model planned with.
        dataset: the dataset of the tasks (unless ``cfg.eval.tasks_dataset`` is set).
        out_dir: the folder the outputs are written under.
        train_history: the training history, passed to ``run_goal_evaluation``.
        action_normalizer: the run's own statistics; when given the planner plans in its
            z-scored action space.

    Returns:
        The report: ``env``, ``model``, ``protocol`` and the evaluation's results.
    """
    tasks_from = cfg.eval.tasks_dataset
    if tasks_from is not None:
        dataset = load_checked_dataset(cfg, Path(tasks_from))
    meta = dataset.meta
    tasks = goal_tasks(cfg, dataset)
    world_model.eval()
    with torch.no_grad():
        report = run_goal_evaluation(
            lambda: make_goal_gym_env(cfg.env, image_size=cfg.model.image_size, **env_options(cfg)),
            tasks,
            build_goal_planner(cfg, world_model, block_dim(dataset), action_normalizer),
            RandomBlockPolicy(block_dim(dataset), meta.action_low, meta.action_high),
            meta.frame_skip,
            out_dir,
            budget=cfg.eval.budget,
            num_envs=cfg.eval.num_envs,
            num_videos=cfg.eval.videos,
            train_history=train_history,
            title=f"{cfg.env} ({cfg.model.name})",
            device=next(world_model.parameters()).device,
            action_normalizer=action_normalizer,
        )
    protocol = {
        "task_source": cfg.eval.task_source,
        "receding_horizon": cfg.eval.receding_horizon,
        "history": cfg.eval.history,
        "normalized_actions": action_normalizer is not None,
    }
    return {"env": cfg.env, "model": cfg.model.name, "protocol": protocol, **report}


def start_run(cfg: DictConfig) -> tuple[torch.device, OfflineLoopConfig, Ranks]:
    """Seed torch, set its threads, pick the device and join ``torchrun``'s ranks (if any),
    checking the config first.

    Checks every value (``validate_config``), ``cfg.train``, the evaluation protocol and the run
    folder (``check_run_folder``), before anything is written. Every rank starts from
    ``cfg.seed`` (the same initial weights); ``OfflineLoop`` gives each its own sampling seed.

    Args:
        cfg: the recipe's config.

    Returns:
        ``(device, loop settings, ranks)``: this rank's device (``cuda:LOCAL_RANK`` under
        ``torchrun``) and ``distributed.start_distributed``'s ranks (``SINGLE`` for one
        process).

    Raises:
        ConfigError: if ``cfg.distributed`` does not fit the device (e.g. nccl on CPU).
    """
    validate_config(cfg, cfg.recipe)
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.num_threads)
    check_run_folder(cfg)
    check_protocol(cfg)
    device, d = resolve_device(cfg.device), cfg.distributed
    try:
        ranks = start_distributed(device, d.backend, d.timeout_s)
    except ValueError as err:
        raise ConfigError(str(err)) from err
    return rank_device(device), offline_loop_config(cfg, device=device), ranks


def epoch_window_offsets(cfg: DictConfig, meta: DatasetMeta | None = None) -> int:
    """Window starts per dataset row that ``train.epochs`` counts (``epoch_steps``).

    ``train.epoch_unit=env_steps`` one per env step, as LeWM's clips (``frame_skip``),
    ``model_steps`` one per row; ``auto`` is ``model_steps`` for a dataset imported with
    every block phase (its rows already start at every env step: ``import_hdf5``) and
    ``env_steps`` otherwise (also while the dataset is not known yet).

    Args:
        cfg: the recipe's config.
        meta: the dataset's meta; None: the dataset is not known yet.

    Returns:
        The window starts per dataset row.

    Raises:
        ValueError: if ``train.epoch_unit`` is not one of ``EPOCH_UNITS``.
    """
    unit = cfg.train.epoch_unit
    if unit not in EPOCH_UNITS:
        raise ValueError(f"train.epoch_unit must be one of {EPOCH_UNITS}, got {unit!r}.")
    if unit == "auto":
        imported = (meta.extra if meta is not None else {}).get("import", {})
        unit = "model_steps" if imported.get("every_phase") else "env_steps"
    return cfg.dataset.frame_skip if unit == "env_steps" else 1


def offline_loop_config(
    cfg: DictConfig, meta: DatasetMeta | None = None, device: torch.device | None = None
) -> OfflineLoopConfig:
    """The loop settings of ``cfg.train`` for a dataset of ``meta``, on ``device``.

    Checked here, so a bad value fails at start; the epoch size of ``train.epochs`` comes from
    the training windows, in ``OfflineLoop``, counted per ``epoch_window_offsets``.

    Args:
        cfg: the recipe's config.
        meta: the dataset's meta; None: the dataset is not known yet.
        device: the device trained on (``train.check_every=auto`` follows it); None: CPU.

    Returns:
        The loop settings.
    """
    t = cfg.train
    return OfflineLoopConfig(
        steps=t.steps,
        epochs=t.epochs,
        log_every=t.log_every,
        checkpoint_every=t.checkpoint_every,
        grad_clip=t.grad_clip,
        progress=cfg.progress,
        lr_schedule=t.lr_schedule,
        warmup_steps=t.warmup_steps,
        warmup_fraction=t.warmup_fraction,
        schedule_interval=t.schedule_interval,
        precision=t.precision,
        # runs saved before the key have none: auto
        check_every=loss_check_every(
            t.get("check_every", "auto"), t.log_every, device or torch.device("cpu")
        ),
        window_offsets=epoch_window_offsets(cfg, meta),
        keep_checkpoints=t.keep_checkpoints,
    )


def make_offline_loop(
    cfg: DictConfig,
    loop_config: OfflineLoopConfig,
    loss: LossModule,
    optimizer: torch.optim.Optimizer,
    buffer: TensorDictReplayBuffer,
    out: Path,
    device: torch.device,
    action_normalizer: ActionNormalizer | None = None,
    dataset_meta: DatasetMeta | None = None,
    ranks: Ranks = SINGLE,
) -> OfflineLoop:
    """The offline loop checkpointing to ``out``; writes config.yaml unless resuming (rank 0
    alone under ``torchrun``, which alone logs).

    The loop runs ``loop_config`` and logs per ``cfg.logger``; the checkpoint's identity is the
    recipe, env and model size, and it holds the action statistics the model trains with.

    Args:
        cfg: the recipe's config.
        loop_config: the loop settings; the epoch unit is resolved for the dataset of
            ``dataset_meta`` when given.
        loss: the loss trained.
        optimizer: the optimizer.
        buffer: the replay buffer of training windows.
        out: the run folder.
        device: the device the loop trains on.
        action_normalizer: the action statistics the model trains with (a resumed run must have
            the same, and ``tcwm-evaluate`` plans with them); None: raw actions.
        dataset_meta: the dataset's meta.
        ranks: this process's ranks (``start_run``'s).

    Returns:
        The offline loop.
    """
    if ranks.main:
        out.mkdir(parents=True, exist_ok=True)
    if ranks.main and not cfg.resume:
        (out / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    if dataset_meta is not None:
        loop_config = replace(loop_config, window_offsets=epoch_window_offsets(cfg, dataset_meta))
    return OfflineLoop(
        loss,
        buffer,
        optimizer,
        loop_config,
        out,
        run_logger(cfg, out, resume=cfg.resume) if ranks.main else None,
        meta={
            "recipe": cfg.recipe,
            "env": cfg.env,
            "model": cfg.model.name,
            # None (raw actions) is stored too, so resuming either way round is refused
            NORMALIZER_META: None if action_normalizer is None else action_normalizer.to_dict(),
        },
        device=device,
        ranks=ranks,
    )


def finished_report(loop: OfflineLoop, out: Path) -> dict | None:
    """The report of a finished run that ``resume=true`` found already evaluated.

    Args:
        loop: the training loop, after ``run``.
        out: the run folder.

    Returns:
        The run's ``eval.json`` when ``loop.run`` found the run at its end and the folder holds
        the evaluation that followed training (written last, atomically); None otherwise: what
        follows training is still to do.
    """
    report = out / "eval.json"
    if not (loop.resumed_finished and report.is_file()):
        return None
    print(f"[resume] {out} is already trained and evaluated: {report} stands.")
    return json.loads(report.read_text())


def evaluate_and_report(
    cfg: DictConfig,
    world_model: LatentWorldModel,
    dataset: OfflineDataset,
    loop: OfflineLoop,
    last: dict[str, float],
    out: Path,
    seconds: dict[str, float],
) -> dict:
    """Run the protocol, write ``eval.json`` and print one line.

    ``eval.json`` holds the report with the training summary and ``seconds``; the line gives
    the planner's success next to the random policy's.

    Args:
        cfg: the recipe's config.
        world_model: the trained world model.
        dataset: the offline dataset.
        loop: the training loop (its history, updates and meta).
        last: the final training metrics.
        out: the run folder.
        seconds: name -> seconds, e.g. dataset and training times.

    Returns:
        The report written to ``eval.json``.
    """
    report = evaluate_planner(
        cfg, world_model, dataset, out, loop.history, normalizer_from_meta(loop.meta)
    )
    report["train_updates"], report["final_train"] = loop.num_updates, last
    report.update({f"{k}_s": round(v, 3) for k, v in seconds.items()})
    write_json_atomic(out / "eval.json", report)  # written last: finished_report trusts it
    planner, random = report["planner"], report["random"]
    print(
        f"[{cfg.recipe}] {cfg.env} (model={cfg.model.name}): success "
        f"{100 * planner['success_rate']:.0f}% (95% CI {100 * planner['ci_low']:.0f}-"
        f"{100 * planner['ci_high']:.0f}%) over {planner['episodes']} episodes; random policy "
        f"{100 * random['success_rate']:.0f}%; {1000 * planner['median_plan_s']:.0f} ms per "
        f"plan, {planner['solves_per_episode']:g} plans per episode. Outputs in {out}"
    )
    return report
