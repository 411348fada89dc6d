"""The online loop: TorchRL Collector -> replay buffer -> updates -> periodic evaluation."""

from __future__ import annotations

import resource
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.checkpoint import Checkpoint, StopOnSignal
from torchrl.collectors import Collector
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.record.loggers import Logger
from tqdm.auto import tqdm

from tcwm_rl.data.replay import DEFAULT_TRAJ_KEY
from tcwm_rl.loops.checkpoint import RunCheckpoint
from tcwm_rl.loops.evaluation import EvalResult, evaluate
from tcwm_rl.loops.logging import host_scalars, trim_csv_scalars
from tcwm_rl.loops.plot import plot_learning_curve
from tcwm_rl.loops.resume import say_finished
from tcwm_rl.loops.stopping import RunStopped, notice_stop
from tcwm_rl.loops.updater import Updater
from tcwm_rl.utils import write_json_atomic
from tcwm_rl.utils.checkpoint import CheckpointError, find_checkpoint


@dataclass
class OnlineLoopConfig:
    """How long and how the online loop collects, trains, evaluates and checkpoints.

    Counts are in agent steps, TD-MPC2's unit (its ``steps``, ``eval_freq``, ``seed_steps``);
    each agent step is ``action_repeat`` env (physics) steps.

    Args:
        total_steps: the agent steps of the run.
        action_repeat: env (physics) steps per agent step.
        max_episode_steps: the most agent steps of an evaluation episode.
        seed_steps: the agent steps of random actions (the Collector's ``init_random_frames``).
        pretrain_updates: the updates done at once after the seed phase.
        updates_per_step: updates per agent step after the seed phase.
        frames_per_batch: the Collector's frames per batch.
        eval_every: evaluate every ``eval_every`` agent steps.
        eval_episodes: the episodes of each evaluation.
        checkpoint_every: checkpoint every ``checkpoint_every`` agent steps (and at the end).
        video_episodes: the episodes recorded as videos at the end.
        log_every: log the training metrics every ``log_every`` agent steps.
        keep_checkpoints: the newest checkpoints kept in the run folder (>= 1).
    """

    total_steps: int
    action_repeat: int
    max_episode_steps: int
    seed_steps: int
    pretrain_updates: int
    updates_per_step: float = 1.0
    frames_per_batch: int = 4
    eval_every: int = 5_000
    eval_episodes: int = 5
    checkpoint_every: int = 5_000
    video_episodes: int = 1
    log_every: int = 500
    keep_checkpoints: int = 2


@dataclass
class LoopState:
    """What a checkpoint keeps of the loop (``OnlineLoop.state_dict``).

    Its step counts are agent steps.
    """

    agent_steps: int = 0
    updates_due: float = 0.0
    pretrained: bool = False  # the pretraining burst is done
    pretrain_done: int = 0  # its updates so far (a stop may cut the burst short)
    traj_offset: int = 0  # added to this collector's trajectory ids
    next_traj_id: int = 0  # one more than the largest id in the buffer
    random_return: float | None = None  # the random policy's mean evaluation return
    random_tasks: dict[str, dict[str, float]] | None = None  # multi-task: its per-task means
    # one row per evaluation: agent_steps, env_steps (physics), return (mean), return_std,
    # returns (per episode), multi-task: tasks (name -> its return, success), ...
    evals: list[dict[str, Any]] = field(default_factory=list)
    # (agent steps, return) of every finished training episode, at the end of its batch
    train_returns: list[tuple[int, float]] = field(default_factory=list)
    last_eval: int = 0
    last_checkpoint: int = 0
    last_log: int = 0
    wall_seconds: float = 0.0  # seconds of running summed over resumed pieces
    peak_rss_mb: float = 0.0  # the largest resident set of any piece so far
    step_unit: str = "agent"  # absent from checkpoints that counted env steps


