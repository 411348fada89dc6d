import functools
import os
from contextlib import contextmanager

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch
from tensordict import TensorDict

from tcwm_rl.models import TDMPCModelSize, make_tdmpc_world_model

torch.set_num_threads(1)  # tiny models: OpenMP sync costs more than a second thread gives

TINY = TDMPCModelSize(latent_dim=16, enc_dim=32, mlp_dim=32, num_q=3, num_bins=21)


# Overrides that shrink the goal recipes (tcwm_rl.recipes.lewm / .tcwm) to seconds.
LEWM_TINY = [
    "num_threads=1",
    "progress=false",
    "model.image_size=32",
    "model.latent_dim=16",
    "model.backbone_dim=32",
    "model.conv_channels=4",
    "model.projector_dim=32",
    "model.predictor_heads=2",
    "model.predictor_head_dim=8",
    "model.predictor_mlp_dim=32",
    "batch_size=8",
    "dataset.episodes=10",
    "dataset.episode_steps=8",
    "train.lr_schedule=constant",  # not TwoRoom's benchmarked cosine warm-up (env_model/)
    "train.warmup_steps=0",
    "loss.num_projections=64",
    "train.log_every=5",
    "train.checkpoint_every=10",
    "planner.num_samples=32",
    "planner.num_elites=4",
    "planner.iterations=2",
    "eval.episodes=4",
    "eval.num_envs=2",
    "eval.videos=1",
]

TCWM_TINY = [
    "num_threads=1",
    "progress=false",
    "frozen.input_size=32",
    "model.image_size=32",
    "model.latent_dim=16",
    "model.aligned_dim=4",
    "model.proprio_embed_dim=8",
    "model.predictor_heads=2",
    "model.predictor_head_dim=8",
    "model.predictor_mlp_dim=32",
    "model.proprio_head_dim=16",
    "batch_size=8",
    "dataset.episodes=10",
    "dataset.episode_steps=8",
    "train.steps=6",
    "train.log_every=3",
    "planner.num_samples=32",
    "planner.num_elites=4",
    "planner.iterations=2",
    "cost.proprio_weight=1.0",
    "eval.episodes=2",
    "eval.num_envs=2",
    "eval.videos=0",
]


# Overrides of a TD-MPC2 run of seconds (Pendulum, a tiny model and planner).
TDMPC_TINY = [
    "env=Pendulum-v1",
    "progress=false",
    "batch_size=16",
    "model.latent_dim=16",
    "model.enc_dim=32",
    "model.mlp_dim=32",
    "planner.num_samples=16",
    "planner.num_elites=4",
    "planner.iterations=1",
    "planner.num_policy_samples=2",
    "train.seed_steps=200",
    "train.pretrain_updates=5",
    "train.eval_every=400",
    "train.eval_episodes=1",
    "train.checkpoint_every=400",
    "train.video_episodes=0",
    "num_threads=1",
]


@pytest.fixture(scope="session")
def tdmpc_tiny() -> tuple[str, ...]:
    """``key=value`` overrides of a TD-MPC2 run at a tiny scale (seconds)."""
    return tuple(TDMPC_TINY)


@pytest.fixture
def lewm_tiny() -> list[str]:
    """``key=value`` overrides of a LeWM run at a tiny scale (seconds)."""
    return list(LEWM_TINY)


@pytest.fixture
def lewm_cfg(tmp_path, lewm_tiny: list[str]):
    """``lewm_cfg(*overrides)``: a tiny LeWM config writing its dataset and run under
    ``tmp_path`` (``data/``, ``run/``), with the ``key=value`` overrides given."""
    from tcwm_rl.recipes import lewm
    from tcwm_rl.recipes.config import compose_config

    def make(*extra: str):
        overrides = [
            *lewm_tiny,
            f"dataset.path={tmp_path / 'data'}",
            f"output_dir={tmp_path / 'run'}",
        ]
        return compose_config(lewm.CONFIG_DIR, overrides=[*overrides, *extra])

    return make


@pytest.fixture
def tcwm_tiny() -> list[str]:
    """``key=value`` overrides of a TC-WM run at a tiny scale (seconds)."""
    return list(TCWM_TINY)


@pytest.fixture
def tiny_size() -> TDMPCModelSize:
    return TINY


@pytest.fixture
def tiny_wm():
    torch.manual_seed(0)
    return make_tdmpc_world_model("observation", [5], 2, TINY)


