"""Tests for tcwm_rl.envs.make_env (dm_control, Meta-World, gymnasium)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import functools

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from tcwm_rl.envs import (
    ENV_FAMILIES,
    get_action_repeat,
    get_max_episode_steps,
    make_env,
)
from tcwm_rl.envs.gym import repeat_action, resize_frame


def _step(env, td, action):
    td = td.clone(False)
    td["action"] = torch.as_tensor(action, dtype=torch.float32).reshape(env.action_spec.shape)
    return env.step(td)


def _assert_common(td, action_dim):
    """Keys/dtypes/shapes shared by every family, on a rollout of shape [T]."""
    T = td.shape[0]
    assert td["action"].dtype == torch.float32 and td["action"].shape == (T, action_dim)
    assert td["next", "reward"].dtype == torch.float32
    assert td["next", "reward"].shape == (T, 1)
    for key in ("done", "terminated", "truncated"):
        assert td["next", key].dtype == torch.bool and td["next", key].shape == (T, 1)
    assert td["is_init"].dtype == torch.bool and td["is_init"].shape == (T, 1)


# ----------------------------------------------------------------------------- dmc


@pytest.fixture(scope="module")
def dmc_state():
    return make_env("dmc/cartpole-swingup", seed=0)


def test_dmc_state_keys_shapes(dmc_state):
    env = dmc_state
    assert env.action_spec.dtype == torch.float32
    assert torch.equal(env.action_spec.space.low, -torch.ones(1))
    assert torch.equal(env.action_spec.space.high, torch.ones(1))
    td = env.rollout(5)
    _assert_common(td, 1)
    # cartpole: position (3) + velocity (2), flattened
    assert td["observation"].dtype == torch.float32 and td["observation"].shape == (5, 5)
    assert td["next", "observation"].shape == (5, 5)
    assert "pixels" not in td.keys() and "pixels" not in td["next"].keys()  # noqa: SIM118 (TensorDict has no `in`)
    assert get_action_repeat(env) == env.action_repeat == 2
    assert get_max_episode_steps(env) == env.max_episode_steps == 500


def test_dmc_domain_with_underscore():
    env = make_env("dmc/ball_in_cup-catch")
    td = env.rollout(2)
    # ball_in_cup: position (4) + velocity (4)
    assert td["observation"].shape == (2, 8)
    assert env.action_spec.shape == (2,)


def test_dmc_state_dict_with_scalar_entry():
    # walker has a scalar "height" entry: 14 + 1 + 9
    env = make_env("dmc/walker-walk")
    assert env.rollout(2)["observation"].shape == (2, 24)


def test_dmc_episode_truncated_not_terminated(dmc_state):
    td = dmc_state.rollout(1000)  # breaks at the first done
    assert td.shape == (500,)  # 1000 physics steps / action repeat 2
    assert td["next", "truncated"][-1].item() and td["next", "done"][-1].item()
    assert not td["next", "terminated"].any()
    assert not td["next", "done"][:-1].any()


def _raw_dmc(domain, task, seed):
    from dm_control import suite

    raw = suite.load(domain, task, task_kwargs={"random": seed})
    # make_env(seed=...) == env.set_seed(seed): a fresh RandomState, then one reset
    raw.task._random = np.random.RandomState(seed)
    raw.reset()
    return raw


def _flat(obs):
    return np.concatenate([np.asarray(v, dtype=np.float32).reshape(-1) for v in obs.values()])


@pytest.mark.parametrize("repeat", [1, 3])
def test_dmc_action_repeat_sums_rewards(repeat):
    seed = 5
    env = make_env("dmc/cartpole-swingup", action_repeat=repeat, seed=seed)
    raw = _raw_dmc("cartpole", "swingup", seed)
    td = env.reset()
    np.testing.assert_allclose(td["observation"].numpy(), _flat(raw.reset().observation))
    rng = np.random.default_rng(0)
    for _ in range(10):
        a = rng.uniform(-1, 1, size=(1,))
        out = _step(env, td, a)
        expected = 0.0
        for _ in range(repeat):
            ts = raw.step(a.astype(np.float32))
            expected += ts.reward
        np.testing.assert_allclose(out["next", "reward"].item(), expected, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(
            out["next", "observation"].numpy(), _flat(ts.observation), rtol=1e-5, atol=1e-5
        )
        td = out["next"]
    assert get_max_episode_steps(env) == -(-1000 // repeat)


def test_dmc_seed_reproducible():
    a = make_env("dmc/reacher-easy", seed=1)
    b = make_env("dmc/reacher-easy", seed=1)
    c = make_env("dmc/reacher-easy", seed=2)
    obs_a, obs_b, obs_c = (e.reset()["observation"] for e in (a, b, c))
    assert torch.equal(obs_a, obs_b)
    assert not torch.equal(obs_a, obs_c)
    c.set_seed(1)  # set_seed does what the seed argument does
    a.set_seed(1)
    assert torch.equal(a.reset()["observation"], c.reset()["observation"])


@pytest.fixture(scope="module")
def dmc_pixels():
    return make_env("dmc/cartpole-swingup", obs_type="pixels", image_size=64, frame_stack=3)


def test_dmc_pixels_keys_shapes(dmc_pixels):
    td = dmc_pixels.rollout(4)
    _assert_common(td, 1)
    assert td["pixels"].dtype == torch.uint8
    assert td["pixels"].shape == (4, 9, 64, 64)
    assert td["next", "pixels"].shape == (4, 9, 64, 64)
    assert "observation" not in td.keys() and "observation" not in td["next"].keys()  # noqa: SIM118 (TensorDict has no `in`)
    spec = dmc_pixels.observation_spec["pixels"]
    assert spec.shape == (9, 64, 64) and spec.dtype == torch.uint8
    # frame stacking: newest frame last, shifted by one frame each step
    assert torch.equal(td["next", "pixels"][0, :6], td["pixels"][0, 3:])
    assert torch.equal(td["pixels"][1], td["next", "pixels"][0])
    # at reset all stacked frames are the reset frame
    assert torch.equal(td["pixels"][0, :3], td["pixels"][0, 6:])
    # pixels change between steps and are not blank
    frames = td["next", "pixels"][:, 6:].float()
    assert (frames[1:] - frames[:-1]).abs().sum(dim=(1, 2, 3)).min() > 0
    assert frames.std() > 10


@pytest.mark.parametrize(
    "kwargs, camera, size",
    [
        ({"obs_type": "pixels", "image_size": 32}, 0, 32),  # the observation: TD-MPC2's camera
        ({"record_pixels": True, "image_size": 32, "video_size": 40}, "lookatcart", 40),  # video
    ],
)
def test_dmc_pixels_rendered_once_per_agent_step(kwargs, camera, size):
    env = make_env("dmc/cartpole-swingup", action_repeat=4, **kwargs)
    physics = env.base_env.physics
    calls = []
    original = physics.render

    def counting_render(*args, **kwargs):
        calls.append(kwargs)
        return original(*args, **kwargs)

    physics.render = counting_render
    try:
        td = env.rollout(3)
    finally:
        del physics.render
    assert td["pixels"].shape[-2:] == (size, size)
    assert len(calls) == 1 + 3  # reset + one per agent step (not 4 per step)
    assert calls[0]["camera_id"] == camera and calls[0]["height"] == calls[0]["width"] == size


def test_dmc_record_pixels_state():
    env = make_env("dmc/cartpole-swingup", record_pixels=True, image_size=48)
    td = env.rollout(3)
    assert td["observation"].shape == (3, 5) and td["observation"].dtype == torch.float32
    # one frame (no stack) at video_size's default 256 px, whatever the image_size
    assert td["next", "pixels"].shape == (3, 3, 256, 256)
    assert td["next", "pixels"].dtype == torch.uint8


def _body_columns(frame: np.ndarray) -> np.ndarray:
    """Column of every pixel of cartpole's orange cart and pole in ``frame [H, W, 3]``
    (the floor, rails and sky are blue)."""
    rgb = frame.astype(int)
    return np.nonzero((rgb[..., 0] > 100) & (rgb[..., 0] > rgb[..., 2] + 60))[1]


def test_dmc_video_camera_keeps_the_cart_in_frame():
    """Drive the cart to the end of its rail: camera 0 sees it at the frame's edge, the
    video camera in the middle half of the frame."""
    size = 64
    env = make_env("dmc/cartpole-swingup", record_pixels=True, video_size=size, seed=0)
    td = env.reset()
    while td["observation"][0] < 1.6:  # cart position; the rail ends at 1.8
        td = _step(env, td, [1.0])["next"]
    video = _body_columns(td["pixels"].permute(1, 2, 0).numpy())
    fixed = _body_columns(env.base_env.physics.render(size, size, camera_id=0))
    assert fixed.max() == size - 1  # clipped by camera 0's frame
    assert len(video) > 50 and size / 4 < video.mean() < 3 * size / 4


def test_is_init_only_at_reset(dmc_state):
    td = dmc_state.rollout(6)
    assert td["is_init"][:, 0].tolist() == [True] + [False] * 5
    assert not td["next", "is_init"].any()


# ----------------------------------------------------------------------------- mw
# (Meta-World's own tests: tests/envs/test_metaworld.py)


@pytest.fixture(scope="module")
def mw_state():
    return make_env("mw/reach-v3", seed=0)


def test_mixed_renderers_in_one_process():
    """dm_control and gymnasium/Meta-World renderers must not corrupt each other's frames."""

    def reset_frame(env):
        env.set_seed(0)
        return env.reset()["pixels"][-3:].clone()

    dmc = make_env("dmc/cartpole-swingup", obs_type="pixels", image_size=32)
    dmc_ref = reset_frame(dmc)
    mw = make_env("mw/reach-v3", obs_type="pixels", image_size=32)
    mw_ref = reset_frame(mw)
    assert torch.equal(reset_frame(dmc), dmc_ref)
    assert torch.equal(reset_frame(mw), mw_ref)
    assert torch.equal(reset_frame(dmc), dmc_ref)
    # Meta-World's corner cameras render upside down; we flip it: in the left half (the arm
    # is on the right) the grey background is at the top, the brown table at the bottom
    red_minus_blue = (mw_ref[0].float() - mw_ref[2].float())[:, :16]
    assert red_minus_blue[-4:].mean() > 20 + red_minus_blue[:4].mean()


