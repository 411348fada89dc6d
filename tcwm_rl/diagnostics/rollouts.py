"""What a planner needs of a world model's dynamics, measured on real trajectories: how open-loop
rollouts drift from the encoded real future (``rollout_error``; TC-WM's proprio head on them:
``proprio_rollout_error``), whether the predicted next
latent moves with the action (``action_sensitivity``), and whether latent distance to a goal
orders states as their true distance does (``goal_distance_quality``).

Every function takes the trajectories already encoded: ``latents [N, T, Z]`` (the encoder's
output on each step's observation, e.g. ``world_model.encode_obs``) and ``actions [N, T, A]``
(``actions[:, t]`` leads from step ``t`` to ``t + 1``; the last step's is unused), so it works
for any ``LatentWorldModel``: Markov (TD-MPC, TD-MPC2) or window-aware (``history`` > 1: LeWM,
TC-WM), whose rollouts then start from the real past window.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from tcwm_rl.models.world_model import LatentWorldModel


@dataclass(frozen=True)
class RolloutError:
    """Open-loop latent error at horizons ``1..H``.

    Attributes:
        horizons: ``[1, ..., H]``.
        mse: the mean squared latent error (summed over latent dims) at each horizon.
        normalized: ``mse`` over the mean squared distance between two random latents of the
            data: 0 is exact, 1 no closer to the real future than a random latent of the data.
        slope: the least-squares slope of ``normalized`` against the horizon (its growth per step).
        starts: the rollouts averaged at each horizon.
    """

    horizons: list[int]
    mse: list[float]
    normalized: list[float]
    slope: float
    starts: int


@dataclass(frozen=True)
class ActionSensitivity:
    """How far the predicted next latent moves when the action is swapped.

    Attributes:
        ratio: ``moved`` over ``real_spread``: ~0 for a dynamics that ignores its action; near
            the data's own action-driven share of the next latents' spread for a model whose
            actions act as the data's do.
        moved: the mean squared distance between the predictions from one latent (and past)
            under its logged action and under an action drawn from elsewhere in the data.
        real_spread: the mean squared distance between two random real next latents.
        pairs: the swaps averaged.
        real_step: the mean squared distance a real latent moves in one step, at the same steps.
        per_step: ``moved`` over ``real_step``: the swap's effect against a whole real step's
            (~0 ignores actions; in an env whose steps are driven by the action alone, such as
            a point mass moved by its velocity command, near 2 for two independent actions).
    """

    ratio: float
    moved: float
    real_spread: float
    pairs: int
    real_step: float
    per_step: float


def check_trajectories(latents: torch.Tensor, actions: torch.Tensor, steps: int) -> None:
    """Raise a ValueError unless ``latents [N, T, Z]`` and ``actions [N, T, A]`` agree and
    ``T >= steps``."""
    if latents.dim() != 3 or actions.dim() != 3 or latents.shape[:2] != actions.shape[:2]:
        raise ValueError(
            f"diagnostics: latents [N, T, Z] and actions [N, T, A] of the same N, T; got "
            f"{list(latents.shape)} and {list(actions.shape)}."
        )
    if latents.shape[1] < steps:
        raise ValueError(
            f"diagnostics: trajectories of {latents.shape[1]} steps; this needs at least {steps} "
            "(the model's history plus the horizon)."
        )


def random_pair_distance(latents: torch.Tensor, pairs: int = 4096, seed: int = 0) -> float:
    """The mean squared distance between two latents drawn at random from ``latents [..., Z]``."""
    flat = latents.reshape(-1, latents.shape[-1]).float()
    generator = torch.Generator().manual_seed(seed)
    i = torch.randint(len(flat), (pairs,), generator=generator)
    j = torch.randint(len(flat), (pairs,), generator=generator)
    return float((flat[i] - flat[j]).pow(2).sum(-1).mean())


def _past(
    latents: torch.Tensor,
    actions: torch.Tensor,
    rows: torch.Tensor,
    cols: torch.Tensor,
    history: int,
) -> dict[str, torch.Tensor]:
    """``rollout``'s past window of each step ``(rows, cols)``: its ``history - 1`` real latents
    and actions before it; {} for a Markov model."""
    if history == 1:
        return {}
    idx = cols[:, None] + torch.arange(-(history - 1), 0)
    return {
        "past_latents": latents[rows[:, None], idx],
        "past_actions": actions[rows[:, None], idx],
    }


def _open_loop(
    world_model: LatentWorldModel,
    latents: torch.Tensor,
    actions: torch.Tensor,
    horizon: int,
    max_starts: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The open-loop rollouts of ``rollout_error``: imagined latents ``[S, H, Z]`` and, for
    each, its trajectory ``[S]`` and the steps it imagines ``[S, H]``."""
    if horizon < 1:
        raise ValueError(f"rollout_error: horizon must be >= 1, got {horizon}.")
    history = world_model.history
    check_trajectories(latents, actions, history + horizon)
    first, last = history - 1, latents.shape[1] - 1 - horizon
    starts = torch.linspace(first, last, min(max_starts, last - first + 1)).round().long().unique()
    rows = torch.arange(latents.shape[0]).repeat_interleave(len(starts))
    cols = starts.repeat(latents.shape[0])
    steps = cols[:, None] + torch.arange(horizon)  # [S, H]
    past = _past(latents, actions, rows, cols, history)
    imagined = world_model.rollout(latents[rows, cols], actions[rows[:, None], steps], **past)
    return imagined[:, 1:], rows, steps + 1


