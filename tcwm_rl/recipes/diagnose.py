"""Planning-reliability diagnostics of a trained run: its world model on real trajectories
(open-loop rollout error over horizons, action sensitivity, collapse, memory, goal-distance
quality; in goal envs reset to dataset states, counterfactual interventions and the planner's
exploitation gap), one report.

    tcwm-diagnose run=runs/lewm/tworoom-cpu-s1
    tcwm-diagnose run=runs/tdmpc/dmc_cartpole-swingup-state-s1 horizon=5 episodes=16
    tcwm-diagnose run=runs/lewm/tworoom-cpu-s1 dataset=runs/datasets/tworoom-random  # shifted data

``run=`` is a run folder of any recipe: a goal recipe's (``tcwm-lewm``, ``tcwm-tcwm``) is
diagnosed on its dataset's held-out episodes (its true ``proprio`` for the goal-distance
check), or with ``dataset=`` on every episode of another dataset of its env (shifted data:
another behaviour policy's; a dataset of another env, image size or frame skip is a named
error), a ``tcwm-tdmpc`` run on the newest complete episodes of its checkpoint's replay
buffer. A goal run trained with ``model.dynamics_ensemble=K`` also has its planner measured
with ``uncertainty_penalty=`` ``penalty=`` (default 1). ``episodes=`` caps the trajectories
(default 32), ``horizon=`` sets the longest open-loop horizon (default: the run's planning
horizon), ``tasks=`` the goal tasks of the exploitation gap (default 50), ``out=`` the
report's folder (default ``<run>/diagnostics``): ``report.md``, ``report.json``,
``rollout_error.png`` (and ``calibration.png`` for an ensemble).
"""

from __future__ import annotations

import resource
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from torchrl.checkpoint import Checkpoint

from tcwm_rl.data import DEFAULT_TRAJ_KEY, ActionNormalizer, DatasetError, OfflineDataset
from tcwm_rl.diagnostics.exploitation import PLAN_SEED, ExploitationGap, exploitation_gap
from tcwm_rl.diagnostics.interventions import InterventionError, intervention_error
from tcwm_rl.diagnostics.report import EnvChecks, diagnose, timed, write_report
from tcwm_rl.diagnostics.rollouts import random_pair_distance
from tcwm_rl.envs import make_goal_gym_env
from tcwm_rl.envs.multitask import is_multitask
from tcwm_rl.models import LatentWorldModel
from tcwm_rl.modules import DynamicsEnsemble
from tcwm_rl.recipes.config import ConfigError, check_output_folder
from tcwm_rl.recipes.goal import GOAL_RECIPES
from tcwm_rl.utils import CheckpointError, find_checkpoint

ENCODE_CHUNK = 256  # frames encoded per call


@dataclass
class Trajectories:
    """A run's model and the data it is diagnosed on.

    Attributes:
        world_model: the run's model, its checkpoint's weights loaded.
        latents: the encoded trajectories ``[N, T, Z]``.
        actions: their actions ``[N, T, A]``, as the model takes them.
        states: their true states ``[N, T, S]`` (goal recipes' ``proprio``), or None.
        horizon: the run's planning horizon.
        config: the run's config.
        source: where the trajectories come from, in words.
        env_checks: the diagnostics run in the real env (goal runs), or why each is skipped.
    """

    world_model: LatentWorldModel
    latents: torch.Tensor
    actions: torch.Tensor
    states: torch.Tensor | None
    horizon: int
    config: DictConfig
    source: str
    env_checks: EnvChecks = field(default_factory=EnvChecks)


@torch.no_grad()
def encode(world_model: LatentWorldModel, steps: TensorDictBase) -> torch.Tensor:
    """``encode_obs`` of the encoder's keys of ``[N, T]`` steps, in chunks -> ``[N, T, Z]``
    (TC-WM's encoder reads ``pixels`` and ``proprio``, LeWM's ``pixels``, TD-MPC's its
    observation)."""
    flat = steps.select(*world_model.encoder.in_keys).reshape(-1)
    latents = [
        world_model.encode_obs(*(part.get(k) for k in world_model.encoder.in_keys))
        for part in flat.split(ENCODE_CHUNK)
    ]
    return torch.cat(latents).reshape(*steps.shape[:2], -1)


