"""The encoders: TD-MPC2's pixel encoder by default (``common/layers.py: conv, ShiftAug``),
the CPU deviations as named options, and the state encoder."""

import math
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

from tcwm_rl.diagnostics import latent_spread
from tcwm_rl.models import TDMPCModelSize
from tcwm_rl.models.tdmpc import tdmpc_encoder
from tcwm_rl.modules import ConvEncoder, RandomShift, SimNorm, StateEncoder

# the cpu model size's options (configs/tdmpc/model/cpu.yaml)
CPU = {"shift_pad": 4, "shift_in_eval": False, "conv_init": "orthogonal"}


def grid_sample_shift(x: torch.Tensor, pad: int, shift: torch.Tensor) -> torch.Tensor:
    """TD-MPC2's ShiftAug for given integer offsets ``shift`` [N, 2] in [0, 2 pad] ((x, y),
    pad included), written from its maths: replicate-pad, then bilinear ``grid_sample`` on a
    normalised grid of the first H padded pixel centres, moved by 2 shift / (H + 2 pad)."""
    x = x.float()
    n, _, h, w = x.shape
    size = h + 2 * pad
    x = F.pad(x, (pad,) * 4, mode="replicate")
    centres = torch.linspace(-1.0 + 1.0 / size, 1.0 - 1.0 / size, size)[:h]
    grid = torch.stack(torch.meshgrid(centres, centres, indexing="xy"), -1)  # [H, W, (x, y)]
    grid = grid.expand(n, h, w, 2) + shift.float().view(n, 1, 1, 2) * (2.0 / size)
    return F.grid_sample(x, grid, padding_mode="zeros", align_corners=False)


def shift_aug(x: torch.Tensor, pad: int = 3) -> torch.Tensor:
    """ShiftAug's forward: its own draw of the offsets, then the crop."""
    shift = torch.randint(0, 2 * pad + 1, (x.shape[0], 1, 1, 2), dtype=torch.float32)
    return grid_sample_shift(x, pad, shift.view(-1, 2))


class ReferenceConv(torch.nn.Module):
    """TD-MPC2's ``conv(in_shape, 32, act=SimNorm)`` on the convs of ``encoder``."""

    def __init__(self, encoder: ConvEncoder) -> None:
        super().__init__()
        self.convs = [m for m in encoder.convs if isinstance(m, torch.nn.Conv2d)]

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        x = shift_aug(pixels).div(255.0).sub(0.5)
        for i, conv in enumerate(self.convs):
            x = conv(x.contiguous())
            x = F.relu(x) if i < 3 else x
        return SimNorm(8)(x.flatten(1))


def test_state_encoder_shapes_and_gradients():
    enc = StateEncoder(5, 16, [32])
    obs = torch.randn(3, 4, 5, requires_grad=True)
    z = enc(obs)
    assert z.shape == (3, 4, 16)
    z.sum().backward()
    assert obs.grad is not None and all(p.grad is not None for p in enc.parameters())


def test_random_shift_is_tdmpc2s_grid_sample_shift_for_every_offset():
    pad, n = 3, (2 * 3 + 1) ** 2
    torch.manual_seed(0)
    x = torch.randint(0, 256, (n, 9, 64, 64), dtype=torch.uint8)
    offsets = torch.cartesian_prod(torch.arange(2 * pad + 1), torch.arange(2 * pad + 1))
    reference = grid_sample_shift(x, pad, offsets)  # all 49 (x, y) offsets
    padded = F.pad(x.float(), (pad,) * 4, mode="replicate")
    crops = torch.stack(
        [padded[i, :, dy : dy + 64, dx : dx + 64] for i, (dx, dy) in enumerate(offsets.tolist())]
    )
    # grid_sample's bilinear weights round: within 0.002 of the integer pixels, equal rounded
    assert (reference - crops).abs().max() < 2e-3 and torch.equal(reference.round(), crops)
    # RandomShift draws the same offsets from the same seed and crops the same pixels
    torch.manual_seed(5)
    ours = RandomShift(pad)(x)
    torch.manual_seed(5)
    theirs = shift_aug(x, pad)
    assert ours.dtype == torch.uint8 and torch.equal(ours.float(), theirs.round())
    assert not torch.equal(ours, x)


def test_random_shift_shifts_in_eval_mode_as_shift_aug_unless_told_not_to():
    torch.manual_seed(0)
    x = torch.randint(0, 256, (16, 3, 64, 64), dtype=torch.uint8)
    shift = RandomShift().eval()  # TD-MPC2's: pad 3, and ShiftAug has no train/eval switch
    assert shift.pad == 3 and shift.in_eval and not torch.equal(shift(x), x)
    drq = RandomShift(4, in_eval=False)
    assert not torch.equal(drq.train()(x), x) and torch.equal(drq.eval()(x), x)
    assert torch.equal(RandomShift(0).train()(x), x)
    with pytest.raises(ValueError, match="non-negative integer"):
        RandomShift(-1)


