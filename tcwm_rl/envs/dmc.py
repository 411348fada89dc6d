"""DeepMind Control suite environments (``dmc/<domain>-<task>``).

The suite env is wrapped at the ``dm_env`` level, *below* TorchRL, so that

* action repeat steps the physics ``action_repeat`` times, sums the rewards and
  stops early on the last time step of an episode (``ActionRepeat``);
* the dict of state observations becomes one flat float32 vector
  (``FlattenObservation``);
* pixels (``dm_control.suite.wrappers.pixels.Wrapper``, added by
  ``DMControlWrapper(from_pixels=True)``) are rendered once per *agent* step, not
  once per physics sub-step as TorchRL's ``frame_skip`` would do.
"""

from __future__ import annotations

import collections
import math
from typing import Any

import dm_env
import numpy as np
from dm_env import specs
from torchrl.envs.libs.dm_control import DMControlWrapper

from tcwm_rl.envs.rendering import keep_egl_display_at_exit, use_small_shadow_map

# Physics (control) steps per episode for tasks without a time limit (lqr-*);
# every other suite task already has 1000.
DEFAULT_EPISODE_STEPS = 1000

# Camera of the pixel observation (TD-MPC2's); the default camera of quadruped looks at the floor.
_CAMERA_IDS = {"quadruped": 2}
# Camera of the state+pixels observation where it differs from the pixels one: quadruped's
# egocentric camera (on the torso, looking ahead: what the body's proprioception cannot tell).
STATE_PIXELS_CAMERAS: dict[str, int | str] = {"quadruped": "egocentric"}
# Camera of ``record_pixels`` videos where it differs from the observation's: cartpole's camera
# 0 is fixed and the cart drives out of its view, "lookatcart" turns to follow the cart. The
# walking domains' camera 0 already tracks the body (mode trackcom); the other domains' bodies
# have a fixed base or stay in a small arena.
VIDEO_CAMERAS: dict[str, int | str] = {"cartpole": "lookatcart"}


def _patch_quadruped_for_numpy2() -> None:
    """dm_control 1.0.28's quadruped calls ``np.in1d``, removed in numpy 2.4.

    Replaces only ``quadruped.Physics._get_sensor_names`` with the same code using
    ``np.isin`` (identical for the 1-D arrays involved); no-op on older numpy.
    """
    if hasattr(np, "in1d"):
        return
    from dm_control.suite import quadruped

    if getattr(quadruped.Physics._get_sensor_names, "_tcwm_patched", False):
        return

    def _get_sensor_names(self, *sensor_types):
        try:
            sensor_names = self._sensor_types_to_names[sensor_types]
        except KeyError:
            [sensor_ids] = np.where(np.isin(self.model.sensor_type, sensor_types))
            sensor_names = [self.model.id2name(s_id, "sensor") for s_id in sensor_ids]
            self._sensor_types_to_names[sensor_types] = sensor_names
        return sensor_names

    _get_sensor_names._tcwm_patched = True
    quadruped.Physics._get_sensor_names = _get_sensor_names


def dmc_tasks() -> list[str]:
    """All ``"<domain>-<task>"`` names of the dm_control suite (``suite.ALL_TASKS``)."""
    from dm_control import suite

    return [f"{domain}-{task}" for domain, task in suite.ALL_TASKS]


def parse_dmc_name(domain_task: str) -> tuple[str, str]:
    """Split ``"<domain>-<task>"`` on the first ``-`` and validate it against the suite.

    Domain and task names may contain underscores (``ball_in_cup-catch``,
    ``cartpole-swingup_sparse``) but no ``-``.

    Args:
        domain_task: the name ``"<domain>-<task>"``.

    Returns:
        ``(domain, task)``.

    Raises:
        ValueError: naming the bad domain or task and listing the valid ones.
    """
    from dm_control import suite

    domain, sep, task = domain_task.partition("-")
    domains = sorted({d for d, _ in suite.ALL_TASKS})
    if domain not in domains:
        raise ValueError(
            f"Unknown dm_control domain {domain!r} (from {'dmc/' + domain_task!r}). "
            f"Valid domains: {domains}. Valid names: "
            f"{['dmc/' + t for t in dmc_tasks()]}"
        )
    tasks = [t for d, t in suite.ALL_TASKS if d == domain]
    if not sep or task not in tasks:
        raise ValueError(
            f"Unknown dm_control task {task!r} for domain {domain!r} "
            f"(from {'dmc/' + domain_task!r}). Valid tasks for {domain!r}: {tasks}. "
            f"Valid names: {['dmc/' + t for t in dmc_tasks()]}"
        )
    return domain, task


def default_camera(domain: str, obs_type: str) -> int | str:
    """The pixel observation's camera of ``domain`` when none is asked for.

    Args:
        domain: the dm_control domain.
        obs_type: ``"pixels"`` or ``"state+pixels"``.

    Returns:
        The camera's index or name.
    """
    camera = _CAMERA_IDS.get(domain, 0)
    return STATE_PIXELS_CAMERAS.get(domain, camera) if obs_type == "state+pixels" else camera


