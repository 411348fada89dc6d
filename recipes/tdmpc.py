"""TD-MPC2 recipe: online model-based RL with MPPI planning in a learned latent space.

    python recipes/tdmpc.py env=dmc/cartpole-swingup steps=100000 seed=1
    python recipes/tdmpc.py env=mw/reach-v3 obs=state model=5M device=cuda
    python recipes/tdmpc.py env=dmc/cartpole-swingup output_dir=runs/x eval_only=true

Every setting is in configs/tdmpc/ (see configs/tdmpc/config.yaml); overrides are hydra's
``key=value``. Writes config.yaml, CSV metrics, checkpoint.pt, learning_curve.png and
evaluation videos to the output folder; ``eval_only=true`` evaluates a run's checkpoint
into eval_checkpoint.json.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.envs import RewardSum

from tcwm_rl.config import compose_config, resolve_device
from tcwm_rl.data import make_replay_buffer
from tcwm_rl.envs import get_max_episode_steps, make_env
from tcwm_rl.loops import OnlineLoop, OnlineLoopConfig, TDMPCUpdater, make_logger
from tcwm_rl.models import TDMPCModelSize, make_tdmpc_world_model
from tcwm_rl.objectives import TDMPCLoss
from tcwm_rl.planners import LatentMPC, RewardValueCost

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs" / "tdmpc"


# consistency_coef=auto: TD-MPC2's 20 for state; for pixels TD-MPC1's 2: with 20 the pixel
# encoder learnt nothing from seed-phase cartpole frames (benchmarks/pixel_representation.py)
CONSISTENCY_COEF = {"observation": 20.0, "pixels": 2.0}


def tdmpc_discount(episode_length: int) -> float:
    """TD-MPC2's heuristic: (L/5 - 1) / (L/5) for episode length L, clipped to [0.95, 0.995]."""
    frac = episode_length / 5
    return min(max((frac - 1) / frac, 0.95), 0.995)


def auto(value, default):
    return default if value == "auto" else value


def output_dir(cfg: DictConfig) -> Path:
    if cfg.output_dir is not None:
        return Path(cfg.output_dir)
    return Path("runs") / "tdmpc" / f"{cfg.env.replace('/', '_')}-{cfg.obs}-s{cfg.seed}"


def build_updater(
    cfg: DictConfig,
    obs_shape: Sequence[int],
    action_dim: int,
    discount: float,
    device: torch.device | str = "cpu",
) -> TDMPCUpdater:
    """World model of ``cfg.model`` for observations of ``obs_shape`` (``[D]`` state or
    ``[C, H, W]`` pixels), its ``TDMPCLoss`` (``cfg.loss``) and optimisers (``cfg.optim``)."""
    obs_key = "observation" if len(obs_shape) == 1 else "pixels"
    size = TDMPCModelSize(**{k: v for k, v in cfg.model.items() if k != "name"})
    world_model = make_tdmpc_world_model(obs_key, obs_shape, action_dim, size).to(device)
    coefs = {k: v for k, v in cfg.loss.items() if k not in ("discount", "consistency_coef")}
    consistency = auto(cfg.loss.consistency_coef, CONSISTENCY_COEF[obs_key])
    loss = TDMPCLoss(world_model, discount=discount, consistency_coef=consistency, **coefs)
    return TDMPCUpdater(loss, **cfg.optim)


