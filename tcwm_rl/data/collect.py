"""Collect an offline dataset from a goal environment with a per-env collection policy, in
one process or several.

Each episode draws its own RNG from ``(seed, episode index)``, so a collection resumed after
a kill writes exactly the episodes an uninterrupted one would have, and N worker processes
write exactly the episodes one process would.
"""

from __future__ import annotations

import multiprocessing
from collections import deque
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict
from tqdm import tqdm

from tcwm_rl.data.offline import ENV_OPTIONS, DatasetError, DatasetMeta
from tcwm_rl.data.writing import open_writer
from tcwm_rl.envs.goal import goal_env_module, make_goal_gym_env
from tcwm_rl.envs.tworoom import LENIENT_SUCCESS_RADIUS, straight_action, tworoom_expert
from tcwm_rl.utils import LazyRegistry

# policy(env, rng) -> one env action; a fresh policy per episode (it may keep state).
CollectionPolicy = Callable[[gymnasium.Env, np.random.Generator], np.ndarray]


def random_policy(env: gymnasium.Env, rng: np.random.Generator) -> np.ndarray:
    """Uniform actions in the env's action box.

    Args:
        env: the env whose action box to draw in.
        rng: the episode's random generator.

    Returns:
        One env action.
    """
    space = env.action_space
    return rng.uniform(space.low, space.high).astype(np.float32)


class CorrelatedRandomPolicy:
    """Random actions that persist.

    ``a_t = clip(rho * a_{t-1} + sqrt(1 - rho^2) * s * eps)`` with ``eps ~ N(0, 1)`` and ``s``
    the action box's half-width, so a joint keeps pushing the same way for ~``1 / (1 - rho)``
    steps and the arm sweeps wide instead of jittering in place (with uniform actions most
    Reacher starts are still within reach of the goal 25 steps later).

    Args:
        rho: the correlation of consecutive actions, in [0, 1).

    Raises:
        ValueError: if ``rho`` is not in [0, 1).
    """

    def __init__(self, rho: float = 0.95) -> None:
        if not 0.0 <= rho < 1.0:
            raise ValueError(f"CorrelatedRandomPolicy: rho must be in [0, 1), got {rho!r}.")
        self.rho = rho
        self.action: np.ndarray | None = None

    def __call__(self, env: gymnasium.Env, rng: np.random.Generator) -> np.ndarray:
        low, high = env.action_space.low, env.action_space.high
        centre, half = (high + low) / 2, (high - low) / 2
        if self.action is None:
            self.action = rng.uniform(low, high)
        noise = np.sqrt(1 - self.rho**2) * half * rng.standard_normal(low.shape)
        self.action = np.clip(centre + self.rho * (self.action - centre) + noise, low, high)
        return self.action.astype(np.float32)


class TwoRoomWanderingExpert:
    """TwoRoom's noisy scripted expert, wandering from target to target.

    It heads for a target (through the door when it lies in the other room) and draws a new
    free target each time it gets within the success radius, so the agent keeps moving for
    the whole episode (starts and goals 25 steps apart in such data are rarely trivially
    close).

    With ``straight_prob`` > 0 each target is first approached, with that probability, by a
    straight leg of up to ``straight_steps`` env steps that ignores the wall: a cross-room
    leg presses into the wall and slides along its face (into the door when it gets there).
    Without such legs the data holds almost no wall contact and a model learns to walk
    through the wall, which CEM then exploits.

    Args:
        noise: the noise of the expert's actions.
        straight_prob: the probability of a straight leg towards each target, in [0, 1].
        straight_steps: the most env steps of a straight leg (>= 1).

    Raises:
        ValueError: if ``straight_prob`` is not in [0, 1] or ``straight_steps`` < 1.
    """

    def __init__(
        self, noise: float = 0.3, straight_prob: float = 0.0, straight_steps: int = 20
    ) -> None:
        if not 0.0 <= straight_prob <= 1.0:
            raise ValueError(
                f"TwoRoomWanderingExpert: straight_prob must be in [0, 1], got {straight_prob!r}."
            )
        if straight_steps < 1:
            raise ValueError(
                f"TwoRoomWanderingExpert: straight_steps must be >= 1, got {straight_steps!r}."
            )
        self.noise, self.straight_prob, self.straight_steps = noise, straight_prob, straight_steps
        self.target: np.ndarray | None = None
        self.straight_left = 0

    def _new_target(self, target: np.ndarray, rng: np.random.Generator) -> None:
        self.target = target
        straight = self.straight_prob > 0 and rng.uniform() < self.straight_prob
        self.straight_left = int(rng.integers(1, self.straight_steps + 1)) if straight else 0

    def __call__(self, env: gymnasium.Env, rng: np.random.Generator) -> np.ndarray:
        inner = env.unwrapped
        state = inner.get_state()
        if self.target is None:
            self._new_target(inner.goal_state, rng)
        # arrived: the radius the datasets were collected with (the success criterion's
        # before it became the reference's), so a seed still gives the same episodes
        if np.linalg.norm(state - self.target) < LENIENT_SUCCESS_RADIUS:
            self._new_target(inner.geometry.sample_free(rng), rng)
        if self.straight_left > 0:
            self.straight_left -= 1
            return straight_action(state, self.target, rng, self.noise, inner.max_speed)
        return tworoom_expert(state, self.target, rng, self.noise, geometry=inner.geometry)