def check_camera(physics: Any, domain: str, camera: int | str) -> int | str:
    """``camera`` if the domain's model has it: a camera name or an index into its cameras.

    Args:
        physics: the task's physics (its ``model`` lists the cameras).
        domain: the dm_control domain, for the message.
        camera: a camera name or index.

    Returns:
        ``camera``.

    Raises:
        ValueError: naming the camera and the domain's cameras (names and indices).
    """
    model = physics.model
    names = [model.id2name(i, "camera") for i in range(model.ncam)]
    is_index = isinstance(camera, int) and not isinstance(camera, bool)
    if (is_index and 0 <= camera < model.ncam) or (isinstance(camera, str) and camera in names):
        return camera
    cameras = ", ".join(f"{i}: {name!r}" for i, name in enumerate(names))
    raise ValueError(
        f"Unknown camera {camera!r} for dm_control domain {domain!r}; its cameras (index: "
        f"name) are {cameras}."
    )


class _DmEnvWrapper(dm_env.Environment):
    """Base ``dm_env`` wrapper: forwards everything (``physics``, ``task``, ...) to ``env``."""

    def __init__(self, env: dm_env.Environment):
        self._env = env

    def reset(self) -> dm_env.TimeStep:
        return self._env.reset()

    def step(self, action: np.ndarray) -> dm_env.TimeStep:
        return self._env.step(action)

    def observation_spec(self) -> Any:
        return self._env.observation_spec()

    def action_spec(self) -> Any:
        return self._env.action_spec()

    def reward_spec(self) -> Any:
        return self._env.reward_spec()

    def discount_spec(self) -> Any:
        return self._env.discount_spec()

    def close(self) -> None:
        self._env.close()

    def __getattr__(self, name: str) -> Any:
        # only called when normal lookup fails; guard against recursion before
        # ``_env`` is set (e.g. while unpickling).
        if name == "_env":
            raise AttributeError(name)
        return getattr(self._env, name)


class ActionRepeat(_DmEnvWrapper):
    """Repeats each action ``repeat`` times on a ``dm_env`` environment.

    Rewards are summed, discounts multiplied, and the loop stops at the first
    ``LAST`` time step (so a time limit of 1000 physics steps gives 500 agent steps
    at ``repeat=2``). Only the final observation is returned.

    Not gymnasium's ``RepeatAction``: this is a ``dm_env`` (time steps with discounts), below
    dm_control's pixel wrapper so that only the last sub-step is rendered.

    Args:
        env: the ``dm_env`` environment to wrap.
        repeat: physics steps per agent step.

    Raises:
        ValueError: if ``repeat`` < 1.
    """

    def __init__(self, env: dm_env.Environment, repeat: int):
        super().__init__(env)
        if repeat < 1:
            raise ValueError(f"action_repeat must be >= 1, got {repeat}")
        self._repeat = int(repeat)

    def step(self, action: np.ndarray) -> dm_env.TimeStep:
        reward = 0.0
        discount = 1.0
        time_step = None
        for _ in range(self._repeat):
            time_step = self._env.step(action)
            if time_step.first():  # the inner env auto-reset: nothing to sum
                return time_step
            reward += time_step.reward or 0.0
            discount *= time_step.discount if time_step.discount is not None else 1.0
            if time_step.last():
                break
        return time_step._replace(reward=reward, discount=discount)


class FlattenObservation(_DmEnvWrapper):
    """Concatenates the observation dict into one float32 vector under ``key``.

    The order is the (fixed) order of the env's ``observation_spec()`` dict;
    scalars become one entry each.

    Args:
        env: the ``dm_env`` environment to wrap.
        key: the observation key of the flat vector.
    """

    def __init__(self, env: dm_env.Environment, key: str = "observation"):
        super().__init__(env)
        self._key = key
        spec = env.observation_spec()
        self._keys = list(spec.keys())
        dim = sum(int(np.prod(s.shape)) for s in spec.values())
        self._spec = collections.OrderedDict(
            [(key, specs.Array(shape=(dim,), dtype=np.float32, name=key))]
        )

    def _flatten(self, time_step: dm_env.TimeStep) -> dm_env.TimeStep:
        obs = time_step.observation
        flat = np.concatenate(
            [np.asarray(obs[k], dtype=np.float32).reshape(-1) for k in self._keys]
        )
        return time_step._replace(observation=collections.OrderedDict([(self._key, flat)]))

    def reset(self) -> dm_env.TimeStep:
        return self._flatten(self._env.reset())

    def step(self, action: np.ndarray) -> dm_env.TimeStep:
        return self._flatten(self._env.step(action))

    def observation_spec(self) -> Any:
        return self._spec


