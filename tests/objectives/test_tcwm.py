"""TC-WM: the task-centric projection (and its ablations), InfoNCE, the linear decoder, the
world model with a frozen stand-in encoder, TCWMLoss, and a short training run whose aligned
slice must linearly predict proprioception."""

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from tcwm_rl.loops import Updater
from tcwm_rl.models import TCWMModelSize, make_tcwm_world_model
from tcwm_rl.modules.projection import (
    PROJECTION_KINDS,
    LinearDecoder,
    TaskCentricProjection,
    TCWMEncoder,
)
from tcwm_rl.objectives import TCWMLoss, info_nce
from tcwm_rl.objectives import tcwm as tcwm_objective

EMBED, PROPRIO, ACTION = 32, 2, 2
SIZE = TCWMModelSize(
    latent_dim=16,
    aligned_dim=4,
    proprio_embed_dim=16,
    predictor_depth=1,
    predictor_heads=2,
    predictor_head_dim=16,
    predictor_mlp_dim=64,
    proprio_head_dim=32,
)


class PooledStandIn(nn.Module):
    """A frozen "foundation" encoder: uint8 ``[..., 3, H, W]`` -> ``[..., out_dim]``."""

    def __init__(self, out_dim: int = EMBED) -> None:
        super().__init__()
        self.linear = nn.Linear(3, out_dim).requires_grad_(False)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.linear(pixels.float().mean((-1, -2)) / 255)


class GridStandIn(nn.Module):
    """A frozen patch encoder: ``[..., 3, H, W]`` -> a 2 x 2 grid ``[..., 4, channels]``."""

    def __init__(self, channels: int = 8) -> None:
        super().__init__()
        self.linear = nn.Linear(3, channels).requires_grad_(False)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        h, w = pixels.shape[-2:]
        x = pixels.float().unflatten(-1, (2, w // 2)).unflatten(-3, (2, h // 2)).mean((-1, -3))
        return self.linear(x.flatten(-2).transpose(-1, -2) / 255)  # [..., 4, channels]


def make_wm(frozen: nn.Module | None = None, size: TCWMModelSize = SIZE, embed_dim: int = EMBED):
    return make_tcwm_world_model(frozen or PooledStandIn(), embed_dim, PROPRIO, ACTION, size)


def windows(batch: int = 8, window: int = 4, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "embedding": torch.randn(batch, window, EMBED, generator=g),
            "proprio": torch.rand(batch, window, PROPRIO, generator=g) * 2 - 1,
            "action": torch.rand(batch, window, ACTION, generator=g) * 2 - 1,
        },
        batch_size=[batch, window],
    )


# --- projection ---------------------------------------------------------------------------
def projection(kind: str) -> TaskCentricProjection:
    torch.manual_seed(0)
    return TaskCentricProjection(12, 3, 8, aligned_dim=3, proprio_embed_dim=5, kind=kind)


def superposition_gap(proj: TaskCentricProjection) -> float:
    x1, x2 = torch.randn(2, 10, 12 + 5).unbind(0)
    gap = proj.project_x(x1 + x2) - proj.project_x(x1) - proj.project_x(x2)
    return gap.abs().max().item()


@pytest.mark.parametrize("kind", ["linear", "random"])
def test_projection_map_is_linear(kind):
    proj = projection(kind)
    assert superposition_gap(proj) < 1e-5
    x = torch.randn(10, 17)
    torch.testing.assert_close(proj.project_x(-2.5 * x), -2.5 * proj.project_x(x))
    e, p = torch.randn(4, 6, 12), torch.rand(4, 6, 3)
    z = proj(e, p)
    assert z.shape == (4, 6, 8)
    torch.testing.assert_close(z, proj.project_x(torch.cat([e, proj.proprio_embed(p)], -1)))


def test_linear_projection_is_one_trainable_matrix():
    proj = projection("linear")
    assert isinstance(proj.map, nn.Linear) and proj.map.bias is None
    assert proj.map.weight.shape == (8, 17) and proj.map.weight.requires_grad


def test_random_projection_is_a_fixed_buffer_and_proprio_mlp_still_trains():
    proj = projection("random")
    names = dict(proj.named_parameters())
    assert all(name.startswith("proprio_embed.") for name in names)
    assert "map.weight" in dict(proj.named_buffers())
    proj(torch.randn(5, 12), torch.rand(5, 3)).pow(2).sum().backward()
    assert proj.map.weight.grad is None
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in names.values())