def make_slice_batch(
    batch: int = 32,
    horizon: int = 3,
    obs_dim: int = 5,
    action_dim: int = 2,
    seed: int = 0,
    action_reward: bool = False,
) -> TensorDict:
    """A fixed batch of [B, T] transitions of a simple linear system with reward -|x|
    (or -|a - 0.5|^2 with ``action_reward``, whose best action is 0.5 everywhere)."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch, obs_dim, generator=g)
    action = torch.rand(batch, horizon, action_dim, generator=g) * 2 - 1
    mix = torch.randn(action_dim, obs_dim, generator=g) * 0.3
    observations, nexts, rewards = [], [], []
    for t in range(horizon):
        observations.append(obs)
        obs = 0.9 * obs + action[:, t] @ mix
        nexts.append(obs)
        if action_reward:
            rewards.append(-(action[:, t] - 0.5).pow(2).sum(-1, keepdim=True))
        else:
            rewards.append(-obs.abs().mean(-1, keepdim=True))
    return TensorDict(
        {
            "observation": torch.stack(observations, 1),
            "action": action,
            ("next", "observation"): torch.stack(nexts, 1),
            ("next", "reward"): torch.stack(rewards, 1),
            ("next", "terminated"): torch.zeros(batch, horizon, 1, dtype=torch.bool),
        },
        batch_size=[batch, horizon],
    )


@pytest.fixture
def slice_batch() -> TensorDict:
    return make_slice_batch()


@pytest.fixture
def slice_batch_of():
    """``make_slice_batch`` itself, for tests that need other sizes or seeds."""
    return make_slice_batch


TDMPC2_FIXTURES = os.path.join(os.path.dirname(__file__), "fixtures", "tdmpc2_reference")


@pytest.fixture(scope="session")
def tdmpc2_reference():
    """``load(variant)``: the official TD-MPC2's golden outputs (``"q2"``: 2 Q-nets, no
    dropout; ``"q5"``: 5 Q-nets, dropout 0.01), fixtures/tdmpc2_reference/README.md."""
    cache = {}

    def load(variant: str) -> dict:
        if variant not in cache:
            path = os.path.join(TDMPC2_FIXTURES, f"tdmpc2_small_{variant}.pt")
            cache[variant] = torch.load(path, weights_only=True)
        return cache[variant]

    return load


def reference_batch(fx: dict) -> TensorDict:
    """The reference's time-major batch (obs ``[T+1, B]``, ...) as our slices ``[B, T]``."""
    b = fx["batch"]

    def batch_major(x):
        return x.transpose(0, 1).contiguous()

    return TensorDict(
        {
            "observation": batch_major(b["obs"][:-1]),
            "action": batch_major(b["action"]),
            "next": {
                "observation": batch_major(b["obs"][1:]),
                "reward": batch_major(b["reward"]),
                "terminated": batch_major(b["terminated"]).bool(),
            },
        },
        batch_size=[b["action"].shape[1], b["action"].shape[0]],
    )


@pytest.fixture(scope="session")
def reference_slices():
    """``reference_slices(fx)``: the fixture's batch as a ``[B, T]`` TensorDict of slices."""
    return reference_batch


@pytest.fixture(scope="session")
def reference_cem_solver():
    """stable-worldmodel 0.1.1's ``CEMSolver`` class (LeWM's planner), loaded from its files
    without running the package's ``__init__`` (which imports its whole dependency set);
    skips when the reference is not installed (``pip install --no-deps
    stable-worldmodel==0.1.1 einops loguru``)."""
    import importlib.util
    import sys
    import types
    from typing import Protocol, runtime_checkable

    spec = importlib.util.find_spec("stable_worldmodel")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("stable-worldmodel 0.1.1 is not installed (pip install --no-deps ...)")
    pytest.importorskip("loguru")
    root = next(iter(spec.submodule_search_locations))
    saved = {k: v for k, v in sys.modules.items() if k.startswith("stable_worldmodel")}
    package = types.ModuleType("stable_worldmodel")
    package.__path__ = [root]
    protocols = types.ModuleType("stable_worldmodel.protocols")

    @runtime_checkable
    class Actionable(Protocol):  # the protocol's one method (stable_worldmodel/protocols.py)
        def get_action(self, *args, **kwargs): ...

    protocols.Actionable = Actionable
    solver = types.ModuleType("stable_worldmodel.solver")
    solver.__path__ = [os.path.join(root, "solver")]
    sys.modules.update(
        {
            "stable_worldmodel": package,
            "stable_worldmodel.protocols": protocols,
            "stable_worldmodel.solver": solver,
        }
    )
    try:
        cem = importlib.import_module("stable_worldmodel.solver.cem")
    finally:
        for key in [k for k in sys.modules if k.startswith("stable_worldmodel")]:
            del sys.modules[key]
        sys.modules.update(saved)
    return cem.CEMSolver


def load_reference_file(relative: str):
    """A module of the installed stable-worldmodel 0.1.1 loaded from its file alone (its
    package's ``__init__`` imports the reference's whole dependency set); skips when the
    reference is not installed (``pip install --no-deps stable-worldmodel==0.1.1``)."""
    import importlib.util

    spec = importlib.util.find_spec("stable_worldmodel")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("stable-worldmodel 0.1.1 is not installed (pip install --no-deps ...)")
    root = next(iter(spec.submodule_search_locations))
    name = "_reference_" + relative.replace("/", "_").removesuffix(".py")
    loader = importlib.util.spec_from_file_location(name, os.path.join(root, relative))
    module = importlib.util.module_from_spec(loader)
    loader.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def reference_file():
    """``reference_file("data/normalization.py")``: that module of the reference
    (``load_reference_file``)."""
    return load_reference_file