def _common_length(episodes: list[TensorDictBase], needed: int, what: str) -> list[TensorDictBase]:
    """The episodes of at least ``needed`` steps, cut to the shortest of them."""
    long = [e for e in episodes if e.shape[0] >= needed]
    if len(long) < 2:
        raise ConfigError(
            f"diagnose: {what} has {len(long)} trajectories of {needed} or more steps (the "
            f"model's history plus the horizon); it needs 2. Lower horizon= or collect longer "
            "episodes."
        )
    length = min(e.shape[0] for e in long)
    return [e[:length] for e in long]


@dataclass
class GoalRun:
    """A goal recipe's run loaded for diagnosis.

    Attributes:
        config: the run's config.
        dataset: the dataset it trained on.
        world_model: its model, the newest checkpoint's weights loaded, in eval mode.
        normalizer: the action statistics it plans with (None: raw actions).
    """

    config: DictConfig
    dataset: OfflineDataset
    world_model: LatentWorldModel
    normalizer: ActionNormalizer | None


def load_goal_run(run_dir: Path) -> GoalRun:
    """A ``tcwm-lewm`` / ``tcwm-tcwm`` run folder's config, dataset, model and action statistics."""
    from tcwm_rl.recipes.evaluate import load_action_normalizer, load_run_config, load_world_model
    from tcwm_rl.recipes.goal import prepare_dataset

    cfg = load_run_config(run_dir, [])
    dataset = prepare_dataset(cfg, collect=False)
    world_model = load_world_model(cfg, run_dir, dataset).eval()
    return GoalRun(cfg, dataset, world_model, load_action_normalizer(cfg, run_dir))


def goal_run(
    run_dir: Path,
    episodes: int,
    horizon: int | None,
    penalty: float = 1.0,
    dataset_dir: Path | None = None,
    out: Path | None = None,
    tasks: int = 50,
) -> Trajectories:
    """A goal recipe's model on its dataset's held-out episodes (all, if none is held out), or
    on every episode of another dataset of its env (``dataset_dir``: shifted data, e.g. another
    behaviour policy's); the planner's exploitation gap on ``tasks`` goal tasks, an
    ensemble's also with ``uncertainty_penalty=penalty``; the memory check's goal evaluations
    write under ``out`` (None: not run)."""
    from tcwm_rl.recipes.goal import load_checked_dataset

    loaded = load_goal_run(run_dir)
    cfg, world_model, normalizer = loaded.config, loaded.world_model, loaded.normalizer
    dataset, held = loaded.dataset, loaded.dataset.split(cfg.dataset.holdout)[1]
    if dataset_dir is not None:  # DatasetError naming what differs from the run's env
        dataset = load_checked_dataset(cfg, dataset_dir)
        held = dataset.episode_ids()
    ids = held if len(held) >= 2 else dataset.episode_ids()
    horizon = horizon or int(cfg.planner.horizon)
    chosen = [dataset.episode(int(i)) for i in ids[:episodes]]
    chosen = _common_length(chosen, world_model.history + horizon, f"{run_dir}'s dataset")
    steps = torch.stack(chosen)
    actions = steps["action"].float()
    if normalizer is not None:
        actions = normalizer.normalize(actions)
    states = steps["proprio"].float() if "proprio" in steps else None
    kind = "held-out " if len(held) >= 2 and dataset_dir is None else ""
    source = f"{len(chosen)} {kind}episodes of {dataset_dir or 'its dataset'}"
    latents, seconds = encode(world_model, steps), {}
    with timed(seconds, "interventions"):
        probes = interventions(cfg, dataset, world_model, steps, latents, actions, normalizer)
    with timed(seconds, "exploitation gap"):
        gap = exploitation(cfg, dataset, world_model, normalizer, count=tasks)
    penalised: tuple[float, ExploitationGap | str] | str = "skipped: the dynamics is no ensemble"
    if isinstance(world_model.dynamics.module, DynamicsEnsemble):
        with timed(seconds, "penalised gap"):
            gap_p = exploitation(cfg, dataset, world_model, normalizer, penalty, tasks)
        penalised = (penalty, gap_p)
    memory = "skipped: no output folder"
    if out is not None:
        with timed(seconds, "memory"):
            memory = memory_success(cfg, dataset, world_model, normalizer, out / "memory")
    checks = EnvChecks(probes, gap, penalised, memory, seconds)
    return Trajectories(world_model, latents, actions, states, horizon, cfg, source, checks)


