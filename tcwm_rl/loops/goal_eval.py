"""LeWM's goal-reaching evaluation: start at a random state of a dataset episode (a held-out
one, ``sample_goal_tasks``, or any row of the dataset as the reference draws them,
``sample_dataset_tasks``), the goal is the state ``goal_offset`` env steps later in the same
episode, act for ``budget`` env steps, success by the environment's own criterion."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tcwm_rl.data.normalization import ActionNormalizer
from tcwm_rl.data.offline import OfflineDataset
from tcwm_rl.loops.evaluation import write_video
from tcwm_rl.loops.plot import plot_goal_eval
from tcwm_rl.utils import write_json_atomic


@dataclass(frozen=True)
class GoalTask:
    """One evaluation episode: dataset ``episode``, start model ``step`` and the states.

    Args:
        episode: the dataset episode.
        step: the start model step in the episode.
        start_state: the state at ``step``.
        goal_state: the goal state, ``goal_offset`` env steps later in the same episode.
    """

    episode: int
    step: int
    start_state: np.ndarray
    goal_state: np.ndarray


@dataclass
class GoalEvalResult:
    """The per-task outcomes of a goal-reaching evaluation, and its plan times.

    Times are all amortised per env.

    Args:
        successes: per task, whether it succeeded.
        plan_seconds: per batched call that solved, its time.
        success_steps: per task, the env steps until the first success, None when it never
            came.
        final_states: per task, the env's ``info["state"]`` where the task stopped.
        held_at_start: per task, whether the criterion already held at the start state (any
            policy that keeps still succeeds there).
        solves: per task, the policy's solves in the task's episode.
        episode_plan_seconds: per task, the policy's time over the episode.
    """

    successes: list[bool]
    plan_seconds: list[float] = field(default_factory=list)
    success_steps: list[int | None] = field(default_factory=list)
    final_states: list[list[float]] = field(default_factory=list)
    held_at_start: list[bool] = field(default_factory=list)
    solves: list[int] = field(default_factory=list)
    episode_plan_seconds: list[float] = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.successes))

    @property
    def confidence_interval(self) -> tuple[float, float]:
        """Wilson 95% interval of the success rate."""
        n, p, z = len(self.successes), self.success_rate, 1.96
        centre = (p + z * z / (2 * n)) / (1 + z * z / n)
        half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
        return max(0.0, centre - half), min(1.0, centre + half)

    @property
    def median_plan_seconds(self) -> float | None:
        return float(np.median(self.plan_seconds)) if self.plan_seconds else None

    def summary(self) -> dict[str, float | int | None]:
        low, high = self.confidence_interval
        per_episode = self.episode_plan_seconds
        return {
            "episodes": len(self.successes),
            "success_rate": self.success_rate,
            "ci_low": low,
            "ci_high": high,
            "median_plan_s": self.median_plan_seconds,
            "solves_per_episode": float(np.mean(self.solves)) if self.solves else None,
            "median_episode_plan_s": float(np.median(per_episode)) if per_episode else None,
            "held_at_start": int(sum(self.held_at_start)),
        }

    def task_records(self, tasks: list[GoalTask]) -> list[dict]:
        """One row per task, for failure analysis from ``eval.json``.

        Args:
            tasks: the tasks, in the order of the results.

        Returns:
            One dict per task: dataset episode and step, start, goal and final state,
            success and the step it came at (also ``held_at_start``, ``solves``, ``plan_s``).
        """
        return [
            {
                "episode": task.episode,
                "step": task.step,
                "success": success,
                "success_step": step,
                "start_state": task.start_state.tolist(),
                "goal_state": task.goal_state.tolist(),
                "final_state": final,
                "held_at_start": held,
                "solves": solves,
                "plan_s": seconds,
            }
            for task, success, step, final, held, solves, seconds in zip(
                tasks,
                self.successes,
                self.success_steps,
                self.final_states,
                self.held_at_start,
                self.solves,
                self.episode_plan_seconds,
                strict=True,
            )
        ]


def _offset_steps(dataset: OfflineDataset, goal_offset: int) -> int:
    """``goal_offset`` env steps in model steps (rows) of ``dataset``."""
    frame_skip = dataset.meta.frame_skip
    if goal_offset % frame_skip:
        raise ValueError(
            f"goal_offset ({goal_offset} env steps) must be a multiple of the dataset's "
            f"frame_skip ({frame_skip})."
        )
    return goal_offset // frame_skip


def _task(dataset: OfflineDataset, episode: int, step: int, offset: int) -> GoalTask:
    rows = dataset.episode(episode)
    return GoalTask(
        episode,
        step,
        rows["state"][step].numpy().copy(),
        rows["state"][step + offset].numpy().copy(),
    )


def sample_goal_tasks(
    dataset: OfflineDataset,
    episodes: torch.Tensor,
    num_tasks: int,
    goal_offset: int,
    seed: int = 0,
) -> list[GoalTask]:
    """``num_tasks`` (start, goal) pairs from the given dataset episodes.

    A random start model step and the state exactly ``goal_offset`` env steps later in the
    same episode.

    Args:
        dataset: the offline dataset.
        episodes: the dataset episodes to draw from (e.g. the held-out split).
        num_tasks: the number of tasks.
        goal_offset: env steps from start to goal; a multiple of the dataset's frame skip.
        seed: the seed of the draws.

    Returns:
        The tasks.

    Raises:
        ValueError: if ``goal_offset`` is not a multiple of the frame skip or does not fit in
            an episode, or there are no episodes to draw from.
    """
    length = dataset.meta.episode_steps
    offset = _offset_steps(dataset, goal_offset)
    if offset >= length:
        raise ValueError(
            f"goal_offset ({goal_offset} env steps = {offset} model steps) does not fit in "
            f"episodes of {length} model steps."
        )
    if len(episodes) == 0:
        raise ValueError("sample_goal_tasks: no episodes to draw from (held-out split is empty).")
    rng = np.random.default_rng(seed)
    tasks = []
    for _ in range(num_tasks):
        episode = int(episodes[rng.integers(len(episodes))])
        tasks.append(_task(dataset, episode, int(rng.integers(length - offset)), offset))
    return tasks


def sample_dataset_tasks(
    dataset: OfflineDataset, num_tasks: int, goal_offset: int, seed: int = 42
) -> list[GoalTask]:
    """``num_tasks`` start rows drawn as LeWM's reference draws them.

    As stable-worldmodel 0.1.1, ``scripts/plan/eval_wm.py``: from every row of the dataset
    (training episodes included: its evaluation file is its training file) whose state
    ``goal_offset`` env steps later is in the same episode, without replacement, by
    ``np.random.default_rng(seed).choice(n - 1)`` over the ``n`` such rows (its quirk: the
    last one is never drawn), in row order.

    Args:
        dataset: the offline dataset.
        num_tasks: the number of tasks.
        goal_offset: env steps from start to goal; a multiple of the dataset's frame skip.
        seed: the seed of the draw.

    Returns:
        The tasks.

    Raises:
        ValueError: if ``goal_offset`` is not a multiple of the frame skip, or the dataset
            has too few start rows for ``num_tasks``.
    """
    offset = _offset_steps(dataset, goal_offset)
    lengths = dataset.episode_lengths
    usable = (lengths - offset).clamp_min(0)  # start rows per episode
    episodes = torch.arange(len(lengths)).repeat_interleave(usable)
    steps = torch.arange(int(usable.sum())) - (usable.cumsum(0) - usable).repeat_interleave(usable)
    if num_tasks > len(steps) - 1:
        raise ValueError(
            f"sample_dataset_tasks: {num_tasks} tasks asked for, but the dataset has "
            f"{len(steps)} start rows with the goal {goal_offset} env steps later in the same "
            f"episode (at most {max(len(steps) - 1, 0)} can be drawn); ask for fewer tasks or "
            "use a larger dataset."
        )
    picks = np.sort(np.random.default_rng(seed).choice(len(steps) - 1, num_tasks, replace=False))
    return [_task(dataset, int(episodes[i]), int(steps[i]), offset) for i in picks]


class RandomBlockPolicy(TensorDictModuleBase):
    """Uniform random action blocks in ``[low, high]``: the baseline of the protocol.

    Writes ``action`` ``[B, action_dim]``; ``reset()`` is a no-op.

    Args:
        action_dim: the size of an action block.
        low: the lowest action.
        high: the highest action.
    """

    in_keys = ["pixels"]
    out_keys = ["action"]
    num_solves = 0  # it draws, it never solves

    def __init__(self, action_dim: int, low: float = -1.0, high: float = 1.0) -> None:
        super().__init__()
        self.action_dim, self.low, self.high = action_dim, low, high

    def reset(self) -> None:
        pass

    def forward(self, td: TensorDict) -> TensorDict:
        action = torch.rand(*td.batch_size, self.action_dim) * (self.high - self.low) + self.low
        td.set("action", action)
        return td


def _stack_obs(observations: list[dict[str, np.ndarray]], is_init: bool) -> TensorDict:
    def chw(key: str) -> torch.Tensor:
        return torch.from_numpy(np.stack([o[key].transpose(2, 0, 1) for o in observations]))

    batch = len(observations)
    return TensorDict(
        {
            "pixels": chw("pixels"),
            "goal_pixels": chw("goal_pixels"),
            "proprio": torch.from_numpy(np.stack([o["proprio"] for o in observations])),
            "goal_proprio": torch.from_numpy(np.stack([o["goal_proprio"] for o in observations])),
            "is_init": torch.full((batch, 1), is_init),
        },
        batch_size=[batch],
    )


def evaluate_goal_reaching(
    make_env: Callable[[], gymnasium.Env],
    tasks: list[GoalTask],
    policy: TensorDictModuleBase,
    frame_skip: int,
    budget: int = 50,
    num_envs: int = 10,
    video_dir: str | Path | None = None,
    num_videos: int = 3,
    device: str | torch.device = "cpu",
    action_normalizer: ActionNormalizer | None = None,
) -> GoalEvalResult:
    """Run every task for ``budget`` env steps, ``num_envs`` at a time in lockstep.

    ``policy`` (e.g. ``LatentMPC`` with ``GoalLatentCost``) reads ``pixels``,
    ``goal_pixels`` (uint8 ``[B, 3, H, W]``), ``proprio``, ``goal_proprio`` and ``is_init``
    (on ``device``) and writes an action block ``action [B, frame_skip * A]``, once per block;
    its ``frame_skip`` env actions are executed in turn. With ``action_normalizer`` the
    policy acts in its z-scored space and each block is de-normalised before ``env.step``.
    A task succeeds when the env's criterion holds at any step of the budget; the env then
    stops moving (its further actions are not applied). A policy's ``num_solves`` (LatentMPC:
    solves since ``reset()``; with a receding horizon > 1 most calls execute a pending block)
    counts its solves, else every call is one. ``plan_seconds`` holds the time of each batched
    call that solved divided by the number of envs in it (the amortised time of one plan);
    ``solves`` and ``episode_plan_seconds`` the solves and the amortised policy time of each
    task's episode. Videos (start | goal | what happened) of the first ``num_videos`` tasks go
    to ``video_dir`` as GIFs.

    Args:
        make_env: builds one env.
        tasks: the tasks to run.
        policy: the policy that writes action blocks.
        frame_skip: env actions per action block.
        budget: env steps per task; a multiple of ``frame_skip``.
        num_envs: the envs run in lockstep.
        video_dir: the folder of the videos; None: no videos.
        num_videos: the number of first tasks recorded as videos.
        device: the device the policy's inputs are on.
        action_normalizer: de-normalises the policy's z-scored action blocks; None: env
            actions.

    Returns:
        The per-task outcomes and plan times.

    Raises:
        ValueError: if ``budget`` is not a multiple of ``frame_skip``.
    """
    if budget % frame_skip:
        raise ValueError(f"budget ({budget}) must be a multiple of frame_skip ({frame_skip}).")
    envs = [make_env() for _ in range(min(num_envs, len(tasks)))]
    result = GoalEvalResult(successes=[])
    for first in range(0, len(tasks), len(envs)):
        chunk = tasks[first : first + len(envs)]
        active = envs[: len(chunk)]
        resets = [
            env.reset(options={"state": t.start_state, "goal_state": t.goal_state})
            for env, t in zip(active, chunk, strict=True)
        ]
        obs = [o for o, _ in resets]
        result.held_at_start.extend(bool(info["success"]) for _, info in resets)
        frames = [[o["pixels"]] for o in obs]
        goals = [o["goal_pixels"] for o in obs]
        done = np.zeros(len(chunk), dtype=bool)
        success_steps: list[int | None] = [None] * len(chunk)
        states = [t.start_state for t in chunk]
        policy.reset()
        episode_seconds = 0.0
        for block in range(budget // frame_skip):
            td = _stack_obs(obs, is_init=block == 0).to(device)
            solved = _solve_count(policy, block)
            start = time.perf_counter()
            with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
                actions = policy(td).get("action")
                if action_normalizer is not None:
                    actions = action_normalizer.denormalize(actions)
                actions = actions.cpu().numpy()
            seconds = (time.perf_counter() - start) / len(chunk)
            episode_seconds += seconds
            if _solve_count(policy, block + 1) > solved:
                result.plan_seconds.append(seconds)
            for i, env in enumerate(active):
                for k, a in enumerate(actions[i].reshape(frame_skip, -1)):
                    if done[i]:
                        break
                    obs[i], _, _, _, info = env.step(a)
                    states[i] = info["state"]
                    done[i] = bool(info["success"])
                    if done[i]:
                        success_steps[i] = block * frame_skip + k + 1
                frames[i].append(obs[i]["pixels"])
        result.successes.extend(done.tolist())
        result.solves.extend([_solve_count(policy, budget // frame_skip)] * len(chunk))
        result.episode_plan_seconds.extend([episode_seconds] * len(chunk))
        result.success_steps.extend(success_steps)
        result.final_states.extend(np.asarray(s, dtype=float).tolist() for s in states)
        if video_dir is not None:
            for i in range(len(chunk)):
                if first + i < num_videos:
                    _write_task_video(
                        Path(video_dir) / f"task{first + i:03d}.gif", frames[i], goals[i]
                    )
    for env in envs:
        env.close()
    return result


def _solve_count(policy: TensorDictModuleBase, calls: int) -> int:
    """The policy's solves this episode after ``calls`` calls: its ``num_solves`` where it
    counts them, else one per call."""
    return getattr(policy, "num_solves", calls)


def _write_task_video(path: Path, frames: list[np.ndarray], goal: np.ndarray) -> None:
    """Each frame shows start | goal | current, side by side."""
    start = frames[0]
    tiles = [np.concatenate([start, goal, f], axis=1) for f in frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    write_video(path, np.stack(tiles), fps=4)


def run_goal_evaluation(
    make_env: Callable[[], gymnasium.Env],
    tasks: list[GoalTask],
    planner: TensorDictModuleBase,
    baseline: TensorDictModuleBase,
    frame_skip: int,
    out_dir: str | Path,
    budget: int = 50,
    num_envs: int = 10,
    num_videos: int = 3,
    train_history: list[dict[str, float]] | None = None,
    title: str = "goal reaching",
    device: str | torch.device = "cpu",
    action_normalizer: ActionNormalizer | None = None,
) -> dict:
    """The protocol for ``planner`` and for ``baseline`` on the same ``tasks``.

    Writes ``eval.json`` (both summaries), ``summary.png`` and the planner's videos to
    ``out_dir``.

    Args:
        make_env: builds one env.
        tasks: the tasks to run.
        planner: the planner, acting in the z-scored space of ``action_normalizer`` when
            given.
        baseline: the baseline policy (env actions).
        frame_skip: env actions per action block.
        out_dir: the folder of ``eval.json``, ``summary.png`` and ``videos/``.
        budget: env steps per task.
        num_envs: the envs run in lockstep.
        num_videos: the number of first tasks recorded as the planner's videos.
        train_history: the training metrics plotted in ``summary.png``; None: none.
        title: the figure's title.
        device: the device the policies' inputs are on.
        action_normalizer: de-normalises the planner's action blocks; None: env actions.

    Returns:
        The report: both summaries, ``budget`` and the per-task records.
    """
    out_dir = Path(out_dir)
    common = dict(frame_skip=frame_skip, budget=budget, num_envs=num_envs, device=device)
    planned = evaluate_goal_reaching(
        make_env,
        tasks,
        planner,
        video_dir=out_dir / "videos",
        num_videos=num_videos,
        action_normalizer=action_normalizer,
        **common,
    )
    reference = evaluate_goal_reaching(make_env, tasks, baseline, **common)
    report = {
        "planner": planned.summary(),
        "random": reference.summary(),
        "budget": budget,
        "tasks": {
            "planner": planned.task_records(tasks),
            "random": reference.task_records(tasks),
        },
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out_dir / "eval.json", report)
    plot_goal_eval(train_history or [], planned, reference, out_dir / "summary.png", title)
    return report
