"""Import a stable-worldmodel HDF5 dataset (LeWM's released datasets) into a dataset folder of
model steps (``tcwm_rl.data.offline``), with the reference reader's mapping.

The reference stores env steps and makes model steps when it reads a window
(stable-worldmodel 0.1.1, ``stable_worldmodel/data/dataset.py: Dataset.__getitem__`` and
``formats/hdf5.py: HDF5Dataset._load_slice``): a clip of ``T`` model steps may start at any
env step ``s`` of an episode of ``L`` env steps with ``s + T * fs <= L`` (``fs`` the frame
skip); it holds the frames (and every other column) of env steps ``s, s + fs, ...`` and the
actions of env steps ``s ... s + T * fs - 1`` reshaped to ``[T, fs * A]``: each block's
``fs`` actions concatenated in time order. LeWM's training z-scores actions with the whole
column's statistics (NaN rows left out) and then replaces NaN actions (the last row of an
episode, where ``World.collect`` leaves the reset's NaN) with 0: the column's mean action.

Here phase ``p`` (``0 <= p < fs``) of source episode ``e`` becomes one episode: row ``k``
holds the frame, proprio and state of env step ``p + k fs`` and the block of actions
``p + k fs ... p + (k + 1) fs - 1``, for each ``k`` whose block is complete
(``(L - p) // fs`` rows; a tail shorter than a block has no row, as no reference clip reaches
past the episode's end). The windows of ``T`` consecutive rows of these episodes are then
exactly the reference's clips, one for one. NaN actions are written as the column's mean
(z-score 0, the reference's fill), and its statistics are kept in ``meta.extra["import"]
["action_stats"]`` for the recipes to z-score with (``ActionNormalizer``). With
``every_phase=False`` only phase 0 is kept (blocks aligned to the episode start, as the
collector writes them; ``1 / fs`` of the rows).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from tqdm import tqdm

from tcwm_rl.data.hdf5_source import HDF5Source
from tcwm_rl.data.offline import ENV_OPTIONS, DatasetError, DatasetMeta, DatasetWriter
from tcwm_rl.data.writing import open_writer
from tcwm_rl.envs.goal import make_goal_gym_env

POLICY = "hdf5"  # DatasetMeta.policy of an imported dataset
# meta.extra entries a resumed import must share with the first run.
RESUME_EXTRA = ("source", "import", ENV_OPTIONS)
# The steps/ memory map is reopened after this many bytes are written, so the pages already
# written leave this process's resident set (they stay in the page cache, not in its RSS).
REOPEN_BYTES = 256 * 2**20


class PlannedEpisode(NamedTuple):
    """One episode of the imported folder.

    Phase ``phase`` of source episode ``source``, ``steps`` model steps long.
    """

    source: int
    phase: int
    steps: int


def episode_plan(
    lengths: np.ndarray, frame_skip: int, every_phase: bool = True, min_episode_steps: int = 1
) -> list[PlannedEpisode]:
    """The episodes an import writes, in order, from the source's episode lengths.

    Args:
        lengths: the source's episode lengths (env steps).
        frame_skip: env steps per model step.
        every_phase: keep the phases ``0 ... frame_skip - 1`` of each source episode; else
            only phase 0.
        min_episode_steps: the fewest complete blocks a kept phase has.

    Returns:
        For each source episode its phases ``0 ... frame_skip - 1`` (only 0 without
        ``every_phase``) that have at least ``min_episode_steps`` complete blocks.
    """
    phases = range(frame_skip if every_phase else 1)
    plan = []
    for source, length in enumerate(lengths.tolist()):
        for phase in phases:
            steps = max(length - phase, 0) // frame_skip
            if steps >= min_episode_steps:
                plan.append(PlannedEpisode(source, phase, steps))
    return plan


def resize_frames(frames: torch.Tensor, size: int) -> torch.Tensor:
    """uint8 ``[n, 3, H, W]`` -> uint8 ``[n, 3, size, size]`` (bilinear, antialiased).

    Args:
        frames: uint8 frames ``[n, 3, H, W]``.
        size: the new height and width.

    Returns:
        The resized uint8 frames ``[n, 3, size, size]``.
    """
    out = F.interpolate(frames.float(), size=(size, size), mode="bilinear", antialias=True)
    return out.round_().clamp_(0, 255).to(torch.uint8)


def model_step_rows(
    columns: dict[str, np.ndarray],
    planned: PlannedEpisode,
    frame_skip: int,
    episode: int,
    resize_to: int | None = None,
    nan_fill: np.ndarray | float = 0.0,
) -> tuple[TensorDict, int]:
    """The rows of a planned episode from its source episode's columns.

    Args:
        columns: the source episode's columns (``[L, ...]`` each, as ``HDF5Source.episode``
            gives).
        planned: the planned episode.
        frame_skip: env steps per model step.
        episode: the episode index written as ``episode``.
        resize_to: the size to resize ``pixels`` to; None: not resized.
        nan_fill: what NaN action entries are written as (a value per action dimension
            ``[A]``, or one for all).

    Returns:
        The rows (batch ``[planned.steps]``): ``pixels`` uint8 ``[3, H, W]`` (resized to
        ``resize_to`` when given), ``action`` float32 ``[frame_skip * A]``, every other
        column as float32 ``[D]``, ``episode`` (= ``episode``) and ``step`` int64; and how
        many NaN action entries were written as ``nan_fill``.
    """
    n, start = planned.steps, planned.phase
    frames = slice(start, start + n * frame_skip, frame_skip)  # the block starts
    action = columns["action"][start : start + n * frame_skip].astype(np.float32)
    nan = np.isnan(action)
    action = np.where(nan, np.asarray(nan_fill, dtype=np.float32), action)
    action = action.reshape(n, frame_skip * action.shape[-1])
    pixels = torch.from_numpy(np.ascontiguousarray(columns["pixels"][frames])).permute(0, 3, 1, 2)
    if resize_to is not None:
        pixels = resize_frames(pixels, resize_to)
    rows = {
        name: torch.from_numpy(data[frames].astype(np.float32))
        for name, data in columns.items()
        if name not in ("pixels", "action")
    }
    rows.update(
        pixels=pixels.contiguous(),
        action=torch.from_numpy(action),
        episode=torch.full((n,), episode, dtype=torch.int64),
        step=torch.arange(n, dtype=torch.int64),
    )
    return TensorDict(rows, batch_size=[n]), int(nan.sum())


def _positive_int(name: str, value: int) -> int:
    if isinstance(value, bool) or int(value) != value or value < 1:
        raise DatasetError(f"import_hdf5: {name} must be a positive integer, got {value!r}.")
    return int(value)


def _env_action_bounds(
    env: str, image_size: int, action_dim: int, src: Path, env_options: dict
) -> tuple[float, float]:
    """The action bounds of goal env ``env`` (built with ``env_options``), whose action size
    must be the file's."""
    gym_env = make_goal_gym_env(env, image_size=image_size, **env_options)
    space = gym_env.action_space
    gym_env.close()
    if int(np.prod(space.shape)) != action_dim:
        raise DatasetError(
            f"{src}: column 'action' has {action_dim} entries per env step; env {env!r} takes "
            f"{int(np.prod(space.shape))}. Import it for the env it was recorded in."
        )
    return float(np.min(space.low)), float(np.max(space.high))


