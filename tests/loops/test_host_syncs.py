"""The hot paths of the GPU path read nothing back to the host: an update (TD-MPC2's, LeWM's)
between two loss checks, and a TD-MPC2 plan. Checked on CPU by making every Python-level read
of a tensor (``.item()``, ``.tolist()``, ``.cpu()``, ``float()``, ``bool()``, ...) raise while
they run; reads inside C++ ops (``nonzero``, boolean masks) are the GPU benchmark's to catch
with ``torch.cuda.set_sync_debug_mode``."""

import pytest
import torch
from tensordict import TensorDict
from torch.nn import functional as F
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tcwm_rl.loops import NonFiniteLossError, TDMPCUpdater, Updater
from tcwm_rl.loops.logging import host_scalars
from tcwm_rl.models import LeWMModelSize, make_lewm_world_model
from tcwm_rl.modules.mlp import SparseDropout
from tcwm_rl.objectives import JEPALoss, SIGReg, TDMPCLoss
from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import compose_config, loss_check_every


@pytest.fixture
def gpu_dropout(monkeypatch):
    """``SparseDropout`` as it runs on a GPU (``F.dropout``): its CPU-only draw of the dropped
    positions reads its own random numbers."""
    monkeypatch.setattr(
        SparseDropout, "forward", lambda self, x: F.dropout(x, self.p, self.training)
    )


def test_tdmpc2_updates_between_checks_read_nothing(
    tiny_wm, slice_batch, no_host_reads, gpu_dropout
):
    updater = TDMPCUpdater(TDMPCLoss(tiny_wm), check_every=4)
    updater.step(slice_batch)  # lazy state (the Q scale, Adam's moments) made outside
    with no_host_reads():
        for _ in range(2):
            metrics = updater.step(slice_batch)
    scalars = host_scalars(metrics)  # read once, when logged
    assert all(isinstance(v, float) for v in scalars.values()) and "grad_norm" in scalars
    with no_host_reads(), pytest.raises(AssertionError, match="host read"):
        updater.step(slice_batch)  # the 4th: its check reads the terms kept since the last


def test_lewm_updates_between_checks_read_nothing(no_host_reads):
    torch.manual_seed(0)
    size = LeWMModelSize(image_size=32, latent_dim=32, backbone_dim=64, conv_channels=8)
    loss = JEPALoss(make_lewm_world_model(10, size), sigreg_weight=0.1, sigreg=SIGReg(64))
    batch = TensorDict(
        {
            "pixels": torch.randint(0, 255, (6, 4, 3, 32, 32), dtype=torch.uint8),
            "action": torch.rand(6, 4, 10) * 2 - 1,
        },
        batch_size=[6, 4],
    )
    # fused: the for-each AdamW reads its step count, a CPU tensor on a GPU too (no sync)
    optimizer = torch.optim.AdamW(loss.parameters(), lr=1e-3, fused=True)
    updater = Updater(loss, {"model": optimizer}, grad_clip=1.0, check_every=100)
    assert "effective_rank" in updater.step(batch)  # an update the loop logs: its SVD
    loss.report_diagnostics = False  # as OfflineLoop sets it for the updates it does not log
    with no_host_reads():
        assert "effective_rank" not in updater.step(batch)


def test_a_nan_between_checks_is_named_with_its_own_update(tiny_wm, slice_batch):
    updater = TDMPCUpdater(TDMPCLoss(tiny_wm), check_every=3)
    bad = slice_batch.clone()
    bad["next", "reward"][0, 0] = float("nan")
    updater.step(bad)  # update 0: kept unread
    updater.step(slice_batch)
    with pytest.raises(NonFiniteLossError, match="became nan at update 0"):
        updater.step(slice_batch)  # update 2 checks updates 0 to 2


def test_check_every_auto_reads_every_update_on_cpu_only():
    assert loss_check_every("auto", 500, torch.device("cpu")) == 1
    assert loss_check_every("auto", 500, torch.device("cuda")) == 500
    assert loss_check_every(7, 500, torch.device("cuda")) == 7


def test_a_tdmpc2_plan_reads_nothing(tiny_wm, tdmpc_tiny, no_host_reads, gpu_dropout):
    cfg = compose_config(tdmpc.CONFIG_DIR, overrides=list(tdmpc_tiny))
    planner = tdmpc.build_planner(cfg, tiny_wm, 2, 0.99)
    obs = torch.randn(3, 5)
    for is_init in (True, False):
        td = TensorDict({"observation": obs, "is_init": torch.full((3, 1), is_init)}, [3])
        for mode in (ExplorationType.RANDOM, ExplorationType.DETERMINISTIC):
            with set_exploration_type(mode), no_host_reads():
                action = planner(td.clone()).get("action")
            assert action.shape == (3, 2)


def test_a_goal_plan_reads_only_the_reset_flags_at_its_start(lewm_tiny, no_host_reads):
    """LeWM's CEM: the first plan of an episode reads ``is_init`` (the window, goal and pending
    blocks restart on the host); the solve itself reads nothing."""
    from tcwm_rl.recipes.goal import build_goal_planner, lewm_model_size

    cfg = compose_config("lewm", overrides=[*lewm_tiny, "eval.receding_horizon=1"])
    world_model = make_lewm_world_model(10, lewm_model_size(cfg))
    planner = build_goal_planner(cfg, world_model, 10)
    frames = torch.randint(0, 255, (2, 1, 3, 32, 32), dtype=torch.uint8)
    td = TensorDict({"pixels": frames[0], "goal_pixels": frames[1]}, [1])
    planner(td.clone().set("is_init", torch.ones(1, 1, dtype=torch.bool)))
    with no_host_reads():
        for _ in range(2):
            assert planner(td.clone()).get("action").shape == (1, 10)
