"""Episode evaluation of a policy on a TorchRL env, with optional GIF/MP4 videos."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type


@dataclass
class EvalResult:
    """Per-episode returns (and successes when the env reports ``success``)."""

    returns: list[float]
    successes: list[float] = field(default_factory=list)

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def success_rate(self) -> float | None:
        return float(np.mean(self.successes)) if self.successes else None


def frames_from_rollout(rollout: TensorDictBase, key: str = "pixels") -> np.ndarray:
    """``rollout[key]`` uint8 ``[T, C, H, W]`` (C = 3 x frames) -> ``[T, H, W, 3]`` (newest frame)."""
    pixels = rollout.get(key)[..., -3:, :, :]
    return pixels.permute(0, 2, 3, 1).cpu().numpy().astype(np.uint8)


def write_video(path: str | Path, frames: np.ndarray, fps: int = 25) -> Path:
    """Write ``frames [T, H, W, 3]`` as a GIF (``.gif``) or MP4 through imageio."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        imageio.mimsave(path, list(frames), duration=1000 / fps, loop=0)
    else:
        imageio.mimsave(path, list(frames), fps=fps)
    return path


def evaluate(
    env: EnvBase,
    policy,
    episodes: int,
    max_steps: int,
    video_dir: str | Path | None = None,
    video_episodes: int = 0,
    video_prefix: str = "eval",
) -> EvalResult:
    """Run ``episodes`` episodes with deterministic exploration; ``policy=None`` acts at
    random. Reads ``("next", "reward")``, ``("next", "success")`` when present and
    ``pixels`` for the first ``video_episodes`` videos."""
    result = EvalResult(returns=[])
    if hasattr(policy, "reset"):
        policy.reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for episode in range(episodes):
            rollout = env.rollout(
                max_steps, policy=policy, auto_reset=True, break_when_any_done=True
            )
            result.returns.append(float(rollout.get(("next", "reward")).sum()))
            success = rollout.get(("next", "success"), None)
            if success is not None:
                result.successes.append(float(success.any()))
            if video_dir is not None and episode < video_episodes and "pixels" in rollout:
                write_video(
                    Path(video_dir) / f"{video_prefix}_ep{episode}.gif",
                    frames_from_rollout(rollout),
                )
    return result
