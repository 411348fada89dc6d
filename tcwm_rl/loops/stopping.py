"""A run stopped by SIGINT or SIGTERM at a safe point, after saving its checkpoint: the
exception both loops raise (TorchRL's ``StopOnSignal`` catches the signal) and the line said
at once when the signal comes."""

from __future__ import annotations

import os
import signal
from pathlib import Path


class RunStopped(SystemExit):
    """A run stopped by SIGINT or SIGTERM (``OnlineLoop.run``, ``OfflineLoop.run``) after
    saving its checkpoint.

    ``resume=true`` continues it. A ``SystemExit`` with code 128 + the signal's number (130
    for SIGINT, 143 for SIGTERM: a shell's code for a process a signal ended), so the
    process exits without a traceback and a scheduler or a ``&&`` chain sees an unfinished
    run, not a finished one.

    Args:
        signal_name: the signal's name (``SIGINT`` or ``SIGTERM``).
        done: the count the run stopped at.
        unit: what ``done`` counts (``agent steps``, ``updates``).
        checkpoint: the folder of the checkpoint it saved.
    """

    def __init__(self, signal_name: str, done: int, unit: str, checkpoint: Path) -> None:
        super().__init__(128 + signal.Signals[signal_name].value)
        self.signal_name, self.done, self.unit, self.checkpoint = (
            signal_name,
            done,
            unit,
            checkpoint,
        )

    def __str__(self) -> str:
        return (
            f"{self.signal_name}: the run stopped at {self.done} {self.unit} with its "
            f"checkpoint {self.checkpoint}; resume=true continues it."
        )


def notice_stop(signal_name: str) -> None:
    """``StopOnSignal``'s callback: say at once that the run will stop.

    ``os.write``, not ``print``: a signal handler may run while a tqdm bar is half way through
    writing to ``sys.stderr``, and a second buffered write there would raise.

    Args:
        signal_name: the signal's name.
    """
    os.write(
        2,
        f"\n{signal_name}: the run saves a checkpoint and stops at its next safe point "
        "(a second signal stops it at once, without one)\n".encode(),
    )