def observation(obs: dict, prefix: str = "") -> TensorDict:
    """A goal env's observation (``pixels`` ``[H, W, 3]``, ``proprio``; ``prefix="goal_"``: its
    goal's) as the encoder's ``pixels`` ``[3, H, W]`` and ``proprio``."""
    # a copy: a renderer may hand back a flipped view (Reacher's), which torch cannot wrap
    pixels = torch.from_numpy(np.ascontiguousarray(obs[f"{prefix}pixels"])).permute(2, 0, 1)
    return TensorDict(
        {"pixels": pixels, "proprio": torch.as_tensor(obs[f"{prefix}proprio"]).float()}
    )


def run_plan(
    env: gymnasium.Env, state: Any, goal_state: Any, blocks: torch.Tensor, frame_skip: int
) -> list[TensorDict]:
    """Reset the env to ``state`` (and its goal) and run each action block of ``blocks``
    ``[H, frame_skip * A]``; the observation at the start and after each block."""
    obs, _ = env.reset(options={"state": np.asarray(state), "goal_state": np.asarray(goal_state)})
    seen = [observation(obs)]
    for block in blocks:
        for action in block.reshape(frame_skip, -1).numpy():
            obs, *_ = env.step(action)
        seen.append(observation(obs))
    return seen


def interventions(
    cfg: DictConfig,
    dataset: OfflineDataset,
    world_model: LatentWorldModel,
    steps: TensorDictBase,
    latents: torch.Tensor,
    actions: torch.Tensor,
    normalizer: ActionNormalizer | None,
    probes: int = 64,
) -> InterventionError | str:
    """Counterfactual probes of a goal run: from ``probes`` dataset states (each with its real
    past window), the logged action block and a uniformly random one executed in the env
    reset to the state, their encoded outcomes against the model's predictions."""
    from tcwm_rl.recipes.goal import env_options

    if "state" not in steps:
        return "skipped: the dataset stores no env state to reset to"
    env = make_goal_gym_env(cfg.env, image_size=cfg.model.image_size, **env_options(cfg))
    meta, history = dataset.meta, world_model.history
    generator = torch.Generator().manual_seed(0)
    n, t_len = steps.shape
    rows = torch.randint(n, (probes,), generator=generator)
    cols = torch.randint(history - 1, t_len - 1, (probes,), generator=generator)
    raw_logged = steps["action"][rows, cols].float()
    low, high = float(meta.action_low), float(meta.action_high)
    raw_random = low + (high - low) * torch.rand(raw_logged.shape, generator=generator)
    outcomes = []
    for raw in (raw_logged, raw_random):
        seen = [
            run_plan(env, steps["state"][r, c], steps["state"][r, c], a[None], meta.frame_skip)[-1]
            for r, c, a in zip(rows, cols, raw, strict=True)
        ]
        outcomes.append(encode(world_model, torch.stack(seen)[:, None])[:, 0])
    env.close()
    model_actions = [
        normalizer.normalize(a) if normalizer is not None else a for a in (raw_logged, raw_random)
    ]
    window = cols[:, None] + torch.arange(-(history - 1), 1)
    return intervention_error(
        world_model,
        latents[rows[:, None], window],
        actions[rows[:, None], window[:, :-1]],
        *model_actions,
        *outcomes,
        random_pair_distance(latents),
    )


