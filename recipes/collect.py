"""Collect an offline dataset folder (TorchRL memmap storage + meta.json) from a goal env.

    python recipes/collect.py env=tworoom episodes=400 out=runs/datasets/tworoom

Per-env collection policies: TwoRoom a noisy scripted expert (``policy=random`` for
uniform actions). Run the same command again to resume a killed collection; nothing
already written is lost, and a folder loads only once complete.
"""

from __future__ import annotations

import sys
from pathlib import Path

from omegaconf import DictConfig

from tcwm_rl.config import compose_config
from tcwm_rl.data import DatasetMeta, collect_dataset, default_dataset_dir

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs" / "collect"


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


def main(argv: list[str] | None = None) -> None:
    run(compose_config(CONFIG_DIR, "config", sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    main()
