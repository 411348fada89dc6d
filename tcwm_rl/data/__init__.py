"""Replay buffers and datasets."""

from tcwm_rl.data.replay import DEFAULT_TRAJ_KEY, make_replay_buffer

__all__ = ["DEFAULT_TRAJ_KEY", "make_replay_buffer"]