def test_random_shift_is_a_crop_of_the_replicate_padded_image():
    pad, x = 4, torch.randint(0, 256, (6, 9, 64, 64), dtype=torch.uint8)
    torch.manual_seed(3)
    shifted = RandomShift(pad).train()(x)
    torch.manual_seed(3)  # the same draw: an (x, y) offset in [-pad, pad] per image
    offsets = torch.randint(0, 2 * pad + 1, (6, 2)) - pad
    padded = F.pad(x.float(), (pad,) * 4, mode="replicate")
    for i, (dx, dy) in enumerate(offsets.tolist()):
        crop = padded[i, :, pad + dy : pad + dy + 64, pad + dx : pad + dx + 64]
        assert torch.equal(shifted[i].float(), crop)
    assert shifted.dtype == torch.uint8 and len(set(map(tuple, offsets.tolist()))) > 1


@pytest.mark.parametrize("mode", ["train", "eval"])
def test_conv_encoder_defaults_are_tdmpc2s_conv(mode):
    torch.manual_seed(0)
    enc = ConvEncoder(9, 512).train(mode == "train")
    assert enc.augment.pad == 3 and enc.augment.in_eval and enc.conv_init == "default"
    assert isinstance(enc.project, torch.nn.Identity) and enc.conv_dim == 512  # 32 x 4 x 4
    convs = [m for m in enc.convs if isinstance(m, torch.nn.Conv2d)]
    shapes = [(c.in_channels, c.out_channels, c.kernel_size[0], c.stride[0]) for c in convs]
    assert shapes == [(9, 32, 7, 2), (32, 32, 5, 2), (32, 32, 3, 2), (32, 32, 3, 1)]
    assert [type(m).__name__ for m in enc.convs].count("ReLU") == 3
    pixels = torch.randint(0, 256, (6, 9, 64, 64), dtype=torch.uint8)
    with torch.no_grad():
        torch.manual_seed(1)
        ours = enc(pixels)
        torch.manual_seed(1)  # the same shifts: the latent is SimNorm of the flat convs
        theirs = ReferenceConv(enc)(pixels)
    assert ours.shape == (6, 512) and torch.allclose(ours, theirs, atol=1e-6)


def test_conv_encoder_default_init_is_torchs_and_orthogonal_is_an_option():
    torch.manual_seed(0)
    default = ConvEncoder(9, 512)
    orthogonal = ConvEncoder(9, 512, conv_init="orthogonal")
    for conv in (m for m in default.convs if isinstance(m, torch.nn.Conv2d)):
        # kaiming_uniform(a=sqrt 5): U(+-1/sqrt(fan_in)) weights and biases
        bound = 1.0 / math.sqrt(conv.weight[0].numel())
        assert conv.weight.abs().max() <= bound and conv.bias.abs().max() <= bound
        assert float(conv.weight.detach().std()) == pytest.approx(bound / math.sqrt(3), rel=0.1)
        assert conv.bias.abs().max() > 0
    for conv in (m for m in orthogonal.convs if isinstance(m, torch.nn.Conv2d)):
        weight = conv.weight.flatten(1)  # orthogonal rows with ReLU gain, zero bias
        assert torch.allclose(weight @ weight.T, 2.0 * torch.eye(32), atol=1e-4)
        assert not conv.bias.any()
    with pytest.raises(ValueError, match=r"conv_init must be one of \['default', 'orthogonal'\]"):
        ConvEncoder(9, 512, conv_init="xavier")


def test_conv_encoder_projects_to_another_latent_width():
    enc = ConvEncoder(9, 64)  # an extension: TD-MPC2's pixel latent is the conv output
    linear, norm = enc.project
    assert (linear.in_features, linear.out_features) == (512, 64)
    assert isinstance(norm, torch.nn.LayerNorm)
    assert ConvEncoder(9, 64, image_size=48).conv_dim == 128  # 32 x 2 x 2


def test_conv_encoder_reads_uint8_stacks_and_checks_shape():
    enc = ConvEncoder(9, 64, image_size=64)
    pixels = torch.randint(0, 256, (2, 3, 9, 64, 64), dtype=torch.uint8)
    z = enc(pixels)
    assert z.shape == (2, 3, 64)
    groups = z.unflatten(-1, (8, 8)).sum(-1)
    assert torch.allclose(groups, torch.ones_like(groups), atol=1e-5)
    z.sum().backward()
    assert all(p.grad is not None for p in enc.parameters())
    with pytest.raises(ValueError, match=r"expects pixels \[\.\.\., 9, 64, 64\]"):
        enc(torch.zeros(2, 3, 32, 32, dtype=torch.uint8))
    # float frames in [0, 255] give the same latent (the same shifts) and are left as they were
    frames = pixels.float()
    before = frames.clone()
    torch.manual_seed(0)
    from_float = enc(frames)
    torch.manual_seed(0)
    assert torch.allclose(from_float, enc(pixels), atol=1e-6)
    assert torch.equal(frames, before)


