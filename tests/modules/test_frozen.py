"""Frozen foundation encoders (tcwm_rl.modules.frozen) and the on-disk embedding cache
(tcwm_rl.data.embeddings)."""

import json
import shutil
from dataclasses import asdict

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torch import nn

from tcwm_rl.data import cache_embeddings, collect_dataset, load_cached_embeddings, load_dataset
from tcwm_rl.loops import RunCheckpoint, Updater, recalibrate_batchnorm
from tcwm_rl.models import (
    FROZEN_BACKENDS,
    LeWMModelSize,
    make_frozen_encoder,
    make_lewm_world_model,
)
from tcwm_rl.modules import FrozenEncoder, frozen_encoder_module
from tcwm_rl.modules.frozen import IMAGENET_MEAN, IMAGENET_STD, DINOv2ViT, efficientnet_weights_file
from tcwm_rl.objectives import JEPALoss


def frames(*lead: int, size: int = 32, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (*lead, 3, size, size), generator=g, dtype=torch.uint8)


@pytest.fixture(scope="module")
def effnet() -> FrozenEncoder:
    return make_frozen_encoder("efficientnet_lite0")


# --- the frozen module ------------------------------------------------------------------------


def test_frozen_encoder_gets_no_gradient_and_stays_in_eval(effnet):
    assert not any(p.requires_grad for p in effnet.parameters())
    head = nn.Linear(effnet.out_shape[0], 1)
    model = nn.Sequential(effnet, head).train()
    assert not any(m.training for m in effnet.modules()) and head.training
    x = frames(4)
    model(x).sum().backward()
    assert head.weight.grad is not None and head.weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in effnet.parameters())
    assert torch.equal(effnet(x), effnet(x))


def test_pooled_and_grid_shapes_with_leading_dims(effnet):
    assert (effnet.backend, effnet.output, effnet.input_size) == (
        "efficientnet_lite0",
        "pooled",
        96,
    )
    assert effnet.out_shape == (1280,) and effnet.grid_hw == (3, 3)
    x = frames(2, 3)
    pooled = effnet(x)
    assert pooled.shape == (2, 3, 1280)
    assert torch.allclose(pooled[1, 2], effnet(x[1, 2]), atol=1e-5)  # no batch dim at all
    grid_encoder = make_frozen_encoder("efficientnet_lite0", output="grid", input_size=64)
    grid = grid_encoder(x)
    assert grid_encoder.grid_hw == (2, 2) and grid_encoder.out_shape == (4, 1280)
    assert grid.shape == (2, 3, 4, 1280)
    # pooled is the global average of the same feature map (at the same input size)
    pooled_64 = make_frozen_encoder("efficientnet_lite0", input_size=64)(x)
    assert torch.allclose(grid.mean(-2), pooled_64, atol=1e-5)
    with pytest.raises(ValueError, match="uint8"):
        effnet(x.float())


