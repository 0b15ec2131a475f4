"""Dataset collection: roll a policy out in vectorised environments and flatten to D4RL rows.

Rows are written environment-major (all of env 0's steps in time order, then env 1's, ...), so
every trajectory is contiguous in the file. The last step collected in each environment is
marked `timeouts=True` unless it was terminal, so no episode silently runs into the next.
"""
from __future__ import annotations

import importlib.metadata as md
import platform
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


def hardware() -> dict[str, str]:
    """The device the data was simulated on and, for the CPU, its model. XLA's CPU code follows the
    processor (its vector instructions), and the same command, commit and versions have given other
    datasets on another machine (benchmark notes, sixty-fifth session)."""
    out = {"device": jax.devices()[0].device_kind, "machine": platform.machine()}
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "")
    except OSError:
        model = ""
    out["cpu"] = model or platform.processor() or "unknown"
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


def same_start_rollouts(fns, act: Callable[[jax.Array, jax.Array], jax.Array], key: jax.Array, groups: int, k: int,
                        length: int, noise_scales, render_fn: Callable | None = None):
    """k rollouts of `length` steps from each of `groups` initial states, for ranking queries.

    The k members of a group are reset from the same key, so they start in the same state, and act
    with `act(obs, key)` plus Gaussian action noise of std `noise_scales[j]` (clipped to the action
    bounds): the only thing that separates them is the noise. After a member terminates, its state
    is frozen, its reward is 0 and its actions are 0, so every member has exactly `length` steps.
    `fns` is single-env `EnvFns` (`envs.registry.make_fns`). Returns (Segment with leaves
    [groups, k, length, ...], render states [groups, k, length, D] or None); with `render_fn`
    (`envs.render.render_state_fn`) the state before each step is kept for drawing frames.
    """
    import jax.numpy as jnp

    from rl_core.types import Segment
    spec = fns.spec
    n = groups * k
    k_reset, k_run = jax.random.split(key)
    inner, obs = jax.vmap(fns.reset)(jnp.repeat(jax.random.split(k_reset, groups), k, axis=0))
    scales = jnp.tile(jnp.asarray(noise_scales, jnp.float32), groups)  # [n]

    def body(carry, kk):
        inner, obs, alive = carry
        k_act, k_noise = jax.random.split(kk)
        a = act(obs, k_act)
        a = jnp.clip(a + scales[:, None] * jax.random.normal(k_noise, a.shape), spec.action_low, spec.action_high)
        a = jnp.where(alive[:, None], a, 0.0)
        drawn = jax.vmap(render_fn)(inner) if render_fn is not None else jnp.zeros((n, 0))
        new_inner, new_obs, r, term = jax.vmap(fns.step)(inner, a)
        keep = lambda new, old: jnp.where(alive.reshape(alive.shape + (1,) * (new.ndim - 1)), new, old)  # noqa: E731
        inner = jax.tree.map(keep, new_inner, inner)
        next_obs = jnp.where(alive[:, None], new_obs, obs)
        r = jnp.where(alive, r.astype(jnp.float32), 0.0)
        out = (obs, a, next_obs, r, drawn)
        return (inner, next_obs, jnp.logical_and(alive, ~term.astype(bool))), out

    _, (o, a, no, r, drawn) = jax.lax.scan(body, (inner, obs, jnp.ones(n, bool)), jax.random.split(k_run, length))

    def shape(x):  # [length, n, ...] -> [groups, k, length, ...]
        x = jnp.moveaxis(x, 0, 1)
        return x.reshape((groups, k) + x.shape[1:])
    seg = Segment(obs=shape(o), action=shape(a), next_obs=shape(no), reward=shape(r))
    return seg, (shape(drawn) if render_fn is not None else None)
