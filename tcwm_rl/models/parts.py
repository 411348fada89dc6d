"""A world model's named parts: a user's module in place of a recipe's default, wrapped with
the TensorDict keys of the part it replaces."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn


def check_part_names(parts: Mapping[str, object], known: Iterable[str], where: str) -> None:
    """Check that every entry of ``parts`` names a known part.

    Args:
        parts: the parts by name.
        known: the known part names.
        where: the caller's name, for the error message.

    Raises:
        TypeError: naming the entries of ``parts`` that are not among ``known``.
    """
    known = list(known)
    unknown = sorted(set(parts) - set(known))
    if unknown:
        raise TypeError(f"{where}: unknown part(s) {unknown}; the parts are {', '.join(known)}.")


def as_part(
    name: str, module: nn.Module, in_keys: Sequence, out_keys: Sequence
) -> TensorDictModuleBase:
    """``module`` as the part ``name``.

    A TensorDictModule as it is, a plain ``nn.Module`` wrapped to read ``in_keys`` and write
    ``out_keys``.

    Args:
        name: the part's name, for the error message.
        module: the part's module.
        in_keys: the keys a plain module's wrapper reads.
        out_keys: the keys a plain module's wrapper writes.

    Returns:
        The part as a TensorDictModule.

    Raises:
        TypeError: if ``module`` is neither an ``nn.Module`` nor a TensorDictModule.
    """
    if isinstance(module, TensorDictModuleBase):
        return module
    if not isinstance(module, nn.Module):
        raise TypeError(
            f"the world model's {name} must be an nn.Module or a TensorDictModule, got "
            f"{type(module).__name__}."
        )
    return TensorDictModule(module, in_keys=list(in_keys), out_keys=list(out_keys))
