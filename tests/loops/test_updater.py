"""tcwm_rl.loops.updater: the one optimisation step both loops use."""

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from tcwm_rl.loops import StaleOptimizerError, TDMPCUpdater, Updater
from tcwm_rl.objectives import TDMPCLoss


def test_a_module_swapped_in_after_the_updater_is_named_at_the_next_step(tiny_wm, slice_batch):
    updater = TDMPCUpdater(TDMPCLoss(tiny_wm))
    updater.step(slice_batch)
    latent_dim = tiny_wm.encoder.module(slice_batch["observation"][:1, 0]).shape[-1]
    tiny_wm.encoder = TensorDictModule(nn.Linear(5, latent_dim), ["observation"], ["latent"])
    with pytest.raises(StaleOptimizerError, match=r"world_model\.encoder\.module\.weight"):
        updater.step(slice_batch)
    rebuilt = TDMPCUpdater(TDMPCLoss(tiny_wm))  # built after the swap: the new encoder trains
    before = tiny_wm.encoder.module.weight.detach().clone()
    rebuilt.step(slice_batch)
    assert not torch.equal(before, tiny_wm.encoder.module.weight)


def test_each_optimiser_is_clipped_and_the_schedule_follows_the_count(tiny_wm, slice_batch):
    loss = TDMPCLoss(tiny_wm)
    params = [p for p in loss.parameters() if p.requires_grad]
    optim = torch.optim.SGD(params, lr=0.1)
    updater = Updater(loss, {"all": optim}, grad_clip=1e-3, lr_factor=lambda n: 1.0 / (n + 1))
    metrics = updater.step(slice_batch)
    assert metrics["lr_factor"] == 1.0 and metrics["grad_norm"] > 1e-3  # the norm before clipping
    clipped = torch.cat([p.grad.flatten() for p in params if p.grad is not None]).norm()
    assert clipped == pytest.approx(1e-3, rel=1e-3)
    updater.step(slice_batch)
    assert optim.param_groups[0]["lr"] == pytest.approx(0.05) and updater.num_updates == 2
    state = updater.state_dict()
    again = Updater(loss, {"all": torch.optim.SGD(params, lr=0.1)}, lr_factor=lambda n: 1.0)
    again.load_state_dict(state)
    assert again.num_updates == 2