def test_mlp_projection_is_not_linear():
    proj = projection("mlp")
    assert superposition_gap(proj) > 1e-2
    assert all(p.requires_grad for p in proj.map.parameters())


def test_aligned_and_context_slices():
    proj = projection("linear")
    z = torch.arange(16.0).view(2, 8)
    assert proj.aligned_slice == slice(0, 3) and proj.context_slice == slice(3, 8)
    torch.testing.assert_close(proj.aligned(z), z[:, :3])
    torch.testing.assert_close(proj.context(z), z[:, 3:])
    assert PROJECTION_KINDS == ("linear", "random", "mlp")


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"aligned_dim": 8}, "aligned_dim"),
        ({"aligned_dim": 0}, "aligned_dim"),
        ({"embed_dim": 0}, "embed_dim"),
        ({"proprio_dim": 0}, "proprio_dim"),
        ({"latent_dim": 0}, "latent_dim"),
        ({"proprio_embed_dim": 0}, "proprio_embed_dim"),
        ({"kind": "conv"}, "kind"),
    ],
)
def test_projection_bad_dims_name_the_field(kwargs, field):
    args = {"embed_dim": 12, "proprio_dim": 3, "latent_dim": 8, "aligned_dim": 3, **kwargs}
    with pytest.raises(ValueError, match=rf"\b{field}\b"):
        TaskCentricProjection(**args)


def test_projection_rejects_wrong_input_widths():
    proj = projection("linear")
    with pytest.raises(ValueError, match="embed_dim=12"):
        proj(torch.randn(5, 11), torch.rand(5, 3))
    with pytest.raises(ValueError, match="proprio_dim=3"):
        proj(torch.randn(5, 12), torch.rand(5, 2))


# --- InfoNCE ------------------------------------------------------------------------------
def codes(n: int = 16, dim: int = 64, seed: int = 0) -> torch.Tensor:
    """Random unit codes: in 64 dims, 16 of them are nearly orthogonal."""
    return nn.functional.normalize(
        torch.randn(n, dim, generator=torch.Generator().manual_seed(seed)), dim=-1
    )


def test_info_nce_is_lowest_at_perfect_alignment():
    a = codes()
    perfect = info_nce(a, a, temperature=0.1)
    shuffled = info_nce(a, a.roll(1, 0), temperature=0.1)
    unrelated = info_nce(a, codes(seed=1), temperature=0.1)
    assert perfect < 0.05 < math.log(16) - 1 < min(shuffled, unrelated)


def test_info_nce_is_symmetric():
    """Swapping the sides gives the same loss although each direction alone differs."""
    a, b = codes(seed=2)[:, :8], codes(seed=3)[:, :8]
    labels = torch.arange(16)
    a_to_b = nn.functional.cross_entropy(codes_logits(a, b), labels)
    b_to_a = nn.functional.cross_entropy(codes_logits(b, a), labels)
    assert not torch.isclose(a_to_b, b_to_a)
    torch.testing.assert_close(info_nce(a, b, 0.5), info_nce(b, a, 0.5))
    torch.testing.assert_close(info_nce(a, b, 0.5), (a_to_b + b_to_a) / 2)


def codes_logits(a: torch.Tensor, b: torch.Tensor, temperature: float = 0.5) -> torch.Tensor:
    return nn.functional.normalize(a, dim=-1) @ nn.functional.normalize(b, dim=-1).T / temperature


@pytest.mark.parametrize("temperature", [0.01, 0.1, 1.0])
def test_info_nce_matches_closed_form_on_orthonormal_codes(temperature):
    """Diagonal logits 1/t, off-diagonal 0: loss = log(1 + (N - 1) exp(-1/t)), which falls
    towards 0 as the temperature falls."""
    n = 8
    expected = math.log1p((n - 1) * math.exp(-1 / temperature))
    eye = torch.eye(n)
    torch.testing.assert_close(info_nce(eye, 3.0 * eye, temperature), torch.tensor(expected))


