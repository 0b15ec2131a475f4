"""Offscreen rendering of trajectory segments, headless, on a CPU or a GPU machine.

A segment is rendered from the physics states stored with it, so a person labelling it sees exactly
the steps the reward model is trained on. Two pieces:

- `render_state_fn(name)`: a jittable function of one environment's inner state (`VecEnvState.inner`,
  unbatched) returning the flat float32 vector a frame is drawn from: `qpos`, plus the goal
  position for point_mass (whose goal is not part of `qpos`). Loops store this vector next to
  each transition (see `experiments.preferences`, `--teacher human`).
- `SegmentRenderer(name)`: draws those vectors with MuJoCo's own OpenGL renderer into uint8 frames
  [T, H, W, 3]; `to_gif` encodes frames as an animated GIF that any browser plays.

The OpenGL backend is chosen by `MUJOCO_GL`, as in MuJoCo itself:
- `egl` (the default here when the variable is unset) runs headless through libEGL. It uses the GPU
  where there is one, and Mesa's software rasteriser (llvmpipe, Debian packages `libegl1`,
  `libegl-mesa0` and `libgl1-mesa-dri`) on a machine without one. This is what the tests use.
- `osmesa` runs through Mesa's off-screen library (Debian package `libosmesa6`).
- `glfw` needs a display.
Frames are drawn from a fresh `MjData` by `mj_forward` on the stored `qpos`, so a frame depends only
on the stored state and never on the rendering history. Velocities are not needed to draw a frame.
"""
from __future__ import annotations

import io
import os
import warnings
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs.brax_env import BRAX_ENVS

# side-view tracking camera for bodies that move through the world; a fixed view for the rest
_TRACKING = {"hopper": (3.5, -10.0), "walker2d": (4.0, -10.0), "halfcheetah": (4.5, -10.0), "ant": (6.0, -30.0),
             "humanoid": (5.0, -10.0), "swimmer": (3.0, -60.0)}
_FIXED = {"reacher": (0.75, -70.0), "pusher": (2.0, -50.0), "inverted_pendulum": (3.5, -5.0),
          "inverted_double_pendulum": (4.0, -5.0), "point_mass": (1.0, -80.0)}
RENDERABLE = tuple(sorted(set(_TRACKING) | set(_FIXED)))


def _check(name: str) -> None:
    if name not in RENDERABLE:
        raise ValueError(f"environment {name!r} cannot be rendered; renderable environments: {', '.join(RENDERABLE)}")


def render_model(name: str) -> mujoco.MjModel:
    """The MuJoCo model frames of `name` are drawn with."""
    _check(name)
    if name == "point_mass":
        from envs.point_mass import POINT_MASS_XML
        return mujoco.MjModel.from_xml_string(POINT_MASS_XML)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from brax import envs as brax_envs
        return brax_envs.get_environment(name, backend="mjx").sys.mj_model


def render_state_fn(name: str) -> Callable:
    """`f(inner_state) -> float32 [D]`, jittable: the vector one frame is drawn from."""
    _check(name)
    if name == "point_mass":
        # an MJX state carries qpos in `data`; the closed-form one (backend "jax") carries it itself
        return lambda inner: jnp.concatenate([getattr(inner, "data", inner).qpos, inner.goal]).astype(jnp.float32)

    def brax_qpos(inner):
        ps = inner.pipeline_state
        q = ps.qpos if hasattr(ps, "qpos") else ps.q  # MJX `Data`, or a Brax generalized/positional state
        return q.astype(jnp.float32)
    return brax_qpos


def render_state_size(name: str) -> int:
    """D, the length of `render_state_fn(name)`'s vector."""
    return render_model(name).nq + (2 if name == "point_mass" else 0)


def gl_backend() -> str:
    """The OpenGL backend used: `MUJOCO_GL` when set, else egl."""
    backend = os.environ.get("MUJOCO_GL", "").strip().lower() or "egl"
    if backend not in ("egl", "osmesa", "glfw"):
        raise ValueError(f"MUJOCO_GL={backend!r} is not supported for offscreen rendering; use egl or osmesa")
    return backend


