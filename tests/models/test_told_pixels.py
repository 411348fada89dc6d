"""TOLD's pixel encoder (nicklashansen/tdmpc f4d85ec ``src/algorithm/helper.py: enc`` with
``modality: pixels``, ``RandomShiftsAug``): its layers, shapes and init, the random shift in
updates only, and the reference's ``_encoder.<i>.*`` keys mapping onto ``net.<i>.*``."""

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from tcwm_rl.models import TDMPCModelSize
from tcwm_rl.models.told import told_encoder
from tcwm_rl.modules.told import TOLDPixelEncoder
from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import compose_config

torch.set_num_threads(1)
# the reference's pixel _encoder: index -> (module type, (in, out, kernel, stride) of a conv)
REFERENCE_LAYOUT = {
    1: (nn.Conv2d, (9, 32, 7, 2)),
    2: (nn.ReLU, None),
    3: (nn.Conv2d, (32, 32, 5, 2)),
    4: (nn.ReLU, None),
    5: (nn.Conv2d, (32, 32, 3, 2)),
    6: (nn.ReLU, None),
    7: (nn.Conv2d, (32, 32, 3, 2)),
    8: (nn.ReLU, None),
    9: (nn.Flatten, None),
    10: (nn.Linear, None),
}
REFERENCE_KEYS = {f"_encoder.{i}.{p}" for i in (1, 3, 5, 7, 10) for p in ("weight", "bias")}


class Div255(nn.Module):
    """The reference's NormalizeImg."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.div(255.0)


def reference_encoder(channels: int, latent_dim: int, image_size: int) -> nn.Sequential:
    """A Sequential in the reference's layout: NormalizeImg at 0, convs at 1, 3, 5, 7, Flatten
    at 9 and the Linear at 10 (its in-width from a forward, as ``_get_out_shape``)."""
    layers = [Div255()]
    for i, kernel in enumerate((7, 5, 3, 3)):
        layers += [nn.Conv2d(32 if i else channels, 32, kernel, stride=2), nn.ReLU()]
    flat = nn.Sequential(*layers, nn.Flatten())(torch.zeros(1, channels, image_size, image_size))
    return nn.Sequential(*layers, nn.Flatten(), nn.Linear(flat.shape[-1], latent_dim))


def shifts_aug(x: torch.Tensor, pad: int) -> torch.Tensor:
    """RandomShiftsAug's forward from its maths: one [N, 1, 1, 2] draw of offsets in [0, 2 pad],
    replicate padding, bilinear grid_sample on the first H padded pixel centres."""
    n, _, h, _ = x.shape
    size = h + 2 * pad
    x = F.pad(x, (pad,) * 4, mode="replicate")
    centres = torch.linspace(-1.0 + 1.0 / size, 1.0 - 1.0 / size, size)[:h]
    grid = torch.stack(torch.meshgrid(centres, centres, indexing="xy"), -1).expand(n, h, h, 2)
    shift = torch.randint(0, 2 * pad + 1, (n, 1, 1, 2), dtype=x.dtype) * (2.0 / size)
    return F.grid_sample(x, grid + shift, padding_mode="zeros", align_corners=False)


def pixel_size(**kw) -> TDMPCModelSize:
    """model=told's widths and pixel options (configs/tdmpc/model/told.yaml)."""
    told = dict(latent_dim=50, enc_dim=256, mlp_dim=512, num_q=2, num_bins=0, q_dropout=0.0)
    pixels = dict(num_channels=32, shift_pad=4, shift_in_eval=False, conv_init="orthogonal")
    return TDMPCModelSize(**{**told, **pixels, **kw})


@pytest.fixture(scope="module")
def encoder() -> TOLDPixelEncoder:
    torch.manual_seed(0)
    return told_encoder([9, 84, 84], pixel_size())


def test_the_pixel_encoder_has_the_references_layers_and_shapes(encoder):
    assert isinstance(encoder, TOLDPixelEncoder) and len(encoder.net) == 11
    for i, (kind, conv) in REFERENCE_LAYOUT.items():
        layer = encoder.net[i]
        assert type(layer) is kind, i
        if conv is not None:
            shape = (layer.in_channels, layer.out_channels, layer.kernel_size, layer.stride)
            assert shape == (*conv[:2], conv[2:3] * 2, conv[3:] * 2), i
            assert layer.padding == (0, 0), i
    # 84 -> 39 -> 18 -> 8 -> 3: 32 x 3 x 3 = 288 features into the latent
    assert encoder.conv_dim == 288 and encoder.net[10].in_features == 288
    assert encoder.net[10].out_features == 50
    frames = torch.randint(0, 256, (5, 2, 9, 84, 84), dtype=torch.uint8)
    assert encoder.eval()(frames).shape == (5, 2, 50)
    with pytest.raises(ValueError, match=r"pixels \[\.\.\., 9, 84, 84\]"):
        encoder(frames[..., :64, :64])


def test_the_pixel_encoder_starts_as_orthogonal_init(encoder):
    for i in (1, 3, 5, 7):  # convs: orthogonal rows at the ReLU gain, zero bias
        w = encoder.net[i].weight.detach().flatten(1)
        assert torch.allclose(w @ w.T, 2.0 * torch.eye(32), atol=1e-4), i
        assert not encoder.net[i].bias.any()
    w = encoder.net[10].weight.detach()  # the Linear: gain 1
    assert torch.allclose(w @ w.T, torch.eye(50), atol=1e-4) and not encoder.net[10].bias.any()
    torch_default = told_encoder([9, 84, 84], pixel_size(conv_init="default"))
    w = torch_default.net[1].weight.detach().flatten(1)
    assert not torch.allclose(w @ w.T, 2.0 * torch.eye(32), atol=1e-2)
    assert torch_default.net[1].bias.any()


