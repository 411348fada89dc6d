"""Open a dataset folder for writing: resume it when it was started with the same settings,
else create it. Shared by the collector (``tcwm_rl.data.collect``) and the HDF5 importer
(``tcwm_rl.data.hdf5_import``), so both write, count and resume episodes the same way."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from tensordict import TensorDictBase

from tcwm_rl.data.offline import META_FILE, DatasetError, DatasetMeta, DatasetWriter, read_meta

# Metadata a resumed dataset must share with the run resuming it.
RESUME_FIELDS = ("env", "image_size", "frame_skip", "episode_steps", "policy", "seed")


def check_resume(
    meta: DatasetMeta, wanted: DatasetMeta, path: Path, extra_keys: Sequence[str] = ()
) -> None:
    """Check that a dataset can be resumed by a run that would write ``wanted``.

    Args:
        meta: the metadata of the dataset at ``path``.
        wanted: the metadata of the dataset this run would write.
        path: the dataset folder, for the message.
        extra_keys: the ``extra`` keys that must match too.

    Raises:
        DatasetError: naming the first setting (a ``RESUME_FIELDS`` field,
            ``target_episodes`` or ``extra[key]`` for ``key`` in ``extra_keys``) in which the
            dataset at ``path`` differs from the one this run would write.
    """
    for key in RESUME_FIELDS:
        have, want = getattr(meta, key), getattr(wanted, key)
        if have != want:
            raise DatasetError(
                f"{path} holds a dataset with {key}={have!r}; this run asks for "
                f"{key}={want!r}. Resume with the same settings or pick another folder."
            )
    if wanted.target_episodes != meta.target_episodes:
        raise DatasetError(
            f"{path} was started for episodes={meta.target_episodes}, this run asks for "
            f"episodes={wanted.target_episodes}; resume with the same number or use a new folder."
        )
    for key in extra_keys:
        have, want = meta.extra.get(key), wanted.extra.get(key)
        if have != want:
            raise DatasetError(
                f"{path} holds a dataset with extra[{key!r}]={have!r}; this run asks for "
                f"{want!r}. Resume with the same source and settings or pick another folder."
            )


def open_writer(
    path: Path,
    wanted: DatasetMeta,
    example_row: Callable[[], TensorDictBase],
    extra_keys: Sequence[str] = (),
) -> DatasetWriter:
    """Open a writer on ``path``: resume the dataset there, or create a new one.

    Args:
        path: the dataset folder.
        wanted: the metadata of the dataset to write; an existing one is checked against it
            (:func:`check_resume`).
        example_row: makes a row (a TensorDict with batch ``[]``) that a new dataset's rows
            are shaped like; called only when the folder is new.
        extra_keys: the ``extra`` keys a resumed dataset must share.

    Returns:
        A writer on the dataset there resumed, or on a new one of ``wanted.capacity`` rows
        shaped like ``example_row()``.

    Raises:
        DatasetError: as :func:`check_resume`.
    """
    if (path / META_FILE).exists():
        check_resume(read_meta(path), wanted, path, extra_keys)
        return DatasetWriter.resume(path)
    return DatasetWriter.create(path, wanted, example_row())
