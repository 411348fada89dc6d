"""A world-model part is swapped from the command line (``model.<part>._target_``) or from
Python (``build_updater(..., encoder=module)``) without copying the recipe, and the swapped
module is the one that trains."""

import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from tcwm_rl.models import TDMPCModelSize, make_tdmpc_world_model
from tcwm_rl.modules import SimNorm, StateEncoder
from tcwm_rl.recipes.config import compose_config
from tcwm_rl.recipes.tdmpc import build_updater

TINY = ["model.latent_dim=16", "model.enc_dim=16", "model.mlp_dim=16", "model.num_bins=21"]


class WideEncoder(nn.Module):
    """A user's encoder: the recipe calls it with ``obs_shape`` and ``size`` plus its keys."""

    def __init__(self, obs_shape: list[int], size: TDMPCModelSize, width: int = 32) -> None:
        super().__init__()
        self.width = width
        self.net = nn.Sequential(
            nn.Linear(obs_shape[0], width), nn.ELU(), nn.Linear(width, size.latent_dim)
        )
        self.norm = SimNorm(size.simnorm_group)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.norm(self.net(observation))


def trains(updater, module: nn.Module, slice_batch) -> bool:
    before = [p.detach().clone() for p in module.parameters()]
    updater.step(slice_batch)
    return all(not torch.equal(b, p) for b, p in zip(before, module.parameters(), strict=True))


def test_a_config_target_swaps_the_encoder_and_it_trains(slice_batch):
    target = f"{__name__}.WideEncoder"
    cfg = compose_config(
        "tdmpc", overrides=[*TINY, f"model.encoder._target_={target}", "+model.encoder.width=24"]
    )
    updater = build_updater(cfg, [5], 2, discount=0.9)
    encoder = updater.loss.world_model.encoder.module
    assert isinstance(encoder, WideEncoder) and encoder.width == 24
    assert trains(updater, encoder, slice_batch)


def test_a_module_given_in_python_wins_over_the_config(slice_batch):
    cfg = compose_config("tdmpc", overrides=TINY)
    size = TDMPCModelSize(latent_dim=16, enc_dim=16, mlp_dim=16)
    mine = TensorDictModule(WideEncoder([5], size, width=8), ["observation"], ["latent"])
    updater = build_updater(cfg, [5], 2, discount=0.9, encoder=mine)
    assert updater.loss.world_model.encoder is mine
    assert trains(updater, mine, slice_batch)
    default = build_updater(cfg, [5], 2, discount=0.9).loss.world_model.encoder.module
    assert isinstance(default, StateEncoder)  # TD-MPC2's when nothing is swapped


def test_an_unknown_part_or_a_non_module_is_named(tiny_size):
    with pytest.raises(TypeError, match="unknown part.*'decoder'"):
        make_tdmpc_world_model("observation", [5], 2, tiny_size, decoder=nn.Identity())
    with pytest.raises(TypeError, match="encoder must be an nn.Module"):
        make_tdmpc_world_model("observation", [5], 2, tiny_size, encoder=lambda x: x)
