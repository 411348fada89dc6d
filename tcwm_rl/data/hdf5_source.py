"""Read a stable-worldmodel HDF5 dataset (the format of LeWM's released datasets) one episode
at a time, after checking its layout.

The layout (stable-worldmodel 0.1.1, ``stable_worldmodel/data/formats/hdf5.py``:
``HDF5Writer``): ``ep_len`` [E] and ``ep_offset`` [E] (episode ``e`` is rows
``[ep_offset[e], ep_offset[e] + ep_len[e])``), and one dataset per column with one row per
*env step*: ``pixels`` uint8 ``[N, H, W, 3]``, ``action`` ``[N, A]`` (the action taken from
that row's observation; ``World.collect`` leaves NaN in an episode's last row), and columns
such as ``proprio`` ``[N, P]`` and ``state`` ``[N, S]``.
"""

from __future__ import annotations

import contextlib
import hashlib
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from tcwm_rl.data.offline import DatasetError
from tcwm_rl.utils import require

LAYOUT_KEYS = ("ep_len", "ep_offset")
REQUIRED_COLUMNS = ("pixels", "action")
# Observation columns read besides the required ones when the caller names none.
DEFAULT_EXTRA_COLUMNS = ("proprio", "state")
RESERVED_KEYS = ("episode", "step")  # written by the import itself


def import_h5py() -> ModuleType:
    """Import ``h5py``, plus hdf5plugin's compression filters when installed.

    Returns:
        The ``h5py`` module (the ``hdf5`` extra).

    Raises:
        ImportError: if ``h5py`` is not installed, naming the ``hdf5`` extra.
    """
    h5py = require("h5py", "hdf5", "importing a stable-worldmodel HDF5 dataset")
    with contextlib.suppress(ImportError):  # registers Blosc, LZ4, ... filters with HDF5
        import hdf5plugin  # noqa: F401
    return h5py


