"""Brax environments as `EnvFns`. MJX is the default backend; the older Brax pipelines
("generalized", "positional", "spring") are accepted where CPU tests need speed."""
from __future__ import annotations

import warnings

import jax

from envs.core import EnvFns
from rl_core.types import EnvSpec

BRAX_ENVS = ("inverted_pendulum", "inverted_double_pendulum", "reacher", "pusher", "hopper",
             "halfcheetah", "walker2d", "ant", "humanoid", "swimmer")
BACKENDS = ("mjx", "generalized", "positional", "spring")


def brax_env_fns(name: str, backend: str = "mjx", **kwargs) -> EnvFns:
    """Wrap `brax.envs.get_environment(name, backend=...)` as pure single-env functions."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r} for env {name!r}; choose one of {BACKENDS}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from brax import envs as brax_envs
        env = brax_envs.get_environment(name, backend=backend, **kwargs)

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