def test_repeat_action_success_any_substep():
    class Fake(gym.Env):
        """Reward t at step t; success only at step ``success_at``; truncated at step 5."""

        observation_space = gym.spaces.Box(-1, 1, (1,), np.float32)
        action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

        def reset(self, *, seed=None, options=None):
            self.t, self.success_at = 0, (options or {}).get("success_at", 2)
            return np.zeros(1, np.float32), {}

        def step(self, action):
            self.t += 1
            info = {"success": float(self.t == self.success_at)}
            return np.zeros(1, np.float32), float(self.t), False, self.t >= 5, info

    env = repeat_action(Fake(), 3)
    assert isinstance(env, gym.wrappers.RepeatAction)
    env.reset()
    _, r, _, trunc, info = env.step(np.zeros(1))
    assert r == 1 + 2 + 3 and info["success"] is True and not trunc  # sub-step 2 of 3
    _, r, _, trunc, info = env.step(np.zeros(1))
    assert r == 4 + 5 and info["success"] is False and trunc  # stops at truncation
    # the episode ended after 2 sub-steps: the next one's agent steps start afresh
    env.reset(options={"success_at": 1})
    assert env.step(np.zeros(1))[-1]["success"] is True  # sub-step 1 of 3
    last = repeat_action(Fake(), 3, success_over_repeats=False)  # the last sub-step's success
    last.reset(options={"success_at": 3})
    assert last.step(np.zeros(1))[-1]["success"] == 1.0
    last.reset(options={"success_at": 2})
    assert last.step(np.zeros(1))[-1]["success"] == 0.0


