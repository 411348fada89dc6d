"""Fixtures shared by the loop tests."""

from collections.abc import Callable

import pytest


@pytest.fixture
def loop_counters() -> Callable[[object], dict]:
    """``loop_counters(loop)``: an online loop's counters, evaluations and buffer size, to
    compare a resumed run with an uninterrupted one."""

    def counters(loop) -> dict:
        state = loop.state
        return {
            "evals": [(r["agent_steps"], r["env_steps"]) for r in state.evals],
            "updates": loop.updater.num_updates,
            "buffer": len(loop.buffer),
            **{k: getattr(state, k) for k in ("agent_steps", "updates_due", "pretrain_done")},
            **{k: getattr(state, k) for k in ("last_eval", "last_checkpoint", "last_log")},
        }

    return counters
