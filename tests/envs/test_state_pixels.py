"""make_env(obs_type="state+pixels"): the state vector and a dm_control camera's stacked frames
in one TensorDict, rendered once per agent step; quadruped's egocentric camera by default."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch

from tcwm_rl.envs import OBS_TYPES, make_env

SIZE = 32


def _actions(env, steps: int, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(steps, *env.action_spec.shape, generator=generator) * 2 - 1


def _run(env, actions: torch.Tensor):
    """The rollout of ``actions`` from a reset ([T])."""
    it = iter(actions)
    return env.rollout(len(actions), policy=lambda td: td.set("action", next(it)))


@pytest.fixture(scope="module")
def quadruped():
    return make_env("dmc/quadruped-walk", obs_type="state+pixels", image_size=SIZE, seed=0)


def test_state_pixels_is_an_obs_type():
    assert "state+pixels" in OBS_TYPES


def test_keys_shapes_dtypes_and_stacking(quadruped):
    td = _run(quadruped, _actions(quadruped, 4))
    for where in (td, td["next"]):
        assert where["observation"].dtype == torch.float32
        assert where["observation"].shape == (4, 78)
        assert where["pixels"].dtype == torch.uint8
        assert where["pixels"].shape == (4, 9, SIZE, SIZE)
    spec = quadruped.observation_spec
    assert spec["observation"].shape == (78,) and spec["pixels"].shape == (9, SIZE, SIZE)
    assert spec["pixels"].dtype == torch.uint8
    # frame stacking as obs_type="pixels": newest frame last, shifted by one frame per step
    assert torch.equal(td["next", "pixels"][0, :6], td["pixels"][0, 3:])
    assert torch.equal(td["pixels"][1], td["next", "pixels"][0])
    assert torch.equal(td["pixels"][0, :3], td["pixels"][0, 6:])  # reset: the reset frame
    # the state vector is not stacked: the next step's observation is the next root's
    assert torch.equal(td["observation"][1], td["next", "observation"][0])


def test_state_is_the_state_modes_vector():
    """Same seed, same actions: the state vector of state+pixels is obs_type="state"'s."""
    fused = make_env("dmc/cartpole-swingup", obs_type="state+pixels", image_size=SIZE, seed=3)
    state = make_env("dmc/cartpole-swingup", obs_type="state", seed=3)
    actions = _actions(state, 5)
    a, b = _run(fused, actions), _run(state, actions)
    assert torch.equal(a["next", "observation"], b["next", "observation"])
    assert torch.equal(a["next", "reward"], b["next", "reward"])


def test_egocentric_camera_renders_a_view_that_moves_with_the_body(quadruped):
    td = _run(quadruped, _actions(quadruped, 12, seed=1))
    newest = td["next", "pixels"][:, 6:].float()  # [T, 3, H, W]
    assert newest.std() > 10  # not blank
    assert (newest[1:] - newest[:-1]).abs().mean(dim=(1, 2, 3)).min() > 0.5  # it moves
    physics = quadruped.base_env.physics
    frame = torch.as_tensor(physics.render(SIZE, SIZE, camera_id="egocentric").copy())
    assert torch.equal(td["next", "pixels"][-1, 6:], frame.permute(2, 0, 1))
    assert not torch.equal(frame, torch.as_tensor(physics.render(SIZE, SIZE, camera_id=2).copy()))


@pytest.mark.parametrize(
    "name, camera, used",
    [
        ("dmc/quadruped-walk", None, "egocentric"),  # state+pixels' default for quadruped
        ("dmc/cartpole-swingup", None, 0),  # elsewhere obs_type="pixels"'s camera
        ("dmc/cartpole-swingup", "lookatcart", "lookatcart"),  # by name
        ("dmc/quadruped-walk", 1, 1),  # by index
    ],
)
def test_camera_rendered_once_per_agent_step(name, camera, used):
    env = make_env(name, obs_type="state+pixels", image_size=SIZE, action_repeat=4, camera=camera)
    physics = env.base_env.physics
    calls = []
    original = physics.render

    def counting_render(*args, **kwargs):
        calls.append(kwargs)
        return original(*args, **kwargs)

    physics.render = counting_render
    try:
        env.rollout(3)
    finally:
        del physics.render
    assert len(calls) == 1 + 3  # reset + one per agent step (not 4 per step)
    assert {c["camera_id"] for c in calls} == {used}
    assert calls[0]["height"] == calls[0]["width"] == SIZE


def test_the_pixels_mode_keeps_its_quadruped_camera():
    env = make_env("dmc/quadruped-walk", obs_type="pixels", image_size=SIZE)
    frame = env.reset()["pixels"][-3:]
    physics = env.base_env.physics
    assert torch.equal(
        frame, torch.as_tensor(physics.render(SIZE, SIZE, camera_id=2).copy()).permute(2, 0, 1)
    )


@pytest.mark.parametrize(
    "name, kwargs, match",
    [
        ("Pendulum-v1", {}, r"valid families \['dmc'\]"),
        ("mw/reach-v3", {}, r"valid families \['dmc'\].*'mw'"),
        ("dmc/cartpole-swingup", {"camera": "egocentric"}, r"0: 'fixed', 1: 'lookatcart'"),
        ("dmc/cartpole-swingup", {"camera": 2}, r"Unknown camera 2 .*'cartpole'"),
    ],
)
def test_bad_state_pixels_envs_and_cameras_raise(name, kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_env(name, obs_type="state+pixels", image_size=SIZE, **kwargs)


def test_a_camera_needs_a_pixel_observation():
    with pytest.raises(ValueError, match="camera='lookatcart' picks the pixel observation"):
        make_env("dmc/cartpole-swingup", obs_type="state", camera="lookatcart")
