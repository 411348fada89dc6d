"""The online loop: TorchRL Collector -> replay buffer -> updates -> periodic evaluation."""

from __future__ import annotations

import resource
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from torchrl.collectors import Collector
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.record.loggers import Logger
from tqdm.auto import tqdm

from tcwm_rl.data.replay import DEFAULT_TRAJ_KEY, buffer_snapshot, restore_buffer
from tcwm_rl.loops.checkpoint import capture_rng, restore_rng
from tcwm_rl.loops.evaluation import EvalResult, evaluate
from tcwm_rl.loops.logging import trim_csv_scalars
from tcwm_rl.loops.plot import plot_learning_curve
from tcwm_rl.loops.updater import Updater
from tcwm_rl.utils import load_checkpoint, save_checkpoint, write_json_atomic


@dataclass
class OnlineLoopConfig:
    """Counts are in env steps (agent steps x ``action_repeat``), as TD-MPC2 reports them."""

    total_env_steps: int
    action_repeat: int
    max_episode_steps: int  # agent steps per episode
    seed_env_steps: int
    pretrain_updates: int
    updates_per_step: float = 1.0
    frames_per_batch: int = 4  # agent steps per collector batch
    eval_every: int = 10_000
    eval_episodes: int = 5
    checkpoint_every: int = 10_000
    video_episodes: int = 1
    log_every: int = 1_000


@dataclass
class LoopState:
    agent_steps: int = 0
    updates_due: float = 0.0
    pretrained: bool = False
    traj_offset: int = 0  # added to this collector's trajectory ids
    next_traj_id: int = 0  # one more than the largest id in the buffer
    evals: list[dict[str, float]] = field(default_factory=list)
    last_eval: int = 0
    last_checkpoint: int = 0
    last_log: int = 0
    # seconds of running summed over resumed pieces (0 in a checkpoint from before this field)
    wall_seconds: float = 0.0
    peak_rss_mb: float = 0.0  # the largest resident set of any piece so far


