"""What a latent tells apart: the state error of latent nearest neighbours."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class StateField:
    """Columns of a state vector that make one named quantity.

    A position (Euclidean distance over ``columns``) or, with ``angle``, one angle (wrapped
    absolute difference).

    Args:
        columns: the state columns of the quantity.
        angle: the quantity is one angle (one column).

    Raises:
        ValueError: if ``columns`` is empty, or has more than one column with ``angle``.
    """

    columns: tuple[int, ...]
    angle: bool = False

    def __post_init__(self) -> None:
        if not self.columns or (self.angle and len(self.columns) != 1):
            raise ValueError(
                f"StateField: columns must be non-empty (one column for an angle), got "
                f"columns={self.columns}, angle={self.angle}."
            )

    def error(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """Per-row error between two batches of states.

        Args:
            a: states ``[N, S]``.
            b: states ``[N, S]``.

        Returns:
            The per-row error ``[N]``.
        """
        cols = list(self.columns)
        if self.angle:
            diff = a[:, cols[0]] - b[:, cols[0]]
            return torch.remainder(diff + math.pi, 2 * math.pi).sub(math.pi).abs()
        return (a[:, cols] - b[:, cols]).norm(dim=-1)


def neighbour_state_errors(
    query_latents: torch.Tensor,
    reference_latents: torch.Tensor,
    query_states: torch.Tensor,
    reference_states: torch.Tensor,
    fields: dict[str, StateField],
    seed: int = 0,
) -> dict[str, dict[str, float]]:
    """State errors of each query's nearest reference latent, against chance.

    For each query (e.g. a held-out frame) its nearest reference latent (e.g. among the
    training frames) by Euclidean distance, the metric a goal-latent cost plans with. A field
    the latent encodes has a neighbour error far below chance; one it ignores sits at chance.

    Args:
        query_latents: the query latents ``[N, Z]``.
        reference_latents: the reference latents ``[M, Z]``.
        query_states: the query states ``[N, S]``.
        reference_states: the reference states ``[M, S]``.
        fields: the named state quantities to score.
        seed: the seed of the random references (the chance level).

    Returns:
        Per field ``{"neighbour": median error of that neighbour's state to the query's,
        "chance": median error of a random reference's}``.

    Raises:
        ValueError: if a latents tensor and its states tensor differ in their number of rows.
    """
    if query_latents.shape[0] != query_states.shape[0] or (
        reference_latents.shape[0] != reference_states.shape[0]
    ):
        raise ValueError(
            "neighbour_state_errors: each latents tensor needs one state row per latent, got "
            f"{list(query_latents.shape)} / {list(query_states.shape)} (query) and "
            f"{list(reference_latents.shape)} / {list(reference_states.shape)} (reference)."
        )
    ref = reference_latents.float()
    nearest = torch.cat([torch.cdist(q.float(), ref).argmin(1) for q in query_latents.split(1024)])
    generator = torch.Generator().manual_seed(seed)
    random = torch.randint(len(ref), (len(query_latents),), generator=generator)
    q_states, r_states = query_states.double(), reference_states.double()
    return {
        name: {
            "neighbour": float(field.error(q_states, r_states[nearest]).median()),
            "chance": float(field.error(q_states, r_states[random]).median()),
        }
        for name, field in fields.items()
    }


def neighbour_retrieval(latents: torch.Tensor, states: torch.Tensor) -> float:
    """The median true-state error of each frame's nearest latent among the other half of the
    trajectories (even against odd ones), over the same error of a random frame there.

    Args:
        latents: the encoded trajectories ``[N, T, Z]``, N >= 2.
        states: their true states ``[N, T, S]``.

    Returns:
        The ratio: ~0 the latent tells the states apart across episodes, ~1 it does not.
    """
    fields = {"state": StateField(tuple(range(states.shape[-1])))}
    errors = neighbour_state_errors(
        latents[0::2].flatten(0, 1),
        latents[1::2].flatten(0, 1),
        states[0::2].flatten(0, 1),
        states[1::2].flatten(0, 1),
        fields,
    )["state"]
    return errors["neighbour"] / max(errors["chance"], 1e-12)
