"""Collect an offline dataset folder (TorchRL memmap storage + meta.json) from a goal env, or
import one from a stable-worldmodel HDF5 file (LeWM's released datasets).

    tcwm-collect env=tworoom episodes=400 out=runs/datasets/tworoom
    tcwm-collect import_hdf5=pusht_expert_train.h5 env=pusht frame_skip=5 image_size=224 out=DIR
    tcwm-collect verify DIR

Per-env collection policies: TwoRoom a noisy scripted expert (``policy=random`` for
uniform actions). Run the same command again to resume a killed collection or import;
nothing already written is lost, and a folder loads only once complete. ``verify DIR``
checks a dataset folder's metadata, file sizes and checksums (exit status 1 on a mismatch).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from omegaconf import DictConfig

from tcwm_rl.data import (
    DatasetError,
    DatasetMeta,
    collect_dataset,
    default_dataset_dir,
    import_hdf5,
    verify_dataset,
)
from tcwm_rl.recipes.config import check_output_folder, config_dir, hydra_app
from tcwm_rl.recipes.validation import validate_config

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
        workers=cfg.workers,
    )


def check(cfg: DictConfig) -> None:
    """Check the config's values and that its dataset folder can be written, writing nothing.

    Args:
        cfg: the ``collect`` config.

    Raises:
        ConfigError: a bad value (``validate_config``) or a dataset folder that cannot be
            written (``check_output_folder``).
    """
    validate_config(cfg, "collect")
    check_output_folder(output_dir(cfg), "out")


def run(cfg: DictConfig) -> DatasetMeta:
    check(cfg)
    out = output_dir(cfg)
    meta = make_dataset(cfg, out)
    print(
        f"[collect] {meta.env}: {meta.num_episodes} episodes, {meta.num_steps} model steps "
        f"(frame skip {meta.frame_skip}, policy {meta.policy}) in {out}"
    )
    return meta


VERIFY = "verify"
collect_main = hydra_app("collect", run, check=check)


def verify(args: Sequence[str]) -> int:
    """``tcwm-collect verify DIR``: check a dataset folder, print the result.

    Args:
        args: the command line after ``verify``: one dataset folder.

    Returns:
        The exit status: 0 when the folder checks out (or has no checksums to check, which
        the report says), 1 on a damaged or mismatching folder, 2 on a bad command line.
    """
    if len(args) != 1:
        sys.stderr.write("usage: tcwm-collect verify DIR\n")
        return 2
    try:
        print(verify_dataset(args[0]))
    except DatasetError as err:
        sys.stderr.write(f"tcwm-collect verify: {err}\n")
        return 1
    return 0


def main(argv: Sequence[str] | None = None) -> None:
    """``tcwm-collect``: collect or import (hydra's command line), or ``verify DIR``.

    ``verify`` is a subcommand rather than a config key: it takes a folder, no config, and
    runs without hydra.

    Args:
        argv: the command line; None: ``sys.argv[1:]``.

    Raises:
        SystemExit: after ``verify``, with its exit status.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == [VERIFY]:
        raise SystemExit(verify(argv[1:]))
    collect_main(argv)


if __name__ == "__main__":
    main()
