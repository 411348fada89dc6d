"""SumFusedEncoder and the fused encoders of obs=state+pixels (tdmpc_encoder, told_encoder given
key -> shape): one projection per modality, summed, then the method's output norm."""

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from tcwm_rl.models import TDMPCModelSize, make_tdmpc_world_model
from tcwm_rl.models.tdmpc import tdmpc_encoder
from tcwm_rl.models.told import told_encoder
from tcwm_rl.modules import ConvEncoder, SimNorm
from tcwm_rl.modules.encoders import SumFusedEncoder
from tcwm_rl.modules.told import TOLDPixelEncoder

torch.set_num_threads(1)
SIZE = TDMPCModelSize(latent_dim=16, enc_dim=32, mlp_dim=32, shift_pad=0, num_channels=8)
SHAPES = {"observation": [5], "pixels": [6, 40, 40]}


def _inputs(batch: int = 4) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(0)
    obs = torch.randn(batch, 5, generator=generator)
    pixels = torch.randint(0, 256, (batch, 6, 40, 40), generator=generator, dtype=torch.uint8)
    return obs, pixels


def test_the_latent_is_the_sum_of_the_projections():
    torch.manual_seed(0)
    state, frames = nn.Linear(5, 16), nn.Sequential(nn.Flatten(), nn.LazyLinear(16))
    fused = SumFusedEncoder({"observation": state, "pixels": frames})
    obs, pixels = _inputs()
    pixels = pixels.float() / 255
    latent = fused(obs, pixels)
    torch.testing.assert_close(latent, state(obs) + frames(pixels))
    # a modality zeroed changes the latent by that modality's projection only
    blind = fused(obs, torch.zeros_like(pixels))
    torch.testing.assert_close(latent - blind, frames(pixels) - frames(torch.zeros_like(pixels)))
    deaf = fused(torch.zeros_like(obs), pixels)
    torch.testing.assert_close(latent - deaf, state(obs) - state(torch.zeros_like(obs)))


def test_out_follows_the_sum_and_the_observations_come_in_key_order():
    a, b = nn.Linear(3, 8), nn.Linear(2, 8)
    fused = SumFusedEncoder({"b": b, "a": a}, out=SimNorm(4))
    assert fused.keys == ["b", "a"]
    xb, xa = torch.randn(7, 2), torch.randn(7, 3)
    torch.testing.assert_close(fused(xb, xa), SimNorm(4)(b(xb) + a(xa)))
    with pytest.raises(ValueError, match=r"reads 2 observations \(\['b', 'a'\]"):
        fused(xb)
    with pytest.raises(ValueError, match="at least one encoder"):
        SumFusedEncoder({})


def test_tdmpc2_fused_encoder_norms_the_sum_only():
    torch.manual_seed(0)
    encoder = tdmpc_encoder(SHAPES, SIZE)
    assert isinstance(encoder, SumFusedEncoder) and encoder.keys == list(SHAPES)
    state, frames = encoder.encoders["observation"], encoder.encoders["pixels"]
    assert isinstance(state[-1], nn.Linear)  # a plain projection, no SimNorm of its own
    assert isinstance(frames, ConvEncoder) and isinstance(frames.project, nn.Linear)
    assert isinstance(frames.simnorm, nn.Identity)
    obs, pixels = _inputs()
    z_state, z_frames = state(obs), frames(pixels)
    assert z_state.shape == z_frames.shape == (4, 16)
    # the branches are not normed: their SimNorm groups do not sum to one
    assert not torch.allclose(z_state.view(4, 2, 8).sum(-1), torch.ones(4, 2))
    latent = encoder(obs, pixels)
    expected = SimNorm(8)(nn.functional.layer_norm(z_state + z_frames, (16,)))
    torch.testing.assert_close(latent, expected)  # LayerNorm at its init, then SimNorm
    torch.testing.assert_close(latent.view(4, 2, 8).sum(-1), torch.ones(4, 2))


def test_conv_encoder_without_out_norm_projects_even_at_the_conv_width():
    conv = ConvEncoder(3, 512, image_size=64, out_norm=False)
    assert conv.conv_dim == 512 and isinstance(conv.project, nn.Linear)
    assert isinstance(ConvEncoder(3, 512, image_size=64).project, nn.Identity)  # as before


def test_told_fused_encoder_sums_told_encoders_without_a_norm():
    torch.manual_seed(0)
    encoder = told_encoder(SHAPES, SIZE)
    assert isinstance(encoder, SumFusedEncoder) and isinstance(encoder.out, nn.Identity)
    assert isinstance(encoder.encoders["pixels"], TOLDPixelEncoder)
    state = encoder.encoders["observation"]
    assert [type(m) for m in state] == [nn.Linear, nn.ELU, nn.Linear]  # TOLD's state encoder
    obs, pixels = _inputs()
    expected = state(obs) + encoder.encoders["pixels"](pixels)
    torch.testing.assert_close(encoder(obs, pixels), expected)


def test_world_model_encoder_reads_both_keys():
    torch.manual_seed(0)
    model = make_tdmpc_world_model(["observation", "pixels"], SHAPES, 2, SIZE)
    assert list(model.encoder.in_keys) == ["observation", "pixels"]
    obs, pixels = _inputs()
    td = model.encode(TensorDict({"observation": obs, "pixels": pixels}, [4]))
    torch.testing.assert_close(td["latent"], model.encode_obs(obs, pixels))
    assert td["latent"].shape == (4, 16)
    with pytest.raises(ValueError, match="keys .* must be obs_key"):
        make_tdmpc_world_model(["pixels", "observation"], SHAPES, 2, SIZE)
