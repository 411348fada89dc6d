"""Whether data fits on an accelerator beside the training that uses it."""

from __future__ import annotations

import torch

# TD-MPC2's rule for its replay buffer (tdmpc2/common/buffer.py: Buffer._reserve_buffer): on
# the GPU when 2.5 x its bytes are below the free memory, so 40% of it at most.
DEVICE_SHARE = 0.4


def fits_on_device(nbytes: int, device: torch.device, free_bytes: int | None = None) -> bool:
    """Whether ``nbytes`` go on ``device``: a CUDA device with ``nbytes`` at most
    ``DEVICE_SHARE`` of its free memory (``free_bytes``; None: ``torch.cuda.mem_get_info``);
    never another device (CPU data already is where it is used).

    Args:
        nbytes: the data's size in bytes.
        device: the training device.
        free_bytes: the device's free memory; None: asked of CUDA.

    Returns:
        True to put the data on ``device``.
    """
    if device.type != "cuda":
        return False
    free = torch.cuda.mem_get_info(device)[0] if free_bytes is None else free_bytes
    return nbytes <= DEVICE_SHARE * free
