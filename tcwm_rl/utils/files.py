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
    """Flush the entries of a folder to disk.

    The entries are the names created, renamed or removed in it. A no-op where a folder
    cannot be opened (Windows, whose renames are durable).

    Args:
        path: the folder.
    """
    if os.name == "nt":
        return
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(root: str | Path) -> None:
    """Flush every file and every folder's entries under a folder to disk.

    Files include memory-mapped writes; folders go deepest first, ``root`` last. Symbolic
    links are not followed.

    Args:
        root: the folder.
    """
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
    """Durably rename a finished folder to a new name.

    ``source`` is fsynced (:func:`fsync_tree`), renamed in one ``os.replace``, then the parent
    is fsynced.

    Args:
        source: the finished folder.
        destination: the new name, in the same parent folder, which must not hold it yet.

    Returns:
        ``destination``.

    Raises:
        FileExistsError: if ``destination`` exists.
    """
    source, destination = Path(source), Path(destination)
    if destination.exists():
        raise FileExistsError(f"publish_dir: '{destination}' exists; publish under a new name.")
    fsync_tree(source)
    os.replace(source, destination)
    fsync_dir(destination.parent)
    return destination


@contextmanager
def atomic_write(path: str | Path, mode: str = "w") -> Iterator[IO[Any]]:
    """Write a file atomically through a temporary file next to it.

    When the block ends without an error the temporary file is flushed to disk, renamed over
    ``path`` (``os.replace``) and the folder fsynced, else it is deleted. A killed write
    leaves the previous file (or none), never half of one. Creates ``path``'s folder.

    Args:
        path: the file to write.
        mode: ``"w"`` or ``"wb"``.

    Returns:
        A context manager yielding the open temporary file.
    """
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
    """Write ``text`` to ``path`` through :func:`atomic_write`.

    Args:
        path: the file to write.
        text: the text.
    """
    with atomic_write(path) as f:
        f.write(text)


def write_json_atomic(path: str | Path, payload: Any) -> None:
    """Write ``payload`` as indented JSON to ``path`` through :func:`atomic_write`.

    Args:
        path: the file to write.
        payload: the JSON value.
    """
    with atomic_write(path) as f:
        json.dump(payload, f, indent=1)


@contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Fill a folder atomically through a hidden temporary folder next to it.

    When the block ends without an error the temporary folder is fsynced
    (:func:`fsync_tree`) and replaces ``path`` (an old ``path`` is first moved aside, so the
    name never points at a half-deleted folder), and the parent folder is fsynced; else it is
    deleted. A SIGKILL may leave a hidden ``.<name>.*`` folder behind, never a partial
    ``path``. Creates ``path``'s parent folder.

    Args:
        path: the folder to write.

    Returns:
        A context manager yielding the temporary folder to fill.
    """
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
    """Hex SHA-1 of a file.

    Args:
        path: the file.
        chunk: the size in bytes of the chunks it is read in.

    Returns:
        The hex SHA-1 digest.
    """
    digest = hashlib.sha1()
    with Path(path).open("rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()
