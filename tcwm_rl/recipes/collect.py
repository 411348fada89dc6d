"""Collect an offline dataset folder (TorchRL memmap storage + meta.json) from a goal env, or
import one from a stable-worldmodel HDF5 file (LeWM's released datasets).

    tcwm-collect env=tworoom episodes=400 out=runs/datasets/tworoom
    tcwm-collect import_hdf5=pusht_expert_train.h5 env=pusht frame_skip=5 image_size=224 out=DIR

Per-env collection policies: TwoRoom a noisy scripted expert (``policy=random`` for
uniform actions). Run the same command again to resume a killed collection or import;
nothing already written is lost, and a folder loads only once complete.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from tcwm_rl.data import DatasetMeta, collect_dataset, default_dataset_dir, import_hdf5
from tcwm_rl.recipes.config import config_dir, hydra_app

CONFIG_DIR = config_dir("collect")


def output_dir(cfg: DictConfig) -> Path:
    """The dataset folder of a collection or import.

    Args:
        cfg: the ``collect`` config.

    Returns:
        ``cfg.out``, or the default folder named after the collection (or import) settings.
    """
    if cfg.out is not None:
        return Path(cfg.out)
    if cfg.import_hdf5 is not None:
        name = f"{Path(cfg.import_hdf5).stem}-{cfg.image_size}px-fs{cfg.frame_skip}"
        return Path("runs") / "datasets" / name
    return default_dataset_dir(
        cfg.env, cfg.image_size, cfg.frame_skip, cfg.episodes, cfg.seed, cfg.policy
    )


def make_dataset(cfg: DictConfig, out: Path) -> DatasetMeta:
    """Import or collect the dataset into ``out``.

    Imports ``cfg.import_hdf5`` into ``out`` when it is set, else collects from the env.

    Args:
        cfg: the ``collect`` config.
        out: the dataset folder to write.

    Returns:
        The dataset's meta.
    """
    if cfg.import_hdf5 is not None:
        h = cfg.hdf5
        return import_hdf5(
            cfg.import_hdf5,
            out,
            env=cfg.env,
            frame_skip=cfg.frame_skip,
            image_size=cfg.image_size,
            resize=h.resize,
            every_phase=h.every_phase,
            min_episode_steps=h.min_episode_steps,
            extra_columns=None if h.columns is None else list(h.columns),
            progress=cfg.progress,
            env_options=dict(cfg.env_options),
        )
    return collect_dataset(
        out,
        cfg.env,
        episodes=cfg.episodes,
        episode_steps=cfg.episode_steps,
        frame_skip=cfg.frame_skip,
        image_size=cfg.image_size,
        seed=cfg.seed,
        policy=cfg.policy,
        progress=cfg.progress,
        env_options=dict(cfg.env_options),
    )


def run(cfg: DictConfig) -> DatasetMeta:
    out = output_dir(cfg)
    meta = make_dataset(cfg, out)
    print(
        f"[collect] {meta.env}: {meta.num_episodes} episodes, {meta.num_steps} model steps "
        f"(frame skip {meta.frame_skip}, policy {meta.policy}) in {out}"
    )
    return meta


main = hydra_app("collect", run)


if __name__ == "__main__":
    main()
