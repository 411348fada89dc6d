"""File helpers every layer may use: atomic writes, checksums, reading checkpoints, and the
import of an optional dependency that names its extra when missing."""

from tcwm_rl.utils.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_PREFIX,
    CheckpointError,
    check_checkpoint,
    find_checkpoint,
    load_checkpoint,
)
from tcwm_rl.utils.files import (
    atomic_dir,
    atomic_write,
    file_sha1,
    fsync_dir,
    fsync_tree,
    publish_dir,
    write_json_atomic,
    write_text_atomic,
)
from tcwm_rl.utils.imports import LazyRegistry, require

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_PREFIX",
    "CheckpointError",
    "LazyRegistry",
    "atomic_dir",
    "atomic_write",
    "check_checkpoint",
    "file_sha1",
    "find_checkpoint",
    "fsync_dir",
    "fsync_tree",
    "load_checkpoint",
    "publish_dir",
    "require",
    "write_json_atomic",
    "write_text_atomic",
]
