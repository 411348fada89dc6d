"""Optional dependencies (env suites) imported where they are used, and a registry whose
entries import theirs only when looked up."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator, Mapping
from types import ModuleType
from typing import TypeVar

V = TypeVar("V")


def require(module: str, extra: str, what: str) -> ModuleType:
    """Import an optional dependency, naming the extra that installs it when missing.

    ``import module`` and return it.

    Args:
        module: the module to import.
        extra: the ``tcwm_rl`` extra that installs it.
        what: what needs it, for the message (e.g. ``env 'dmc/cartpole-swingup'``).

    Returns:
        The imported module.

    Raises:
        ImportError: a one-line one when it (or a package it needs) is not installed, naming
            the extra that installs it, e.g. ``dm_control is needed for env
            'dmc/cartpole-swingup': pip install 'tcwm_rl[dmc]'``.
    """
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as err:
        missing = err.name or module
        raise ImportError(
            f"{missing} is needed for {what}: pip install 'tcwm_rl[{extra}]'"
        ) from err


class LazyRegistry(Mapping[str, V]):
    """A read-only ``name -> value`` mapping whose values are made on first access.

    A value is made by ``loaders[name]()`` on first access (e.g. a loader that imports an
    optional suite), then kept. Listing the names, ``len`` and ``in`` load nothing.

    Args:
        loaders: the loader that makes each name's value.
    """

    def __init__(self, loaders: Mapping[str, Callable[[], V]]) -> None:
        self._loaders = dict(loaders)
        self._values: dict[str, V] = {}

    def __getitem__(self, name: str) -> V:
        if name not in self._values:
            self._values[name] = self._loaders[name]()  # KeyError for an unknown name
        return self._values[name]

    def __contains__(self, name: object) -> bool:
        return name in self._loaders

    def __iter__(self) -> Iterator[str]:
        return iter(self._loaders)

    def __len__(self) -> int:
        return len(self._loaders)
