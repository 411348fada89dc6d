"""Pieces shared by the goal-reaching recipes (``recipes/lewm.py`` and
``recipes/evaluate.py``): the dataset folder of a config, the world model of a config, the
CEM goal planner and the evaluation protocol run."""

from __future__ import annotations

from pathlib import Path

import torch
from omegaconf import DictConfig

from tcwm_rl.data import (
    OfflineDataset,
    collect_dataset,
    default_dataset_dir,
    load_dataset,
    read_meta,
)
from tcwm_rl.envs import make_goal_gym_env
from tcwm_rl.loops import RandomBlockPolicy, run_goal_evaluation, sample_goal_tasks
from tcwm_rl.models import LatentWorldModel, LeWMModelSize, make_lewm_world_model
from tcwm_rl.planners import GoalLatentCost, LatentMPC


def dataset_dir(cfg: DictConfig) -> Path:
    """``cfg.dataset.path``, or the default folder named after the dataset settings."""
    if cfg.dataset.path is not None:
        return Path(cfg.dataset.path)
    d = cfg.dataset
    return default_dataset_dir(cfg.env, cfg.model.image_size, d.frame_skip, d.episodes, d.seed)


def prepare_dataset(cfg: DictConfig, collect: bool = True) -> OfflineDataset:
    """Load the config's dataset (collecting it first when the folder does not hold a
    complete one and ``collect``), checked against the env, image size, frame skip and the
    training window / goal offset."""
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
        )
    offset_steps = cfg.eval.goal_offset // cfg.dataset.frame_skip
    return load_dataset(
        path,
        expect={
            "env": cfg.env,
            "image_size": cfg.model.image_size,
            "frame_skip": cfg.dataset.frame_skip,
        },
        min_episode_steps=max(cfg.model.history + 1, offset_steps + 1),
    )


def build_lewm_world_model(cfg: DictConfig, action_dim: int) -> LatentWorldModel:
    size = LeWMModelSize(**{k: v for k, v in cfg.model.items() if k != "name"})
    return make_lewm_world_model(action_dim, size)


def build_goal_planner(
    cfg: DictConfig, world_model: LatentWorldModel, action_dim: int
) -> LatentMPC:
    """``cfg.planner`` (CEM by default) toward the goal image's latent, encoded once per
    episode."""
    return LatentMPC(
        world_model,
        GoalLatentCost(),
        action_dim,
        goal_keys={"pixels": "goal_pixels"},
        **cfg.planner,
    )


def evaluate_planner(
    cfg: DictConfig,
    world_model: LatentWorldModel,
    dataset: OfflineDataset,
    out_dir: Path,
    train_history: list[dict[str, float]] | None = None,
) -> dict:
    """LeWM's protocol on the dataset's held-out episodes for the planner and a random
    policy; writes eval.json, summary.png and videos under ``out_dir``."""
    _, held_out = dataset.split(cfg.dataset.holdout)
    meta = dataset.meta
    block_dim = meta.action_dim * meta.frame_skip
    tasks = sample_goal_tasks(
        dataset, held_out, cfg.eval.episodes, cfg.eval.goal_offset, seed=cfg.eval.seed
    )
    world_model.eval()
    with torch.no_grad():
        report = run_goal_evaluation(
            lambda: make_goal_gym_env(cfg.env, image_size=cfg.model.image_size),
            tasks,
            build_goal_planner(cfg, world_model, block_dim),
            RandomBlockPolicy(block_dim, meta.action_low, meta.action_high),
            meta.frame_skip,
            out_dir,
            budget=cfg.eval.budget,
            num_envs=cfg.eval.num_envs,
            num_videos=cfg.eval.videos,
            train_history=train_history,
            title=f"{cfg.env} ({cfg.model.name})",
            device=next(world_model.parameters()).device,
        )
    return {"env": cfg.env, "model": cfg.model.name, **report}