def exploitation(
    cfg: DictConfig,
    dataset: OfflineDataset,
    world_model: LatentWorldModel,
    normalizer: ActionNormalizer | None,
    penalty: float | None = None,
    count: int = 50,
) -> ExploitationGap | str:
    """The planner's plans against random plans on ``count`` of the run's goal tasks (LeWM's
    protocol's): each plan's predicted goal cost against the goal cost of executing it in the
    env. ``penalty``: the planner's ``uncertainty_penalty`` (None: the run's own); the gap
    is always of the plain goal cost."""
    from tcwm_rl.recipes.goal import (
        block_dim,
        build_goal_cost,
        build_goal_planner,
        env_options,
        goal_tasks,
    )

    tasks = goal_tasks(cfg, dataset)[:count]
    if len(tasks) < 2:
        return "skipped: fewer than 2 goal tasks in the dataset"
    planning = cfg if penalty is None else OmegaConf.merge(cfg, {"uncertainty_penalty": penalty})
    planner = build_goal_planner(planning, world_model, block_dim(dataset), normalizer)
    torch.manual_seed(PLAN_SEED)  # every planner compared plans on the same noise
    goal_cost = build_goal_cost(OmegaConf.merge(cfg, {"uncertainty_penalty": 0.0}), world_model)
    env = make_goal_gym_env(cfg.env, image_size=cfg.model.image_size, **env_options(cfg))
    meta, generator = dataset.meta, torch.Generator().manual_seed(1)
    paths: dict[str, list] = {"planned": [], "random": []}
    starts, goals = [], []
    for task in tasks:
        obs, _ = env.reset(options={"state": task.start_state, "goal_state": task.goal_state})
        starts.append(observation(obs))
        goals.append(observation(obs, "goal_"))
    start, goal = torch.stack(starts), torch.stack(goals)
    td = TensorDict(
        {**start.to_dict(), **{f"goal_{k}": v for k, v in goal.items()}},
        batch_size=[len(tasks)],
    )
    td.set("is_init", torch.ones(len(tasks), dtype=torch.bool))
    planner.reset()
    planner.plan(td)  # every task in one batch
    for task, plan in zip(tasks, planner.warm_start_mean, strict=True):  # [H, A] each
        raw_random = float(meta.action_low) + float(
            meta.action_high - meta.action_low
        ) * torch.rand(plan.shape, generator=generator)
        plans = {
            "planned": (plan, normalizer.denormalize(plan) if normalizer is not None else plan),
            "random": (
                normalizer.normalize(raw_random) if normalizer is not None else raw_random,
                raw_random,
            ),
        }
        for name, (model_plan, raw_plan) in plans.items():
            seen = run_plan(env, task.start_state, task.goal_state, raw_plan, meta.frame_skip)
            real = encode(world_model, torch.stack(seen)[None])[0]  # [H + 1, Z]
            imagined = world_model.rollout(real[:1], model_plan[None])[0]
            paths[name].append((imagined, real, model_plan))
    env.close()
    context = TensorDict(
        {"goal_latent": encode(world_model, goal[:, None])[:, 0], "goal_proprio": goal["proprio"]},
        batch_size=[len(tasks)],
    )
    stacked = {
        k: tuple(torch.stack(parts) for parts in zip(*v, strict=True)) for k, v in paths.items()
    }
    return exploitation_gap(goal_cost, context, stacked["planned"], stacked["random"])


