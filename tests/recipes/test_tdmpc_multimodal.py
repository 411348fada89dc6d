"""obs=state+pixels in the tdmpc recipe, both methods: the encoder fuses the state vector and
the camera's frames, the buffer holds both, the planner acts on both, a checkpoint resumes."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch

from tcwm_rl.loops import load_checkpoint
from tcwm_rl.modules.encoders import SumFusedEncoder
from tcwm_rl.recipes import tdmpc
from tcwm_rl.recipes.config import ConfigError, compose_config
from tcwm_rl.recipes.validation import validate_config

# TD-MPC's pixel encoder needs frames of >= 39 px. Rendering dominates on CPU (~20 ms a
# frame): 20 agent steps per episode at repeat 50, 20 seed steps.
MULTIMODAL = [
    "env=dmc/cartpole-swingup",
    "obs=state+pixels",
    "image_size=40",
    "frame_stack=2",
    "action_repeat=50",
    "model.num_channels=8",
    "train.frames_per_batch=4",
    "train.seed_steps=20",
    "train.pretrain_updates=3",
    "train.eval_every=30",
]


def _cfg(tdmpc_tiny, method, out, *extra):
    overrides = [*tdmpc_tiny, f"method={method}", *MULTIMODAL, f"output_dir={out}", *extra]
    return compose_config(tdmpc.CONFIG_DIR, overrides=overrides)


@pytest.mark.parametrize("method", ["tdmpc2", "tdmpc"])
def test_state_pixels_run_collects_updates_plans_and_resumes(method, tmp_path, tdmpc_tiny):
    evals = tdmpc.run(_cfg(tdmpc_tiny, method, tmp_path, "steps=30"))
    assert [e["agent_steps"] for e in evals] == [30]
    meta = {"recipe": "tdmpc", "obs": "state+pixels"}
    saved = load_checkpoint(tmp_path, meta)
    assert saved["updater"]["num_updates"] > 3  # the pretraining updates and one per step after
    from tcwm_rl.data import read_buffer

    stored = read_buffer(saved["replay_buffer"])
    assert stored["observation"].shape == (30, 5) and stored["observation"].dtype == torch.float32
    assert stored["pixels"].shape == (30, 6, 40, 40) and stored["pixels"].dtype == torch.uint8
    assert stored["next", "pixels"].shape == (30, 6, 40, 40)
    assert stored["next", "observation"].shape == (30, 5)

    resumed = _cfg(tdmpc_tiny, method, tmp_path, "steps=36", "resume=true")
    loop = tdmpc.build(resumed)
    world_model = loop.updater.loss.world_model
    assert isinstance(world_model.encoder.module, SumFusedEncoder)
    assert list(world_model.encoder.in_keys) == ["observation", "pixels"]
    assert list(loop.policy.in_keys)[:2] == ["observation", "pixels"]
    # the planner acts on a fresh observation of both keys
    loop.policy.eval()
    with torch.no_grad():
        action = loop.policy(loop.eval_env.reset())["action"]
    assert action.shape == (1,) and action.abs().max() <= 1
    evals = loop.run(resume=True)
    after = load_checkpoint(tmp_path, meta)
    assert after["loop"]["agent_steps"] == 36 and evals[-1]["agent_steps"] == 36
    assert after["updater"]["num_updates"] > saved["updater"]["num_updates"]
    assert read_buffer(after["replay_buffer"])["pixels"].shape == (36, 6, 40, 40)


def test_state_pixels_video_env_keeps_both_keys_and_a_large_frame():
    from tcwm_rl.loops.video import VIDEO_KEY, make_video_env

    env = make_video_env(
        "dmc/cartpole-swingup", obs_type="state+pixels", image_size=40, video_size=80,
        seed=0, frame_stack=2, action_repeat=50, camera="lookatcart",
    )  # fmt: skip
    td = env.rollout(2)
    assert td["next", "observation"].shape == (2, 5)
    assert td["next", "pixels"].shape == (2, 6, 40, 40)  # the policy's frames
    assert td["next", VIDEO_KEY].shape == (2, 3, 80, 80)  # the observation's camera, large


def test_state_pixels_consistency_coef_auto_is_the_pixel_one(tdmpc_tiny, tmp_path):
    cfg = _cfg(tdmpc_tiny, "tdmpc2", tmp_path)
    shapes = {"observation": (5,), "pixels": (6, 40, 40)}
    updater = tdmpc.build_updater(cfg, shapes, 1, 0.99)
    assert updater.loss.consistency_coef == 2.0  # model=cpu with pixels: TD-MPC1's


@pytest.mark.parametrize(
    "env, match",
    [
        ("Pendulum-v1", r"'state\+pixels'.*valid families \['dmc'\].*'gym'"),
        ("mw/reach-v3", r"'state\+pixels'.*valid families \['dmc'\].*'mw'"),
    ],
)
def test_state_pixels_outside_dm_control_is_a_named_error(env, match, tdmpc_tiny, tmp_path):
    cfg = _cfg(tdmpc_tiny, "tdmpc2", tmp_path, f"env={env}")
    with pytest.raises(ValueError, match=match):
        tdmpc.run(cfg)
    assert not (tmp_path / "config.yaml").exists()


def test_camera_key(tdmpc_tiny, tmp_path):
    for good in ("camera=lookatcart", "camera=1"):
        validate_config(_cfg(tdmpc_tiny, "tdmpc2", tmp_path, good), "tdmpc")
    with pytest.raises(ConfigError, match="camera must be null or a camera name or an index"):
        validate_config(_cfg(tdmpc_tiny, "tdmpc2", tmp_path, "camera=-1"), "tdmpc")
    with pytest.raises(ValueError, match="Unknown camera 'egocentric' for dm_control domain"):
        tdmpc.build(_cfg(tdmpc_tiny, "tdmpc2", tmp_path, "camera=egocentric"))
