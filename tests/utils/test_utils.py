"""File and import helpers (tcwm_rl.utils), the env factories' errors for a missing suite,
and the transformer block shared by the ViT and DINOv2."""

import hashlib
import json
import sys

import pytest
import torch
from torch import nn

from tcwm_rl.envs import make_env
from tcwm_rl.envs.goal import goal_env_module
from tcwm_rl.modules import ViTBlock
from tcwm_rl.utils import (
    LazyRegistry,
    atomic_dir,
    atomic_write,
    file_sha1,
    require,
    write_json_atomic,
)


def test_atomic_write_replaces_or_leaves_the_old_file(tmp_path):
    path = tmp_path / "sub" / "meta.json"
    write_json_atomic(path, {"a": 1})
    assert json.loads(path.read_text()) == {"a": 1}
    with pytest.raises(RuntimeError), atomic_write(path) as f:
        f.write('{"a": ')
        raise RuntimeError("killed mid-write")
    assert json.loads(path.read_text()) == {"a": 1}
    assert sorted(p.name for p in path.parent.iterdir()) == ["meta.json"]  # no temporary left


def test_atomic_dir_replaces_or_leaves_the_old_folder(tmp_path):
    target = tmp_path / "cache"
    for text in ("old", "new"):
        with atomic_dir(target) as tmp:
            (tmp / "data").write_text(text)
    assert (target / "data").read_text() == "new"
    with pytest.raises(RuntimeError), atomic_dir(target) as tmp:
        (tmp / "data").write_text("half")
        raise RuntimeError("killed mid-write")
    assert (target / "data").read_text() == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["cache"]


def test_file_sha1_is_the_files_digest(tmp_path):
    path = tmp_path / "weights.bin"
    path.write_bytes(b"x" * 1000)
    assert file_sha1(path, chunk=64) == hashlib.sha1(b"x" * 1000).hexdigest()


def test_require_names_the_extra_in_one_line(monkeypatch):
    assert require("json", "none", "nothing") is json
    monkeypatch.setitem(sys.modules, "dm_control", None)  # as if it were not installed
    with pytest.raises(ImportError) as err:
        require("dm_control", "dmc", "env 'dmc/cartpole-swingup'")
    assert str(err.value) == (
        "dm_control is needed for env 'dmc/cartpole-swingup': pip install 'tcwm_rl[dmc]'"
    )


@pytest.mark.parametrize(
    ("suite", "build", "extra"),
    [
        ("dm_control", lambda: make_env("dmc/cartpole-swingup"), "dmc"),
        ("metaworld", lambda: make_env("mw/reach-v3"), "metaworld"),
        ("ogbench", lambda: goal_env_module("cube"), "cube"),
        ("gym_pusht", lambda: goal_env_module("pusht"), "pusht"),
        ("dm_control", lambda: goal_env_module("reacher"), "dmc"),
    ],
)
def test_a_missing_suite_names_its_extra(monkeypatch, suite, build, extra):
    monkeypatch.setitem(sys.modules, suite, None)
    with pytest.raises(ImportError, match=rf"^{suite} is needed .*'tcwm_rl\[{extra}\]'$"):
        build()


def test_lazy_registry_loads_on_first_lookup_only():
    calls = []
    registry = LazyRegistry({"a": lambda: calls.append("a") or 1, "b": lambda: 2})
    assert list(registry) == ["a", "b"] and len(registry) == 2 and "a" in registry
    assert "c" not in registry and registry.get("c") is None and calls == []
    assert registry["a"] == 1 and registry["a"] == 1 and calls == ["a"]


def test_vit_block_loads_the_earlier_layout_and_keeps_the_parameter_order():
    """DINOv2's module names (attn.qkv, mlp.fc1, ...) replaced qkv, proj, mlp.0, mlp.2:
    a state dict of that layout still loads, and the parameters (which an optimizer state
    refers to by position) come in the same order."""
    torch.manual_seed(0)
    dim, hidden = 8, 32
    old = nn.ModuleDict(
        {
            "norm1": nn.LayerNorm(dim),
            "norm2": nn.LayerNorm(dim),
            "qkv": nn.Linear(dim, 3 * dim),
            "proj": nn.Linear(dim, dim),
            "mlp": nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim)),
        }
    )
    for param in old.parameters():
        nn.init.normal_(param)
    block = ViTBlock(dim, num_heads=2)
    block.load_state_dict(old.state_dict())
    pairs = zip(block.parameters(), old.parameters(), strict=True)
    assert all(torch.equal(new, earlier) for new, earlier in pairs)
    with_scale = ViTBlock(dim, num_heads=2, layer_scale=1e-5)
    assert with_scale.state_dict()["ls1.gamma"].shape == (dim,)
    assert "ls1.gamma" not in block.state_dict()
