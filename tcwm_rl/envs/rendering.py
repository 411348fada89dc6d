"""OpenGL housekeeping so several MuJoCo renderers can share one process.

dm_control renders through its own EGL contexts, gymnasium / Meta-World through
``mujoco.egl``. Neither expects the other: both assume their context stays
current between frames, and both register ``eglTerminate`` at exit on the same
display, before their contexts are freed. Without these helpers, a process that
builds e.g. a dm_control and a Meta-World pixel env renders wrong frames (lost
textures) and prints EGL errors at exit. (dm_control's side of the re-binding is
``tcwm_rl.envs.dmc.RebindGLContext``.)
"""

from __future__ import annotations

import atexit
import contextlib
import sys
import weakref

import gymnasium

SHADOW_MAP_SIZE = 512


def make_gym_context_current(env: gymnasium.Env) -> None:
    """Re-binds the GL context of a gymnasium MuJoCo env's offscreen viewer, if any.

    Args:
        env: the gymnasium MuJoCo env whose offscreen viewer's context is made current.
    """
    renderer = getattr(env.unwrapped, "mujoco_renderer", None)
    viewer = getattr(renderer, "viewer", None)
    if viewer is not None and hasattr(viewer, "make_context_current"):
        viewer.make_context_current()


def _close(ref: weakref.ref) -> None:
    env = ref()
    if env is not None:
        with contextlib.suppress(Exception):  # best effort at interpreter exit
            env.close()


def close_at_exit(env: gymnasium.Env) -> None:
    """Closes ``env`` (freeing its GL context) at exit, before EGL is torn down.

    Call after the env's first render: exit hooks run last-registered-first, so
    this runs before the hooks the renderer registered when it was created.

    Args:
        env: the env to close at exit.
    """
    atexit.register(_close, weakref.ref(env))


def keep_egl_display_at_exit() -> None:
    """Drops the ``eglTerminate`` exit hooks of dm_control and ``mujoco.egl``.

    Both terminate the same EGL display at exit; whichever runs first makes the
    other library's context cleanup fail noisily. The process exit releases the
    display anyway. Call after a renderer was created (its hook exists by then).
    """
    egl = sys.modules.get("OpenGL.EGL")
    if egl is not None and hasattr(egl, "eglTerminate"):
        atexit.unregister(egl.eglTerminate)


def use_small_shadow_map(model) -> None:
    """Shrinks a MuJoCo model's shadow map to ``SHADOW_MAP_SIZE`` before its first render.

    The shadow map is ``vis.quality.shadowsize``, 4096 texels by default. With software OpenGL
    (no GPU) a 64x64 dm_control frame then renders ~2.3x faster, and its pixels move by
    0.3 / 255 on average (cartpole).

    Args:
        model: an ``mujoco.MjModel`` or dm_control's wrapper of one.
    """
    quality = model.vis.quality
    quality.shadowsize = min(SHADOW_MAP_SIZE, int(quality.shadowsize))
