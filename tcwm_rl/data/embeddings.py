"""On-disk cache of frozen-encoder embeddings of a dataset's frames: the encoder runs once
per frame, not once per epoch.

Layout, inside the dataset folder::

    embeddings/<backend>-<output>-<input_size>[-s<feature_stride>]-<weights stem>-<sha1[:8]>/
        meta.json   backend, output, input_size, feature_stride, out_shape, weights (file,
                    bytes, sha1), num_steps, the dataset's meta.json, format_version
        data/       tensordict memmap: ``embedding`` float32 ``[num_steps, *out_shape]``,
                    row ``i`` = ``encoder(steps["pixels"][i])``

A cache is written into a hidden temporary folder and renamed into place only once every
row and its meta.json are on disk, so a killed run never leaves a cache that loads (a
SIGKILL may leave a hidden ``.<name>.*`` folder behind, which is never read). A cache whose
meta.json differs from what the dataset and encoder give now is rebuilt, with a warning.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any, Protocol

import torch
from tensordict import TensorDict
from torch import nn
from tqdm import tqdm

from tcwm_rl.data.offline import META_FILE, DatasetError, OfflineDataset, read_meta
from tcwm_rl.utils import atomic_dir, file_sha1

CACHE_FORMAT_VERSION = 1
EMBEDDINGS_DIR = "embeddings"
DATA_DIR = "data"
EMBEDDING_KEY = "embedding"


class FrameEncoder(Protocol):
    """What the cache needs of an encoder (``tcwm_rl.modules.FrozenEncoder`` is one).

    The fields that identify it (a cache is keyed on them), its parameters (for their
    device) and a call on uint8 frames ``[N, 3, H, W]`` -> ``[N, *out_shape]``.
    """

    @property
    def backend(self) -> str: ...

    @property
    def output(self) -> str: ...

    @property
    def input_size(self) -> int: ...

    @property
    def out_shape(self) -> tuple[int, ...]: ...

    @property
    def feature_stride(self) -> int | None: ...

    @property
    def weights_path(self) -> Path | None: ...

    def parameters(self) -> Iterator[nn.Parameter]: ...

    def __call__(self, pixels: torch.Tensor) -> torch.Tensor: ...


def _weights_identity(encoder: FrameEncoder) -> dict[str, Any] | None:
    path = encoder.weights_path
    if path is None:
        return None
    return {"file": path.name, "bytes": path.stat().st_size, "sha1": file_sha1(path)}


def _json(value: Any) -> Any:
    """``value`` as it reads back from JSON (tuples become lists), for comparisons."""
    return json.loads(json.dumps(value))


def _expected_meta(encoder: FrameEncoder, dataset_meta: dict[str, Any]) -> dict[str, Any]:
    """What a cache of ``encoder`` over a dataset with ``dataset_meta`` must record
    (JSON-normalised, so that it compares equal to a meta.json read back)."""
    meta = {
        "format_version": CACHE_FORMAT_VERSION,
        "backend": encoder.backend,
        "output": encoder.output,
        "input_size": encoder.input_size,
        "feature_stride": encoder.feature_stride,
        "out_shape": list(encoder.out_shape),
        "weights": _weights_identity(encoder),
        "num_steps": dataset_meta["num_steps"],
        "dataset": dataset_meta,
    }
    return _json(meta)


def _cache_dir(dataset_path: Path, meta: dict[str, Any]) -> Path:
    name = f"{meta['backend']}-{meta['output']}-{meta['input_size']}"
    if meta["feature_stride"] is not None:
        name += f"-s{meta['feature_stride']}"
    if meta["weights"] is not None:
        name += f"-{Path(meta['weights']['file']).stem}-{meta['weights']['sha1'][:8]}"
    return dataset_path / EMBEDDINGS_DIR / name


def _mismatch(found: dict[str, Any], expected: dict[str, Any]) -> str | None:
    """The first field where ``found`` differs from ``expected`` ("field: found -> wanted")."""
    for key, wanted in expected.items():
        if found.get(key) != wanted:
            return f"{key}: cached {found.get(key)!r}, now {wanted!r}"
    return None


def _load(folder: Path, expected: dict[str, Any]) -> torch.Tensor | str:
    """The cached embeddings in ``folder``, or why they cannot be used."""
    try:
        found = json.loads((folder / META_FILE).read_text())
    except (OSError, ValueError) as err:
        return f"its {META_FILE} cannot be read ({err})"
    reason = _mismatch(found, expected)
    if reason is not None:
        return f"it does not match ({reason})"
    try:
        embeddings = TensorDict.load_memmap(folder / DATA_DIR)[EMBEDDING_KEY]
    except Exception as err:  # a damaged folder is rebuilt, whatever the damage
        return f"its data cannot be read ({err})"
    shape = [expected["num_steps"], *expected["out_shape"]]
    if list(embeddings.shape) != shape:
        return f"its data has shape {list(embeddings.shape)}, expected {shape}"
    return embeddings


def load_cached_embeddings(dataset_path: str | Path, encoder: FrameEncoder) -> torch.Tensor | None:
    """Load the cached embeddings of a dataset under an encoder, if a valid cache matches.

    Args:
        dataset_path: the dataset folder.
        encoder: the encoder the embeddings were made with.

    Returns:
        The cached embeddings ``[num_steps, *encoder.out_shape]`` (memory-mapped float32), or
        None when no valid cache matches the dataset's current meta.json and the encoder
        (backend, output, size, weights).
    """
    dataset_path = Path(dataset_path)
    expected = _expected_meta(encoder, asdict(read_meta(dataset_path)))
    folder = _cache_dir(dataset_path, expected)
    if not folder.is_dir():
        return None
    loaded = _load(folder, expected)
    return None if isinstance(loaded, str) else loaded


def _write(
    folder: Path,
    dataset: OfflineDataset,
    encoder: FrameEncoder,
    meta: dict[str, Any],
    batch_size: int,
    progress: bool,
) -> None:
    """Encode every row's ``pixels`` into ``folder/data`` (memmap), then write meta.json."""
    n = meta["num_steps"]
    data = TensorDict(
        {EMBEDDING_KEY: torch.zeros(encoder.out_shape, dtype=torch.float32)}, batch_size=[]
    )
    data = data.expand(n).memmap_like(prefix=folder / DATA_DIR)
    device = next(encoder.parameters()).device
    pixels = dataset.steps["pixels"]
    for start in tqdm(range(0, n, batch_size), desc="embeddings", disable=not progress):
        batch = pixels[start : start + batch_size].to(device)
        data[EMBEDDING_KEY][start : start + len(batch)] = encoder(batch).cpu()
    (folder / META_FILE).write_text(json.dumps(meta, indent=1))


