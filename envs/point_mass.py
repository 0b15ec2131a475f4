"""A goal-reaching point mass defined here, straight from an MJCF model with `mujoco.mjx`.

It uses no Brax env class and is the template for adding your own task: write the MJCF, load it with
`mujoco.MjModel.from_xml_string`, move it to the device with `mjx.put_model`, and give pure
`reset`/`step` functions over `mjx.Data`. The mass slides in a 0.6 m square towards a goal drawn
uniformly at reset. Observation (8): position (2), velocity (2), goal (2), goal - position (2).
Reward: -|goal - position| - 0.01 |a|^2. Episodes never terminate; the time limit truncates them.

`point_mass_jax_fns` is the same task in closed form (`envs.make("point_mass", backend="jax")`):
MuJoCo's Euler step of this model, with its implicit joint damping, written out in jax.numpy. Away
from the walls it gives MJX's trajectory to float precision (tests/envs check this); at a wall it
stops the mass dead where MuJoCo's joint limit is a soft constraint that lets it sink in slightly and
push back. It compiles in a fraction of MJX's time, which is what CPU tests and quick
experiments need; results that are reported should come from the MJX model.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
from flax import struct
from mujoco import mjx

from envs.core import EnvFns
from rl_core.types import EnvSpec

POINT_MASS_XML = """
<mujoco model="point_mass">
  <option timestep="0.02"/>
  <worldbody>
    <geom name="floor" type="plane" size=".4 .4 .1" contype="0" conaffinity="0"/>
    <light pos="0 0 1" dir="0 0 -1" diffuse=".8 .8 .8"/>
    <!-- drawn at the episode's goal by envs.render; a site has no effect on the dynamics -->
    <site name="goal" type="sphere" size=".03" pos="0 0 .02" rgba="0 .8 0 .6"/>
    <body name="mass" pos="0 0 .02">
      <joint name="x" type="slide" axis="1 0 0" limited="true" range="-.3 .3" damping="1"/>
      <joint name="y" type="slide" axis="0 1 0" limited="true" range="-.3 .3" damping="1"/>
      <geom name="mass" type="sphere" size=".02" mass=".3" contype="0" conaffinity="0" rgba=".9 .2 .2 1"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="x" gear="1" ctrllimited="true" ctrlrange="-1 1"/>
    <motor joint="y" gear="1" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""

GOAL_RANGE = 0.25
FRAME_SKIP = 2
# the MJCF's physics, for the closed-form version
TIMESTEP = 0.02
MASS = 0.3
DAMPING = 1.0
WALL = 0.3


@struct.dataclass
class PointMassState:
    data: mjx.Data
    goal: jax.Array  # [2]


def observation(data, goal: jax.Array) -> jax.Array:
    """[pos(2), vel(2), goal(2), goal - pos(2)] of an `mjx.Data` or a `PointMassJaxState`."""
    pos, vel = data.qpos[:2], data.qvel[:2]
    return jnp.concatenate([pos, vel, goal, goal - pos])


SPEC = EnvSpec(name="point_mass", observation_size=8, action_size=2, max_episode_steps=200)


def _draw_start(key) -> tuple[jax.Array, jax.Array]:
    """The mass's start position and the goal, each uniform in the ±GOAL_RANGE square."""
    k_pos, k_goal = jax.random.split(key)
    qpos = jax.random.uniform(k_pos, (2,), minval=-GOAL_RANGE, maxval=GOAL_RANGE)
    goal = jax.random.uniform(k_goal, (2,), minval=-GOAL_RANGE, maxval=GOAL_RANGE)
    return qpos, goal


def _reward(obs: jax.Array, action: jax.Array) -> jax.Array:
    return -jnp.linalg.norm(obs[6:8]) - 0.01 * jnp.sum(action**2)


def point_mass_fns() -> EnvFns:
    """Pure single-env functions of the point-mass reaching task."""
    mj_model = mujoco.MjModel.from_xml_string(POINT_MASS_XML)
    model = mjx.put_model(mj_model)
    data0 = mjx.make_data(model)

    def reset(key):
        qpos, goal = _draw_start(key)
        data = mjx.forward(model, data0.replace(qpos=qpos, qvel=jnp.zeros(2)))
        return PointMassState(data, goal), observation(data, goal)

    def step(state, action):
        data = state.data.replace(ctrl=jnp.clip(action, -1.0, 1.0))
        data = jax.lax.fori_loop(0, FRAME_SKIP, lambda _, d: mjx.step(model, d), data)
        obs = observation(data, state.goal)
        return state.replace(data=data), obs, _reward(obs, action), jnp.zeros((), bool)

    return EnvFns(reset=reset, step=step, spec=SPEC)


@struct.dataclass
class PointMassJaxState:
    qpos: jax.Array  # [2]
    qvel: jax.Array  # [2]
    goal: jax.Array  # [2]


def point_mass_jax_fns() -> EnvFns:
    """The point-mass task in closed form: no MuJoCo model, the same observation, reward and spec.

    One physics step is MuJoCo's semi-implicit Euler with implicit damping:
    `v' = v + h (u - D v) / (m + h D)`, `x' = x + h v'`. A wall clips x' to ±0.3 and zeroes the
    velocity into it (a hard stop; see the module docstring for how that differs from MJX).
    """
    def reset(key):
        qpos, goal = _draw_start(key)
        state = PointMassJaxState(qpos, jnp.zeros(2), goal)
        return state, observation(state, goal)

    def physics(_, qv):
        q, v, u = qv
        v = v + TIMESTEP * (u - DAMPING * v) / (MASS + TIMESTEP * DAMPING)
        q = q + TIMESTEP * v
        v = jnp.where(q > WALL, jnp.minimum(v, 0.0), jnp.where(q < -WALL, jnp.maximum(v, 0.0), v))
        return jnp.clip(q, -WALL, WALL), v, u

    def step(state, action):
        u = jnp.clip(action, -1.0, 1.0)
        q, v, _ = jax.lax.fori_loop(0, FRAME_SKIP, physics, (state.qpos, state.qvel, u))
        state = state.replace(qpos=q, qvel=v)
        obs = observation(state, state.goal)
        return state, obs, _reward(obs, action), jnp.zeros((), bool)

    return EnvFns(reset=reset, step=step, spec=SPEC)
