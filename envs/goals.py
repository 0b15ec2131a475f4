"""Goal tasks: a success predicate on observations and a sampler of success examples.

Each `GoalTask` names its environment, gives `success(obs) -> bool` (the true predicate, which
the goal-classifier work uses to score policies and to answer active queries) and
`sample_success_examples(key, n) -> obs [n, obs_dim]`: observations of solved states drawn
broadly over the state space, as a person would photograph "what success looks like".
`state_at_distance(key, d) -> obs [obs_dim]` (point_mass and reacher; None for pusher) is a random
state whose goal lies at distance d: the near misses with which `bench/classifier_shape` probes a
classifier's reward.
Tasks:
- point_mass: the mass within 3 cm of its goal (easy, defined in this repo on MJX);
- reacher: the fingertip within 2 cm of the target (Brax reacher);
- pusher: the object within 5 cm of the goal in the plane (Brax pusher; harder: the arm has to
  reach the object first, then push it).
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from envs.brax_env import brax_env
from envs.point_mass import GOAL_RANGE


class GoalTask(NamedTuple):
    name: str
    env_name: str
    success: Callable[[jax.Array], jax.Array]
    sample_success_examples: Callable[[jax.Array, int], jax.Array]
    threshold: float
    state_at_distance: Callable[[jax.Array, jax.Array], jax.Array] | None = None
    velocity_dims: tuple = ()  # the observation dimensions that are velocities


# which observation dimensions are velocities, per task: point_mass [pos 2, vel 2, goal 2, goal - pos 2];
# Brax reacher [cos 2, sin 2, target 2, fingertip velocity xy 2, tip - target 3]; Brax pusher
# [arm qpos 7, arm qvel 7, tip 3, object 3, goal 3]
VELOCITY_DIMS = {"point_mass": (2, 3), "reacher": (6, 7), "pusher": tuple(range(7, 14))}
# observation sizes, from the same layouts (so a command line can check dimensions before building an env)
OBS_DIMS = {"point_mass": 8, "reacher": 11, "pusher": 23}


POINT_MASS_RADIUS = 0.03
REACHER_RADIUS = 0.02
PUSHER_RADIUS = 0.05


def _point_mass_task() -> GoalTask:
    def success(obs):
        return jnp.linalg.norm(obs[..., 6:8], axis=-1) < POINT_MASS_RADIUS

    def sample(key, n):
        k_goal, k_off, k_vel = jax.random.split(key, 3)
        goal = jax.random.uniform(k_goal, (n, 2), minval=-GOAL_RANGE, maxval=GOAL_RANGE)
        ang = jax.random.uniform(k_off, (n,), maxval=2 * jnp.pi)
        rad = 0.9 * POINT_MASS_RADIUS * jnp.sqrt(jax.random.uniform(jax.random.fold_in(k_off, 1), (n,)))
        pos = goal + rad[:, None] * jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)
        vel = 0.05 * jax.random.normal(k_vel, (n, 2))
        return jnp.concatenate([pos, vel, goal, goal - pos], axis=-1)

    def at(key, d):
        k_goal, k_dir, k_vel = jax.random.split(key, 3)
        goal = jax.random.uniform(k_goal, (2,), minval=-GOAL_RANGE, maxval=GOAL_RANGE)
        ang = jax.random.uniform(k_dir, (), maxval=2 * jnp.pi)
        pos = goal + d * jnp.array([jnp.cos(ang), jnp.sin(ang)])
        vel = 0.05 * jax.random.normal(k_vel, (2,))
        return jnp.concatenate([pos, vel, goal, goal - pos])

    return GoalTask("point_mass", "point_mass", success, sample, POINT_MASS_RADIUS, at, VELOCITY_DIMS["point_mass"])


def _reacher_task(backend: str) -> GoalTask:
    env = brax_env("reacher", backend)

    def success(obs):
        return jnp.linalg.norm(obs[..., -3:-1], axis=-1) < REACHER_RADIUS

    def arm_and_tip(key):
        """A uniformly random arm pose and its fingertip's (x, y)."""
        arm = jax.random.uniform(key, (2,), minval=jnp.array([-jnp.pi, -2.8]), maxval=jnp.array([jnp.pi, 2.8]))
        q = env.sys.init_q.at[:2].set(arm)
        tip = env._get_obs(env.pipeline_init(q, jnp.zeros(env.sys.qd_size())))  # tip - target with target at q[2:]
        return q, tip[-3:-1] + q[2:]

    def one(key):
        k_q, k_qd, k_off = jax.random.split(key, 3)
        q, tip_xy = arm_and_tip(k_q)
        off = 0.5 * REACHER_RADIUS * jax.random.uniform(k_off, (2,), minval=-1.0, maxval=1.0)
        q = q.at[2:].set(tip_xy + off)
        qd = jnp.zeros(env.sys.qd_size()).at[:2].set(0.05 * jax.random.normal(k_qd, (2,)))
        return env._get_obs(env.pipeline_init(q, qd))

    def at(key, d):
        k_q, k_dir = jax.random.split(key)
        q, tip_xy = arm_and_tip(k_q)
        ang = jax.random.uniform(k_dir, (), maxval=2 * jnp.pi)
        q = q.at[2:].set(tip_xy + d * jnp.array([jnp.cos(ang), jnp.sin(ang)]))
        return env._get_obs(env.pipeline_init(q, jnp.zeros(env.sys.qd_size())))

    return GoalTask("reacher", "reacher", success, lambda key, n: jax.vmap(one)(jax.random.split(key, n)),
                    REACHER_RADIUS, at, VELOCITY_DIMS["reacher"])


def _pusher_task(backend: str) -> GoalTask:
    env = brax_env("pusher", backend)

    def success(obs):
        return jnp.linalg.norm(obs[..., 17:19] - obs[..., 20:22], axis=-1) < PUSHER_RADIUS

    def one(key):
        k_reset, k_arm, k_off = jax.random.split(key, 3)
        q = env.reset(k_reset).pipeline_state.q
        q = q.at[:7].add(jax.random.uniform(k_arm, (7,), minval=-0.4, maxval=0.4))
        off = 0.5 * PUSHER_RADIUS * jax.random.uniform(k_off, (2,), minval=-1.0, maxval=1.0)
        q = q.at[-4:-2].set(q[-2:] + off)  # object slides onto the goal
        return env._get_obs(env.pipeline_init(q, jnp.zeros(env.sys.qd_size())))

    return GoalTask("pusher", "pusher", success, lambda key, n: jax.vmap(one)(jax.random.split(key, n)),
                    PUSHER_RADIUS, velocity_dims=VELOCITY_DIMS["pusher"])


GOAL_TASKS = ("point_mass", "reacher", "pusher")


def make_goal_task(name: str, backend: str = "mjx") -> GoalTask:
    """The goal task `name` (one of GOAL_TASKS). Its `sample_success_examples` is jitted (n static): run
    op by op, the MJX samplers took 42 s (reacher) and 65 s (pusher) for 200 examples on the 2-core CPU,
    against 4 s and 18 s compiled, and the loop's held-out examples are drawn before its clock starts."""
    if name == "point_mass":
        task = _point_mass_task()
    elif name == "reacher":
        task = _reacher_task(backend)
    elif name == "pusher":
        task = _pusher_task(backend)
    else:
        raise ValueError(f"unknown goal task {name!r}; available: {', '.join(GOAL_TASKS)}")
    return task._replace(sample_success_examples=jax.jit(task.sample_success_examples, static_argnums=1))