@pytest.fixture(scope="session")
def reference_lewm():
    """stable-worldmodel 0.1.1's LeWM model code (``wm/lewm/module.py``, ``wm/lewm/lewm.py``,
    ``wm/loss.py``: they import only torch and einops) as a namespace of its modules' names;
    skips when the reference or einops is not installed."""
    from types import SimpleNamespace

    pytest.importorskip("einops")
    names = {}
    for relative in ("wm/lewm/module.py", "wm/lewm/lewm.py", "wm/loss.py"):
        module = load_reference_file(relative)
        names.update({k: v for k, v in vars(module).items() if not k.startswith("_")})
    reference = SimpleNamespace(**names)
    reference.build = functools.partial(build_reference_lewm, reference)
    reference.build_config = REFERENCE_LEWM_CONFIG
    return reference


def build_reference_lewm(
    ref, transformers, *, image: int, patch: int, width: int, embed: int, block: int, seed: int = 0
):
    """A small LeWM of the reference's classes ``ref`` (``reference_lewm``) as its training
    config builds one (vit_hf: HuggingFace ``ViTModel`` with 2 layers and 3 heads, no pooler,
    no mask token; ``Predictor`` of 2 blocks, 4 heads of 8, history 3; ``Embedder``; BatchNorm
    ``MLP`` projectors 64 wide), in eval mode, with every weight and BatchNorm statistic
    randomised (AdaLN-zero's zero gates would hide the blocks). The heads and dropout a state
    dict does not hold are ``REFERENCE_LEWM_CONFIG``."""
    torch.manual_seed(seed)
    config = transformers.ViTConfig(
        hidden_size=width,
        num_hidden_layers=2,
        num_attention_heads=3,
        intermediate_size=4 * width,
        image_size=image,
        patch_size=patch,
    )
    vit = transformers.ViTModel(config, add_pooling_layer=False, use_mask_token=False)
    model = ref.LeWM(
        encoder=vit,
        predictor=ref.Predictor(
            num_frames=3,
            depth=2,
            heads=4,
            mlp_dim=64,
            input_dim=embed,
            hidden_dim=embed,
            output_dim=embed,
            dim_head=8,
            dropout=0.0,
        ),
        action_encoder=ref.Embedder(input_dim=block, emb_dim=embed),
        projector=ref.MLP(width, 64, embed, norm_fn=torch.nn.BatchNorm1d),
        pred_proj=ref.MLP(embed, 64, embed, norm_fn=torch.nn.BatchNorm1d),
    )
    with torch.no_grad():
        for name, tensor in model.state_dict().items():
            if name.endswith("running_var"):
                tensor.uniform_(0.5, 2.0)
            elif tensor.is_floating_point():
                tensor.copy_(tensor + 0.2 * torch.randn_like(tensor))
    return model.eval()


# what a state dict of ``build_reference_lewm``'s models does not hold (its config.json's part)
REFERENCE_LEWM_CONFIG = {
    "encoder": {"num_attention_heads": 3},
    "predictor": {"heads": 4, "dim_head": 8, "dropout": 0.0},
}


@pytest.fixture
def disk_events(monkeypatch):
    """The fsyncs and renames of the test, in order: ``("fsync", path)`` and
    ``("rename", source, destination)`` (``os.replace`` and ``os.rename``); Linux only (a
    file descriptor's path comes from ``/proc/self/fd``)."""
    if not os.path.isdir("/proc/self/fd"):
        pytest.skip("needs /proc/self/fd (Linux) to name the file an fsync flushes")
    events: list[tuple[str, ...]] = []
    real = {name: getattr(os, name) for name in ("fsync", "replace", "rename")}

    def fsync(fd):
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real["fsync"](fd)

    def renamer(name):
        def rename(source, destination, *args, **kwargs):
            events.append(("rename", os.fspath(source), os.fspath(destination)))
            real[name](source, destination, *args, **kwargs)

        return rename

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", renamer("replace"))
    monkeypatch.setattr(os, "rename", renamer("rename"))
    return events


# what reads a tensor back to the host (a device sync on a GPU); tests/loops/test_host_syncs.py
HOST_READS = ("item", "tolist", "cpu", "numpy", "__bool__", "__float__", "__int__", "__index__")


@pytest.fixture
def no_host_reads(monkeypatch):
    """``with no_host_reads():`` any Python-level read of a tensor raises an
    ``AssertionError`` naming it."""

    @contextmanager
    def guard():
        with monkeypatch.context() as patch:
            for name in HOST_READS:

                def read(self, *args, _name=name, **kwargs):
                    raise AssertionError(f"host read: Tensor.{_name}")

                patch.setattr(torch.Tensor, name, read)
            yield

    return guard
