"""Episode evaluation of a policy on a TorchRL env, with GIF videos that also go to the
run's logger (wandb, TensorBoard) when it takes videos."""

from __future__ import annotations

import importlib.util
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import imageio.v2 as imageio
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.record.loggers import Logger, MLFlowLogger, TensorboardLogger, WandbLogger

from tcwm_rl.loops.video import VIDEO_KEY

# Logger class -> (the module its ``log_video`` encodes with, extra ``log_video`` kwargs).
# wandb encodes through moviepy (a GIF needs no ffmpeg); TensorBoard's ``add_video`` imports
# ``moviepy.editor``, which only moviepy < 2 has; mlflow writes MP4 with torchcodec. CSV is
# not here: its ``log_video`` writes MP4 through torchcodec too, and the GIF is its video.
VIDEO_LOGGERS: dict[type[Logger], tuple[str, dict[str, Any]]] = {
    WandbLogger: ("moviepy", {"format": "gif"}),
    TensorboardLogger: ("moviepy.editor", {}),
    MLFlowLogger: ("torchcodec", {}),
}


@dataclass
class EvalResult:
    """Per-episode returns (and successes when the env reports ``success``, tasks when it is
    a multi-task env's).

    Args:
        returns: the return of each episode.
        successes: each episode's success (1.0 or 0.0); empty when the env reports none.
        tasks: each episode's task index (its ``"task"``); empty for a single-task env.
    """

    returns: list[float]
    successes: list[float] = field(default_factory=list)
    tasks: list[int] = field(default_factory=list)

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def success_rate(self) -> float | None:
        return float(np.mean(self.successes)) if self.successes else None

    def by_task(self) -> dict[int, EvalResult]:
        """The episodes of each task (index -> its episodes), in task order; {} single-task."""
        split: dict[int, EvalResult] = {}
        for i, task in enumerate(self.tasks):
            part = split.setdefault(task, EvalResult(returns=[]))
            part.returns.append(self.returns[i])
            if self.successes:
                part.successes.append(self.successes[i])
        return dict(sorted(split.items()))


def frames_from_rollout(rollout: TensorDictBase, key: str = "pixels") -> torch.Tensor:
    """The newest frame of each step of a rollout's stacked pixel frames.

    Args:
        rollout: the rollout, holding ``key`` uint8 ``[T, C, H, W]`` (C = 3 x frames).
        key: the key of the frames.

    Returns:
        The newest frames, uint8 ``[T, 3, H, W]``, on the cpu.
    """
    return rollout.get(key)[..., -3:, :, :].cpu()


def write_video(path: str | Path, frames: np.ndarray, fps: int = 25) -> Path:
    """Write ``frames [T, H, W, 3]`` as a GIF (``.gif``) or MP4 through imageio.

    Args:
        path: the video file; its suffix ``.gif`` picks a GIF, anything else an MP4.
        frames: the frames, ``[T, H, W, 3]``.
        fps: frames per second.

    Returns:
        ``path`` as a ``Path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        imageio.mimsave(path, list(frames), duration=1000 / fps, loop=0)
    else:
        imageio.mimsave(path, list(frames), fps=fps)
    return path


def _importable(module: str) -> bool:
    """Whether ``module`` (dotted: a submodule too, whose parents this imports) can be imported."""
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:  # a parent package is missing
        return False


def log_episode_video(
    logger: Logger | None,
    frames: torch.Tensor,
    path: str | Path,
    name: str,
    step: int | None = None,
    fps: int = 25,
) -> Path:
    """Write ``frames`` as a GIF and pass them to the run's logger when it takes videos.

    Writes ``frames`` as the GIF ``path`` and passes them to
    ``logger.log_video(name, frames[None], step=step)`` for the backends of
    :data:`VIDEO_LOGGERS` (wandb, TensorBoard, mlflow). A CSV logger (or none) keeps the GIF
    only. When the package a backend encodes videos with is missing, a warning names it and
    the GIF is still written.

    Args:
        logger: the run's logger; None: the GIF only.
        frames: the frames, uint8 ``[T, 3, H, W]``.
        path: the GIF file.
        name: the video's name in the logger.
        step: the step the video is logged at.
        fps: frames per second.

    Returns:
        ``path`` as a ``Path``.
    """
    frames = frames.cpu()
    path = write_video(path, frames.permute(0, 2, 3, 1).numpy().astype(np.uint8), fps=fps)
    backend = next((v for cls, v in VIDEO_LOGGERS.items() if isinstance(logger, cls)), None)
    if backend is None:
        return path
    module, kwargs = backend
    if not _importable(module):
        warnings.warn(
            f"{type(logger).__name__}.log_video needs {module}, which is not installed: "
            f"the video {name!r} is only in {path}",
            stacklevel=2,
        )
        return path
    logger.log_video(name, frames[None], step=step, fps=fps, **kwargs)
    return path


def evaluate(
    env: EnvBase,
    policy,
    episodes: int,
    max_steps: int,
    video_dir: str | Path | None = None,
    video_episodes: int = 0,
    video_prefix: str = "eval",
    logger: Logger | None = None,
    step: int | None = None,
) -> EvalResult:
    """Run ``episodes`` episodes with deterministic exploration.

    Reads ``("next", "reward")``, ``("next", "success")`` and ``"task"`` when present and
    ``video_pixels`` (``tcwm_rl.loops.video``), else ``pixels``, for the first
    ``video_episodes`` videos: ``video_dir/<prefix>_ep<i>.gif``, also logged to ``logger``
    as ``<prefix>/video_ep<i>`` at ``step`` (:func:`log_episode_video`).
    An episode succeeds when its last step's ``success`` is True if the env says
    ``episode_success = "final"`` (Meta-World, as TD-MPC2's evaluation), else when any
    step's is.

    Args:
        env: the env to evaluate on.
        policy: the policy; None acts at random.
        episodes: the number of episodes.
        max_steps: the most steps of an episode.
        video_dir: the folder of the videos; None: no videos.
        video_episodes: the number of first episodes recorded as videos.
        video_prefix: the prefix ``<prefix>`` of the videos' file and logger names.
        logger: the run's logger the videos also go to; None: files only.
        step: the step the videos are logged at.

    Returns:
        The episodes' returns and successes.
    """
    result = EvalResult(returns=[])
    final_success = getattr(env, "episode_success", "any") == "final"
    if hasattr(policy, "reset"):
        policy.reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for episode in range(episodes):
            rollout = env.rollout(
                max_steps, policy=policy, auto_reset=True, break_when_any_done=True
            )
            result.returns.append(float(rollout.get(("next", "reward")).sum()))
            if "task" in rollout:
                result.tasks.append(int(rollout.get("task")[0].item()))
            success = rollout.get(("next", "success"), None)
            if success is not None:
                episode_success = success[-1] if final_success else success
                result.successes.append(float(episode_success.any()))
            frame_key = next((k for k in (VIDEO_KEY, "pixels") if k in rollout), None)
            if video_dir is not None and episode < video_episodes and frame_key is not None:
                log_episode_video(
                    logger,
                    frames_from_rollout(rollout, frame_key),
                    Path(video_dir) / f"{video_prefix}_ep{episode}.gif",
                    f"{video_prefix}/video_ep{episode}",
                    step,
                )
    return result
