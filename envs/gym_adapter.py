"""Gymnasium interoperability.

- `GymnasiumVectorEnv`: any of our `VecEnv`s as a `gymnasium.vector.VectorEnv` (NumPy in and out,
  auto-reset inside, `terminations` and `truncations` kept apart, the true final observation of a
  finished episode under `info["final_obs"]`).
- `GymnasiumEnv`: a single environment as a `gymnasium.Env`.
- `evaluate_in_gymnasium`: run one of our policies in Gymnasium's own MuJoCo environments
  (e.g. `Hopper-v5`). Those were written independently of Brax, so matching returns are an
  outside cross-check of both the policy and our environment wrappers. Actions in [-1, 1] are
  rescaled to the Gymnasium action space.
"""
from __future__ import annotations

from typing import Callable

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium.vector.utils import batch_space

from envs.core import VecEnv

# Our names -> Gymnasium's MuJoCo environments with the same observation layout.
GYMNASIUM_IDS = {"hopper": "Hopper-v5", "halfcheetah": "HalfCheetah-v5", "walker2d": "Walker2d-v5",
                 "inverted_pendulum": "InvertedPendulum-v5", "reacher": "Reacher-v5", "ant": "Ant-v5",
                 "pusher": "Pusher-v5"}


def _spaces(env: VecEnv):
    spec = env.spec
    obs = gym.spaces.Box(-np.inf, np.inf, (spec.observation_size,), np.float32)
    act = gym.spaces.Discrete(spec.action_size) if spec.discrete else \
        gym.spaces.Box(spec.action_low, spec.action_high, (spec.action_size,), np.float32)
    return obs, act


class GymnasiumVectorEnv(gym.vector.VectorEnv):
    """A `VecEnv` behind Gymnasium's vector API (autoreset in the same step)."""

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP} if hasattr(gym.vector, "AutoresetMode") else {}

    def __init__(self, env: VecEnv, seed: int = 0):
        self._env = env
        self.num_envs = env.num_envs
        self.single_observation_space, self.single_action_space = _spaces(env)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._reset = jax.jit(env.reset)
        self._step = jax.jit(env.step)
        self._state = None
        self._seed = seed

    def reset(self, *, seed: int | None = None, options=None):
        if seed is not None:
            self._seed = seed
        self._state = self._reset(jax.random.PRNGKey(self._seed))
        self._seed += 1
        return np.asarray(self._state.obs), {}

    def step(self, actions):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        self._state, tr, info = self._step(self._state, jnp.asarray(actions, jnp.float32))
        done = np.asarray(info.done)
        infos = {"final_obs": np.asarray(tr.next_obs), "_final_obs": done,
                 "episode_return": np.asarray(info.episode_return), "_episode_return": done}
        return (np.asarray(self._state.obs), np.asarray(tr.reward), np.asarray(tr.terminated),
                np.asarray(tr.truncated), infos)


class GymnasiumEnv(gym.Env):
    """A single environment (num_envs=1 `VecEnv`) behind `gymnasium.Env`."""

    def __init__(self, env: VecEnv):
        if env.num_envs != 1:
            raise ValueError(f"GymnasiumEnv wraps a VecEnv with num_envs=1, got {env.num_envs}")
        self._vec = GymnasiumVectorEnv(env)
        self.observation_space, self.action_space = _spaces(env)

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        obs, info = self._vec.reset(seed=seed)
        return obs[0], info

    def step(self, action):
        obs, r, term, trunc, info = self._vec.step(np.asarray(action)[None])
        final = info["final_obs"][0] if info["_final_obs"][0] else obs[0]
        return final, float(r[0]), bool(term[0]), bool(trunc[0]), {}


def evaluate_in_gymnasium(policy: Callable[[np.ndarray], np.ndarray], env_id: str, episodes: int = 5,
                          seed: int = 0, max_episode_steps: int | None = None) -> np.ndarray:
    """Returns of `episodes` episodes of `policy(obs[obs_dim]) -> action in [-1, 1]` in `env_id`."""
    env = gym.make(env_id, max_episode_steps=max_episode_steps) if max_episode_steps else gym.make(env_id)
    low, high = env.action_space.low, env.action_space.high
    returns = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        total, done = 0.0, False
        while not done:
            a = np.clip(np.asarray(policy(np.asarray(obs, np.float32))), -1.0, 1.0)
            obs, r, term, trunc, _ = env.step(low + 0.5 * (a + 1.0) * (high - low))
            total += float(r)
            done = term or trunc
        returns.append(total)
    env.close()
    return np.asarray(returns)