def test_info_nce_sharper_temperature_raises_loss_of_wrong_pairs():
    a, b = codes(seed=4), codes(seed=5)
    assert info_nce(a, b, 0.01) > info_nce(a, b, 0.1) > info_nce(a, b, 1.0)


def test_info_nce_rejects_bad_inputs():
    with pytest.raises(ValueError, match=r"\[N, D\]"):
        info_nce(torch.randn(4, 3), torch.randn(5, 3))
    with pytest.raises(ValueError, match="temperature"):
        info_nce(torch.randn(4, 3), torch.randn(4, 3), temperature=0.0)


# --- decoder ------------------------------------------------------------------------------
def test_linear_decoder_recovers_a_known_linear_map():
    torch.manual_seed(0)
    z_true = torch.randn(512, 8)
    mixing = torch.randn(8, 24)
    e = z_true @ mixing
    decoder = LinearDecoder(8, 24)
    optim = torch.optim.Adam(decoder.parameters(), lr=3e-2)
    for _ in range(300):
        optim.zero_grad()
        loss = nn.functional.mse_loss(decoder(z_true), e)
        loss.backward()
        optim.step()
    assert loss.item() / e.pow(2).mean().item() < 1e-4
    torch.testing.assert_close(decoder.linear.weight.detach(), mixing.T, atol=2e-2, rtol=0)


# --- encoder and world model --------------------------------------------------------------
@pytest.mark.parametrize(("frozen", "embed_dim"), [(PooledStandIn(), EMBED), (GridStandIn(8), 32)])
def test_tcwm_encoder_flattens_and_keeps_the_frozen_encoder_frozen(frozen, embed_dim):
    wm = make_wm(frozen, embed_dim=embed_dim).train()
    encoder = wm.encoder.module
    assert isinstance(encoder, TCWMEncoder) and not frozen.training
    pixels = torch.randint(0, 255, (2, 3, 3, 8, 8), dtype=torch.uint8)
    assert encoder.embed(pixels).shape == (2, 3, embed_dim)
    td = TensorDict({"pixels": pixels, "proprio": torch.rand(2, 3, PROPRIO)}, batch_size=[2, 3])
    z = wm.encode(td)["latent"]
    assert z.shape == (2, 3, SIZE.latent_dim)
    z.pow(2).sum().backward()
    frozen_ids = {id(p) for p in frozen.parameters()}
    trainable = [p for p in encoder.parameters() if p.requires_grad]
    assert trainable and not frozen_ids & {id(p) for p in trainable}
    assert all(not p.requires_grad and p.grad is None for p in frozen.parameters())
    assert all(p.grad is not None for p in encoder.projection.parameters())


def test_tcwm_encoder_rejects_a_frozen_encoder_that_drops_leading_dims():
    encoder = TCWMEncoder(nn.Flatten(0), projection("linear"))
    with pytest.raises(ValueError, match="leading dims"):
        encoder.embed(torch.zeros(2, 3, 2, 2))


def test_tcwm_world_model_modules_and_rollout():
    torch.manual_seed(0)
    wm = make_wm().eval()
    assert wm.history == 3
    z = torch.randn(2, 3, SIZE.latent_dim)
    td = TensorDict({"latent": z, "action": torch.zeros(2, 3, ACTION)}, batch_size=[2, 3])
    assert wm.step(td)["next", "latent"].shape == (2, 3, SIZE.latent_dim)
    assert wm.decoder(td)["embedding_reconstruction"].shape == (2, 3, EMBED)
    assert wm.proprio_head(td)["proprio_prediction"].shape == (2, 3, PROPRIO)
    rollout = wm.rollout(z[:, -1], torch.zeros(2, 5, ACTION), z[:, :2], torch.zeros(2, 2, ACTION))
    assert rollout.shape == (2, 6, SIZE.latent_dim)


