"""torch.distributed for the offline loop under ``torchrun``: the process group (gloo on CPU,
NCCL on CUDA), each rank's device, share of the training episodes and seed, rank 0 first for
what is written once (a dataset, an embedding cache), the loss wrapped in
DistributedDataParallel, and a stop that every rank takes at the same update.

A plain ``python -m ...`` (no ``WORLD_SIZE`` above 1 in the environment) is one rank, and
nothing here calls torch.distributed for it.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import timedelta
from typing import Any

import torch
from torch import distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from tcwm_rl.data.storage import DatasetError

BACKENDS = ("auto", "gloo", "nccl")
# how long the other ranks wait while rank 0 writes what is written once: collecting a dataset
# or caching embeddings can take hours, far beyond a collective's timeout
WAIT_FOR_MAIN = timedelta(hours=24)


@dataclass(frozen=True)
class Ranks:
    """This process's place among the training processes.

    Attributes:
        rank: this process's rank (0 logs, evaluates and writes checkpoints).
        world_size: the number of processes.
        wait_group: the gloo group of ``main_first``'s long wait (None for one rank).
    """

    rank: int = 0
    world_size: int = 1
    wait_group: Any = field(default=None, compare=False, repr=False)

    @property
    def main(self) -> bool:
        """Whether this process is rank 0."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        """Whether there are several processes."""
        return self.world_size > 1


SINGLE = Ranks()


def launched_world_size() -> int:
    """The number of processes ``torchrun`` started (``WORLD_SIZE``; 1 without it)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def start_distributed(
    device: torch.device, backend: str = "auto", timeout_s: float = 1800
) -> Ranks:
    """Join ``torchrun``'s process group, or stay one process without it.

    Args:
        device: the device the recipe resolved (``cuda`` becomes ``cuda:LOCAL_RANK``: see
            ``rank_device``).
        backend: ``auto`` (NCCL on CUDA, gloo on CPU), ``gloo`` or ``nccl``
            (``distributed.backend``).
        timeout_s: how long a collective waits for a rank that stopped answering before it
            fails (``distributed.timeout_s``): a crashed rank stops the others with an error,
            and ``torchrun`` ends them, instead of a hang.

    Returns:
        This process's ranks (``SINGLE`` for one process).

    Raises:
        ValueError: if ``backend`` is not one of ``BACKENDS``, or is ``nccl`` on a CPU device.
    """
    if backend not in BACKENDS:
        raise ValueError(f"distributed.backend must be one of {BACKENDS}, got {backend!r}.")
    if launched_world_size() <= 1:
        return SINGLE
    if backend == "nccl" and device.type != "cuda":
        raise ValueError(
            f"distributed.backend=nccl needs CUDA devices, and device is {device.type}: use "
            "distributed.backend=gloo (or auto) on CPU."
        )
    chosen = ("nccl" if device.type == "cuda" else "gloo") if backend == "auto" else backend
    if not dist.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(rank_device(device))
        dist.init_process_group(chosen, timeout=timedelta(seconds=timeout_s))
    wait_group = dist.new_group(backend="gloo", timeout=WAIT_FOR_MAIN)
    return Ranks(dist.get_rank(), dist.get_world_size(), wait_group)


def rank_device(device: torch.device) -> torch.device:
    """This rank's device: ``cuda:LOCAL_RANK`` for a CUDA device under ``torchrun``, else
    ``device``."""
    if device.type == "cuda" and "LOCAL_RANK" in os.environ:
        return torch.device("cuda", int(os.environ["LOCAL_RANK"]))
    return device


def leave_distributed(ranks: Ranks) -> None:
    """End the process group after training (rank 0 then evaluates and saves alone)."""
    if ranks.distributed and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


@contextmanager
def main_first(ranks: Ranks) -> Iterator[None]:
    """Rank 0 runs the block first, the others after it (then they read what it wrote)."""
    if ranks.distributed and not ranks.main:
        dist.barrier(group=ranks.wait_group)
    yield
    if ranks.distributed and ranks.main:
        dist.barrier(group=ranks.wait_group)


def shard_episodes(episodes: Sequence[int] | torch.Tensor, ranks: Ranks) -> Any:
    """This rank's share of the training episodes: every ``world_size``-th from ``rank``, so
    the shares are disjoint and cover them all, for any number of ranks (a run resumes on
    another number of them).

    Raises:
        DatasetError: if there are fewer episodes than ranks.
    """
    if len(episodes) < ranks.world_size:
        raise DatasetError(
            f"torchrun started {ranks.world_size} ranks for {len(episodes)} training "
            f"episode(s), and each rank trains on its own: use --nproc_per_node of at most "
            f"{len(episodes)}, or collect more episodes (dataset.episodes)."
        )
    return episodes[ranks.rank :: ranks.world_size]


def rank_seed(seed: int, ranks: Ranks) -> int:
    """The seed of this rank's sampling: ``seed`` on rank 0 (one process draws as before), a
    distinct one derived from it on every other rank."""
    return seed if ranks.main else (seed * 1_000_003 + ranks.rank) % 2**63


def wrap_loss(loss: nn.Module, ranks: Ranks, device: torch.device) -> nn.Module:
    """The module the updater calls for the loss: ``loss`` itself for one rank, else
    ``DistributedDataParallel`` over it (rank 0's weights and buffers broadcast at the start;
    gradients averaged over the ranks in backward). The loss keeps its own ``state_dict``."""
    if not ranks.distributed:
        return loss
    ids = [device.index] if device.type == "cuda" else None
    return DistributedDataParallel(loss, device_ids=ids)


def agree_min(value: int, ranks: Ranks) -> int:
    """The smallest ``value`` over the ranks (one all-reduce), e.g. the updates of an epoch
    when the ranks' shares hold different numbers of windows: every rank trains as many."""
    if not ranks.distributed:
        return value
    tensor = torch.tensor([value])
    dist.all_reduce(tensor, op=dist.ReduceOp.MIN, group=ranks.wait_group)
    return int(tensor.item())


def any_rank(flag: bool, ranks: Ranks) -> bool:
    """Whether ``flag`` is set on any rank (one all-reduce), so every rank stops at the same
    update when a signal reached some of them first."""
    if not ranks.distributed:
        return flag
    value = torch.tensor([int(flag)])
    dist.all_reduce(value, op=dist.ReduceOp.MAX, group=ranks.wait_group)
    return bool(value.item())


def gather_rng_states(ranks: Ranks) -> list[torch.Tensor]:
    """Every rank's torch RNG state, in rank order (on every rank)."""
    state = torch.get_rng_state()
    if not ranks.distributed:
        return [state]
    states: list[Any] = [None] * ranks.world_size
    dist.all_gather_object(states, state, group=ranks.wait_group)
    return states


def restore_rank_rng(states: Sequence[torch.Tensor], ranks: Ranks) -> None:
    """Set this rank's torch RNG to its saved state; a rank the checkpoint has none for (a run
    resumed on more ranks) draws a fresh seed from the restored rank-0 state instead."""
    if ranks.rank < len(states):
        torch.set_rng_state(states[ranks.rank])
    else:
        torch.manual_seed(rank_seed(int(torch.randint(0, 2**62, ())), ranks))