# ----------------------------------------------------------------------------- gym


@pytest.fixture(scope="module")
def pendulum():
    return make_env("Pendulum-v1", seed=0)


def test_gym_pendulum_keys_and_action_bounds(pendulum):
    env = pendulum
    assert torch.equal(env.action_spec.space.low, -torch.ones(1))
    assert torch.equal(env.action_spec.space.high, torch.ones(1))
    td = env.rollout(4)
    _assert_common(td, 1)
    assert td["observation"].shape == (4, 3) and td["observation"].dtype == torch.float32
    unwrapped = env.base_env.unwrapped
    td = env.reset()
    for a, native in ((1.0, 2.0), (-1.0, -2.0), (0.25, 0.5)):
        _step(env, td, [a])
        assert unwrapped.last_u == pytest.approx(native)
    assert get_max_episode_steps(env) == 100  # 200-step TimeLimit / 2


def test_gym_action_repeat_sums_rewards():
    seed = 7
    env = make_env("Pendulum-v1", action_repeat=2, seed=seed)
    assert env.base_env.num_repeats == 2  # gymnasium's RepeatAction
    raw = gym.make("Pendulum-v1")
    raw.reset(seed=seed)  # what env.set_seed(seed) does
    td = env.reset()
    obs, _ = raw.reset()
    np.testing.assert_allclose(td["observation"].numpy(), obs, rtol=1e-6)
    for a in np.linspace(-1, 1, 7):
        out = _step(env, td, [a])
        expected = sum(raw.step(np.array([2.0 * a], np.float32))[1] for _ in range(2))
        np.testing.assert_allclose(out["next", "reward"].item(), expected, rtol=1e-5)
        td = out["next"]