# env name -> {policy name -> factory of a fresh per-episode policy}; the first is the default.
# The scripted policies of pusht and cube live with their env, whose module (and simulator
# suite) is imported when the env's policies are first looked up.
POLICIES: Mapping[str, dict[str, Callable[[], CollectionPolicy]]] = LazyRegistry(
    {
        "tworoom": lambda: {
            "expert": TwoRoomWanderingExpert,
            "expert_contacts": lambda: TwoRoomWanderingExpert(straight_prob=0.5),
            "random": lambda: random_policy,
        },
        "pusht": lambda: {
            "scripted": goal_env_module("pusht").PushTScriptedPolicy,
            "random": lambda: random_policy,
        },
        "reacher": lambda: {"correlated": CorrelatedRandomPolicy, "random": lambda: random_policy},
        "cube": lambda: {
            "scripted": goal_env_module("cube").CubeScriptedPusher,
            "random": lambda: random_policy,
        },
    }
)


def get_policy(env: str, policy: str | None) -> tuple[str, Callable[[], CollectionPolicy]]:
    """Look up a collection policy of an env.

    Args:
        env: the env name.
        policy: the policy name; None picks the env's default.

    Returns:
        (name, policy factory) for ``env``.

    Raises:
        DatasetError: if the policy is not available for ``env``.
    """
    options = POLICIES.get(env, {"random": lambda: random_policy})
    name = policy or next(iter(options))
    if name not in options:
        raise DatasetError(
            f"collection policy {name!r} is not available for env {env!r}; valid: {list(options)}."
        )
    return name, options[name]


def default_dataset_dir(
    env: str, image_size: int, frame_skip: int, episodes: int, seed: int, policy: str | None = None
) -> Path:
    """The folder where the recipes collect and look for a dataset when no folder is given.

    Args:
        env: the env name.
        image_size: the image size in pixels.
        frame_skip: the env actions per model step.
        episodes: the number of episodes.
        seed: the collection seed.
        policy: the policy name; the suffix is added only for a policy named explicitly.

    Returns:
        ``runs/datasets/<env>-<image_size>px-fs<frame_skip>-n<episodes>-s<seed>[-<policy>]``.
    """
    suffix = f"-{policy}" if policy else ""
    name = f"{env}-{image_size}px-fs{frame_skip}-n{episodes}-s{seed}{suffix}"
    return Path("runs") / "datasets" / name


def collect_episode(
    env: gymnasium.Env,
    make_policy: Callable[[], CollectionPolicy],
    rng: np.random.Generator,
    episode_steps: int,
    frame_skip: int,
    episode: int,
) -> TensorDict:
    """Collect one episode as dataset rows (see ``tcwm_rl.data.offline``).

    Args:
        env: the env to run.
        make_policy: makes the episode's fresh policy.
        rng: the episode's random generator (it also draws the reset seed).
        episode_steps: the model steps of the episode.
        frame_skip: the env actions of each model step.
        episode: the episode index, written as ``episode``.

    Returns:
        The episode's ``episode_steps`` rows: ``pixels``, ``proprio``, ``state``, ``action``,
        ``episode`` and ``step``.
    """
    obs, _ = env.reset(seed=int(rng.integers(2**31)))
    policy = make_policy()
    pixels, proprio, state, actions = [], [], [], []
    for _ in range(episode_steps):
        pixels.append(np.ascontiguousarray(obs["pixels"].transpose(2, 0, 1)))
        proprio.append(np.asarray(obs["proprio"], dtype=np.float32))
        state.append(np.asarray(env.unwrapped.get_state(), dtype=np.float32))
        block = []
        for _ in range(frame_skip):
            action = policy(env, rng)
            obs, *_ = env.step(action)
            block.append(np.asarray(action, dtype=np.float32))
        actions.append(np.concatenate(block))
    length = episode_steps
    return TensorDict(
        {
            "pixels": torch.from_numpy(np.stack(pixels)),
            "proprio": torch.from_numpy(np.stack(proprio)),
            "state": torch.from_numpy(np.stack(state)),
            "action": torch.from_numpy(np.stack(actions)),
            "episode": torch.full((length,), episode, dtype=torch.int64),
            "step": torch.arange(length, dtype=torch.int64),
        },
        batch_size=[length],
    )


_WORKER: dict[str, Any] = {}  # a collection worker's env and settings (``_start_worker``)


def _start_worker(
    env: str,
    image_size: int,
    seed: int,
    episode_steps: int,
    frame_skip: int,
    policy: str | None,
    options: Mapping[str, Any],
) -> None:
    """A collection worker's own env and policy, made once (``ProcessPoolExecutor``'s
    initializer)."""
    torch.set_num_threads(1)
    gym_env = make_goal_gym_env(
        env,
        image_size=image_size,
        seed=seed,
        max_episode_steps=episode_steps * frame_skip,
        **options,
    )
    _WORKER.update(
        env=gym_env,
        policy=get_policy(env, policy)[1],
        seed=seed,
        steps=episode_steps,
        skip=frame_skip,
    )