class RebindGLContext(_DmEnvWrapper):
    """Makes the physics' OpenGL context current again after every step/reset.

    ``dm_control`` caches which GL context it made current on a thread and skips
    ``eglMakeCurrent`` when it thinks its own is still current. Any other MuJoCo
    renderer in the process (gymnasium/Meta-World pixels use ``mujoco.egl``)
    silently invalidates that cache and dm_control then renders with the wrong
    context (blank / wrong textures). Placed just below
    ``pixels.Wrapper``, this re-binds right before each render.

    Args:
        env: the ``dm_env`` environment to wrap (exposing ``physics``).
    """

    def _rebind(self) -> None:
        physics = self._env.physics
        if physics._contexts is None:  # not rendered yet: first render binds it
            return
        gl = physics.contexts.gl
        with gl.make_current() as ctx:
            ctx.call(gl._platform_make_current)

    def reset(self) -> dm_env.TimeStep:
        time_step = self._env.reset()
        self._rebind()
        return time_step

    def step(self, action: np.ndarray) -> dm_env.TimeStep:
        time_step = self._env.step(action)
        self._rebind()
        return time_step


class DMCWrapper(DMControlWrapper):
    """``DMControlWrapper`` that also accepts ``dm_env`` wrappers of suite envs.

    The stock class only accepts ``control.Environment`` / ``pixels.Wrapper``
    instances; any ``dm_env.Environment`` exposing ``physics`` and ``task`` (as the
    wrappers above do, by forwarding) works the same.
    """

    def _check_kwargs(self, kwargs: dict) -> None:
        if "env" not in kwargs:
            raise TypeError("Could not find environment key 'env' in kwargs.")
        env = kwargs["env"]
        if not isinstance(env, dm_env.Environment) or not hasattr(env, "physics"):
            raise TypeError(
                f"env must be a dm_env.Environment with a `physics` attribute, got {type(env)}"
            )


def make_dmc_base(
    domain_task: str,
    *,
    obs_type: str = "state",
    action_repeat: int = 2,
    seed: int = 0,
    image_size: int = 64,
    record_pixels: bool = False,
    camera: int | str | None = None,
    device: str = "cpu",
) -> tuple[DMCWrapper, int]:
    """Builds the TorchRL base env for ``dmc/<domain>-<task>`` (before transforms).

    Writes (per step, under ``"next"``): ``"observation"`` float32 ``[obs_dim]`` when
    ``obs_type`` is ``"state"`` or ``"state+pixels"``; ``"pixels"`` uint8 ``[H, W, 3]``
    (HWC, H = W = ``image_size``) when ``obs_type`` is ``"pixels"`` or ``"state+pixels"``
    (``camera``, by default :func:`default_camera`: camera 0, quadruped camera 2, for
    state+pixels quadruped's ``egocentric``) or ``record_pixels`` (the domain's
    :data:`VIDEO_CAMERAS` camera, else the same); ``"reward"`` float64
    ``[1]`` summed over the repeated physics steps; ``"done"``, ``"terminated"``,
    ``"truncated"`` bool ``[1]`` (the time limit gives ``truncated=True``). Reads
    ``"action"`` (float64 ``[action_dim]``, native bounds).

    Args:
        domain_task: the name ``"<domain>-<task>"``.
        obs_type: ``"state"``, ``"pixels"`` or ``"state+pixels"``.
        action_repeat: physics steps per agent step.
        seed: the task's random seed (``task_kwargs={"random": seed}``).
        image_size: height = width of the ``"pixels"`` frame.
        record_pixels: with ``obs_type="state"``, also write ``"pixels"``.
        camera: the pixel observation's camera (a name or an index of the domain's
            cameras); None: :func:`default_camera`.
        device: device of the output tensors.

    Returns:
        The env and the episode length in agent steps.

    Raises:
        ValueError: for an unknown domain, task or camera.
    """
    from dm_control import suite

    domain, task = parse_dmc_name(domain_task)
    if domain == "quadruped":
        _patch_quadruped_for_numpy2()
    raw = suite.load(domain, task, task_kwargs={"random": seed})
    if not math.isfinite(raw._step_limit):  # lqr-*: no time limit, give it the usual one
        time_limit = DEFAULT_EPISODE_STEPS * raw.control_timestep()
        raw = suite.load(domain, task, task_kwargs={"random": seed, "time_limit": time_limit})
    env_steps = round(raw._step_limit)
    use_small_shadow_map(raw.physics.model)
    env: dm_env.Environment = ActionRepeat(raw, action_repeat)

    pixels = obs_type != "state" or record_pixels
    if obs_type != "pixels":  # the state vector, beside the frames of state+pixels
        env = FlattenObservation(env)
    kwargs: dict[str, Any] = {}
    if pixels:
        env = RebindGLContext(env)
        if obs_type == "state":  # record_pixels: a video frame
            camera = VIDEO_CAMERAS.get(domain, _CAMERA_IDS.get(domain, 0))
        elif camera is None:
            camera = default_camera(domain, obs_type)
        else:
            camera = check_camera(raw.physics, domain, camera)
        kwargs = {
            "from_pixels": True,
            "pixels_only": obs_type == "pixels",
            "render_kwargs": {"height": image_size, "width": image_size, "camera_id": camera},
        }
    base = DMCWrapper(env, device=device, **kwargs)
    if pixels:  # pixels.Wrapper rendered once already: the EGL exit hook exists
        keep_egl_display_at_exit()
    return base, math.ceil(env_steps / action_repeat)