def test_gym_is_init_after_auto_reset(pendulum):
    td = pendulum.rollout(150, break_when_any_done=False)
    init = td["is_init"][:, 0]
    assert init.nonzero().flatten().tolist() == [0, 100]
    assert td["next", "truncated"][99].item() and not td["next", "terminated"].any()


def test_gym_pixels_mujoco():
    env = make_env("InvertedPendulum-v5", obs_type="pixels", image_size=32, frame_stack=2)
    td = env.rollout(2)
    assert td["pixels"].shape == (2, 6, 32, 32) and td["pixels"].dtype == torch.uint8
    # native bounds [-3, 3] rescaled
    assert torch.equal(env.action_spec.space.high, torch.ones(1))


def test_resize_frame():
    frame = np.zeros((100, 50, 3), np.uint8)
    frame[:, :25] = 255
    out = resize_frame(frame, 16)
    assert out.shape == (16, 16, 3) and out.dtype == np.uint8
    assert out[:, 0].min() == 255 and out[:, -1].max() == 0


# ----------------------------------------------------------------------------- misc


def test_collector(dmc_state):
    from torchrl.collectors import Collector
    from torchrl.modules import RandomPolicy

    collector = Collector(
        dmc_state, RandomPolicy(dmc_state.action_spec), frames_per_batch=20, total_frames=40
    )
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    assert batches[0]["observation"].shape == (20, 5)
    assert batches[0]["next", "reward"].dtype == torch.float32


def test_serial_env_helpers():
    from torchrl.envs import SerialEnv

    env = SerialEnv(2, functools.partial(make_env, "Pendulum-v1", action_repeat=4))
    assert get_max_episode_steps(env) == 50 and get_action_repeat(env) == 4
    assert env.rollout(2)["observation"].shape == (2, 2, 3)
    env.close()


def test_env_families():
    assert set(ENV_FAMILIES) == {"dmc", "mw", "gym"}
    assert make_env("gym/Pendulum-v1").rollout(1)["observation"].shape == (1, 3)


@pytest.mark.parametrize(
    "name, bad, listed",
    [
        ("dcm/cartpole-swingup", "'dcm'", "'dmc'"),  # unknown family
        ("dmc/cartpol-swingup", "'cartpol'", "'cartpole'"),  # unknown domain
        ("dmc/cartpole-swingdown", "'swingdown'", "'swingup'"),  # unknown task
        ("dmc/cartpole", "''", "'swingup'"),  # missing task
        ("mw/reach-v2", "'reach-v2'", "'reach-v3'"),  # unknown Meta-World task
        ("Pendulum-v9", "'Pendulum-v9'", "Pendulum-v1"),  # unknown gymnasium id
    ],
)
def test_unknown_names_raise(name, bad, listed):
    with pytest.raises(ValueError) as err:
        make_env(name)
    msg = str(err.value)
    assert bad in msg and listed in msg, msg


def test_unknown_obs_type_raises():
    with pytest.raises(ValueError, match=r"'rgb'.*'state', 'pixels'"):
        make_env("dmc/cartpole-swingup", obs_type="rgb")


@pytest.mark.parametrize("kwarg", ["action_repeat", "frame_stack", "image_size", "video_size"])
def test_bad_ints_raise(kwarg):
    with pytest.raises(ValueError, match=kwarg):
        make_env("Pendulum-v1", **{kwarg: 0})


def test_td_keys_identical_across_families(dmc_state, mw_state, pendulum):
    keys = []
    for env in (dmc_state, mw_state, pendulum):
        td = env.rollout(2)
        keys.append(set(td.exclude("success", ("next", "success")).keys(True, True)))
    assert keys[0] == keys[1] == keys[2]
    assert isinstance(td, TensorDict)