def build(cfg: DictConfig) -> OnlineLoop:
    """Wire env, world model, loss, planner, buffer, logger and loop from ``cfg``."""
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.num_threads)
    torch.set_flush_denormal(True)  # denormal Adam moments made CPU updates ~10% slower
    device = resolve_device(cfg.device)
    env_kwargs = dict(
        obs_type=cfg.obs,
        action_repeat=cfg.action_repeat,
        image_size=cfg.image_size,
        frame_stack=cfg.frame_stack,
        device=str(device),
    )
    env = make_env(cfg.env, seed=cfg.seed, **env_kwargs).append_transform(RewardSum())
    eval_env = make_env(cfg.env, seed=cfg.seed + 10_000, **env_kwargs)
    video_env = None
    if cfg.train.video_episodes > 0:
        video_env = make_env(
            cfg.env, seed=cfg.seed + 20_000, record_pixels=cfg.obs == "state", **env_kwargs
        )
    episode_length = get_max_episode_steps(env)
    obs_key = "observation" if cfg.obs == "state" else "pixels"
    action_dim = env.action_spec.shape[-1]
    discount = auto(cfg.loss.discount, tdmpc_discount(episode_length))
    updater = build_updater(cfg, env.observation_spec[obs_key].shape, action_dim, discount, device)
    world_model = updater.loss.world_model
    planner = LatentMPC(
        world_model, RewardValueCost(world_model, discount), action_dim, **cfg.planner
    )

    out = output_dir(cfg)
    seed_env_steps = auto(cfg.train.seed_steps, max(1000, 5 * episode_length) * cfg.action_repeat)
    loop_cfg = OnlineLoopConfig(
        total_env_steps=cfg.steps,
        action_repeat=cfg.action_repeat,
        max_episode_steps=episode_length,
        seed_env_steps=seed_env_steps,
        pretrain_updates=auto(cfg.train.pretrain_updates, seed_env_steps // cfg.action_repeat),
        updates_per_step=cfg.train.updates_per_step,
        frames_per_batch=cfg.train.frames_per_batch,
        eval_every=cfg.train.eval_every,
        eval_episodes=cfg.train.eval_episodes,
        checkpoint_every=cfg.train.checkpoint_every,
        video_episodes=cfg.train.video_episodes,
        log_every=cfg.train.log_every,
    )
    capacity = auto(cfg.train.buffer_capacity, cfg.steps // cfg.action_repeat + 1)
    buffer = make_replay_buffer(
        capacity, slice_len=cfg.planner.horizon, batch_size=cfg.batch_size, storage_device=device
    )
    meta = {
        "recipe": "tdmpc",
        "env": cfg.env,
        "obs": cfg.obs,
        "model": cfg.model.name,
        "action_repeat": cfg.action_repeat,
        "horizon": cfg.planner.horizon,
    }
    logger = make_logger(cfg.logger.backend, out, "logs", cfg.logger.wandb_mode, cfg.logger.project)
    return OnlineLoop(
        env,
        eval_env,
        planner,
        buffer,
        updater,
        logger,
        out,
        loop_cfg,
        meta,
        video_env=video_env,
        progress=cfg.progress,
    )


def evaluate_run(cfg: DictConfig) -> dict:
    """``eval_only=true``: the planner of ``output_dir``'s checkpoint and a random policy,
    ``train.eval_episodes`` episodes each; writes ``eval_checkpoint.json`` there."""
    out = output_dir(cfg)
    if not (out / "checkpoint.pt").is_file():
        raise FileNotFoundError(
            f"eval_only=true but '{out / 'checkpoint.pt'}' does not exist; set output_dir to "
            "the folder of a run (and env, obs, model to that run's)."
        )
    report = build(cfg).evaluate_checkpoint(cfg.train.eval_episodes)
    planner, rand = report["planner"], report["random"]
    print(
        f"[tdmpc] {cfg.env} checkpoint at {report['env_steps']} env steps: eval return "
        f"{planner['mean_return']:.1f} +- {planner['std_return']:.1f} over {report['episodes']} "
        f"episodes; random policy {rand['mean_return']:.1f}. Written to "
        f"{out / 'eval_checkpoint.json'}"
    )
    return report


def run(cfg: DictConfig) -> list[dict[str, float]]:
    out = output_dir(cfg)
    if cfg.resume and not (out / "checkpoint.pt").is_file():
        raise FileNotFoundError(
            f"resume=true but '{out / 'checkpoint.pt'}' does not exist; run without resume or "
            "set output_dir to the folder of the run to continue."
        )
    loop = build(cfg)
    out.mkdir(parents=True, exist_ok=True)
    if not cfg.resume:
        (out / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    evals = loop.run(resume=cfg.resume)
    final = evals[-1]
    print(
        f"[tdmpc] {cfg.env} ({cfg.obs}, model={cfg.model.name}): eval return {final['return']:.1f} "
        f"after {int(final['env_steps'])} env steps; random policy {loop.random_return:.1f}. "
        f"Outputs in {out}"
    )
    return evals


def main(argv: list[str] | None = None) -> None:
    cfg = compose_config(CONFIG_DIR, "config", sys.argv[1:] if argv is None else argv)
    if cfg.eval_only and cfg.resume:
        raise ValueError("eval_only=true and resume=true: set one (evaluate or continue training).")
    if cfg.eval_only:
        evaluate_run(cfg)
    else:
        run(cfg)


if __name__ == "__main__":
    main()