@torch.no_grad()
def rollout_error(
    world_model: LatentWorldModel,
    latents: torch.Tensor,
    actions: torch.Tensor,
    horizon: int,
    max_starts: int = 64,
) -> RolloutError:
    """Open-loop rollouts from real latents (and their real past window) against the encoded
    real future, at horizons ``1..horizon``.

    Every start ``t`` from ``history - 1`` to ``T - 1 - horizon`` (at most ``max_starts`` of
    them, evenly spaced) of every trajectory is rolled out under the logged actions
    ``actions[:, t : t + horizon]``; horizon ``k``'s error is the squared distance of the
    ``k``-th imagined latent to ``latents[:, t + k]``.

    Args:
        world_model: the model (``rollout``; a window-aware one gets its past from the data).
        latents: the encoded trajectories ``[N, T, Z]``.
        actions: their actions ``[N, T, A]``.
        horizon: the longest horizon H (>= 1).
        max_starts: the most start steps per trajectory.

    Returns:
        The errors per horizon, normalised, and their growth slope.

    Raises:
        ValueError: for shapes that do not fit, or trajectories shorter than history + horizon.
    """
    imagined, rows, steps = _open_loop(world_model, latents, actions, horizon, max_starts)
    real = latents[rows[:, None], steps]
    mse = (imagined.float() - real.float()).pow(2).sum(-1).mean(0)  # [H]
    normalized = mse / max(random_pair_distance(latents), 1e-12)
    k = torch.arange(1, horizon + 1, dtype=torch.float32)
    centred = k - k.mean()
    slope = float((centred * normalized).sum() / centred.pow(2).sum()) if horizon > 1 else 0.0
    return RolloutError(k.int().tolist(), mse.tolist(), normalized.tolist(), slope, len(rows))


@torch.no_grad()
def proprio_rollout_error(
    world_model: LatentWorldModel,
    latents: torch.Tensor,
    actions: torch.Tensor,
    proprio: torch.Tensor,
    horizon: int,
    max_starts: int = 64,
) -> list[float]:
    """TC-WM's proprio head read on ``rollout_error``'s open-loop rollouts, against the real
    proprio, at horizons ``1..horizon``: the mean squared error over the proprio's variance
    (0 exact, 1 no better than the data's mean proprio).

    Args:
        world_model: a model with a ``proprio_head``.
        latents: the encoded trajectories ``[N, T, Z]``.
        actions: their actions ``[N, T, A]``.
        proprio: their real proprio ``[N, T, P]``.
        horizon: the longest horizon.
        max_starts: the most start steps per trajectory.

    Returns:
        The normalised error per horizon.

    Raises:
        ValueError: if the model has no proprio head, or for shapes that do not fit.
    """
    if world_model.proprio_head is None:
        raise ValueError("proprio_rollout_error: the world model has no proprio_head (TC-WM's).")
    imagined, rows, steps = _open_loop(world_model, latents, actions, horizon, max_starts)
    predicted = world_model.proprio_head.module(imagined)  # [S, H, P]
    real = proprio[rows[:, None], steps].float()
    variance = proprio.reshape(-1, proprio.shape[-1]).float().var(0).mean().clamp_min(1e-12)
    return ((predicted.float() - real).pow(2).mean(-1).mean(0) / variance).tolist()


