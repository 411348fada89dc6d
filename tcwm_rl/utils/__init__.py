"""File helpers every layer may use: atomic writes, checksums, checkpoint files, and the
import of an optional dependency that names its extra when missing."""

from tcwm_rl.utils.checkpoint import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)
from tcwm_rl.utils.files import (
    atomic_dir,
    atomic_write,
    file_sha1,
    write_json_atomic,
    write_text_atomic,
)
from tcwm_rl.utils.imports import LazyRegistry, require

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "LazyRegistry",
    "atomic_dir",
    "atomic_write",
    "file_sha1",
    "load_checkpoint",
    "require",
    "save_checkpoint",
    "write_json_atomic",
    "write_text_atomic",
]
