"""``compile=true``: every world-model part compiled in place (``compile_parts``), its state
dict keys unchanged, and a compiled update equal to the eager one."""

import shutil

import pytest
import torch

from tcwm_rl.loops import TDMPCUpdater
from tcwm_rl.loops.logging import host_scalars
from tcwm_rl.models import make_tdmpc_world_model
from tcwm_rl.models.world_model import PARTS
from tcwm_rl.objectives import TDMPCLoss
from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import compose_config
from tcwm_rl.recipes.goal import build_world_model, prepare_dataset


def _compiled(world_model) -> dict[str, bool]:
    parts = {name: getattr(world_model, name) for name in PARTS}
    return {n: p.module._compiled_call_impl is not None for n, p in parts.items() if p is not None}


@pytest.mark.parametrize("flag", [True, False])
def test_the_recipes_compile_every_part_on_request(flag, tdmpc_tiny, lewm_cfg, tmp_path):
    cfg = compose_config(tdmpc.CONFIG_DIR, overrides=[*tdmpc_tiny, f"compile={flag}"])
    updater = tdmpc.build_updater(cfg, [3], 1, 0.99)
    compiled = _compiled(updater.loss.world_model)
    assert set(compiled) == {"encoder", "dynamics", "reward", "value", "policy"}
    assert set(compiled.values()) == {flag}
    lewm = lewm_cfg(f"compile={flag}")
    world_model = build_world_model(lewm, prepare_dataset(lewm))
    assert set(_compiled(world_model).values()) == {flag}


def test_compiling_keeps_the_state_dict_keys(tiny_size):
    eager = make_tdmpc_world_model("observation", [5], 2, tiny_size)
    compiled = make_tdmpc_world_model("observation", [5], 2, tiny_size)
    compiled.compile_parts()
    assert list(compiled.state_dict()) == list(eager.state_dict())


@pytest.mark.slow  # inductor compiles for ~45 s on CPU
@pytest.mark.skipif(shutil.which("g++") is None, reason="inductor's CPU code needs a C++ compiler")
def test_a_compiled_update_equals_the_eager_one(tiny_size, slice_batch, monkeypatch):
    from torch._inductor import config as inductor

    monkeypatch.setattr(inductor, "fallback_random", True)  # the policy's noise: eager's draws
    torch.manual_seed(0)
    eager = make_tdmpc_world_model("observation", [5], 2, tiny_size)
    compiled = make_tdmpc_world_model("observation", [5], 2, tiny_size)
    compiled.load_state_dict(eager.state_dict())
    compiled.compile_parts()
    results = []
    for world_model in (eager, compiled):
        torch.manual_seed(1)  # the same dropout and Q-net draws
        updater = TDMPCUpdater(TDMPCLoss(world_model))
        results.append(host_scalars(updater.step(slice_batch)))
    for key in ("loss_consistency", "loss_reward", "loss_value", "loss_policy"):
        assert results[1][key] == pytest.approx(results[0][key], rel=1e-4, abs=1e-6), key
