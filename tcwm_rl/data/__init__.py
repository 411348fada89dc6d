"""Replay buffers, offline datasets on disk, their collection and their import from
stable-worldmodel HDF5 files."""

from tcwm_rl.data.collect import (
    POLICIES,
    CorrelatedRandomPolicy,
    collect_dataset,
    collect_episode,
    default_dataset_dir,
    get_policy,
)
from tcwm_rl.data.embeddings import cache_embeddings, load_cached_embeddings
from tcwm_rl.data.hdf5_import import episode_plan, import_hdf5, model_step_rows
from tcwm_rl.data.hdf5_source import HDF5Source
from tcwm_rl.data.normalization import ActionNormalizer
from tcwm_rl.data.offline import (
    CHECKED_FIELDS,
    ENV_OPTIONS,
    FORMAT_VERSION,
    DatasetError,
    DatasetMeta,
    DatasetWriter,
    OfflineDataset,
    load_dataset,
    make_window_buffer,
    read_meta,
    verify_dataset,
)
from tcwm_rl.data.replay import (
    DEFAULT_TRAJ_KEY,
    PRIORITY_WEIGHT_KEY,
    PrioritizedTrajectorySampler,
    PrioritySettings,
    ReplayBufferAdapter,
    TaskBalancedSliceSampler,
    TrajectoryReplayBuffer,
    load_buffer,
    make_replay_buffer,
    read_buffer,
    update_slice_priorities,
)
from tcwm_rl.data.writing import open_writer

__all__ = [
    "ActionNormalizer",
    "CHECKED_FIELDS",
    "DEFAULT_TRAJ_KEY",
    "FORMAT_VERSION",
    "POLICIES",
    "PRIORITY_WEIGHT_KEY",
    "PrioritizedTrajectorySampler",
    "PrioritySettings",
    "TaskBalancedSliceSampler",
    "CorrelatedRandomPolicy",
    "DatasetError",
    "DatasetMeta",
    "DatasetWriter",
    "HDF5Source",
    "OfflineDataset",
    "ReplayBufferAdapter",
    "TrajectoryReplayBuffer",
    "cache_embeddings",
    "ENV_OPTIONS",
    "collect_dataset",
    "collect_episode",
    "default_dataset_dir",
    "episode_plan",
    "get_policy",
    "import_hdf5",
    "load_cached_embeddings",
    "load_buffer",
    "load_dataset",
    "make_replay_buffer",
    "make_window_buffer",
    "model_step_rows",
    "read_buffer",
    "open_writer",
    "read_meta",
    "update_slice_priorities",
    "verify_dataset",
]
