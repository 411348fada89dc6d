"""What every converter of reference state dicts shares: its error and a safe file loader."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch

StateDict = Mapping[str, torch.Tensor]


class CheckpointMismatchError(ValueError):
    """A reference state dict that does not fit the model.

    Its message names each missing, extra or mis-shaped key with the expected and the found
    shape.
    """


def load_tensor_file(path: str | Path, what: str) -> Mapping:
    """Load the mapping saved in a checkpoint file, running no code.

    Loaded with ``weights_only=True``: tensors and plain containers only, so a checkpoint file
    runs no code.

    Args:
        path: the checkpoint file.
        what: which file would do, for the errors.

    Returns:
        The mapping saved in ``path``.

    Raises:
        FileNotFoundError: if there is no file at ``path``.
        CheckpointMismatchError: if the file does not load as tensors or holds no mapping.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint: no file at {path} (give {what}).")
    try:
        loaded = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises UnpicklingError or RuntimeError variants
        raise CheckpointMismatchError(
            f"checkpoint {path}: not loadable as tensors ({type(err).__name__}: "
            f"{str(err).splitlines()[0]}); give {what}."
        ) from err
    if not isinstance(loaded, Mapping):
        raise CheckpointMismatchError(
            f"checkpoint {path}: holds a {type(loaded).__name__}, not a state dict (give {what})."
        )
    return loaded
