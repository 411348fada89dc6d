"""TD-MPC2's learnable task embedding (``common/world_model.py: WorldModel._task_emb``)."""

from __future__ import annotations

import torch
from torch import nn


class TaskEmbedding(nn.Module):
    """Task indices ``[..., 1]`` (int64) -> embeddings ``[..., task_dim]``.

    An ``nn.Embedding(num_tasks, task_dim, max_norm=max_norm)`` as the reference's: each row
    looked up is renormalised in place to norm <= ``max_norm`` (torch's ``max_norm``), its
    weights start uniform in [-0.02, 0.02] (``common/init.py: weight_init``), and a row gets
    gradients only from the samples of its task.

    Args:
        num_tasks: the number of tasks (rows).
        task_dim: the embedding width.
        max_norm: the largest norm of a looked-up row (the reference's 1).

    Raises:
        ValueError: if ``num_tasks`` or ``task_dim`` is < 1.
    """

    def __init__(self, num_tasks: int, task_dim: int, max_norm: float = 1.0) -> None:
        super().__init__()
        if num_tasks < 1 or task_dim < 1:
            raise ValueError(
                f"TaskEmbedding needs num_tasks >= 1 and task_dim >= 1, got {num_tasks}, "
                f"{task_dim}."
            )
        self.embedding = nn.Embedding(num_tasks, task_dim, max_norm=max_norm)
        nn.init.uniform_(self.embedding.weight, -0.02, 0.02)
        self.num_tasks, self.task_dim = num_tasks, task_dim

    def forward(self, task: torch.Tensor) -> torch.Tensor:
        if task.dim() == 0 or task.shape[-1] != 1:
            raise ValueError(
                f"TaskEmbedding reads task indices [..., 1] (the 'task' key), got shape "
                f"{tuple(task.shape)}; add a trailing dim with task.unsqueeze(-1)."
            )
        return self.embedding(task.squeeze(-1).long())
