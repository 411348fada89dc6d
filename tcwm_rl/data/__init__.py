"""Replay buffers and datasets."""

from tcwm_rl.data.replay import (
    DEFAULT_TRAJ_KEY,
    buffer_snapshot,
    make_replay_buffer,
    restore_buffer,
)

__all__ = ["DEFAULT_TRAJ_KEY", "buffer_snapshot", "make_replay_buffer", "restore_buffer"]
