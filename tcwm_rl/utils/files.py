"""Writes that a killed process never leaves half done, and file checksums."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any


@contextmanager
def atomic_write(path: str | Path, mode: str = "w") -> Iterator[IO[Any]]:
    """Open a temporary file next to ``path`` (``mode`` ``"w"`` or ``"wb"``); when the block
    ends without an error, flush it to disk and rename it over ``path`` (``os.replace``),
    else delete it. A killed write leaves the previous file (or none), never half of one.
    Creates ``path``'s folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # The pid keeps two processes writing the same file from sharing a temporary file.
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with tmp.open(mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` through :func:`atomic_write`."""
    with atomic_write(path) as f:
        f.write(text)


def write_json_atomic(path: str | Path, payload: Any) -> None:
    """Write ``payload`` as indented JSON to ``path`` through :func:`atomic_write`."""
    with atomic_write(path) as f:
        json.dump(payload, f, indent=1)


@contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """A hidden temporary folder next to ``path`` to fill; when the block ends without an
    error it replaces ``path`` (an old ``path`` is first moved aside, so the name never
    points at a half-deleted folder), else it is deleted. A SIGKILL may leave a hidden
    ``.<name>.*`` folder behind, never a partial ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old.", dir=path.parent))
            path.rename(old / path.name)
            shutil.rmtree(old)
        tmp.rename(path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def file_sha1(path: str | Path, chunk: int = 1 << 22) -> str:
    """Hex SHA-1 of the file ``path``, read in chunks of ``chunk`` bytes."""
    digest = hashlib.sha1()
    with Path(path).open("rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()