# --- loss ---------------------------------------------------------------------------------
def test_tcwm_loss_terms_and_gradients():
    torch.manual_seed(0)
    frozen = PooledStandIn()
    wm = make_wm(frozen)
    loss = TCWMLoss(wm)
    out = loss(windows())
    terms = {"loss_dyn_z", "loss_dyn_s", "loss_align", "loss_rec"}
    diagnostics = {"dyn_z_mse", "dyn_s_mse", "info_nce", "rec_mse", "aligned_std"}
    assert set(out.keys()) == terms | diagnostics
    assert all(torch.isfinite(out[k]) for k in terms | diagnostics)
    assert all(not out[k].requires_grad for k in diagnostics)
    torch.testing.assert_close(out["loss_align"], 0.1 * out["info_nce"])
    sum(out[k] for k in terms).backward()
    projection_ = wm.encoder.module.projection
    for name, module in [
        ("projection W", projection_.map),
        ("proprio MLP", projection_.proprio_embed),
        ("dynamics", wm.dynamics),
        ("decoder", wm.decoder),
        ("proprio head", wm.proprio_head),
        ("alignment target", loss.align_target),
    ]:
        # every parameter is reached; AdaLN-zero blocks start with zero gates, so only some
        # of the dynamics' gradients are nonzero at initialisation
        grads = [p.grad for p in module.parameters()]
        assert grads and all(g is not None for g in grads), name
        assert sum(g.abs().sum() for g in grads) > 0, name
    assert all(p.grad is None and not p.requires_grad for p in frozen.parameters())


@pytest.mark.parametrize("stop_grad", [True, False])
def test_tcwm_loss_stop_gradient_on_the_dynamics_target(stop_grad):
    torch.manual_seed(0)
    loss = TCWMLoss(make_wm(), stop_grad_target=stop_grad)
    td = windows(window=2)
    embedding = td["embedding"].requires_grad_(True)
    (grad,) = torch.autograd.grad(loss(td)["loss_dyn_z"], embedding)
    assert grad[:, 0].abs().sum() > 0  # the dynamics input
    assert (grad[:, 1].abs().sum() > 0) is not stop_grad  # the target frame


def count_info_nce(monkeypatch) -> list[int]:
    calls = []

    def spy(*args, **kwargs):
        calls.append(1)
        return info_nce(*args, **kwargs)

    monkeypatch.setattr(tcwm_objective, "info_nce", spy)
    return calls


def test_align_coef_zero_skips_alignment(monkeypatch):
    calls = count_info_nce(monkeypatch)
    TCWMLoss(make_wm())(windows())
    assert len(calls) == 1
    loss = TCWMLoss(make_wm(), align_coef=0.0)
    out = loss(windows())
    assert len(calls) == 1 and loss.align_target is None
    assert "loss_align" not in out and "info_nce" not in out


def test_rec_coef_zero_skips_reconstruction():
    wm = make_wm()
    calls = []
    wm.decoder.module.register_forward_hook(lambda *_: calls.append(1))
    TCWMLoss(wm)(windows())
    assert len(calls) == 1
    out = TCWMLoss(wm, rec_coef=0.0)(windows())
    assert len(calls) == 1
    assert "loss_rec" not in out and "rec_mse" not in out


def test_tcwm_loss_set_keys():
    loss = TCWMLoss(make_wm())
    loss.set_keys(embedding="dino", proprio="state")
    td = windows()
    td.rename_key_("embedding", "dino").rename_key_("proprio", "state")
    assert loss.in_keys == ["dino", "state", "action"]
    assert torch.isfinite(loss(td)["loss_dyn_z"])


def test_tcwm_loss_validation():
    with pytest.raises(ValueError, match="history"):
        TCWMLoss(make_wm(size=TCWMModelSize(**{**SIZE.__dict__, "history": 1})))
    wm = make_wm()
    wm.decoder = None
    with pytest.raises(ValueError, match="decoder"):
        TCWMLoss(wm)
    TCWMLoss(wm, rec_coef=0.0)
    wm = make_wm()
    wm.proprio_head = None
    with pytest.raises(ValueError, match="proprio_head"):
        TCWMLoss(wm)
    with pytest.raises(ValueError, match="align_coef"):
        TCWMLoss(make_wm(), align_coef=-1.0)
    with pytest.raises(ValueError, match="temperature"):
        TCWMLoss(make_wm(), temperature=0.0)
    loss = TCWMLoss(make_wm())
    with pytest.raises(ValueError, match="W >= 2"):
        loss(windows().reshape(-1))
    with pytest.raises(ValueError, match="W >= 2"):
        loss(windows(window=1))


