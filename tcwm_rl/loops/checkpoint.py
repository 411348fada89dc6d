"""The checkpoints of a run folder through ``torchrl.checkpoint`` (the one save/load path of
the online and the offline loop), and optimizer state restored in its parameters' memory
layout. Reading them without live objects: ``tcwm_rl.utils.checkpoint``."""

from __future__ import annotations

import shutil
from collections.abc import Collection
from pathlib import Path
from typing import Any

import torch
from torchrl.checkpoint import Checkpoint, CheckpointRotation, GlobalRNGState
from torchrl.checkpoint import CheckpointError as TorchRLCheckpointError
from torchrl.data import ReplayBuffer

from tcwm_rl.data.replay import ReplayBufferAdapter
from tcwm_rl.utils.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_PREFIX,
    DIGEST_ALGORITHM,
    CheckpointError,
    check_checkpoint,
    list_checkpoints,
    write_digests,
)
from tcwm_rl.utils.files import publish_dir


class RunCheckpoint:
    """The checkpoints of the run folder ``run_dir``, identified by ``meta``.

    ``meta`` (env, model size, ...) is checked on load, a ``CheckpointError`` naming the field.
    ``save(step)`` writes ``<run_dir>/checkpoint-<n>/``, a TorchRL ``Checkpoint`` folder:
    ``manifest.json`` (its metadata: ``meta``, ``step``, the format, the digests' algorithm),
    one folder per component of ``components`` plus ``rng`` (``GlobalRNGState``), and
    ``digests.json``: the size and SHA-256 of every other file (TorchRL records none), checked
    before anything loads, so a damaged file is a ``CheckpointError`` naming it and the older
    checkpoint that checks out (``tcwm_rl.utils.check_checkpoint``). Objects with
    ``state_dict``/``load_state_dict`` go through TorchRL's state-dict adapter (tensors as
    memmap files); replay buffers through their own ``dumps``/``loads`` (memmap storage,
    ``ReplayBufferAdapter``). ``CheckpointRotation`` keeps the newest ``keep_checkpoints``, so
    one damaged write leaves an older checkpoint to continue from. ``load`` restores the RNG
    last, so nothing drawn while the run's objects were built changes it.

    Atomic and durable: TorchRL writes the folder under a hidden name; its digests are added,
    it is fsynced (every file and folder), published with one rename and the run folder
    fsynced (``tcwm_rl.utils.publish_dir``), before the oldest checkpoint is deleted. So a kill
    leaves the previous checkpoints (and the new one, once published), and a power cut cannot leave a
    published checkpoint whose files are still empty (TorchRL's own publish does not fsync).
    Publishing over an existing folder would move that one aside first, leaving no
    checkpoint between its two renames; so ``n`` counts the saves and is new every time (not
    the step, as in ``RunCheckpointer``: LeWM saves twice at its last step, before and after
    recalibrating BatchNorm) and no folder is ever replaced.

    Args:
        run_dir: the run folder the checkpoints are written to.
        meta: the run's identity (env, model size, ...), checked on load.
        keep_checkpoints: the newest checkpoints kept (``train.keep_checkpoints``, >= 1).
        components: the objects to checkpoint, by name (``state_dict``/``load_state_dict``
            objects or replay buffers).

    Raises:
        ValueError: if ``keep_checkpoints`` is not an integer >= 1.
    """

    def __init__(
        self,
        run_dir: str | Path,
        meta: dict[str, Any],
        keep_checkpoints: int = 2,
        **components: Any,
    ) -> None:
        if (
            isinstance(keep_checkpoints, bool)
            or not isinstance(keep_checkpoints, int)
            or keep_checkpoints < 1
        ):
            raise ValueError(
                f"train.keep_checkpoints={keep_checkpoints!r}: the checkpoints kept must be an "
                "integer >= 1 (2 keeps one to continue from if the newest is damaged)."
            )
        self.run_dir, self.meta = Path(run_dir), dict(meta)
        self.checkpoint = Checkpoint(rng=GlobalRNGState(), **components)
        self.checkpoint.register_adapter(ReplayBuffer, ReplayBufferAdapter())
        self.rotation = CheckpointRotation(
            self.run_dir, keep_last=keep_checkpoints, prefix=CHECKPOINT_PREFIX
        )

    def save(self, step: int) -> Path:
        """Write every component as the checkpoint of ``step``, with its digests.

        Args:
            step: the step the checkpoint is saved at (stored in its metadata).

        Returns:
            The checkpoint's folder.
        """
        # a killed save's folders: .checkpoint-<n>.publish and TorchRL's stage inside its name
        for leftover in self.run_dir.glob(f".*{CHECKPOINT_PREFIX}-*"):
            shutil.rmtree(leftover, ignore_errors=True)
        saved = list_checkpoints(self.run_dir)
        number = int(saved[-1].name.rpartition("-")[2]) + 1 if saved else 0
        final = self.run_dir / f"{CHECKPOINT_PREFIX}-{number:012d}"  # CheckpointRotation's name
        metadata = {
            "format": CHECKPOINT_FORMAT,
            "step": step,
            "meta": self.meta,
            "digests": DIGEST_ALGORITHM,
        }
        written = self.checkpoint.save(self.run_dir / f".{final.name}.publish", metadata=metadata)
        write_digests(written)
        publish_dir(written, final)
        self.rotation.prune()
        return final

    def load(self, components: Collection[str] | None = None) -> int:
        """Restore ``components`` from the newest checkpoint.

        The components are restored once the checkpoint's files (digests), format and
        ``meta`` check out; a checkpoint that does not check out restores nothing.

        Args:
            components: the names of the components to restore; None: all.

        Returns:
            The step the checkpoint was saved at.

        Raises:
            CheckpointError: if a file is damaged (naming it and the older checkpoint that
                checks out), its format or ``meta`` does not check out, or it does not load.
        """
        path = check_checkpoint(self.run_dir, self.meta)
        names = set(self.checkpoint.components if components is None else components)
        try:
            self.checkpoint.load(path, components=names - {"rng"}, map_location="cpu")
            if "rng" in names:
                self.checkpoint.load(path, components={"rng"})
        except TorchRLCheckpointError as err:
            raise CheckpointError(f"resume: checkpoint '{path}' does not load ({err}).") from err
        return Checkpoint.manifest(path)["metadata"]["step"]


def load_optimizer_state(optimizer: torch.optim.Optimizer, state: dict[str, Any]) -> None:
    """Load an optimizer state with each state tensor laid out in memory as its parameter.

    ``optimizer.load_state_dict(state)``, then each per-parameter state tensor laid out
    in memory as its parameter (e.g. channels_last conv weights): torch 2.13's fused Adam
    steps over raw storage, so a state saved in another layout (a checkpoint written before
    a module switched to channels_last, or read back contiguous from memmap files) would
    scramble every update.

    Args:
        optimizer: the optimizer to load the state into.
        state: the optimizer state dict to load.
    """
    optimizer.load_state_dict(state)
    for group in optimizer.param_groups:
        for param in group["params"]:
            per_param = optimizer.state.get(param, {})
            for key, value in per_param.items():
                if (
                    torch.is_tensor(value)
                    and value.shape == param.shape
                    and value.stride() != param.stride()
                ):
                    per_param[key] = torch.empty_like(param, dtype=value.dtype).copy_(value)