def peak_rss_mb() -> float:
    """This process's peak resident set size in MB (``ru_maxrss``: KB on Linux, bytes on macOS)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (2**20 if sys.platform == "darwin" else 2**10)


class OnlineLoop:
    """Trains ``updater`` from data that ``policy`` collects in ``env``.

    Seed phase: random actions for ``seed_env_steps`` (the Collector's ``init_random_frames``),
    then ``pretrain_updates`` updates at once; afterwards ``updates_per_step`` updates per
    agent step. Evaluates every ``eval_every`` env steps on ``eval_env`` (deterministic
    planner), logs to ``logger``, checkpoints to ``out_dir/checkpoint.pt`` every
    ``checkpoint_every`` env steps (models, optimisers, buffer, RNG, counters), and at the
    end writes ``learning_curve.png`` and videos from ``video_env``. A resumed run continues
    from the checkpoint's counters with a fresh episode. Each evaluation row (and the
    ``eval/`` logs) carries ``wall_min``, the minutes the run has spent so far summed over
    its resumed pieces, and ``peak_rss_mb``, the largest peak resident set of any piece.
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
    ) -> None:
        self.env, self.eval_env, self.video_env = env, eval_env, video_env
        self.policy, self.buffer, self.updater = policy, buffer, updater
        self.logger, self.out_dir, self.cfg, self.meta = logger, Path(out_dir), config, meta
        self.progress = progress
        self.state = LoopState()
        self.random_return: float | None = None
        self._clock = (time.perf_counter(), 0.0)  # (start of this piece, wall before it)

    @property
    def checkpoint_path(self) -> Path:
        return self.out_dir / "checkpoint.pt"

    @property
    def env_steps(self) -> int:
        return self.state.agent_steps * self.cfg.action_repeat

    def _account(self) -> None:
        """Bring ``wall_seconds`` and ``peak_rss_mb`` up to now."""
        start, before = self._clock
        self.state.wall_seconds = before + time.perf_counter() - start
        self.state.peak_rss_mb = max(self.state.peak_rss_mb, peak_rss_mb())

    # --- checkpoints ----------------------------------------------------------------------
    def save(self) -> Path:
        self._account()
        state = {
            "updater": self.updater.state_dict(),
            "buffer": buffer_snapshot(self.buffer),
            "loop": asdict(self.state),
            "random_return": self.random_return,
            "rng": capture_rng(),
        }
        return save_checkpoint(self.checkpoint_path, state, self.meta)

    def load(self) -> None:
        state = load_checkpoint(self.checkpoint_path, self.meta)
        self.updater.load_state_dict(state["updater"])
        restore_buffer(self.buffer, state["buffer"])
        self.state = LoopState(**state["loop"])
        self.state.traj_offset = self.state.next_traj_id  # a new collector counts from 0 again
        self.random_return = state["random_return"]
        restore_rng(state["rng"])

    def evaluate_checkpoint(self, episodes: int) -> dict[str, Any]:
        """Evaluate the checkpoint's models for ``episodes`` episodes on ``eval_env``, and a
        random policy for as many; write ``eval_checkpoint.json`` (per-episode returns and
        successes, their means and standard deviations). Trains nothing and writes no
        checkpoint."""
        if episodes < 1:
            raise ValueError(f"evaluate_checkpoint: episodes must be >= 1, got {episodes}.")
        state = load_checkpoint(self.checkpoint_path, self.meta)
        self.updater.load_state_dict(state["updater"])
        report: dict[str, Any] = {
            "env_steps": state["loop"]["agent_steps"] * self.cfg.action_repeat,
            "episodes": episodes,
        }
        for name, policy in (("planner", self.policy), ("random", None)):
            result = evaluate(self.eval_env, policy, episodes, self.cfg.max_episode_steps)
            report[name] = {
                "mean_return": result.mean_return,
                "std_return": float(np.std(result.returns)),
                "returns": result.returns,
                "success_rate": result.success_rate,
                "successes": result.successes,
            }
        write_json_atomic(self.out_dir / "eval_checkpoint.json", report)
        return report

    # --- pieces ---------------------------------------------------------------------------
    def _log(self, metrics: dict[str, float], prefix: str) -> None:
        if self.logger is not None:
            for name, value in metrics.items():
                self.logger.log_scalar(f"{prefix}/{name}", value, step=self.env_steps)

    def _update(self, count: int) -> dict[str, float]:
        metrics: dict[str, float] = {}
        for _ in range(count):
            metrics = self.updater.step(self.buffer.sample())
        return metrics

    def _evaluate(self) -> EvalResult:
        result = evaluate(
            self.eval_env, self.policy, self.cfg.eval_episodes, self.cfg.max_episode_steps
        )
        row = {"env_steps": self.env_steps, "return": result.mean_return}
        if result.success_rate is not None:
            row["success"] = result.success_rate
        self._account()
        row["wall_min"] = round(self.state.wall_seconds / 60, 2)
        row["peak_rss_mb"] = round(self.state.peak_rss_mb, 1)
        self.state.evals.append(row)
        self._log({k: v for k, v in row.items() if k != "env_steps"}, "eval")
        return result

    def _collector(self) -> Collector:
        remaining = -(-self.cfg.total_env_steps // self.cfg.action_repeat) - self.state.agent_steps
        fpb = self.cfg.frames_per_batch
        seed_left = max(
            0, self.cfg.seed_env_steps // self.cfg.action_repeat - self.state.agent_steps
        )
        return Collector(
            self.env,
            self.policy,
            frames_per_batch=fpb,
            total_frames=max(fpb, -(-remaining // fpb) * fpb),
            init_random_frames=-(-seed_left // fpb) * fpb or None,
        )

    # --- main -----------------------------------------------------------------------------
    def run(self, resume: bool = False) -> list[dict[str, float]]:
        if resume:
            self.load()
            trim_csv_scalars(self.logger, self.env_steps)
        self._clock = (time.perf_counter(), self.state.wall_seconds)
        if not resume:
            baseline = evaluate(
                self.eval_env, None, self.cfg.eval_episodes, self.cfg.max_episode_steps
            )
            self.random_return = baseline.mean_return
            scalars = {"return": self.random_return}
            if baseline.success_rate is not None:
                scalars["success"] = baseline.success_rate
            self._log(scalars, "random")
        seed_agent_steps = self.cfg.seed_env_steps // self.cfg.action_repeat
        total_agent_steps = -(-self.cfg.total_env_steps // self.cfg.action_repeat)
        bar = tqdm(
            total=self.cfg.total_env_steps,
            initial=self.env_steps,
            disable=not self.progress,
            desc="env steps",
            dynamic_ncols=True,
        )
        collector = self._collector()
        try:
            for batch in collector:
                batch = batch.reshape(-1)
                traj = batch.get(DEFAULT_TRAJ_KEY) + self.state.traj_offset
                batch.set(DEFAULT_TRAJ_KEY, traj)
                self.state.next_traj_id = max(self.state.next_traj_id, int(traj.max()) + 1)
                self.buffer.extend(batch)
                self.state.agent_steps += batch.numel()
                bar.update(batch.numel() * self.cfg.action_repeat)
                metrics = {}
                if self.state.agent_steps >= seed_agent_steps:
                    if not self.state.pretrained:
                        metrics = self._update(self.cfg.pretrain_updates)
                        self.state.pretrained = True
                    else:
                        self.state.updates_due += self.cfg.updates_per_step * batch.numel()
                        count = int(self.state.updates_due)
                        self.state.updates_due -= count
                        metrics = self._update(count)
                self._episode_log(batch)
                if metrics and self.env_steps - self.state.last_log >= self.cfg.log_every:
                    self._log(metrics, "train")
                    self.state.last_log = self.env_steps
                if self.env_steps - self.state.last_eval >= self.cfg.eval_every:
                    self.state.last_eval = self.env_steps
                    result = self._evaluate()
                    bar.set_postfix(eval_return=f"{result.mean_return:.1f}")
                if self.env_steps - self.state.last_checkpoint >= self.cfg.checkpoint_every:
                    self.state.last_checkpoint = self.env_steps
                    self.save()
                if self.state.agent_steps >= total_agent_steps:
                    break
        finally:
            collector.shutdown()
            bar.close()
        if not self.state.evals or self.state.evals[-1]["env_steps"] != self.env_steps:
            self._evaluate()
        self.save()
        self._finish()
        return self.state.evals

    def _episode_log(self, batch) -> None:
        done = batch.get(("next", "done")).reshape(-1)
        if done.any() and self.logger is not None:
            returns = batch.get(("next", "episode_reward"), None)
            if returns is not None:
                self._log({"episode_return": float(returns.reshape(-1)[done].mean())}, "train")

    def _finish(self) -> None:
        steps = [int(r["env_steps"]) for r in self.state.evals]
        returns = [r["return"] for r in self.state.evals]
        plot_learning_curve(
            steps,
            returns,
            self.out_dir / "learning_curve.png",
            title=str(self.meta.get("env", "")),
            random_return=self.random_return,
        )
        if self.video_env is not None and self.cfg.video_episodes > 0:
            evaluate(
                self.video_env,
                self.policy,
                self.cfg.video_episodes,
                self.cfg.max_episode_steps,
                video_dir=self.out_dir / "videos",
                video_episodes=self.cfg.video_episodes,
            )