def peak_rss_mb() -> float:
    """This process's peak resident set size in MB.

    Returns:
        The peak from ``ru_maxrss`` (KB on Linux, bytes on macOS), in MB.
    """
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (2**20 if sys.platform == "darwin" else 2**10)


def task_summaries(env: EnvBase, result: EvalResult) -> dict[str, dict[str, float]]:
    """A multi-task env's episodes by task: name -> ``return`` (mean), ``return_std``,
    ``episodes`` and ``success`` (when reported); {} for a single-task env.

    Args:
        env: the env evaluated on (a ``MultiTaskEnv``'s ``task_names``).
        result: its evaluation.

    Returns:
        The summaries, in task order.
    """
    names = getattr(env, "task_names", None)
    summaries = {}
    for index, part in result.by_task().items():
        summary = {
            "return": part.mean_return,
            "return_std": float(np.std(part.returns)),
            "episodes": len(part.returns),
        }
        if part.success_rate is not None:
            summary["success"] = part.success_rate
        summaries[names[index] if names else str(index)] = summary
    return summaries


class _StepProgress(TensorDictModuleBase):
    """``policy`` (``None``: the env's random actions, as ``env.rollout`` draws them) with
    ``bar`` ticking once per agent step: an evaluation's progress, seen from outside it."""

    def __init__(
        self, policy: TensorDictModuleBase | None, rand_action: Callable, bar: tqdm
    ) -> None:
        super().__init__()
        self.policy, self._rand_action, self._bar = policy, rand_action, bar
        self.in_keys = list(getattr(policy, "in_keys", []))
        self.out_keys = list(getattr(policy, "out_keys", ["action"]))

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        td = self._rand_action(td) if self.policy is None else self.policy(td)
        self._bar.update()
        return td

    def reset(self) -> None:
        if hasattr(self.policy, "reset"):
            self.policy.reset()