def cache_embeddings(
    dataset: OfflineDataset,
    encoder: FrameEncoder,
    dataset_path: str | Path,
    batch_size: int = 64,
    progress: bool = True,
) -> torch.Tensor:
    """Embeddings of every row's ``pixels`` under ``encoder``, cached on disk.

    Loads the cache without running the encoder when one matches (dataset meta, backend,
    output, input size, weights); otherwise encodes the frames in batches of ``batch_size``
    and writes the cache atomically (a mismatching cache is rebuilt, with a warning).

    Args:
        dataset: the dataset loaded from ``dataset_path`` (it must be that one).
        encoder: the frame encoder.
        dataset_path: the dataset folder; the cache is ``<dataset_path>/embeddings/<name>/``.
        batch_size: the frames encoded per batch.
        progress: show a progress bar.

    Returns:
        The embeddings ``[num_steps, *out_shape]`` float32, memory-mapped from
        ``<dataset_path>/embeddings/<name>/``.

    Raises:
        DatasetError: if ``dataset`` is not the one in ``dataset_path`` now (its meta.json
            differs).
    """
    dataset_path = Path(dataset_path)
    dataset_meta = asdict(dataset.meta)
    if _json(dataset_meta) != _json(asdict(read_meta(dataset_path))):
        raise DatasetError(
            f"cache_embeddings: the dataset given is not the one in {dataset_path} now (its "
            "meta.json differs); load the dataset again from that folder."
        )
    expected = _expected_meta(encoder, dataset_meta)
    folder = _cache_dir(dataset_path, expected)
    if folder.is_dir():
        loaded = _load(folder, expected)
        if not isinstance(loaded, str):
            return loaded
        warnings.warn(f"embedding cache {folder}: {loaded}; rebuilding it.", stacklevel=2)
    with atomic_dir(folder) as tmp:
        _write(tmp, dataset, encoder, expected, batch_size, progress)
    return TensorDict.load_memmap(folder / DATA_DIR)[EMBEDDING_KEY]