def memory_success(
    cfg: DictConfig,
    dataset: OfflineDataset,
    world_model: LatentWorldModel,
    normalizer: ActionNormalizer | None,
    out: Path,
    episodes: int = 16,
) -> tuple[float, float] | str:
    """The goal protocol's success from the current frame alone (``eval.history=1``) and from
    the model's whole window, ``episodes`` tasks each (their outputs under ``out``)."""
    from tcwm_rl.recipes.goal import evaluate_planner

    if world_model.history == 1:
        return "skipped: a Markov model (history 1)"
    rates = []
    for history in (1, world_model.history):
        changed = {"eval": {"history": history, "episodes": episodes, "videos": 0}}
        report = evaluate_planner(
            OmegaConf.merge(cfg, changed),
            world_model,
            dataset,
            out / f"history-{history}",
            action_normalizer=normalizer,
        )
        rates.append(float(report["planner"]["success_rate"]))
    return rates[0], rates[1]


def tdmpc_run(
    run_dir: Path, episodes: int, horizon: int | None, penalty: float = 1.0, tasks: int = 50
) -> Trajectories:
    """A TD-MPC run's model on the newest complete episodes of its replay buffer; in a
    dm_control env also interventions and the planner's exploitation gap on ``tasks`` states
    its planner visits (``recipes/diagnose_online.py``), an ensemble's also with
    ``uncertainty_penalty=penalty``."""
    from tcwm_rl.recipes import tdmpc
    from tcwm_rl.recipes.diagnose_online import online_env_checks

    cfg = OmegaConf.load(run_dir / "config.yaml")
    overrides = {"output_dir": str(run_dir), "eval_only": True, "resume": False}
    cfg = OmegaConf.merge(cfg, {**overrides, "progress": False, "train": {"video_episodes": 0}})
    if len(tdmpc.observation_keys(cfg)) != 1 or is_multitask(cfg.env):
        raise ConfigError(
            f"diagnose: a TD-MPC run of one observation key and one task, got obs={cfg.obs} "
            f"env={cfg.env}."
        )
    loop = tdmpc.build(cfg)
    loop.checkpoints.load({"updater", "replay_buffer"})
    world_model = loop.updater.loss.world_model.eval()
    rows = loop.buffer.storage[: len(loop.buffer)]
    ids = rows.get(DEFAULT_TRAJ_KEY)
    done = rows.get(("next", "done")).reshape(-1)
    ends = torch.nonzero(done).squeeze(-1).tolist()  # the last step of each complete episode
    chosen = [rows[: end + 1][ids[: end + 1] == ids[end]] for end in ends[-episodes:]]
    horizon = horizon or int(cfg.planner.horizon)
    chosen = _common_length(chosen, world_model.history + horizon, f"{run_dir}'s replay buffer")
    steps = torch.stack(chosen)
    latents = encode(world_model, steps)
    source = f"the newest {len(chosen)} complete episodes of the replay buffer"
    agent_steps = Checkpoint.read_component(find_checkpoint(run_dir), "loop")["agent_steps"]
    key = tdmpc.observation_keys(cfg)[0]
    scale = random_pair_distance(latents)
    checks = online_env_checks(cfg, loop, key, int(agent_steps), scale, penalty, tasks)
    if isinstance(checks, str):
        checks = EnvChecks(*[checks] * 4)
    return Trajectories(
        world_model, latents, steps["action"].float(), None, horizon, cfg, source, checks
    )


