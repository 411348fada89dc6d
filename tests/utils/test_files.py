"""Durable publishes (tcwm_rl.utils.files): data and folder entries fsynced before the rename,
the parent folder after it, so a power cut cannot leave a published name over empty files."""

import os

import pytest

from tcwm_rl.utils import atomic_dir, atomic_write, publish_dir


def real(path) -> str:
    return os.path.realpath(path)


def check_durable_publish(events, tree: set[str], source: str, destination: str) -> None:
    """``tree`` (source paths: files and folders) fsynced before the rename of ``source`` to
    ``destination``, and the parent folder fsynced after it."""
    renamed = events.index(("rename", source, destination))
    synced_before = {e[1] for e in events[:renamed] if e[0] == "fsync"}
    assert tree <= synced_before, tree - synced_before
    parent = real(os.path.dirname(destination))
    assert ("fsync", parent) in events[renamed + 1 :]


def test_publish_dir_syncs_every_file_and_folder_then_the_parent(tmp_path, disk_events):
    source = tmp_path / ".stage"
    (source / "components" / "0-buffer").mkdir(parents=True)
    (source / "manifest.json").write_text("{}")
    (source / "components" / "0-buffer" / "rows.memmap").write_bytes(b"\0" * 64)
    tree = {real(p) for p in [source, *source.rglob("*")]}
    destination = tmp_path / "checkpoint-1"
    assert publish_dir(source, destination) == destination
    check_durable_publish(disk_events, tree, str(source), str(destination))
    assert (destination / "components" / "0-buffer" / "rows.memmap").stat().st_size == 64
    (tmp_path / ".again").mkdir()
    with pytest.raises(FileExistsError, match="checkpoint-1' exists; publish under a new name"):
        publish_dir(tmp_path / ".again", destination)


def test_atomic_write_syncs_the_file_then_its_folder(tmp_path, disk_events):
    path = tmp_path / "eval.json"
    with atomic_write(path) as f:
        f.write("{}")
        temporary = f.name
    check_durable_publish(disk_events, {real(temporary)}, temporary, str(path))


def test_atomic_dir_syncs_the_folder_then_its_parent(tmp_path, disk_events):
    target = tmp_path / "cache"
    with atomic_dir(target) as tmp:
        (tmp / "data").write_text("new")
        tree = {real(tmp), real(tmp / "data")}
    check_durable_publish(disk_events, tree, str(tmp), str(target))