def test_efficientnet_earlier_feature_maps_are_local():
    x = torch.randint(
        0, 256, (1, 3, 64, 64), dtype=torch.uint8, generator=torch.Generator().manual_seed(0)
    )
    y = x.clone()
    y[..., 40:56, 40:56] = 0  # a change inside the bottom-right quadrant only
    share = {}
    for stride, channels, side in ((32, 1280, 2), (16, 112, 4), (8, 40, 8)):
        encoder = make_frozen_encoder("efficientnet_lite0", "grid", 64, feature_stride=stride)
        assert encoder.out_shape == (side * side, channels) and encoder.grid_hw == (side, side)
        assert encoder.feature_stride == stride
        change = (encoder(x) - encoder(y)).norm(dim=-1).reshape(side, side)
        share[stride] = float(change[side // 2 :, side // 2 :].sum() / change.sum())
    # the head's cells see the whole frame; the stride-8 cells see their own neighbourhood
    assert share[8] > 0.75 and share[8] > share[16] > share[32]
    pooled = make_frozen_encoder("efficientnet_lite0", "pooled", 64, feature_stride=16)
    assert pooled.out_shape == (112,)


def test_unavailable_feature_stride_names_the_valid_ones():
    with pytest.raises(ValueError, match=r"feature_stride 4 .*\[32, 16, 8\]"):
        make_frozen_encoder("efficientnet_lite0", feature_stride=4)
    with pytest.raises(ValueError, match=r"feature_stride 16 .*\[14\]"):
        make_frozen_encoder("dinov2_vits14", feature_stride=16)


def test_efficientnet_loads_offline_and_separates_images(effnet):
    assert effnet.weights_path == efficientnet_weights_file() and effnet.weights_path.is_file()
    black = torch.zeros(3, 32, 32, dtype=torch.uint8)
    square = black.clone()
    square[0, 8:24, 8:24] = 255
    ramp = torch.arange(32) // 4
    checker = ((ramp[:, None] + ramp[None]) % 2 * 255).to(torch.uint8).expand(3, 32, 32)
    gradient = torch.linspace(0, 255, 32).to(torch.uint8).expand(3, 32, 32)
    noise, other_noise = frames(2, seed=3)
    x = torch.stack([black, square, checker, gradient, noise, other_noise])
    emb = nn.functional.normalize(effnet(x), dim=-1)
    similarity = emb @ emb.T
    assert (similarity[:4, :4] - torch.eye(4)).max() < 0.6  # distinct images, distinct features
    assert similarity[4, 5] > 0.6 > similarity[4, 2]  # two noise images look alike


def test_frozen_encoder_module_writes_embedding(effnet):
    td = TensorDict({"pixels": frames(2, 5)}, batch_size=[2, 5])
    out = frozen_encoder_module(effnet)(td)
    assert out["embedding"].shape == (2, 5, 1280)


def test_unknown_backend_lists_the_valid_ones():
    with pytest.raises(ValueError, match="unknown frozen encoder backend") as err:
        make_frozen_encoder("resnet50")
    assert all(name in str(err.value) for name in FROZEN_BACKENDS)
    with pytest.raises(ValueError, match="pooled"):
        make_frozen_encoder("efficientnet_lite0", output="cls")


# --- DINOv2 ViT-S/14 --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dinov2_file(tmp_path_factory):
    """Random ViT-S/14 weights saved with the official dinov2_vits14_pretrain.pth layout."""
    torch.manual_seed(0)
    state = {k: torch.randn_like(v) * 0.05 for k, v in DINOv2ViT().state_dict().items()}
    state["mask_token"] = torch.zeros(1, 384)
    path = tmp_path_factory.mktemp("dinov2") / "dinov2_vits14_pretrain.pth"
    torch.save(state, path)
    return path, state


def test_dinov2_loads_the_official_layout(dinov2_file):
    path, state = dinov2_file
    assert state["pos_embed"].shape == (1, 1 + 37 * 37, 384)
    for key in ("patch_embed.proj.weight", "blocks.11.ls2.gamma", "blocks.0.attn.qkv.bias"):
        assert key in state
    vit = DINOv2ViT()
    vit.load_state_dict({k: v for k, v in state.items() if k != "mask_token"})
    x = frames(2, size=28)
    mean, std = torch.tensor(IMAGENET_MEAN).view(3, 1, 1), torch.tensor(IMAGENET_STD).view(3, 1, 1)
    with torch.no_grad():
        tokens = vit((x.float() - mean) / std)
    pooled = make_frozen_encoder("dinov2_vits14", input_size=28, weights_path=path)
    grid = make_frozen_encoder("dinov2_vits14", "grid", input_size=28, weights_path=path)
    assert pooled.out_shape == (384,) and grid.out_shape == (4, 384) and grid.grid_hw == (2, 2)
    assert torch.allclose(pooled(x), tokens[:, 0], atol=1e-5)
    assert torch.allclose(grid(x), tokens[:, 1:], atol=1e-5)


def test_dinov2_missing_or_mismatched_weights_are_clear_errors(dinov2_file, tmp_path):
    path, state = dinov2_file
    with pytest.raises(FileNotFoundError, match="dinov2_vits14_pretrain.pth.*frozen.weights_path"):
        make_frozen_encoder("dinov2_vits14")
    with pytest.raises(FileNotFoundError, match="nowhere.pth does not exist"):
        make_frozen_encoder("dinov2_vits14", weights_path=tmp_path / "nowhere.pth")
    broken = tmp_path / "broken.pth"
    torch.save({k: v for k, v in state.items() if k != "blocks.3.attn.qkv.weight"}, broken)
    with pytest.raises(ValueError, match=r"'blocks.3.attn.qkv.weight' is missing.*\(1152, 384\)"):
        make_frozen_encoder("dinov2_vits14", weights_path=broken)
    torch.save({**state, "pos_embed": state["pos_embed"][:, :257]}, broken)
    with pytest.raises(
        ValueError, match=r"'pos_embed' has shape \(1, 257, 384\).*\(1, 1370, 384\)"
    ):
        make_frozen_encoder("dinov2_vits14", weights_path=broken)
    with pytest.raises(ValueError, match="multiple of 14"):
        make_frozen_encoder("dinov2_vits14", input_size=30, weights_path=path)


# --- LeWM encoder -----------------------------------------------------------------------------

LEWM_SIZE = LeWMModelSize(
    image_size=32,
    latent_dim=16,
    backbone_dim=32,
    conv_channels=4,
    projector_dim=32,
    predictor_heads=2,
    predictor_head_dim=8,
    predictor_mlp_dim=32,
)


@pytest.fixture
def lewm_run(tmp_path):
    """A LeWM run folder as recipes/lewm.py writes it (a checkpoint of the JEPALoss state and
    config.yaml), with BatchNorm statistics that differ from their initial values."""
    torch.manual_seed(0)
    world_model = make_lewm_world_model(10, LEWM_SIZE)
    recalibrate_batchnorm(world_model.encoder.module, frames(64, seed=1))
    run = tmp_path / "run"
    loss = JEPALoss(world_model)
    RunCheckpoint(
        run, {}, updater=Updater(loss, {"model": torch.optim.AdamW(loss.parameters())})
    ).save(0)
    (run / "config.yaml").write_text(
        OmegaConf.to_yaml({"model": {"name": "tiny", **asdict(LEWM_SIZE)}})
    )
    return run, world_model


def test_lewm_encoder_matches_the_trained_model(lewm_run):
    run, world_model = lewm_run
    encoder = make_frozen_encoder("lewm", weights_path=run)
    assert (encoder.input_size, encoder.out_shape, encoder.grid_hw) == (32, (16,), None)
    x = frames(2, 3)
    expected = world_model.encoder.module.eval()(x)
    assert torch.allclose(encoder(x), expected, atol=1e-6)
    assert encoder(frames(2, size=64)).shape == (2, 16)  # other frame sizes are resized


def test_lewm_missing_files_and_grid_are_clear_errors(lewm_run, tmp_path):
    run, _ = lewm_run
    with pytest.raises(ValueError, match="output='pooled'"):
        make_frozen_encoder("lewm", "grid", weights_path=run)
    with pytest.raises(FileNotFoundError, match="checkpoint-<n>.*config.yaml"):
        make_frozen_encoder("lewm")
    with pytest.raises(ValueError, match="32 px"):
        make_frozen_encoder("lewm", input_size=64, weights_path=run)
    with pytest.raises(FileNotFoundError, match="holds no checkpoint"):
        make_frozen_encoder("lewm", weights_path=tmp_path / "elsewhere")
    (run / "config.yaml").unlink()
    with pytest.raises(FileNotFoundError, match="config.yaml is missing"):
        make_frozen_encoder("lewm", weights_path=run)


# --- embedding cache --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    path = tmp_path_factory.mktemp("collected") / "data"
    collect_dataset(path, "tworoom", episodes=2, episode_steps=4, image_size=32, progress=False)
    return path


@pytest.fixture
def dataset_path(collected, tmp_path):
    return shutil.copytree(collected, tmp_path / "data")


def count_calls(encoder: FrozenEncoder) -> list:
    calls: list = []
    encoder.register_forward_hook(lambda *_: calls.append(1))
    return calls


def test_cached_embeddings_equal_live_ones_and_are_reused(dataset_path):
    encoder = make_frozen_encoder("efficientnet_lite0")
    calls = count_calls(encoder)
    dataset = load_dataset(dataset_path)
    cached = cache_embeddings(dataset, encoder, dataset_path, batch_size=3, progress=False)
    assert len(calls) == 3  # 8 rows in batches of 3
    assert cached.shape == (8, 1280) and cached.dtype == torch.float32
    assert torch.allclose(cached, encoder(dataset.steps["pixels"][:]), atol=1e-5)
    del calls[:]
    again = cache_embeddings(load_dataset(dataset_path), encoder, dataset_path, progress=False)
    assert not calls and torch.equal(again, cached)
    assert torch.equal(load_cached_embeddings(dataset_path, encoder), cached)
    (folder,) = (dataset_path / "embeddings").iterdir()
    assert folder.name.startswith("efficientnet_lite0-pooled-96-s32-efficientnet-lite0-57934424-")
    meta = json.loads((folder / "meta.json").read_text())
    assert meta["num_steps"] == 8 and meta["out_shape"] == [1280] and meta["weights"]["sha1"]


def test_mismatching_cache_is_rebuilt_never_reused(dataset_path, tmp_path):
    effnet = make_frozen_encoder("efficientnet_lite0")
    cache_embeddings(load_dataset(dataset_path), effnet, dataset_path, progress=False)
    meta_path = dataset_path / "meta.json"  # the dataset changes (e.g. collected again)
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "extra": {"recollected": True}}))
    assert load_cached_embeddings(dataset_path, effnet) is None
    calls = count_calls(effnet)
    with pytest.warns(UserWarning, match="does not match.*dataset.*rebuilding"):
        cache_embeddings(load_dataset(dataset_path), effnet, dataset_path, progress=False)
    assert calls and load_cached_embeddings(dataset_path, effnet) is not None

    # other weights (same file name): another cache, the first one is not used for them
    state = torch.load(efficientnet_weights_file(), weights_only=True)
    state["_bn1.bias"] += 1.0
    other_file = tmp_path / efficientnet_weights_file().name
    torch.save(state, other_file)
    other = make_frozen_encoder("efficientnet_lite0", weights_path=other_file)
    assert load_cached_embeddings(dataset_path, other) is None
    rebuilt = cache_embeddings(load_dataset(dataset_path), other, dataset_path, progress=False)
    assert torch.allclose(rebuilt, other(load_dataset(dataset_path).steps["pixels"][:]), atol=1e-5)
    assert len(list((dataset_path / "embeddings").iterdir())) == 2

    # another feature map of the same weights: another cache as well
    stride16 = make_frozen_encoder("efficientnet_lite0", feature_stride=16)
    assert load_cached_embeddings(dataset_path, stride16) is None
    cache_embeddings(load_dataset(dataset_path), stride16, dataset_path, progress=False)
    assert len(list((dataset_path / "embeddings").iterdir())) == 3


def test_half_written_cache_is_never_loaded(dataset_path):
    encoder = make_frozen_encoder("efficientnet_lite0", input_size=32)
    calls = count_calls(encoder)

    def killed(*_):
        if len(calls) == 1:
            raise KeyboardInterrupt

    handle = encoder.register_forward_pre_hook(killed)
    with pytest.raises(KeyboardInterrupt):
        cache_embeddings(load_dataset(dataset_path), encoder, dataset_path, 4, False)
    assert load_cached_embeddings(dataset_path, encoder) is None
    assert not list((dataset_path / "embeddings").iterdir())  # temporary folder removed
    handle.remove()

    cache_embeddings(load_dataset(dataset_path), encoder, dataset_path, progress=False)
    (folder,) = (dataset_path / "embeddings").iterdir()
    (folder / "meta.json").unlink()  # a folder without its meta.json does not load either
    assert load_cached_embeddings(dataset_path, encoder) is None
    with pytest.warns(UserWarning, match="cannot be read"):
        cached = cache_embeddings(load_dataset(dataset_path), encoder, dataset_path, progress=False)
    assert cached.shape == (8, 1280)