# --- training: the aligned slice carries proprioception ----------------------------------
def moving_point(num: int, generator: torch.Generator, features: tuple) -> TensorDict:
    """2-D points moving by ``0.2 * action`` (clipped to [-1, 1]); the "frozen embedding" is
    16 nonlinear features of the position, cos(p @ F + b), then 16 dims of i.i.d. noise."""
    steps = SIZE.history + 1
    pos = torch.rand(num, PROPRIO, generator=generator) * 2 - 1
    action = torch.rand(num, steps, ACTION, generator=generator) * 2 - 1
    positions = []
    for t in range(steps):
        positions.append(pos)
        pos = (pos + 0.2 * action[:, t]).clamp(-1, 1)
    proprio = torch.stack(positions, 1)
    signal = torch.cos(proprio @ features[0] + features[1])
    noise = torch.randn(num, steps, EMBED - 16, generator=generator)
    return TensorDict(
        {"embedding": torch.cat([signal, noise], -1), "proprio": proprio, "action": action},
        batch_size=[num, steps],
    )


def probe_r2(wm, train: TensorDict, test: TensorDict) -> float:
    """Least-squares linear probe ``z^s -> proprio`` fit on ``train``, R^2 on ``test``."""
    encoder = wm.encoder.module

    def rows(td):
        with torch.no_grad():
            z_s = encoder.projection.aligned(encoder.project(td["embedding"], td["proprio"]))
        x = z_s.flatten(0, 1)
        return torch.cat([x, torch.ones(len(x), 1)], 1), td["proprio"].flatten(0, 1)

    (x, y), (x_test, y_test) = rows(train), rows(test)
    residual = y_test - x_test @ torch.linalg.lstsq(x, y).solution
    return (1 - residual.pow(2).sum(0) / (y_test - y_test.mean(0)).pow(2).sum(0)).mean().item()


def train_r2(align_coef: float, seed: int = 0, steps: int = 250) -> float:
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    features = (
        2 * torch.randn(PROPRIO, 16, generator=g),
        2 * math.pi * torch.rand(16, generator=g),
    )
    train, test = moving_point(256, g, features), moving_point(256, g, features)
    wm = make_wm()
    loss = TCWMLoss(wm, align_coef=align_coef)
    optim = torch.optim.Adam([p for p in loss.parameters() if p.requires_grad], lr=3e-3)
    for _ in range(steps):
        out = loss(train[torch.randint(0, 256, (64,), generator=g)])
        optim.zero_grad()
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        optim.step()
    return probe_r2(wm, train, test)


def test_training_aligns_the_aligned_slice_with_proprio():
    """Calibration (seeds 0-5, 250 steps): with alignment the held-out R^2 of a linear probe
    from z^s (4 of 16 dims) to the 2-D position is 0.95-0.975; without it (align_coef=0: the
    dynamics, proprio-head and reconstruction terms alone) 0.30-0.52, and about 0.2 at
    initialisation. 0.85 sits well under every aligned run and far above the unaligned ones;
    the gap bound checks that the alignment term is what puts proprio into z^s."""
    aligned, unaligned = train_r2(0.1), train_r2(0.0)
    assert aligned > 0.85
    assert aligned > unaligned + 0.2