@torch.no_grad()
def history_error(
    world_model: LatentWorldModel, latents: torch.Tensor, actions: torch.Tensor
) -> list[float]:
    """A window-aware model's one-step error as its history shrinks: entry ``i`` predicts
    from ``i + 1`` real frames (the current one and ``i`` before it), for ``i`` up to the
    trained ``history - 1``, on the same steps; normalised as ``rollout_error``'s.

    Read as memory: an error that grows as the window shrinks means the model uses its past
    (what an ambiguous current frame, e.g. a moving object's unseen velocity, needs).

    Args:
        world_model: the model (``history`` >= 1).
        latents: the encoded trajectories ``[N, T, Z]``.
        actions: their actions ``[N, T, A]``.

    Returns:
        The normalised error per window length ``1..history``.

    Raises:
        ValueError: for shapes that do not fit, or trajectories shorter than history + 1.
    """
    history = world_model.history
    check_trajectories(latents, actions, history + 1)
    n, t_len = latents.shape[:2]
    cols = torch.arange(history - 1, t_len - 1).repeat(n)
    rows = torch.arange(n).repeat_interleave(t_len - history)
    real = latents[rows, cols + 1].float()
    scale = max(random_pair_distance(latents), 1e-12)
    errors = []
    for window in range(1, history + 1):
        past = _past(latents, actions, rows, cols, window)
        imagined = world_model.rollout(latents[rows, cols], actions[rows, cols][:, None], **past)
        errors.append(float((imagined[:, -1].float() - real).pow(2).sum(-1).mean()) / scale)
    return errors


@torch.no_grad()
def action_sensitivity(
    world_model: LatentWorldModel,
    latents: torch.Tensor,
    actions: torch.Tensor,
    pairs: int = 1024,
    seed: int = 0,
) -> ActionSensitivity:
    """The predicted next latent under the logged action against under a swapped one.

    ``pairs`` steps ``(n, t)`` are drawn (with ``t`` past the model's history and before the
    last step); each is predicted one step under its logged action and under the action of
    another drawn step, from the same latent and past window.

    Args:
        world_model: the model.
        latents: the encoded trajectories ``[N, T, Z]``.
        actions: their actions ``[N, T, A]``.
        pairs: the swaps.
        seed: seeds the draws.

    Returns:
        The swap's movement over the real next latents' spread and over a real step.

    Raises:
        ValueError: for shapes that do not fit, or trajectories shorter than history + 1.
    """
    history = world_model.history
    check_trajectories(latents, actions, history + 1)
    n, t_len = latents.shape[:2]
    generator = torch.Generator().manual_seed(seed)
    rows = torch.randint(n, (pairs,), generator=generator)
    cols = torch.randint(history - 1, t_len - 1, (pairs,), generator=generator)
    other = (
        torch.randint(n, (pairs,), generator=generator),
        torch.randint(t_len - 1, (pairs,), generator=generator),
    )
    past = _past(latents, actions, rows, cols, history)
    start = latents[rows, cols]
    logged = world_model.rollout(start, actions[rows, cols][:, None], **past)[:, -1]
    swapped = world_model.rollout(start, actions[other][:, None], **past)[:, -1]
    moved = float((logged.float() - swapped.float()).pow(2).sum(-1).mean())
    spread = random_pair_distance(latents[:, history:], seed=seed)
    step = float((latents[rows, cols + 1].float() - start.float()).pow(2).sum(-1).mean())
    ratio, per_step = moved / max(spread, 1e-12), moved / max(step, 1e-12)
    return ActionSensitivity(ratio, moved, spread, pairs, step, per_step)


def rank_correlation(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Spearman correlation of ``x`` and ``y`` along their last dim (ties broken by order);
    ``[...]`` for ``[..., n]`` inputs."""
    a, b = (v.argsort(-1).argsort(-1).float() for v in (x, y))
    a, b = a - a.mean(-1, keepdim=True), b - b.mean(-1, keepdim=True)
    return (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1)).clamp_min(1e-12)


def goal_distance_quality(latents: torch.Tensor, states: torch.Tensor) -> float:
    """Spearman correlation, along each trajectory, between the latent distance to its last
    step (the goal) and the true state distance to it; the mean over trajectories.

    1: latent distance orders the states as their true distance to the goal does (what a
    goal-latent cost steers by); ~0: unrelated. Trajectories whose states stay put are left out.

    Args:
        latents: the encoded trajectories ``[N, T, Z]``.
        states: their true states ``[N, T, S]`` (positions, say), the same N and T.

    Returns:
        The mean Spearman correlation.

    Raises:
        ValueError: if the shapes do not fit or no trajectory moves.
    """
    if latents.dim() != 3 or states.dim() != 3 or latents.shape[:2] != states.shape[:2]:
        raise ValueError(
            f"goal_distance_quality: latents [N, T, Z] and states [N, T, S] of the same N, T; got "
            f"{list(latents.shape)} and {list(states.shape)}."
        )
    latent_d = (latents[:, :-1] - latents[:, -1:]).float().norm(dim=-1)  # [N, T - 1]
    state_d = (states[:, :-1] - states[:, -1:]).float().norm(dim=-1)
    moving = state_d.std(-1) > 0
    if not moving.any():
        raise ValueError("goal_distance_quality: no trajectory's state moves toward its goal.")
    return float(rank_correlation(latent_d[moving], state_d[moving]).mean())