class OnlineLoop:
    """Trains ``updater`` from data that ``policy`` collects in ``env``.

    Every count is in agent steps (``config``; env steps = agent steps x ``action_repeat``).
    Seed phase: random actions for ``seed_steps`` (the Collector's ``init_random_frames``),
    then ``pretrain_updates`` updates at once; afterwards ``updates_per_step`` updates per
    agent step, until exactly ``total_steps`` (the last collector batch is cut). Batches go
    to ``buffer`` as they come, their ``("collector", "traj_ids")`` moved past the ids it
    holds (a resumed run's collector counts from 0 again); ``("next", "episode_reward")``
    (TorchRL's ``RewardSum``) gives the training-episode returns. Evaluates
    every ``eval_every`` steps on ``eval_env`` (deterministic planner), logs to ``logger`` at
    step = agent steps (``eval/return``, ``eval/return_std``, ``eval/env_steps``,
    ``train/episode_return``, ...), checkpoints to ``out_dir/checkpoint-<n>/``
    (``RunCheckpoint`` at step = agent steps: updater, replay buffer, loop state, RNG) every
    ``checkpoint_every`` steps and at the end, then writes ``learning_curve.png`` (evaluations
    and training-episode returns against agent steps, physics steps on the top axis) and
    videos from ``video_env``; each save first checks the updater's weights and moments
    finite (``Updater.check_finite``), so no checkpoint keeps a blown-up model. A resumed run
    continues from the checkpoint's counters with a fresh episode and the optimiser settings
    that the config changed since (``optim.lr=...``, said on stderr); a finished one (at
    ``total_steps``, evaluated there) collects, trains, logs and saves nothing, says so on
    stderr and only draws a curve or videos that are missing. Each evaluation row carries
    ``agent_steps`` and ``env_steps``, keeps the per-episode ``returns`` and has ``wall_min``,
    the minutes the run has spent so far summed over its resumed pieces, and ``peak_rss_mb``,
    the largest peak resident set of any piece. ``progress`` shows tqdm bars (rate, ETA) on
    stderr: agent steps, and for the pretraining updates, each evaluation and the videos.

    SIGINT or SIGTERM during ``run`` (TorchRL's ``StopOnSignal``) stops it at the next safe
    point: after the current collector batch and its updates, evaluation and checkpoint, or
    between two pretraining updates, or after the random baseline or the final evaluation (an
    evaluation runs to its end). There it saves a checkpoint and raises :class:`RunStopped`
    (exit code 130 / 143); ``resume=true`` then continues with the same counters, update
    count, evaluation and checkpoint steps as a run that was never stopped (a cut
    pretraining burst does its remaining updates first), in a fresh episode as every resume.
    A second signal raises ``KeyboardInterrupt`` at once (the last checkpoint stays).

    Args:
        env: the env the training data is collected in.
        eval_env: the env of the evaluations.
        policy: the policy (planner) that collects and is evaluated.
        buffer: the replay buffer the batches go to.
        updater: the updater trained on buffer samples.
        logger: the run's logger; None: no logging.
        out_dir: the run folder (checkpoints, ``learning_curve.png``, videos).
        config: the counts of the run, in agent steps.
        meta: the run's identity stored with the checkpoint (``env`` titles the curve).
        video_env: the env of the final videos; None: no videos.
        progress: show tqdm bars on stderr.
        step_hooks: each called with the agent steps before collecting starts (a resumed run
            included), after each batch's updates (before its evaluation) and before
            ``evaluate_checkpoint``: schedules of the policy's settings
            (``PlannerSchedule``), e.g. ``lambda step: schedule(planner, step)``.
        after_update: called with each update's batch after its step (e.g. a prioritised
            buffer's priority update from the ``td_error`` the loss wrote into it).
    """

    def __init__(
        self,
        env: EnvBase,
        eval_env: EnvBase,
        policy,
        buffer: TensorDictReplayBuffer,
        updater: Updater,
        logger: Logger | None,
        out_dir: str | Path,
        config: OnlineLoopConfig,
        meta: dict[str, Any],
        video_env: EnvBase | None = None,
        progress: bool = True,
        step_hooks: Sequence[Callable[[int], None]] = (),
        after_update: Callable[[TensorDictBase], None] | None = None,
    ) -> None:
        self.step_hooks, self.after_update = tuple(step_hooks), after_update
        self.env, self.eval_env, self.video_env = env, eval_env, video_env
        self.policy, self.buffer, self.updater = policy, buffer, updater
        self.logger, self.out_dir, self.cfg, self.meta = logger, Path(out_dir), config, meta
        self.progress = progress
        self.state = LoopState()
        self.checkpoints = RunCheckpoint(
            self.out_dir,
            meta,
            keep_checkpoints=config.keep_checkpoints,
            updater=updater,
            replay_buffer=buffer,
            loop=self,
        )
        self._clock = (time.perf_counter(), 0.0)  # (start of this piece, wall before it)
        self._stop: StopOnSignal | None = None  # run()'s, while it runs
        self._saved: tuple[int, int, int] | None = None  # (steps, updates, evals) at the last save

    @property
    def env_steps(self) -> int:
        return self.state.agent_steps * self.cfg.action_repeat

    @property
    def random_return(self) -> float | None:
        return self.state.random_return

    def _account(self) -> None:
        """Bring ``wall_seconds`` and ``peak_rss_mb`` up to now."""
        start, before = self._clock
        self.state.wall_seconds = before + time.perf_counter() - start
        self.state.peak_rss_mb = max(self.state.peak_rss_mb, peak_rss_mb())

    # --- checkpoints ----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return asdict(self.state)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("step_unit") != "agent":
            raise CheckpointError(
                f"resume: the checkpoint in '{self.out_dir}' counts env (physics) steps, as runs "
                "did before steps counted agent steps (TD-MPC2's unit); continue it with the "
                "version that wrote it, or start a new run in another output_dir."
            )
        self.state = LoopState(**state)
        self.state.traj_offset = self.state.next_traj_id  # a new collector counts from 0 again

    def save(self) -> Path:
        """Checkpoint now, once the updater's weights and moments are checked finite.

        Returns:
            The checkpoint's folder.

        Raises:
            NonFiniteStateError: if a weight or moment is NaN or inf (nothing is written).
        """
        self.updater.check_finite()
        self._account()
        path = self.checkpoints.save(self.state.agent_steps)
        self._saved = self._progress_mark()
        return path

    def _progress_mark(self) -> tuple[int, int, int]:
        """What a save would add to the last one: agent steps, updates, evaluations."""
        return self.state.agent_steps, self.updater.num_updates, len(self.state.evals)

    def _stopping(self) -> bool:
        return self._stop is not None and self._stop.requested

    def _stop_if_requested(self) -> None:
        """At a safe point after a stop signal: save (unless nothing happened since the last
        save), say where the run stopped on stderr and raise ``RunStopped``."""
        if not self._stopping():
            return
        path = find_checkpoint(self.out_dir) if self._saved == self._progress_mark() else None
        checkpoint = path or self.save()
        stopped = RunStopped(
            self._stop.signal_name, self.state.agent_steps, "agent steps", checkpoint
        )
        sys.stderr.write(f"{stopped}\n")
        raise stopped

    def load(self) -> None:
        """Restore the newest checkpoint; the optimiser settings that the config changed since
        win (``Updater.resume_notes``, each said on stderr)."""
        self.checkpoints.load()
        for note in self.updater.resume_notes:
            sys.stderr.write(f"{note}\n")
        self._saved = self._progress_mark()

    def evaluate_checkpoint(self, episodes: int) -> dict[str, Any]:
        """Evaluate the checkpoint's models, and a random policy, on ``eval_env``.

        Both for ``episodes`` episodes; writes ``eval_checkpoint.json`` (its agent and env
        steps, per-episode returns and successes, their means and standard deviations).
        Trains nothing and writes no checkpoint.

        Args:
            episodes: the episodes of each policy (>= 1).

        Returns:
            The report written to ``eval_checkpoint.json``.

        Raises:
            ValueError: if ``episodes`` < 1.
        """
        if episodes < 1:
            raise ValueError(f"evaluate_checkpoint: episodes must be >= 1, got {episodes}.")
        self.checkpoints.load({"updater"})
        # the loop state's agent_steps: agent steps in checkpoints of every version
        loop = Checkpoint.read_component(find_checkpoint(self.out_dir), "loop")
        self._run_step_hooks(loop["agent_steps"])
        return self.evaluate_models(episodes, {"agent_steps": loop["agent_steps"]})

    def evaluate_models(self, episodes: int, source: dict[str, Any]) -> dict[str, Any]:
        """Evaluate the models as they are, like ``evaluate_checkpoint``.

        E.g. weights loaded from a reference checkpoint.

        Args:
            episodes: the episodes of each policy (>= 1).
            source: heads the report in ``eval_checkpoint.json`` (``agent_steps`` if known,
                the checkpoint's path, ...).

        Returns:
            The report written to ``eval_checkpoint.json``.

        Raises:
            ValueError: if ``episodes`` < 1.
        """
        if episodes < 1:
            raise ValueError(f"evaluate_models: episodes must be >= 1, got {episodes}.")
        report: dict[str, Any] = dict(source)
        if "agent_steps" in report:
            report["env_steps"] = report["agent_steps"] * self.cfg.action_repeat
        report["episodes"] = episodes
        for name, policy in (("planner", self.policy), ("random", None)):
            result = self._episodes(self.eval_env, policy, episodes, f"eval {name}")
            report[name] = {
                "mean_return": result.mean_return,
                "std_return": float(np.std(result.returns)),
                "returns": result.returns,
                "success_rate": result.success_rate,
                "successes": result.successes,
            }
            if result.tasks:
                report[name]["tasks"] = task_summaries(self.eval_env, result)
        write_json_atomic(self.out_dir / "eval_checkpoint.json", report)
        return report

    # --- pieces ---------------------------------------------------------------------------
    def _log(self, metrics: dict[str, torch.Tensor | float], prefix: str) -> None:
        if self.logger is not None:
            for name, value in host_scalars(metrics).items():
                self.logger.log_scalar(f"{prefix}/{name}", value, step=self.state.agent_steps)

    def _log_tasks(self, tasks: dict[str, dict[str, float]], prefix: str) -> None:
        """Each task's ``return`` and ``success`` as ``<prefix>_task/<name>/...`` ("/" in a
        name as "_")."""
        for name, summary in tasks.items():
            scalars = {k: v for k, v in summary.items() if k in ("return", "success")}
            self._log(scalars, f"{prefix}_task/{name.replace('/', '_')}")

    def _bar(self, total: int, desc: str | None, unit: str, initial: int = 0) -> tqdm:
        """An inner phase's bar (cleared when done); none without ``desc`` or with
        ``progress=False``."""
        return tqdm(
            total=total,
            initial=initial,
            desc=desc,
            unit=unit,
            leave=False,
            disable=not self.progress or desc is None,
            dynamic_ncols=True,
        )

    def _run_step_hooks(self, agent_steps: int) -> None:
        for hook in self.step_hooks:
            hook(agent_steps)

    def _update_once(self) -> dict[str, torch.Tensor | float]:
        """One update on a buffer sample (then ``after_update`` on it); its metrics."""
        batch = self.buffer.sample()
        metrics = self.updater.step(batch)
        if self.after_update is not None:
            self.after_update(batch)
        return metrics

    def _update(self, count: int) -> dict[str, float]:
        """``count`` updates on buffer samples; the last one's metrics."""
        metrics: dict[str, float] = {}
        for _ in range(count):
            metrics = self._update_once()
        return metrics

    def _pretrain(self) -> dict[str, float]:
        """The pretraining burst's remaining updates under a bar, until all
        ``pretrain_updates`` are done (``pretrained``) or a stop is requested."""
        total, metrics = self.cfg.pretrain_updates, {}
        with self._bar(total, "pretraining", "update", self.state.pretrain_done) as bar:
            while self.state.pretrain_done < total and not self._stopping():
                metrics = self._update_once()
                self.state.pretrain_done += 1
                bar.update()
        self.state.pretrained = self.state.pretrain_done >= total
        return metrics

    def _episodes(self, env: EnvBase, policy, episodes: int, desc: str, **video) -> EvalResult:
        """``evaluate`` (``video``: its video arguments) under a bar of agent steps whose
        total assumes full-length episodes."""
        with self._bar(episodes * self.cfg.max_episode_steps, desc, "step") as bar:
            ticking = _StepProgress(policy, env.rand_action, bar)
            return evaluate(env, ticking, episodes, self.cfg.max_episode_steps, **video)

    def _evaluate(self) -> EvalResult:
        episodes = self.cfg.eval_episodes
        result = self._episodes(self.eval_env, self.policy, episodes, f"eval ({episodes} ep)")
        row: dict[str, Any] = {
            "agent_steps": self.state.agent_steps,
            "env_steps": self.env_steps,
            "return": result.mean_return,
            "return_std": float(np.std(result.returns)),
        }
        if result.success_rate is not None:
            row["success"] = result.success_rate
        self._account()
        row["wall_min"] = round(self.state.wall_seconds / 60, 2)
        row["peak_rss_mb"] = round(self.state.peak_rss_mb, 1)
        self._log({k: v for k, v in row.items() if k != "agent_steps"}, "eval")
        tasks = task_summaries(self.eval_env, result)
        self._log_tasks(tasks, "eval")
        self.state.evals.append(
            {**row, "returns": result.returns, **({"tasks": tasks} if tasks else {})}
        )
        return result

    def _collector(self) -> Collector:
        fpb = self.cfg.frames_per_batch
        remaining = self.cfg.total_steps - self.state.agent_steps
        seed_left = max(0, self.cfg.seed_steps - self.state.agent_steps)
        return Collector(
            self.env,
            self.policy,
            frames_per_batch=fpb,
            total_frames=-(-remaining // fpb) * fpb,
            init_random_frames=-(-seed_left // fpb) * fpb or None,
        )

    def _add(self, batch: TensorDictBase) -> int:
        """Put a collector batch into the buffer (cut to end at ``total_steps``, trajectory ids
        moved past the buffer's) and count it; returns its agent steps."""
        # [E, T]: the time steps that reach the total
        envs = batch.numel() // batch.shape[-1]
        left = self.cfg.total_steps - self.state.agent_steps
        batch = batch[..., : -(-left // envs)]
        traj = batch.get(DEFAULT_TRAJ_KEY) + self.state.traj_offset
        batch.set(DEFAULT_TRAJ_KEY, traj)
        self.state.next_traj_id = max(self.state.next_traj_id, int(traj.max()) + 1)
        self.buffer.extend(batch)
        self.state.agent_steps += batch.numel()
        self._episode_log(batch)
        return batch.numel()

    def _train_and_check(self, steps: int, bar: tqdm) -> None:
        """After ``steps`` new agent steps: their updates (the pretraining burst once the seed
        steps are in), then the train log, evaluation and checkpoint when due. A stop that
        cuts the burst short leaves the rest for ``resume`` (``_collect`` calls this again)."""
        metrics = {}
        if self.state.agent_steps >= self.cfg.seed_steps:
            if not self.state.pretrained:
                metrics = self._pretrain()
                if not self.state.pretrained:
                    return
            else:
                self.state.updates_due += self.cfg.updates_per_step * steps
                count = int(self.state.updates_due)
                self.state.updates_due -= count
                metrics = self._update(count)
        self._run_step_hooks(self.state.agent_steps)
        if metrics and self.state.agent_steps - self.state.last_log >= self.cfg.log_every:
            self._log(metrics, "train")
            self.state.last_log = self.state.agent_steps
        if self.state.agent_steps - self.state.last_eval >= self.cfg.eval_every:
            self.state.last_eval = self.state.agent_steps
            result = self._evaluate()
            bar.set_postfix(eval_return=f"{result.mean_return:.1f}")
        if self.state.agent_steps - self.state.last_checkpoint >= self.cfg.checkpoint_every:
            # counted at the end too, where run() writes the checkpoint after the final
            # evaluation: a resume with a larger steps= then saves where a longer run would
            self.state.last_checkpoint = self.state.agent_steps
            if self.state.agent_steps < self.cfg.total_steps:
                self.save()

    def _collect(self) -> None:
        """Collect, train, evaluate and checkpoint up to ``total_steps``, or until a stop is
        requested (returning after the batch at hand)."""
        if self.state.agent_steps >= self.cfg.total_steps:
            return  # a finished run, resumed
        bar = tqdm(
            total=self.cfg.total_steps,
            initial=self.state.agent_steps,
            disable=not self.progress,
            desc=f"agent steps (x{self.cfg.action_repeat} = physics steps)",
            dynamic_ncols=True,
        )
        try:
            self._run_step_hooks(self.state.agent_steps)
            if self.state.agent_steps >= self.cfg.seed_steps and not self.state.pretrained:
                self._train_and_check(0, bar)  # a burst a stop cut short, resumed
            if self._stopping() or self.state.agent_steps >= self.cfg.total_steps:
                return
            threads = torch.get_num_threads()
            collector = self._collector()
            try:
                for batch in collector:
                    steps = self._add(batch)
                    bar.update(steps)
                    self._train_and_check(steps, bar)
                    if self.state.agent_steps >= self.cfg.total_steps or self._stopping():
                        break
            finally:
                collector.shutdown()
                torch.set_num_threads(threads)  # a closed ParallelEnv raises them by its workers
        finally:
            bar.close()

    # --- main -----------------------------------------------------------------------------
    def run(self, resume: bool = False) -> list[dict[str, Any]]:
        """Train to ``total_steps``.

        Args:
            resume: continue from the checkpoint.

        Returns:
            The evaluation rows.

        Raises:
            RunStopped: SIGINT or SIGTERM stopped the run (after saving its checkpoint).
        """
        with StopOnSignal(on_request=notice_stop) as self._stop:
            try:
                self._run(resume)
            finally:
                self._stop = None
        return self.state.evals

    def _finished(self) -> bool:
        """Whether the run has nothing left to do but its curve and videos: at (or past)
        ``total_steps`` with its evaluation at the last step."""
        last = self.state.evals[-1]["agent_steps"] if self.state.evals else None
        return self.state.agent_steps >= self.cfg.total_steps and last == self.state.agent_steps

    def _run(self, resume: bool) -> None:
        if resume:
            self.load()
            if self._finished():  # trains, evaluates, logs and saves nothing
                unit = "agent steps"
                say_finished(
                    self.out_dir, self.state.agent_steps, unit, "steps", self.cfg.total_steps
                )
                self._finish(missing_only=True)
                return
            trim_csv_scalars(self.logger, self.state.agent_steps)
        self._clock = (time.perf_counter(), self.state.wall_seconds)
        if not resume:
            episodes = self.cfg.eval_episodes
            baseline = self._episodes(self.eval_env, None, episodes, f"random ({episodes} ep)")
            self.state.random_return = baseline.mean_return
            scalars = {"return": baseline.mean_return}
            if baseline.success_rate is not None:
                scalars["success"] = baseline.success_rate
            self._log(scalars, "random")
            tasks = task_summaries(self.eval_env, baseline)
            self.state.random_tasks = tasks or None
            self._log_tasks(tasks, "random")
        start = self.state.agent_steps
        self._stop_if_requested()
        self._collect()
        self._stop_if_requested()
        last = self.state.evals[-1]["agent_steps"] if self.state.evals else None
        evaluated = last != self.state.agent_steps
        if evaluated:
            self._evaluate()
        if evaluated or self.state.agent_steps > start:  # a run stopped at its end has nothing new
            self.save()
        self._stop_if_requested()  # a resume draws the curve and the videos
        self._finish()

    def _episode_log(self, batch: TensorDictBase) -> None:
        """Reads ``("next", "done")`` and ``("next", "episode_reward")`` (TorchRL's
        ``RewardSum``): the returns of the episodes that ended in ``batch``."""
        done = batch.get(("next", "done")).reshape(-1)
        returns = batch.get(("next", "episode_reward"), None)
        if not done.any() or returns is None:
            return
        ended = returns.reshape(-1)[done].tolist()
        self.state.train_returns += [(self.state.agent_steps, r) for r in ended]
        self._log({"episode_return": float(np.mean(ended))}, "train")

    def _finish(self, missing_only: bool = False) -> None:
        """Draw ``learning_curve.png`` and record the videos.

        Args:
            missing_only: only those not there yet (a finished run resumed: one killed after
                its last save lacks them).
        """
        curve = self.out_dir / "learning_curve.png"
        if not (missing_only and curve.is_file()):
            plot_learning_curve(
                [int(r["agent_steps"]) for r in self.state.evals],
                [r["return"] for r in self.state.evals],
                curve,
                title=str(self.meta.get("env", "")),
                action_repeat=self.cfg.action_repeat,
                random_return=self.state.random_return,
                stds=[r["return_std"] for r in self.state.evals],
                train_returns=self.state.train_returns,
            )
        episodes, videos = self.cfg.video_episodes, self.out_dir / "videos"
        recorded = missing_only and (videos / f"eval_ep{episodes - 1}.gif").is_file()
        if self.video_env is not None and episodes > 0 and not recorded:
            self._episodes(
                self.video_env,
                self.policy,
                episodes,
                "video",
                video_dir=videos,
                video_episodes=episodes,
                logger=self.logger,
                step=self.state.agent_steps,
            )