def test_reconstruction_sensitivity_finds_the_patches_a_slice_decodes_to():
    from tensordict.nn import TensorDictModule

    from tcwm_rl.diagnostics import reconstruction_sensitivity
    from tcwm_rl.models import LatentWorldModel

    class Encoder(torch.nn.Module):  # latent = [pixels mean ; proprio]: 1 + 2 features
        def forward(self, pixels, proprio):
            return torch.cat([pixels.float().mean((-3, -2, -1))[:, None], proprio], -1)

    decoder = torch.nn.Linear(3, 4 * 2, bias=False)  # 4 patches x 2 channels
    with torch.no_grad():
        decoder.weight.zero_()
        decoder.weight[0:2, 0] = 1.0  # feature 0 (context) -> patch 0
        decoder.weight[6:8, 1:3] = 1.0  # features 1-2 (aligned) -> patch 3
    wm = LatentWorldModel(
        encoder=TensorDictModule(Encoder(), in_keys=["pixels", "proprio"], out_keys=["latent"]),
        dynamics=TensorDictModule(torch.nn.Identity(), in_keys=["latent"], out_keys=["next"]),
        decoder=TensorDictModule(decoder, in_keys=["latent"], out_keys=["rec"]),
    )
    pixels = torch.randint(0, 255, (5, 3, 4, 4), dtype=torch.uint8)
    proprio = torch.rand(5, 2)
    aligned = reconstruction_sensitivity(wm, pixels, proprio, slice(1, 3), grid=4)
    context = reconstruction_sensitivity(wm, pixels, proprio, slice(0, 1), grid=4)
    assert aligned.shape == (5, 4)
    assert torch.all(aligned[:, :3] == 0) and torch.all(aligned[:, 3] > 0)
    assert torch.all(context[:, 1:] == 0) and torch.all(context[:, 0] > 0)


def test_context_split_moves_the_predicted_context_with_the_aligned_slice():
    from tcwm_rl.diagnostics import ContextSplit, swap_slice

    g = torch.Generator().manual_seed(0)
    aligned = torch.randn(500, 3, generator=g)
    mixing = torch.randn(3, 4, generator=g)
    own = 0.1 * torch.randn(500, 4, generator=g)  # what only the context holds
    latents = torch.cat([aligned, aligned @ mixing + 2.0 + own], dim=1)
    split = ContextSplit.fit(latents, slice(0, 3), slice(3, 7))
    assert torch.allclose(split.weight[:3], mixing, atol=0.05)
    assert split.explained(latents) > 0.99
    donors = torch.roll(torch.arange(500), 7)
    with_context = split.swap_aligned(latents, donors)
    rest = split.swap_residual(latents, donors)
    # the aligned swap carries the predicted context; the residual swap moves only `own`
    assert torch.allclose(with_context[:, :3], latents[donors, :3])
    moved = rest[:, 3:] - latents[:, 3:]
    assert torch.equal(rest[:, :3], latents[:, :3])
    assert torch.cosine_similarity(moved.flatten(), (own[donors] - own).flatten(), dim=0) > 0.95
    # together they are the whole swap
    total = (with_context - latents) + (rest - latents)
    assert torch.allclose(total, latents[donors] - latents, atol=1e-4)
    assert torch.equal(swap_slice(latents, donors, slice(0, 3))[:, 3:], latents[:, 3:])


def test_tcwm_optimizer_gives_the_projection_map_its_own_lr():

    from omegaconf import OmegaConf

    from tcwm_rl.recipes.tcwm import make_optimizer

    wm = make_wm()
    loss = TCWMLoss(wm)
    trainable = {id(p) for p in loss.parameters() if p.requires_grad}
    optim = OmegaConf.create({"lr": 1e-3, "weight_decay": 0.0, "projection_lr": 5e-5})
    groups = make_optimizer(loss, wm, optim).param_groups
    assert [g["lr"] for g in groups] == [1e-3, 5e-5]
    assert {id(p) for p in groups[1]["params"]} == {
        id(p) for p in wm.encoder.module.projection.map.parameters()
    }
    assert {id(p) for g in groups for p in g["params"]} == trainable  # nothing left out
    same = make_optimizer(loss, wm, OmegaConf.create({"lr": 1e-3, "projection_lr": None}))
    assert [g["lr"] for g in same.param_groups] == [1e-3]


def test_tcwm_updates_between_checks_read_nothing(no_host_reads):
    """TC-WM's update issues no host read (the GPU path): InfoNCE, decoder, proprio head."""
    torch.manual_seed(0)
    loss = TCWMLoss(make_wm())
    optimizer = torch.optim.AdamW(loss.parameters(), lr=1e-3, fused=True)
    updater = Updater(loss, {"model": optimizer}, grad_clip=1.0, check_every=100)
    batch = windows()
    updater.step(batch)
    with no_host_reads():
        updater.step(batch)
