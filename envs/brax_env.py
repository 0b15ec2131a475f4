"""Brax environments as `EnvFns`. MJX is the default backend; the older Brax pipelines
("generalized", "positional", "spring") are accepted where CPU tests need speed.

"mjx-fast" is MJX with the constraint solver's loops cut to what Brax itself sets for ant on MJX:
Newton, 1 iteration, 4 line-search iterations (`FAST_MJX_SOLVER`). Brax's hopper, walker2d and
halfcheetah keep MuJoCo's defaults (Newton, their XML's 4 iterations, 50 line-search iterations),
and each of those loops is a `while` whose condition XLA's GPU runtime reads back on the host every
pass, the likely reason why hopper's vector step took 11.2 ms at 256 envs on an H200 against ant's
1.4 ms (2026-12-14 throughput file): a 1,000-step evaluation costs about 11 s at any number of
environments. The solver then stops earlier, so contacts are resolved less exactly: it is another
physics, recorded as its own backend in datasets (whose evaluation refuses a different one), never
mixed with "mjx"'s numbers.
Its speed on a GPU is not measured yet.
"""
from __future__ import annotations

import warnings

import jax

from envs.core import EnvFns
from rl_core.types import EnvSpec

BRAX_ENVS = ("inverted_pendulum", "inverted_double_pendulum", "reacher", "pusher", "hopper",
             "halfcheetah", "walker2d", "ant", "humanoid", "swimmer")
BACKENDS = ("mjx", "mjx-fast", "generalized", "positional", "spring")
# the solver options "mjx-fast" replaces (those of brax.envs.ant for backend "mjx")
FAST_MJX_SOLVER = {"opt.iterations": 1, "opt.ls_iterations": 4}


def brax_env(name: str, backend: str = "mjx", **kwargs):
    """`brax.envs.get_environment(name, backend=...)`, with "mjx-fast"'s solver options where asked."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r} for env {name!r}; choose one of {BACKENDS}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from brax import envs as brax_envs
        env = brax_envs.get_environment(name, backend="mjx" if backend == "mjx-fast" else backend, **kwargs)
    if backend == "mjx-fast":
        import mujoco
        env.sys = env.sys.tree_replace({"opt.solver": mujoco.mjtSolver.mjSOL_NEWTON, **FAST_MJX_SOLVER})
    return env


def brax_env_fns(name: str, backend: str = "mjx", **kwargs) -> EnvFns:
    """Wrap `brax_env(name, backend)` as pure single-env functions."""
    env = brax_env(name, backend, **kwargs)

    def reset(key):
        s = env.reset(key)
        return s, s.obs

    def step(s, action):
        s = env.step(s, action)
        return s, s.obs, s.reward, s.done > 0.5

    # Brax's `env.observation_size` runs an eager, op-by-op reset (tens of seconds for MJX on a CPU);
    # tracing it abstractly gives the same size at no cost
    obs_size = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs.shape[-1]
    spec = EnvSpec(name=name, observation_size=int(obs_size), action_size=int(env.action_size),
                   action_low=-1.0, action_high=1.0, discrete=False, max_episode_steps=1000)
    return EnvFns(reset=reset, step=step, spec=spec)
