"""Writes that a killed process or a power cut never leaves half done, and file checksums.

Every publish follows one order: the new file or folder is written and fsynced (its data
and, for a folder, every entry inside it), renamed onto its name in one ``os.replace``, and
then the parent folder is fsynced so that the rename itself is on disk. Without the first
fsync a power cut after the rename could leave the name pointing at empty files; without the
last one it could undo the rename.
"""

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


def fsync_dir(path: str | Path) -> None:
    """Flush the entries of the folder ``path`` (names created, renamed or removed in it) to
    disk; a no-op where a folder cannot be opened (Windows, whose renames are durable)."""
    if os.name == "nt":
        return
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(root: str | Path) -> None:
    """Flush every file under the folder ``root`` (memory-mapped writes too) and every folder's
    entries to disk, deepest first, ``root`` last. Symbolic links are not followed."""
    for folder, _, files in os.walk(root, topdown=False):
        for name in files:
            path = os.path.join(folder, name)
            if os.path.islink(path):
                continue
            fd = os.open(path, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(folder)


def publish_dir(source: str | Path, destination: str | Path) -> Path:
    """Rename the finished folder ``source`` to the new name ``destination`` (in the same
    parent folder, which must not hold it yet) durably: ``source`` fsynced
    (:func:`fsync_tree`), one ``os.replace``, then the parent fsynced. Returns
    ``destination``."""
    source, destination = Path(source), Path(destination)
    if destination.exists():
        raise FileExistsError(f"publish_dir: '{destination}' exists; publish under a new name.")
    fsync_tree(source)
    os.replace(source, destination)
    fsync_dir(destination.parent)
    return destination


@contextmanager
def atomic_write(path: str | Path, mode: str = "w") -> Iterator[IO[Any]]:
    """Open a temporary file next to ``path`` (``mode`` ``"w"`` or ``"wb"``); when the block
    ends without an error, flush it to disk, rename it over ``path`` (``os.replace``) and
    fsync the folder, else delete it. A killed write leaves the previous file (or none),
    never half of one. Creates ``path``'s folder."""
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
        fsync_dir(path.parent)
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
    error it is fsynced (:func:`fsync_tree`) and replaces ``path`` (an old ``path`` is first
    moved aside, so the name never points at a half-deleted folder), and the parent folder
    is fsynced; else it is deleted. A SIGKILL may leave a hidden ``.<name>.*`` folder
    behind, never a partial ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        fsync_tree(tmp)
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old.", dir=path.parent))
            path.rename(old / path.name)
            shutil.rmtree(old)
        tmp.rename(path)
        fsync_dir(path.parent)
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
