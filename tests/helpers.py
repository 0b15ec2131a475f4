"""Shared test helpers."""
import jax
import numpy as np


def assert_vmap_matches_separate_runs(train, keys, hparams, rtol=1e-5, atol=1e-6):
    """jit(vmap(train))(keys, hparams) must equal jit(train) run on each (key, hparams) slice alone.

    Returns the batched output, for further checks.
    """
    batched = jax.jit(jax.vmap(train))(keys, hparams)
    single = jax.jit(train)
    for i in range(keys.shape[0]):
        alone = single(keys[i], jax.tree.map(lambda x: x[i], hparams))
        for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(jax.tree.map(lambda x: x[i], batched))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=rtol, atol=atol)
    return batched


def random_batch(key, n: int = 32, obs_dim: int = 3, action_dim: int = 2):
    """A `Transition` batch of random non-terminal steps with actions in [-1, 1]."""
    from rl_core.types import Transition
    k1, k2, k3, k4 = jax.random.split(key, 4)
    return Transition(obs=jax.random.normal(k1, (n, obs_dim)),
                      action=jax.random.uniform(k2, (n, action_dim), minval=-1, maxval=1),
                      reward=jax.random.normal(k3, (n,)), next_obs=jax.random.normal(k4, (n, obs_dim)),
                      terminated=jax.numpy.zeros(n, bool), truncated=jax.numpy.zeros(n, bool))