def load(
    run_dir: Path,
    episodes: int = 32,
    horizon: int | None = None,
    penalty: float = 1.0,
    dataset_dir: Path | None = None,
    out: Path | None = None,
    tasks: int = 50,
) -> Trajectories:
    """The run's model and trajectories, by its recipe (torch at the run's ``num_threads``).

    Args:
        run_dir: a run folder (config.yaml and a checkpoint).
        episodes: the most trajectories.
        horizon: the longest open-loop horizon; None: the run's planning horizon.
        penalty: the ``uncertainty_penalty`` an ensemble's planner is also measured with.
        dataset_dir: a goal run: another dataset of its env to diagnose on; None: its own.
        out: the report's folder (a goal run's memory check writes its evaluations there).
        tasks: a goal run: the goal tasks its planner's exploitation gap is measured on.

    Returns:
        The model and data.

    Raises:
        ConfigError: if ``run_dir`` has no config.yaml, or its data is too short.
        CheckpointError: if it has no checkpoint.
    """
    path = run_dir / "config.yaml"
    if not path.is_file():
        raise ConfigError(
            f"diagnose: {path} does not exist; run= must be a recipe's output folder."
        )
    find_checkpoint(run_dir)  # CheckpointError naming the folder when there is none
    run_cfg = OmegaConf.load(path)
    recipe = run_cfg.get("recipe")
    torch.set_num_threads(int(run_cfg.get("num_threads") or torch.get_num_threads()))  # the run's
    if recipe in GOAL_RECIPES:
        return goal_run(run_dir, episodes, horizon, penalty, dataset_dir, out, tasks)
    if dataset_dir is not None:
        raise ConfigError(
            "diagnose: dataset= takes another dataset of a goal run's env (tcwm-lewm, tcwm-tcwm); "
            "a TD-MPC run is diagnosed on its replay buffer."
        )
    return tdmpc_run(run_dir, episodes, horizon, penalty, tasks)


def run(
    run_dir: Path,
    out: Path | None = None,
    episodes: int = 32,
    horizon: int | None = None,
    penalty: float = 1.0,
    dataset_dir: Path | None = None,
    tasks: int = 50,
) -> Path:
    """Diagnose ``run_dir`` and write the report.

    Args:
        run_dir: the run folder.
        out: the report's folder; None: ``<run_dir>/diagnostics``.
        episodes: the most trajectories.
        horizon: the longest open-loop horizon; None: the run's planning horizon.
        penalty: the ``uncertainty_penalty`` an ensemble's planner is also measured with.
        dataset_dir: a goal run: another dataset of its env to diagnose on; None: its own.
        tasks: a goal run: the goal tasks its planner's exploitation gap is measured on.

    Returns:
        The report's Markdown file.
    """
    out = out or run_dir / "diagnostics"
    check_output_folder(out, "out")
    start = time.perf_counter()
    torch.manual_seed(0)
    data = load(run_dir, episodes, horizon, penalty, dataset_dir, out, tasks)
    report = diagnose(
        data.world_model,
        data.latents,
        data.actions,
        data.horizon,
        data.states,
        proprio=data.states,  # goal runs' states are their proprio
        env_checks=data.env_checks,
    )
    title = f"Diagnostics of {run_dir.name} ({data.source})"
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    cost = {"wall_s": round(time.perf_counter() - start, 1), "peak_rss_mb": round(peak_kib / 1024)}
    if not isinstance(data.env_checks, str):
        cost["stage_s"] = data.env_checks.seconds
    return write_report(report, out, title, OmegaConf.to_yaml(data.config), cost)


def main(argv: list[str] | None = None) -> None:
    """``tcwm-diagnose run=DIR [dataset=DIR] [out=DIR] [episodes=N] [horizon=H] [penalty=BETA]
    [tasks=N]``."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__)
        return
    args = dict(a.partition("=")[::2] for a in argv)
    known = {"run", "dataset", "out", "episodes", "horizon", "penalty", "tasks"}
    unknown = sorted(set(args) - known)
    try:
        if unknown or "run" not in args:
            raise ConfigError(
                "diagnose: takes run=DIR [dataset=DIR] [out=DIR] [episodes=N] [horizon=H] "
                f"[penalty=BETA] [tasks=N], got {argv}."
            )
        path = run(
            Path(args["run"]),
            Path(args["out"]) if "out" in args else None,
            int(args.get("episodes", 32)),
            int(args["horizon"]) if "horizon" in args else None,
            float(args.get("penalty", 1.0)),
            Path(args["dataset"]) if "dataset" in args else None,
            int(args.get("tasks", 50)),
        )
    except (ConfigError, CheckpointError, DatasetError, ValueError) as err:
        sys.stderr.write(f"tcwm-diagnose: {err}\n")
        raise SystemExit(2) from None
    print(path.read_text())


if __name__ == "__main__":
    main()