def test_conv_encoder_cpu_options_shift_in_training_only():
    torch.manual_seed(0)
    enc = ConvEncoder(9, 64, **CPU)
    assert enc.augment.pad == 4 and enc.conv_init == "orthogonal"
    pixels = torch.randint(0, 256, (4, 9, 64, 64), dtype=torch.uint8)
    with torch.no_grad():
        assert torch.equal(enc.eval()(pixels), enc(pixels))  # no shift when acting
        assert not torch.allclose(enc.train()(pixels), enc(pixels))
    reference = ConvEncoder(9, 64).eval()
    with torch.no_grad():
        assert not torch.allclose(reference(pixels), reference(pixels))  # TD-MPC2's shifts


def test_conv_encoder_latent_does_not_saturate_when_the_projection_grows():
    torch.manual_seed(0)
    enc = ConvEncoder(9, 64, image_size=64, **CPU).eval()
    with torch.no_grad():  # what pretraining did before the LayerNorm: outputs of ~20, one
        enc.project[0].bias.zero_().view(8, 8)[:, 0] = 30.0  # feature per SimNorm group leading
    pixels = torch.randint(0, 256, (32, 9, 64, 64), dtype=torch.uint8)
    with torch.no_grad():
        z = enc(pixels)
        x = pixels.float().div(255.0).sub(0.5)
        logits = enc.project(enc.convs(x))
    # the SimNorm inputs stay at unit scale (they were ~20 before), and frames keep distinct
    # latents (without the norm this set-up gives a spread of 5e-16)
    assert torch.allclose(logits.std(-1), torch.ones(32), atol=0.05)
    assert z.std(0).mean() > 1e-6


def test_orthogonal_convs_let_a_small_object_move_the_latent():
    torch.manual_seed(0)
    frames = torch.full((40, 9, 64, 64), 90, dtype=torch.uint8)  # a 2x8 pole on a plain
    for frame, (r, c) in zip(frames, torch.randint(8, 50, (40, 2)).tolist(), strict=True):
        frame[:, r : r + 8, c : c + 2] = 230  # background, at 40 places
    enc = ConvEncoder(9, 64, **CPU).eval()
    with torch.no_grad():
        spread = latent_spread(enc.conv_features(frames)), latent_spread(enc(frames))
        for conv in enc.convs:
            if isinstance(conv, torch.nn.Conv2d):
                conv.reset_parameters()  # torch's default init, TD-MPC2's
        default = latent_spread(enc.conv_features(frames)), latent_spread(enc(frames))
    # torch's default shrinks the pole's signal through the four convs (25-39x less conv
    # spread, 7-14x less latent spread over five seeds)
    assert spread[0] > 10 * default[0] and spread[1] > 3 * default[1]


def test_tdmpc_encoder_passes_the_size_options_to_the_conv_encoder():
    size = TDMPCModelSize(latent_dim=512, enc_dim=32, mlp_dim=32)
    reference = tdmpc_encoder([9, 64, 64], size)
    assert isinstance(reference, ConvEncoder) and isinstance(reference.project, torch.nn.Identity)
    assert (reference.augment.pad, reference.augment.in_eval, reference.conv_init) == (
        3,
        True,
        "default",
    )
    cpu = tdmpc_encoder([9, 64, 64], replace(size, **CPU))
    assert (cpu.augment.pad, cpu.augment.in_eval, cpu.conv_init) == (4, False, "orthogonal")
    # a state vector's MLP has no such options: the size's are ignored
    assert isinstance(tdmpc_encoder([5], replace(size, **CPU)), StateEncoder)


def test_shared_shifts_reuse_one_draw_per_shift_and_batch_size():
    from tcwm_rl.modules import shared_shifts

    x = torch.randint(0, 256, (16, 3, 64, 64), dtype=torch.uint8)
    shift, other = RandomShift(4).train(), RandomShift(4).train()
    torch.manual_seed(0)
    assert not torch.equal(shift(x), shift(x))  # each call its own offsets
    with shared_shifts():
        first = shift(x)
        assert torch.equal(shift(x), first)
        assert not torch.equal(other(x), first)  # another module draws its own
        assert shift(x[:4]).shape[0] == 4  # another batch size: its own draw
    assert not torch.equal(shift(x), first)
