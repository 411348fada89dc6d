"""Collect an offline dataset folder (TorchRL memmap storage + meta.json) from a goal env.

    tcwm-collect env=tworoom episodes=400 out=runs/datasets/tworoom

Per-env collection policies: TwoRoom a noisy scripted expert (``policy=random`` for
uniform actions). Run the same command again to resume a killed collection; nothing
already written is lost, and a folder loads only once complete.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from tcwm_rl.data import DatasetMeta, collect_dataset, default_dataset_dir
from tcwm_rl.recipes.config import config_dir, hydra_app

CONFIG_DIR = config_dir("collect")


def run(cfg: DictConfig) -> DatasetMeta:
    out = (
        Path(cfg.out)
        if cfg.out is not None
        else default_dataset_dir(
            cfg.env, cfg.image_size, cfg.frame_skip, cfg.episodes, cfg.seed, cfg.policy
        )
    )
    meta = collect_dataset(
        out,
        cfg.env,
        episodes=cfg.episodes,
        episode_steps=cfg.episode_steps,
        frame_skip=cfg.frame_skip,
        image_size=cfg.image_size,
        seed=cfg.seed,
        policy=cfg.policy,
        progress=cfg.progress,
    )
    print(
        f"[collect] {meta.env}: {meta.num_episodes} episodes, {meta.num_steps} model steps "
        f"(frame skip {meta.frame_skip}, policy {meta.policy}) in {out}"
    )
    return meta


main = hydra_app("collect", run)


if __name__ == "__main__":
    main()
