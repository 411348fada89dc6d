"""The representation measures (latent spread, linear probe) and benchmarks/pixel_representation.py
on a checkpoint of real cartpole frames."""

import json

import pytest
import torch
from omegaconf import OmegaConf
from torchrl.envs.utils import RandomPolicy

from tcwm_rl.data import make_replay_buffer, read_buffer
from tcwm_rl.diagnostics import latent_spread, linear_probe_r2
from tcwm_rl.envs import make_env
from tcwm_rl.loops import OnlineLoop, OnlineLoopConfig, load_checkpoint
from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import compose_config


def test_latent_spread_is_zero_for_one_point_and_grows_with_the_spread():
    point = torch.rand(1, 8).expand(50, 8)
    assert latent_spread(point) == 0
    torch.manual_seed(0)
    wide, narrow = torch.randn(500, 8), 0.01 * torch.randn(500, 8)
    assert latent_spread(wide) == pytest.approx(1.0, abs=0.05)
    assert latent_spread(narrow) == pytest.approx(0.01, abs=5e-4)
    with pytest.raises(ValueError, match=r"latent_spread: expected \[N >= 2, D\]"):
        latent_spread(torch.zeros(8))


def test_linear_probe_finds_a_linear_target_and_not_noise():
    torch.manual_seed(0)
    x = torch.randn(400, 6)
    linear = x @ torch.randn(6) + 3.0
    assert linear_probe_r2(x, linear) > 0.999
    assert linear_probe_r2(x, torch.randn(400)) < 0.05
    two = torch.stack([linear, x[:, 0] ** 2], -1)  # a linear target and one with no linear part
    assert 0.4 < linear_probe_r2(x, two) < 0.6  # the mean of the two R^2
    with pytest.raises(ValueError, match="the same N"):
        linear_probe_r2(x, linear[:10])
    with pytest.raises(ValueError, match="train_fraction=0.999 leaves"):
        linear_probe_r2(x[:10], linear[:10], train_fraction=0.999)


TINY_PIXELS = [
    "env=dmc/cartpole-swingup",
    "obs=pixels",
    "batch_size=4",
    "model.latent_dim=16",
    "model.enc_dim=32",
    "model.mlp_dim=32",
    "model.num_channels=8",
]


@pytest.fixture
def pixel_run(tmp_path):
    """A run folder as recipes/tdmpc.py leaves it: config.yaml and a checkpoint whose buffer
    holds 60 random-action steps of 64x64 cartpole frames."""
    cfg = compose_config(tdmpc.CONFIG_DIR, overrides=[*TINY_PIXELS, f"output_dir={tmp_path}"])
    (tmp_path / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    env = make_env(cfg.env, obs_type="pixels", seed=0)
    data = env.rollout(60, RandomPolicy(env.action_spec), break_when_any_done=False)
    data["collector", "traj_ids"] = torch.zeros(60, dtype=torch.long)
    updater = tdmpc.build_updater(cfg, data["pixels"].shape[1:], 1, discount=0.99)
    buffer = make_replay_buffer(60, slice_len=3, batch_size=4)
    buffer.extend(data)
    loop_cfg = OnlineLoopConfig(60, 2, 500, seed_steps=0, pretrain_updates=0)
    loop = OnlineLoop(
        None, None, None, buffer, updater, None, tmp_path, loop_cfg, {"recipe": "tdmpc"}
    )
    loop.state.agent_steps = 60
    loop.save()
    return tmp_path, updater


@pytest.fixture
def probe_script(monkeypatch):
    from benchmarks import pixel_representation

    yield pixel_representation


def test_probe_measures_the_checkpoints_encoder(pixel_run, probe_script, tmp_path):
    run, updater = pixel_run
    results = tmp_path / "probe.json"
    probe_script.main(["--run", str(run), "--results", str(results)])
    (row,) = json.loads(results.read_text())["runs"]
    assert row["mode"] == "checkpoint" and row["env_steps"] == 120 and row["frames"] == 12
    data = read_buffer(load_checkpoint(run, {})["replay_buffer"])
    encoder = updater.loss.world_model.encoder.module.eval()
    with torch.no_grad():
        latent = encoder(data["next", "pixels"][::5])
    assert row["curve"][0]["latent_spread"] == pytest.approx(float(latent_spread(latent)))
    assert "| checkpoint | - | - | 0 |" in results.with_suffix(".md").read_text()


def test_probe_trains_a_fresh_model_on_the_buffer_and_rejects_bad_input(
    pixel_run, probe_script, tmp_path
):
    run, _ = pixel_run
    results = tmp_path / "probe.json"
    args = ["--run", str(run), "--train", "4", "--every", "2", "--results", str(results)]
    probe_script.main([*args, "--extra", "loss.consistency_coef=2"])
    probe_script.main([*args, "--conv-init", "torch"])
    rows = json.loads(results.read_text())["runs"]
    assert [r["conv_init"] for r in rows] == ["orthogonal", "torch"]
    assert rows[0]["extra"] == "loss.consistency_coef=2"
    assert [p["update"] for p in rows[0]["curve"]] == [0, 2, 4]
    assert all(p["consistency"] >= 0 for p in rows[0]["curve"][1:])
    assert rows[0]["curve"][0]["conv_spread"] != rows[1]["curve"][0]["conv_spread"]
    with pytest.raises(Exception, match="not_a_key"):
        probe_script.main([*args, "--extra", "optim.not_a_key=1"])
    with pytest.raises(SystemExit):
        probe_script.main(["--run", str(run), "--conv-init", "torch"])