class HDF5Source:
    """An open, checked stable-worldmodel HDF5 file.

    ``columns`` are the columns read: ``pixels``, ``action`` and ``extra_columns``.

    Args:
        path: the HDF5 file.
        extra_columns: the observation columns to read besides ``pixels`` and ``action``
            (each must exist); ``None``: those of ``DEFAULT_EXTRA_COLUMNS`` the file has.

    Raises:
        DatasetError: on bad input, naming the file, the dataset and what was expected: a
            file that is not HDF5 or is truncated, a missing ``ep_len`` / ``ep_offset`` or
            column, columns of unequal length, an episode past their end, pixels that are not
            uint8 ``[N, H, W, 3]``, data compressed with a filter this HDF5 lacks.
    """

    def __init__(self, path: str | Path, extra_columns: Sequence[str] | None = None) -> None:
        self.path = Path(path)
        self._h5py = h5py = import_h5py()
        if not self.path.is_file():
            raise DatasetError(f"HDF5 dataset {self.path} does not exist (or is not a file).")
        try:
            self.file = h5py.File(self.path, "r")
        except OSError as err:
            raise DatasetError(
                f"{self.path} cannot be opened as an HDF5 file ({err}); a truncated or "
                "interrupted download, or another format? Download it again."
            ) from err
        try:
            self.lengths, self.offsets = self._read_layout()
            self.columns = self._pick_columns(extra_columns)
            self.num_rows = self._check_columns()
        except BaseException:
            self.file.close()
            raise

    def __enter__(self) -> HDF5Source:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.file.close()

    @property
    def num_episodes(self) -> int:
        return len(self.lengths)

    @property
    def pixel_size(self) -> tuple[int, int]:
        """``(H, W)`` of the stored frames."""
        height, width, _ = self.file["pixels"].shape[1:]
        return int(height), int(width)

    @property
    def action_dim(self) -> int:
        return int(self.file["action"].shape[1])

    def episode(self, index: int) -> dict[str, np.ndarray]:
        """Every column's rows of one episode.

        One contiguous read per column, never a whole column.

        Args:
            index: the episode index.

        Returns:
            Every column's rows of episode ``index`` (``[ep_len, ...]`` each; 1-D columns as
            ``[ep_len, 1]``).

        Raises:
            DatasetError: if a read fails (the file is damaged or truncated).
        """
        start = int(self.offsets[index])
        end = start + int(self.lengths[index])
        out = {}
        for name in self.columns:
            try:
                data = self.file[name][start:end]
            except OSError as err:
                raise DatasetError(
                    f"{self.path}: reading column {name!r} of episode {index} (rows "
                    f"{start}-{end}) failed ({err}); the file is damaged or truncated."
                ) from err
            out[name] = data.reshape(len(data), -1) if data.ndim == 1 else data
        return out

    def action_statistics(self, chunk_rows: int = 1 << 16) -> tuple[np.ndarray, np.ndarray]:
        """Per-dimension mean and population std of the whole ``action`` column.

        Rows holding a NaN are left out: what LeWM's reference fits its action
        ``ZScoreScaler`` on. The chunks' moments are merged (Chan et al.), so memory stays
        bounded.

        Args:
            chunk_rows: the rows read at a time.

        Returns:
            The mean and the population std (float64, ``[A]`` each).

        Raises:
            DatasetError: if the column has no row without a NaN.
        """
        column = self.file["action"]
        count, mean, m2 = 0, np.zeros(self.action_dim), np.zeros(self.action_dim)
        for start in range(0, len(column), chunk_rows):
            rows = column[start : start + chunk_rows].astype(np.float64)
            rows = rows.reshape(len(rows), -1)
            rows = rows[~np.isnan(rows).any(axis=1)]
            if not len(rows):
                continue
            n, chunk_mean = len(rows), rows.mean(axis=0)
            delta, total = chunk_mean - mean, count + n
            mean = mean + delta * n / total
            m2 = m2 + ((rows - chunk_mean) ** 2).sum(axis=0) + delta**2 * count * n / total
            count = total
        if count == 0:
            raise DatasetError(f"{self.path}: column 'action' has no row without a NaN.")
        return mean, np.sqrt(m2 / count)

    def fingerprint(self) -> dict[str, Any]:
        """What identifies this file for a resumed import.

        Returns:
            Its size, modification time (ns) and a SHA-1 of its episode layout (``ep_len``,
            ``ep_offset``).
        """
        stat = self.path.stat()
        layout = hashlib.sha1(self.lengths.tobytes() + self.offsets.tobytes()).hexdigest()
        return {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns, "layout_sha1": layout}

    # ------------------------------------------------------------------------ checks

    def _dataset(self, name: str, what: str) -> Any:
        if name not in self.file:
            raise DatasetError(
                f"{self.path} has no {name!r} dataset ({what}); it has {sorted(self.file)}. "
                "A stable-worldmodel HDF5 file holds 'ep_len' and 'ep_offset' beside one "
                "dataset per column."
            )
        node = self.file[name]
        if not hasattr(node, "shape"):
            raise DatasetError(f"{self.path}: {name!r} is a group; expected a dataset ({what}).")
        return node

    def _read_layout(self) -> tuple[np.ndarray, np.ndarray]:
        what = "episode lengths and start rows"
        arrays = []
        for name in LAYOUT_KEYS:
            node = self._dataset(name, what)
            if node.ndim != 1 or node.dtype.kind not in "iu":
                raise DatasetError(
                    f"{self.path}: {name!r} has shape {node.shape} and dtype {node.dtype}; "
                    "expected a 1-D integer array with one entry per episode."
                )
            arrays.append(node[:].astype(np.int64))
        lengths, offsets = arrays
        if len(lengths) != len(offsets):
            raise DatasetError(
                f"{self.path}: 'ep_len' has {len(lengths)} entries and 'ep_offset' "
                f"{len(offsets)}; expected one of each per episode."
            )
        if len(lengths) == 0:
            raise DatasetError(f"{self.path} holds no episode ('ep_len' is empty).")
        if (lengths < 0).any() or (offsets < 0).any():
            raise DatasetError(f"{self.path}: 'ep_len' / 'ep_offset' hold negative entries.")
        return lengths, offsets

    def _pick_columns(self, extra_columns: Sequence[str] | None) -> tuple[str, ...]:
        if extra_columns is None:
            extra_columns = [name for name in DEFAULT_EXTRA_COLUMNS if name in self.file]
        for name in extra_columns:
            if name in RESERVED_KEYS:
                raise DatasetError(
                    f"{self.path}: column {name!r} cannot be imported as an observation: the "
                    f"imported rows write their own {RESERVED_KEYS}."
                )
            self._dataset(name, "an observation column asked for")
        return tuple(dict.fromkeys([*REQUIRED_COLUMNS, *extra_columns]))

    def _check_columns(self) -> int:
        """The number of rows every column has (all must agree and cover every episode)."""
        nodes = {name: self._dataset(name, "a required column") for name in self.columns}
        pixels, action = nodes["pixels"], nodes["action"]
        if pixels.ndim != 4 or pixels.shape[-1] != 3 or pixels.dtype != np.uint8:
            raise DatasetError(
                f"{self.path}: column 'pixels' has shape {pixels.shape} and dtype "
                f"{pixels.dtype}; expected uint8 frames [N, H, W, 3]."
            )
        if action.ndim != 2:
            raise DatasetError(
                f"{self.path}: column 'action' has shape {action.shape}; expected [N, A], "
                "one env action per row."
            )
        num_rows = pixels.shape[0]
        for name, node in nodes.items():
            if node.ndim == 0 or node.shape[0] != num_rows:
                raise DatasetError(
                    f"{self.path}: column {name!r} has shape {node.shape}, 'pixels' has "
                    f"{num_rows} rows; expected one row per env step in every column."
                )
            if node.dtype.kind not in "fiub":
                raise DatasetError(
                    f"{self.path}: column {name!r} has dtype {node.dtype}; expected numbers."
                )
            self._check_filters(name, node)
        ends = self.offsets + self.lengths
        if ends.max() > num_rows:
            episode = int(np.argmax(ends > num_rows))
            raise DatasetError(
                f"{self.path}: episode {episode} spans rows {self.offsets[episode]}-"
                f"{ends[episode]} ('ep_offset' + 'ep_len') but the columns have {num_rows} rows."
            )
        return int(num_rows)

    def _check_filters(self, name: str, node: Any) -> None:
        plist = node.id.get_create_plist()
        for index in range(plist.get_nfilters()):
            code, _, _, label = plist.get_filter(index)
            if not self._h5py.h5z.filter_avail(code):
                raise DatasetError(
                    f"{self.path}: column {name!r} is compressed with HDF5 filter {code} "
                    f"({label.decode(errors='replace')}), which this HDF5 lacks; "
                    "pip install hdf5plugin."
                )