def _import_meta(
    source: HDF5Source,
    env: str,
    frame_skip: int,
    image_size: int,
    plan: list[PlannedEpisode],
    settings: dict,
    env_options: dict,
) -> DatasetMeta:
    """The metadata of the import of ``source`` by ``plan`` (nothing written yet)."""
    low, high = _env_action_bounds(env, image_size, source.action_dim, source.path, env_options)
    return DatasetMeta(
        env=env,
        image_size=image_size,
        frame_skip=frame_skip,
        action_dim=source.action_dim,
        action_low=low,
        action_high=high,
        episode_steps=min(p.steps for p in plan),
        policy=POLICY,
        seed=0,
        target_episodes=len(plan),
        capacity=sum(p.steps for p in plan),
        extra={
            "source_file": str(source.path.resolve()),
            "source": source.fingerprint(),
            "import": settings,
            "filled_nan_actions": 0,
            **({ENV_OPTIONS: env_options} if env_options else {}),
        },
    )


def import_hdf5(
    src: str | Path,
    out: str | Path,
    *,
    env: str,
    frame_skip: int,
    image_size: int,
    resize: bool = False,
    every_phase: bool = True,
    min_episode_steps: int = 1,
    extra_columns: Sequence[str] | None = None,
    progress: bool = True,
    env_options: dict | None = None,
) -> DatasetMeta:
    """Import (or resume importing) a stable-worldmodel HDF5 file into a dataset folder.

    Streams one source episode at a time (memory: one episode's columns and rows, never a
    whole column) through the collector's writer: rows first, then ``meta.json``
    atomically, so a killed import counts only whole episodes, loads as incomplete, and the
    same call resumes it without duplicating an episode. ``meta.extra`` records the source
    (``source_file``; ``source``: its size, mtime and layout hash, checked on resume), the
    import settings (with the action column's statistics, ``action_stats``) and
    ``filled_nan_actions``.

    Args:
        src: the stable-worldmodel HDF5 file.
        out: the dataset folder.
        env: the goal env the data was recorded in (its action size must be the file's).
        frame_skip: env steps per model step.
        image_size: the frames' size; a file of another size raises unless ``resize``.
        resize: resize frames to ``image_size`` (bilinear, antialiased, ``torch``).
        every_phase: one episode per block phase (the reference's clips); else phase 0 only.
        min_episode_steps: drop (phase) episodes with fewer model steps.
        extra_columns: observation columns besides ``pixels`` and ``action``; ``None``:
            ``proprio`` and ``state`` where the file has them.
        progress: show a progress bar.
        env_options: keyword arguments of the env's constructor the recipes will evaluate
            with (e.g. the reference's rendering), kept in ``meta.extra["env_options"]``.

    Returns:
        The final metadata.

    Raises:
        DatasetError: if a count is not a positive integer, the frames are not
            ``image_size`` without ``resize``, no episode has ``min_episode_steps`` complete
            blocks, the env's action size is not the file's, or the dataset at ``out``
            cannot be resumed with these settings.
    """
    src, out = Path(src), Path(out)
    frame_skip = _positive_int("frame_skip", frame_skip)
    image_size = _positive_int("image_size", image_size)
    min_episode_steps = _positive_int("min_episode_steps", min_episode_steps)
    options = dict(env_options or {})
    with HDF5Source(src, extra_columns) as source:
        height, width = source.pixel_size
        if (height, width) != (image_size, image_size) and not resize:
            raise DatasetError(
                f"{src}: column 'pixels' holds {height}x{width} frames; the config asks for "
                f"image_size={image_size}. Use image_size={height} (for square frames) or "
                "resize them on import (resize=True; tcwm-collect hdf5.resize=true)."
            )
        plan = episode_plan(source.lengths, frame_skip, every_phase, min_episode_steps)
        if not plan:
            raise DatasetError(
                f"{src}: no episode has {min_episode_steps} complete block(s) of "
                f"frame_skip={frame_skip} env steps (episodes have {source.lengths.min()}-"
                f"{source.lengths.max()} env steps); lower frame_skip or min_episode_steps."
            )
        mean, std = source.action_statistics()
        settings = {
            "action_stats": {"mean": mean.tolist(), "std": std.tolist()},
            "every_phase": bool(every_phase),
            "min_episode_steps": min_episode_steps,
            "resize": bool(resize),
            "columns": list(source.columns),
        }
        wanted = _import_meta(source, env, frame_skip, image_size, plan, settings, options)
        resize_to = image_size if resize else None

        def rows_of(index: int, columns: dict[str, np.ndarray]) -> tuple[TensorDict, int]:
            return model_step_rows(columns, plan[index], frame_skip, index, resize_to, mean)

        writer = open_writer(
            out,
            wanted,
            lambda: rows_of(0, source.episode(plan[0].source))[0][0],
            RESUME_EXTRA,
        )
        todo = range(writer.meta.num_episodes, len(plan))
        bar = tqdm(
            total=len(plan), initial=todo.start, desc=f"import {src.name}", disable=not progress
        )
        written = 0
        with bar:
            for source_episode, group in itertools.groupby(todo, key=lambda i: plan[i].source):
                columns = source.episode(source_episode)
                for index in group:
                    rows, filled = rows_of(index, columns)
                    writer.meta.extra["filled_nan_actions"] += filled
                    writer.append(rows)
                    written += rows.bytes()
                    bar.update(1)
                if written >= REOPEN_BYTES:
                    writer, written = DatasetWriter.resume(out), 0
    return writer.meta