def test_the_reference_encoders_keys_map_onto_net_and_compute_the_same(encoder):
    reference = reference_encoder(9, 50, 84)
    keys = {f"_encoder.{k}" for k in reference.state_dict()}
    assert keys == REFERENCE_KEYS
    ours = {f"_encoder.{k.removeprefix('net.')}": v for k, v in encoder.state_dict().items()}
    assert set(ours) == REFERENCE_KEYS  # the converter's map: _encoder.<i>.* <-> net.<i>.*
    reference.load_state_dict({k.removeprefix("_encoder."): v for k, v in ours.items()})
    frames = torch.randint(0, 256, (4, 9, 84, 84), dtype=torch.uint8)
    with torch.no_grad():
        # planning (eval mode): no shift, the reference's h(obs) of the float frames
        assert torch.allclose(encoder.eval()(frames), reference(frames.float()), atol=1e-6)
        # an update (train mode): the same offsets from the same seed, the same crops (to
        # grid_sample's rounding of the bilinear weights)
        torch.manual_seed(7)
        shifted = encoder.train()(frames)
        torch.manual_seed(7)
        expected = reference(shifts_aug(frames.float(), 4))
        assert torch.allclose(shifted, expected, atol=1e-4)
        assert not torch.allclose(shifted, reference(frames.float()), atol=1e-3)


def test_the_shift_is_in_updates_only():
    torch.manual_seed(1)
    enc = told_encoder([9, 84, 84], pixel_size())
    frames = torch.randint(0, 256, (8, 9, 84, 84), dtype=torch.uint8)
    with torch.no_grad():
        assert enc.augment.pad == 4 and not enc.augment.in_eval
        assert torch.equal(enc.eval()(frames), enc.eval()(frames))
        assert not torch.equal(enc.train()(frames), enc.train()(frames))
        in_eval = told_encoder([9, 84, 84], pixel_size(shift_in_eval=True)).eval()
        assert not torch.equal(in_eval(frames), in_eval(frames))


def test_method_tdmpc_pixels_builds_the_pixel_encoder_of_pixels_yaml():
    cfg = compose_config(tdmpc.CONFIG_DIR, overrides=["method=tdmpc_pixels"])
    shape = [3 * cfg.frame_stack, cfg.image_size, cfg.image_size]
    enc = told_encoder(shape, tdmpc.tdmpc_model_size(cfg))
    assert shape == [9, 84, 84] and enc.augment.pad == 4 and not enc.augment.in_eval
    assert enc.net[1].out_channels == 32 and enc.net[10].out_features == 50


def test_bad_frames_are_named():
    with pytest.raises(ValueError, match="image_size >= 39"):
        told_encoder([9, 32, 32], pixel_size())
    with pytest.raises(ValueError, match="square"):
        told_encoder([9, 84, 64], pixel_size())
    with pytest.raises(ValueError, match=r"\[obs_dim\].*\[C, H, W\]"):
        told_encoder([4, 84], pixel_size())
    state = told_encoder([5], pixel_size())  # the state encoder is as it was
    assert [type(m) for m in state] == [nn.Linear, nn.ELU, nn.Linear]
    assert state[0].in_features == 5 and state[2].out_features == 50


def test_the_next_frames_are_shifted_once_for_the_online_and_target_encoders(monkeypatch):
    """The reference augments next_obs once and encodes that crop with both encoders."""
    from tensordict import TensorDict

    from tcwm_rl.modules import RandomShift

    small = ["image_size=40", "model.latent_dim=8", "model.enc_dim=16", "model.mlp_dim=16"]
    cfg = compose_config(tdmpc.CONFIG_DIR, overrides=["method=tdmpc_pixels", *small])
    loss = tdmpc.build_updater(cfg, [9, 40, 40], 1, 0.99).loss
    assert loss.target_encoder
    crops, forward = [], RandomShift.forward
    monkeypatch.setattr(
        RandomShift, "forward", lambda self, x: crops.append(forward(self, x)) or crops[-1]
    )
    batch, horizon = 4, 3
    frames = lambda: torch.randint(0, 256, (batch, horizon, 9, 40, 40), dtype=torch.uint8)  # noqa: E731
    td = TensorDict(
        {
            "pixels": frames(),
            "action": torch.rand(batch, horizon, 1) * 2 - 1,
            ("next", "pixels"): frames(),
            ("next", "reward"): torch.rand(batch, horizon, 1),
            ("next", "terminated"): torch.zeros(batch, horizon, 1, dtype=torch.bool),
        },
        [batch, horizon],
    )
    torch.manual_seed(0)
    loss(td)
    next_crops = [c for c in crops if c.shape[0] == batch * horizon]
    assert len(next_crops) == 2 and torch.equal(next_crops[0], next_crops[1])
    assert not torch.equal(next_crops[0], td["next", "pixels"].reshape(-1, 9, 40, 40))
    crops.clear()
    loss(td)  # the next update draws its own shift
    assert not torch.equal(next_crops[0], [c for c in crops if c.shape[0] == batch * horizon][0])