def _gl_context(width: int, height: int):
    backend = gl_backend()
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext
        else:
            from mujoco.glfw import GLContext
        return GLContext(width, height)
    except Exception as e:  # missing libEGL/libOSMesa, no display, a conflicting PYOPENGL_PLATFORM, ...
        raise RuntimeError(f"could not create a headless OpenGL context with MUJOCO_GL={backend}: {e!r}. "
                           "Install libegl1 + libegl-mesa0 + libgl1-mesa-dri (egl) or libosmesa6 (MUJOCO_GL=osmesa)"
                           ) from e


class SegmentRenderer:
    """Draw stored states of environment `name` as RGB frames; call `close()` (or use `with`)."""

    def __init__(self, name: str, width: int = 240, height: int = 180):
        self.name = name
        self.model = render_model(name)
        if width > self.model.vis.global_.offwidth or height > self.model.vis.global_.offheight:
            raise ValueError(f"frame size {width}x{height} exceeds the model's offscreen buffer "
                             f"{self.model.vis.global_.offwidth}x{self.model.vis.global_.offheight}")
        self.width, self.height = width, height
        self.state_size = render_state_size(name)
        self.data = mujoco.MjData(self.model)
        self._ctx = _gl_context(width, height)
        self._ctx.make_current()
        self._con = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._scene = mujoco.MjvScene(self.model, maxgeom=2000)
        self._opt = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._cam = mujoco.MjvCamera()
        if name in _TRACKING:
            dist, elev = _TRACKING[name]
            self._cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
            self._cam.trackbodyid = 1
        else:
            dist, elev = _FIXED[name]
            self._cam.type = mujoco.mjtCamera.mjCAMERA_FREE
            self._cam.lookat[:] = self.model.stat.center
        self._cam.distance, self._cam.elevation, self._cam.azimuth = dist, elev, 90.0
        self._goal_site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "goal") if name == "point_mass" \
            else -1

    def _set_state(self, vec: np.ndarray) -> None:
        nq = self.model.nq
        self.data.qpos[:] = vec[:nq]
        self.data.qvel[:] = 0.0
        if self._goal_site >= 0:
            self.model.site_pos[self._goal_site, :2] = vec[nq:nq + 2]
        mujoco.mj_forward(self.model, self.data)

    def frames(self, states) -> np.ndarray:
        """uint8 [T, height, width, 3] for states [T, D] (from `render_state_fn`)."""
        states = np.asarray(states, np.float64)
        if states.ndim != 2 or states.shape[1] != self.state_size:
            raise ValueError(f"{self.name}: render states must be [T, {self.state_size}], got shape {states.shape}")
        if not np.all(np.isfinite(states)):
            raise ValueError(f"{self.name}: render states contain NaN or inf")
        self._ctx.make_current()
        out = np.empty((states.shape[0], self.height, self.width, 3), np.uint8)
        for t, vec in enumerate(states):
            self._set_state(vec)
            mujoco.mjv_updateScene(self.model, self.data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL,
                                   self._scene)
            mujoco.mjr_render(self._rect, self._scene, self._con)
            mujoco.mjr_readPixels(out[t], None, self._rect, self._con)
        return out[:, ::-1]  # OpenGL's origin is the bottom-left corner

    def close(self) -> None:
        if self._ctx is not None:
            self._con.free()
            self._ctx.free()
            self._ctx = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def to_gif(frames: np.ndarray, fps: float = 25.0) -> bytes:
    """An animated, looping GIF of uint8 frames [T, H, W, 3]."""
    from PIL import Image
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 [T, H, W, 3], got {frames.dtype} {frames.shape}")
    images = [Image.fromarray(f) for f in frames]
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], loop=0,
                   duration=max(20, int(round(1000.0 / fps))))
    return buf.getvalue()


def frame_rate(name: str) -> float:
    """Real-time frames per second of one environment step of `name`."""
    if name == "point_mass":
        from envs.point_mass import FRAME_SKIP
        return 1.0 / (render_model(name).opt.timestep * FRAME_SKIP)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from brax import envs as brax_envs
        return 1.0 / float(brax_envs.get_environment(name, backend="mjx").dt)


def batched_render_states(name: str) -> Callable:
    """`render_state_fn` vmapped over the environment axis of `VecEnvState.inner`."""
    return jax.vmap(render_state_fn(name))
