"""LeWM recipe: a goal-conditioned JEPA world model trained offline from pixel/action
trajectories (next-embedding MSE + SIGReg), then goal-image planning with CEM.

    python recipes/lewm.py                                   # TwoRoom, CPU scale
    python recipes/lewm.py env=tworoom train.steps=3000 seed=2
    python recipes/lewm.py model=paper device=cuda dataset.path=DIR

Every setting is in configs/lewm/ (see configs/lewm/config.yaml). The dataset folder is
collected first when it does not hold a complete dataset (``recipes/collect.py`` does the
same step alone). Writes config.yaml, CSV metrics, checkpoint.pt, eval.json, a summary
figure and episode videos to the output folder.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from tcwm_rl.config import compose_config, resolve_device
from tcwm_rl.data import (
    collect_dataset,
    default_dataset_dir,
    load_dataset,
    make_window_buffer,
    read_meta,
)
from tcwm_rl.envs import make_goal_gym_env
from tcwm_rl.loops import (
    OfflineLoop,
    OfflineLoopConfig,
    RandomBlockPolicy,
    evaluate_goal_reaching,
    make_logger,
    plot_goal_eval,
    sample_goal_tasks,
)
from tcwm_rl.models import LatentWorldModel, LeWMModelSize, make_lewm_world_model
from tcwm_rl.objectives import JEPALoss, SIGReg
from tcwm_rl.planners import GoalLatentCost, LatentMPC

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs" / "lewm"


def output_dir(cfg: DictConfig) -> Path:
    if cfg.output_dir is not None:
        return Path(cfg.output_dir)
    return Path("runs") / "lewm" / f"{cfg.env}-{cfg.model.name}-s{cfg.seed}"


def dataset_dir(cfg: DictConfig) -> Path:
    if cfg.dataset.path is not None:
        return Path(cfg.dataset.path)
    d = cfg.dataset
    return default_dataset_dir(cfg.env, cfg.model.image_size, d.frame_skip, d.episodes, d.seed)


def ensure_dataset(cfg: DictConfig) -> Path:
    """Collect the dataset unless the folder already holds a complete one."""
    path = dataset_dir(cfg)
    if not (path / "meta.json").exists() or not read_meta(path).complete:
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
    return path


def build_world_model(cfg: DictConfig, action_dim: int) -> LatentWorldModel:
    size = LeWMModelSize(**{k: v for k, v in cfg.model.items() if k != "name"})
    return make_lewm_world_model(action_dim, size)


def build_planner(cfg: DictConfig, world_model: LatentWorldModel, action_dim: int) -> LatentMPC:
    """CEM toward the goal image's latent (encoded once per episode)."""
    return LatentMPC(
        world_model,
        GoalLatentCost(),
        action_dim,
        goal_keys={"pixels": "goal_pixels"},
        **cfg.planner,
    )


def run(cfg: DictConfig) -> dict:
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.num_threads)
    device = resolve_device(cfg.device)
    out = output_dir(cfg)
    if cfg.resume and not (out / "checkpoint.pt").is_file():
        raise FileNotFoundError(
            f"resume=true but '{out / 'checkpoint.pt'}' does not exist; run without resume or "
            "set output_dir to the folder of the run to continue."
        )
    window = cfg.model.history + 1
    offset_steps = cfg.eval.goal_offset // cfg.dataset.frame_skip
    dataset = load_dataset(
        ensure_dataset(cfg),
        expect={
            "env": cfg.env,
            "image_size": cfg.model.image_size,
            "frame_skip": cfg.dataset.frame_skip,
        },
        min_episode_steps=max(window, offset_steps + 1),
    )
    train_eps, held_out = dataset.split(cfg.dataset.holdout)
    block_dim = dataset.meta.action_dim * dataset.meta.frame_skip
    world_model = build_world_model(cfg, block_dim).to(device)
    loss = JEPALoss(
        world_model,
        sigreg_weight=cfg.loss.sigreg_weight,
        sigreg=SIGReg(cfg.loss.num_projections, cfg.loss.num_knots),
    )
    optimizer = torch.optim.AdamW(loss.parameters(), **cfg.optim)
    out.mkdir(parents=True, exist_ok=True)
    if not cfg.resume:
        (out / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    loop = OfflineLoop(
        loss,
        make_window_buffer(dataset.rows_of(train_eps), window, cfg.batch_size),
        optimizer,
        OfflineLoopConfig(
            steps=cfg.train.steps,
            log_every=cfg.train.log_every,
            checkpoint_every=cfg.train.checkpoint_every,
            grad_clip=cfg.train.grad_clip,
            progress=cfg.progress,
        ),
        out,
        make_logger(cfg.logger.backend, out, "logs", cfg.logger.wandb_mode, cfg.logger.project),
        meta={"recipe": "lewm", "env": cfg.env, "model": cfg.model.name},
        device=device,
    )
    last = loop.run(resume=cfg.resume)

    world_model.eval()
    tasks = sample_goal_tasks(
        dataset, held_out, cfg.eval.episodes, cfg.eval.goal_offset, seed=cfg.eval.seed
    )

    def make_env():
        return make_goal_gym_env(cfg.env, image_size=cfg.model.image_size)

    common = dict(frame_skip=dataset.meta.frame_skip, budget=cfg.eval.budget)
    planned = evaluate_goal_reaching(
        make_env,
        tasks,
        build_planner(cfg, world_model, block_dim),
        num_envs=cfg.eval.num_envs,
        video_dir=out / "videos",
        num_videos=cfg.eval.videos,
        **common,
    )
    baseline = evaluate_goal_reaching(
        make_env,
        tasks,
        RandomBlockPolicy(block_dim, dataset.meta.action_low, dataset.meta.action_high),
        num_envs=cfg.eval.num_envs,
        **common,
    )
    report = {
        "env": cfg.env,
        "model": cfg.model.name,
        "train_updates": loop.num_updates,
        "final_train": last,
        "lewm": planned.summary(),
        "random": baseline.summary(),
    }
    (out / "eval.json").write_text(json.dumps(report, indent=1))
    plot_goal_eval(loop.history, planned, baseline, out / "summary.png", title=f"LeWM {cfg.env}")
    low, high = planned.confidence_interval
    print(
        f"[lewm] {cfg.env} (model={cfg.model.name}): success {100 * planned.success_rate:.0f}% "
        f"(95% CI {100 * low:.0f}-{100 * high:.0f}%) over {len(tasks)} episodes; random policy "
        f"{100 * baseline.success_rate:.0f}%; {1000 * planned.median_plan_seconds:.0f} ms per "
        f"plan. Outputs in {out}"
    )
    return report


def main(argv: list[str] | None = None) -> None:
    run(compose_config(CONFIG_DIR, "config", sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    main()
