"""Z-scored action blocks, as LeWM's reference (stable-worldmodel 0.1.1) trains and plans
with them: each env action dimension shifted by the dataset's mean and divided by its std.

The reference fits ``ZScoreScaler`` (``stable_worldmodel/data/normalization.py``, through
``data.utils.column_normalizer`` in ``scripts/train/lewm.py``) on the whole ``action`` column
of the training file, every env step of every episode (before its train/validation split;
rows with a NaN dropped): per-dimension mean and population std (ddof 0). It normalises
``(x - mean) / max(std, 1e-8)`` and de-normalises ``z * std + mean``. Its planner samples in
that space and the env receives the de-normalised action.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn


class ActionNormalizer(nn.Module):
    """Z-scores the ``action`` blocks ``[..., frame_skip * A]`` per env-action dimension.

    The statistics ``mean`` / ``std`` ``[A]`` are the same for each of the block's env
    actions. Called on a TensorDict (a replay buffer's ``transform``) it writes the z-scored
    ``action``; ``denormalize`` maps a planned block back for ``env.step``. ``to_dict`` /
    ``from_dict`` carry the statistics in a checkpoint's metadata.

    Args:
        mean: the per env-action-dimension mean ``[A]``.
        std: the per env-action-dimension std ``[A]``.
        frame_skip: the number of env actions in a block (>= 1).

    Raises:
        ValueError: if ``mean`` and ``std`` are not ``[A]`` vectors of one size, or
            ``frame_skip`` < 1.
    """

    EPS = 1e-8  # the reference ZScoreScaler's floor on the std when normalising

    def __init__(self, mean: torch.Tensor, std: torch.Tensor, frame_skip: int) -> None:
        super().__init__()
        mean, std = torch.as_tensor(mean).float(), torch.as_tensor(std).float()
        if mean.ndim != 1 or mean.shape != std.shape:
            raise ValueError(
                f"ActionNormalizer: mean and std must be [action_dim] vectors of one size, got "
                f"{tuple(mean.shape)} and {tuple(std.shape)}."
            )
        if frame_skip < 1:
            raise ValueError(f"ActionNormalizer: frame_skip must be >= 1, got {frame_skip}.")
        self.frame_skip = frame_skip
        self.register_buffer("mean", mean)
        self.register_buffer("std", std)

    @classmethod
    def fit(cls, blocks: torch.Tensor, frame_skip: int) -> ActionNormalizer:
        """Fit the statistics of action blocks.

        Per env-action dimension over all ``N * frame_skip`` env actions, in float64, env
        actions holding a NaN left out (as the reference).

        Args:
            blocks: the action blocks ``[N, frame_skip * A]`` (every row of a dataset).
            frame_skip: the number of env actions in a block.

        Returns:
            A normalizer with the blocks' mean and population std (ddof 0).

        Raises:
            ValueError: if ``blocks`` is not ``[N, frame_skip * A]`` or every env action
                holds a NaN.
        """
        if blocks.ndim != 2 or blocks.shape[1] % frame_skip:
            raise ValueError(
                f"ActionNormalizer.fit: expected action blocks [N, frame_skip * A] with "
                f"frame_skip={frame_skip}, got shape {tuple(blocks.shape)}."
            )
        actions = blocks.double().reshape(-1, blocks.shape[1] // frame_skip)
        actions = actions[~actions.isnan().any(1)]
        if len(actions) == 0:
            raise ValueError("ActionNormalizer.fit: no action without a NaN to fit on.")
        mean = actions.mean(0)
        std = (actions - mean).pow(2).mean(0).sqrt()  # population std (ddof 0), as numpy's
        return cls(mean, std, frame_skip)

    def _block(self, stat: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """``stat [A]`` repeated over the block's env actions, as ``like``'s dtype/device."""
        if like.shape[-1] != self.frame_skip * stat.shape[0]:
            raise ValueError(
                f"ActionNormalizer: action blocks of {like.shape[-1]} values do not match "
                f"frame_skip {self.frame_skip} x action_dim {stat.shape[0]}."
            )
        return stat.repeat(self.frame_skip).to(like)

    def normalize(self, action: torch.Tensor) -> torch.Tensor:
        """Env-space blocks -> z-scores.

        Args:
            action: env-space blocks ``[..., frame_skip * A]``.

        Returns:
            The z-scores, ``(action - mean) / max(std, EPS)``.

        Raises:
            ValueError: if the blocks do not hold ``frame_skip`` x ``A`` values.
        """
        std = self._block(self.std, action).clamp_min(self.EPS)
        return (action - self._block(self.mean, action)) / std

    def denormalize(self, action: torch.Tensor) -> torch.Tensor:
        """Z-scores -> env-space blocks.

        The reference's ``inverse_transform``: no floor, no clipping.

        Args:
            action: z-scored blocks ``[..., frame_skip * A]``.

        Returns:
            The env-space blocks, ``action * std + mean``.

        Raises:
            ValueError: if the blocks do not hold ``frame_skip`` x ``A`` values.
        """
        return action * self._block(self.std, action) + self._block(self.mean, action)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Z-score a sampled batch's ``action`` (the replay buffer's transform).

        Args:
            tensordict: the sampled batch; its ``action`` is overwritten.

        Returns:
            The batch with its ``action`` z-scored.
        """
        return tensordict.set("action", self.normalize(tensordict.get("action")))

    def to_dict(self) -> dict[str, Any]:
        """The statistics as JSON values.

        Returns:
            ``mean``, ``std`` (lists, so they compare equal after a round trip) and
            ``frame_skip``.
        """
        return {
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "frame_skip": self.frame_skip,
        }

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ActionNormalizer:
        missing = {"mean", "std", "frame_skip"} - set(values)
        if missing:
            raise ValueError(
                f"ActionNormalizer.from_dict: missing {sorted(missing)} in {values!r}."
            )
        return cls(torch.tensor(values["mean"]), torch.tensor(values["std"]), values["frame_skip"])
