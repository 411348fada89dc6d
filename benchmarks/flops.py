"""Floating-point work of one call, counted by op (matmuls, convolutions, attention) with
torch's FLOP formulas. Replaces ``torch.utils.flop_counter.FlopCounterMode`` because its
module tracker fails on TensorDict-returning modules (it tests their truth value)."""

from __future__ import annotations

from collections.abc import Callable

from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry


class _Counter(TorchDispatchMode):
    def __init__(self) -> None:
        super().__init__()
        self.flops = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        formula = flop_registry.get(func._overloadpacket)
        if formula is None:  # a composite op (e.g. linear under inference_mode): count its parts
            with self:
                out = func.decompose(*args, **kwargs)
            if out is not NotImplemented:
                return out
        out = func(*args, **kwargs)
        if formula is not None:
            self.flops += formula(*args, **kwargs, out_val=out)
        return out


def count_gflop(fn: Callable[[], object]) -> float:
    """GFLOP (2 per multiply-add) that one call of ``fn`` runs in torch ops with a formula."""
    with _Counter() as counter:
        fn()
    return counter.flops / 1e9
