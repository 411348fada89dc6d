"""Compose a recipe's hydra config from YAML files and ``key=value`` overrides, with errors
that name the bad key or option and list what is valid."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.core.global_hydra import GlobalHydra
from hydra.errors import ConfigCompositionException, MissingConfigException
from omegaconf import DictConfig, OmegaConf


class ConfigError(ValueError):
    """A config override names an unknown key or an option that does not exist."""


def _groups(config_dir: Path) -> dict[str, list[str]]:
    return {
        d.name: sorted(p.stem for p in d.glob("*.yaml"))
        for d in sorted(config_dir.iterdir())
        if d.is_dir()
    }


@contextmanager
def _only_hydra_entries_in_config_store() -> Iterator[None]:
    """Hide non-hydra entries of hydra's global ConfigStore while composing: importing
    ``torchrl.trainers.algorithms.configs`` registers groups named ``env``, ``model``,
    ``loss``, ... that would otherwise shadow this project's keys of the same names."""
    store = ConfigStore.instance()
    saved = store.repo
    store.repo = {k: v for k, v in saved.items() if k == "hydra" or k.startswith("_dummy")}
    try:
        yield
    finally:
        store.repo = saved


def compose_config(
    config_dir: str | Path, config_name: str = "config", overrides: Sequence[str] = ()
) -> DictConfig:
    """Compose ``config_dir/config_name.yaml`` with ``overrides`` (``key=value`` strings).

    Unknown keys and unknown group options raise ``ConfigError`` naming them and listing
    the valid keys / options. The result is read-only and struct-locked.
    """
    config_dir = Path(config_dir).resolve()
    GlobalHydra.instance().clear()
    try:
        with (
            _only_hydra_entries_in_config_store(),
            initialize_config_dir(config_dir=str(config_dir), version_base="1.3"),
        ):
            base = compose(config_name)
            try:
                cfg = compose(config_name, overrides=list(overrides))
            except (ConfigCompositionException, MissingConfigException) as err:
                groups = _groups(config_dir)
                keys = sorted(k for k in base if k not in groups)
                options = "; ".join(f"{g}: {', '.join(v)}" for g, v in groups.items())
                cause = err.__cause__ or err
                raise ConfigError(
                    f"bad config override ({cause}). Valid keys: {', '.join(keys)}. "
                    f"Config groups and their options: {options}. Nested keys are written "
                    "with dots, e.g. planner.num_samples=256."
                ) from err
    finally:
        GlobalHydra.instance().clear()
    OmegaConf.set_readonly(cfg, True)
    return cfg


def resolve_device(name: str) -> torch.device:
    """``device`` config value -> torch device: ``auto`` picks CUDA when present."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name not in ("cpu", "cuda") and not name.startswith("cuda:"):
        raise ValueError(f"device: unknown value {name!r}; valid: auto, cpu, cuda, cuda:N.")
    return torch.device(name)
