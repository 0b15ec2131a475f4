"""Headless rendering of stored segment states (MUJOCO_GL=egl by default, llvmpipe on a CPU)."""
import io

import jax
import numpy as np
import pytest
from PIL import Image

import envs
from envs.render import SegmentRenderer, render_state_fn, render_state_size, to_gif


def _states(name, steps, key=0):
    env = envs.make(name, 1, backend="mjx")
    state = jax.jit(env.reset)(jax.random.PRNGKey(key))
    fn = jax.jit(jax.vmap(render_state_fn(name)))
    step = jax.jit(env.step)
    out = []
    for t in range(steps):
        out.append(np.asarray(fn(state.inner))[0])
        action = np.ones((1, env.spec.action_size), np.float32)
        state, _, _ = step(state, action)
    return np.stack(out)


def test_point_mass_frames_have_the_size_asked_and_follow_the_state():
    states = _states("point_mass", 12)
    assert states.shape == (12, render_state_size("point_mass"))
    with SegmentRenderer("point_mass", width=96, height=64) as r:
        frames = r.frames(states)
        assert frames.shape == (12, 64, 96, 3) and frames.dtype == np.uint8
        assert frames.std() > 1.0  # not a blank image
        # the mass moves under a constant push: frames change; the same state draws the same frame
        assert np.abs(frames[0].astype(int) - frames[-1]).mean() > 0.05
        again = r.frames(states[:1])
        np.testing.assert_array_equal(again[0], frames[0])
        moved_goal = states[:1].copy()
        moved_goal[0, 2:] = -moved_goal[0, 2:]
        assert np.abs(r.frames(moved_goal)[0].astype(int) - frames[0]).sum() > 0


def test_brax_env_frames_change_with_qpos():
    from types import SimpleNamespace

    from envs.render import render_model
    qpos0 = np.asarray(render_model("hopper").qpos0, np.float32)
    # a Brax env state keeps qpos in its pipeline state (MJX `Data`)
    inner = SimpleNamespace(pipeline_state=SimpleNamespace(qpos=jax.numpy.asarray(qpos0)))
    state = np.asarray(render_state_fn("hopper")(inner))[None]
    np.testing.assert_array_equal(state[0], qpos0)
    with SegmentRenderer("hopper", width=80, height=60) as r:
        a = r.frames(state)
        bent = state.copy()
        bent[0, 3:] += 0.8  # bend the joints
        b = r.frames(bent)
    assert a.shape == (1, 60, 80, 3)
    assert np.abs(a.astype(int) - b).mean() > 0.1


def test_gif_round_trip_keeps_every_frame():
    frames = np.zeros((5, 16, 24, 3), np.uint8)
    for t in range(5):
        frames[t, :, : 4 * (t + 1)] = 255
    gif = to_gif(frames, fps=10)
    with Image.open(io.BytesIO(gif)) as im:
        assert im.size == (24, 16) and im.n_frames == 5


def test_render_input_errors():
    with pytest.raises(ValueError, match="cannot be rendered"):
        render_state_fn("notifications")
    with SegmentRenderer("point_mass", width=32, height=32) as r:
        with pytest.raises(ValueError, match=r"must be \[T, 4\]"):
            r.frames(np.zeros((3, 5)))
        with pytest.raises(ValueError, match="NaN"):
            r.frames(np.full((2, 4), np.nan))
    with pytest.raises(ValueError, match="offscreen buffer"):
        SegmentRenderer("point_mass", width=4000, height=32)
