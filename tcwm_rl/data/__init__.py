"""Replay buffers, offline datasets on disk and their collection."""

from tcwm_rl.data.collect import (
    POLICIES,
    CorrelatedRandomPolicy,
    collect_dataset,
    collect_episode,
    default_dataset_dir,
    get_policy,
)
from tcwm_rl.data.embeddings import cache_embeddings, load_cached_embeddings
from tcwm_rl.data.offline import (
    CHECKED_FIELDS,
    FORMAT_VERSION,
    DatasetError,
    DatasetMeta,
    DatasetWriter,
    OfflineDataset,
    load_dataset,
    make_window_buffer,
    read_meta,
)
from tcwm_rl.data.replay import (
    DEFAULT_TRAJ_KEY,
    ReplayBufferAdapter,
    TrajectoryReplayBuffer,
    load_buffer,
    make_replay_buffer,
    read_buffer,
)

__all__ = [
    "CHECKED_FIELDS",
    "DEFAULT_TRAJ_KEY",
    "FORMAT_VERSION",
    "POLICIES",
    "CorrelatedRandomPolicy",
    "DatasetError",
    "DatasetMeta",
    "DatasetWriter",
    "OfflineDataset",
    "ReplayBufferAdapter",
    "TrajectoryReplayBuffer",
    "cache_embeddings",
    "collect_dataset",
    "collect_episode",
    "default_dataset_dir",
    "get_policy",
    "load_cached_embeddings",
    "load_buffer",
    "load_dataset",
    "make_replay_buffer",
    "make_window_buffer",
    "read_buffer",
    "read_meta",
]