def _worker_episode(index: int) -> TensorDict:
    """Episode ``index``, collected in a worker (the same rows as in one process)."""
    w = _WORKER
    rng = np.random.default_rng([w["seed"], index])
    return collect_episode(w["env"], w["policy"], rng, w["steps"], w["skip"], index)


def _collect_in_workers(
    writer: Any, episodes: int, workers: int, settings: tuple, bar: tqdm
) -> None:
    """Episodes ``writer.meta.num_episodes .. episodes - 1`` from ``workers`` spawned
    processes (spawn: a forked child would share the parent's GL context), appended whole in
    index order as they come back; at most ``2 x workers`` are in flight.

    Raises:
        DatasetError: if a worker died (what was appended before stays).
    """
    context = multiprocessing.get_context("spawn")
    index = writer.meta.num_episodes
    pending: deque[Future] = deque()
    with ProcessPoolExecutor(
        workers, mp_context=context, initializer=_start_worker, initargs=settings
    ) as pool:
        try:
            while pending or index < episodes:
                while index < episodes and len(pending) < 2 * workers:
                    pending.append(pool.submit(_worker_episode, index))
                    index += 1
                writer.append(pending.popleft().result())
                bar.update(1)
        except BrokenProcessPool as err:
            for future in pending:
                future.cancel()
            raise DatasetError(
                f"a collection worker died ({err}); the {writer.meta.num_episodes} episodes "
                "written are kept: run the same command again to resume."
            ) from err


def collect_dataset(
    path: str | Path,
    env: str,
    episodes: int,
    episode_steps: int = 20,
    frame_skip: int = 5,
    image_size: int = 64,
    seed: int = 0,
    policy: str | None = None,
    progress: bool = True,
    env_options: Mapping[str, Any] | None = None,
    workers: int = 1,
) -> DatasetMeta:
    """Collect (or resume collecting) ``episodes`` episodes of ``env`` into ``path``.

    Each episode draws its RNG from ``(seed, episode index)``, so ``workers`` processes
    collect the same dataset as one; episodes are appended whole, in order, and a kill (of
    this process or of a worker) loses at most those in flight.

    Args:
        path: the dataset folder.
        env: the env name.
        episodes: the number of episodes.
        episode_steps: the model steps per episode.
        frame_skip: the env actions in each model step's block.
        image_size: the image size in pixels.
        seed: the collection seed.
        policy: the collection policy; None: the env's default.
        progress: show a progress bar.
        env_options: keyword arguments of the env's constructor (e.g. PushT's
            ``reference_frames``), kept in ``meta.extra["env_options"]`` when given (a resume
            with other options is refused).
        workers: the collection processes (1: this one).

    Returns:
        The final metadata.

    Raises:
        DatasetError: if a count is not a positive integer, the policy is not available, or
            the dataset at ``path`` cannot be resumed with these settings.
    """
    for name, value in (
        ("episodes", episodes),
        ("episode_steps", episode_steps),
        ("frame_skip", frame_skip),
        ("workers", workers),
    ):
        if int(value) != value or value < 1:
            raise DatasetError(f"{name} must be a positive integer, got {value!r}.")
    path = Path(path)
    policy_name, policy_fn = get_policy(env, policy)
    options = dict(env_options or {})
    gym_env = make_goal_gym_env(
        env,
        image_size=image_size,
        seed=seed,
        max_episode_steps=episode_steps * frame_skip,
        **options,
    )
    space = gym_env.action_space
    wanted = DatasetMeta(
        env=env,
        image_size=image_size,
        frame_skip=frame_skip,
        action_dim=int(np.prod(space.shape)),
        action_low=float(np.min(space.low)),
        action_high=float(np.max(space.high)),
        episode_steps=episode_steps,
        policy=policy_name,
        seed=seed,
        target_episodes=episodes,
        capacity=episodes * episode_steps,
        extra={ENV_OPTIONS: options} if options else {},
    )
    writer = open_writer(
        path,
        wanted,
        lambda: collect_episode(
            gym_env, policy_fn, np.random.default_rng([seed, 0]), 1, frame_skip, 0
        )[0],
        (ENV_OPTIONS,),
    )
    bar = tqdm(
        total=episodes,
        initial=writer.meta.num_episodes,
        desc=f"collect {env}",
        disable=not progress,
    )
    with bar:
        if workers > 1:
            settings = (env, image_size, seed, episode_steps, frame_skip, policy, options)
            _collect_in_workers(writer, episodes, workers, settings, bar)
        for index in range(writer.meta.num_episodes, episodes):
            rng = np.random.default_rng([seed, index])
            writer.append(
                collect_episode(gym_env, policy_fn, rng, episode_steps, frame_skip, index)
            )
            bar.update(1)
    gym_env.close()
    return writer.meta
