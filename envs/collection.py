"""Dataset collection: roll a policy out in vectorised environments and flatten to D4RL rows.

Rows are written environment-major (all of env 0's steps in time order, then env 1's, ...), so
every trajectory is contiguous in the file. The last step collected in each environment is
marked `timeouts=True` unless it was terminal, so no episode silently runs into the next.
"""
from __future__ import annotations

import importlib.metadata as md
from typing import Callable

import jax
import numpy as np

from envs.core import VecEnv
from rl_core.datasets import OfflineDataset, from_transitions
from rl_core.types import Transition


def rollout(env: VecEnv, policy: Callable[[jax.Array, jax.Array], jax.Array], key: jax.Array,
            steps_per_env: int) -> Transition:
    """`steps_per_env` vector steps under `policy(obs, key)`; leaves [steps, num_envs, ...]."""
    k_reset, k_run = jax.random.split(key)

    def body(state, k):
        state, tr, _ = env.step(state, policy(state.obs, k))
        return state, tr

    _, traj = jax.lax.scan(body, env.reset(k_reset), jax.random.split(k_run, steps_per_env))
    return traj


def flatten_time_major(traj: Transition, rows: int | None = None) -> Transition:
    """[T, E, ...] -> [E*T, ...] env-major, cutting to the first `rows` steps and closing each env's
    last episode with a timeout."""
    traj = jax.tree.map(np.asarray, traj)
    if rows is not None:
        traj = jax.tree.map(lambda x: x[:rows], traj)
    truncated = traj.truncated.copy()
    truncated[-1] = np.logical_or(truncated[-1], ~traj.terminated[-1])
    traj = traj.replace(truncated=truncated)
    return jax.tree.map(lambda x: np.swapaxes(x, 0, 1).reshape((-1,) + x.shape[2:]), traj)


def versions() -> dict[str, str]:
    """Versions of the packages that determine the simulated data."""
    out = {}
    for p in ("jax", "brax", "mujoco", "mujoco-mjx", "offline-rl-jax"):
        try:
            out[p] = md.version(p)
        except md.PackageNotFoundError:
            pass
    return out


def collect_dataset(env: VecEnv, policy, key, num_transitions: int, metadata: dict) -> OfflineDataset:
    """Roll out `policy` for about `num_transitions` transitions and return them as a dataset."""
    steps = max(1, -(-num_transitions // env.num_envs))
    traj = jax.jit(lambda k: rollout(env, policy, k, steps))(key)
    ds = from_transitions(flatten_time_major(traj), metadata)
    returns = ds.episode_returns()
    ds.metadata.setdefault("policy_returns", {"mean": float(returns.mean()), "std": float(returns.std()),
                                              "episodes": int(returns.size)})
    return ds


def uniform_policy(env: VecEnv):
    """Uniform random actions in the env's bounds."""
    spec = env.spec
    return lambda obs, k: jax.random.uniform(k, (obs.shape[0], spec.action_size), minval=spec.action_low,
                                             maxval=spec.action_high)
