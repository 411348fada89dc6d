"""TorchRL transforms that bring every family to the same data contract."""

from __future__ import annotations

from torchrl.data import Bounded
from torchrl.envs import (
    CatFrames,
    Compose,
    DoubleToFloat,
    EnvBase,
    InitTracker,
    PermuteTransform,
    Transform,
)
from torchrl.envs.transforms import ActionScaling


def needs_action_scaling(env: EnvBase) -> bool:
    """True if the env's ``"action"`` spec is not already bounded to exactly [-1, 1].

    Args:
        env: the env whose ``"action"`` spec is checked.

    Returns:
        True if the spec's bounds are not exactly [-1, 1].

    Raises:
        ValueError: if the action spec is not a bounded continuous spec.
    """
    spec = env.action_spec
    if not isinstance(spec, Bounded):
        raise ValueError(  # noqa: TRY004  (make_env raises ValueError only)
            f"Expected a bounded continuous action spec, got {spec}"
        )
    low, high = spec.space.low, spec.space.high
    return not (bool((low == -1).all()) and bool((high == 1).all()))


def contract_transforms(
    base_env: EnvBase, *, obs_type: str, frame_stack: int, pixels: bool
) -> Compose:
    """Transforms from a family's base env to the shared data contract.

    In order:

    * ``DoubleToFloat``: float64 ``"observation"``/``"reward"`` -> float32, and
      float32 ``"action"`` -> float64 on the way in when the env wants float64.
    * ``ActionScaling`` (only if needed): exposes ``"action"`` in [-1, 1] and maps
      it affinely to the native bounds before the env sees it.
    * ``PermuteTransform`` on ``"pixels"`` (when pixels exist): uint8 HWC -> CHW.
    * ``CatFrames(frame_stack, dim=-3)`` on ``"pixels"`` (``obs_type`` ``"pixels"`` or
      ``"state+pixels"``, whose ``"observation"`` is not stacked):
      ``[3 * frame_stack, H, W]``, oldest frame first; at reset the first frame is
      repeated.
    * ``InitTracker``: writes ``"is_init"`` bool ``[1]``, True only on the reset step.

    Args:
        base_env: the family's base env (its action spec decides ``ActionScaling``).
        obs_type: ``"state"``, ``"pixels"`` or ``"state+pixels"``; the last two add
            ``CatFrames``.
        frame_stack: frames stacked by ``CatFrames`` (only added when > 1).
        pixels: whether the env writes ``"pixels"`` (adds ``PermuteTransform``).

    Returns:
        The ``Compose`` of these transforms.

    Raises:
        ValueError: if the action spec is not a bounded continuous spec.
    """
    transforms: list[Transform] = [DoubleToFloat()]
    if needs_action_scaling(base_env):
        transforms.append(ActionScaling())
    if pixels:
        transforms.append(PermuteTransform((-1, -3, -2), in_keys=["pixels"]))
        if obs_type in ("pixels", "state+pixels") and frame_stack > 1:
            transforms.append(CatFrames(N=frame_stack, dim=-3, in_keys=["pixels"]))
    transforms.append(InitTracker())
    return Compose(*transforms)
