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
