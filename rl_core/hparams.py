"""Static versus traced hyperparameters.

Static ones set shapes, scan lengths or Python branches (layer sizes, batch size, number of envs,
steps) and live in a `NamedTuple` config that is closed over. Traced ones are only arithmetic
(learning rates, discount, tau, entropy target, `cql_alpha`, ...) and live in a `flax.struct`
dataclass: a pytree, so `jax.vmap` batches it and a sweep of 32 values is one compiled program.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np


def as_traced(hparams: Any) -> Any:
    """Convert every field of a hyperparameter dataclass to a float32 array (so it can be traced)."""
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), hparams)


def replace(hparams: Any, **changes: Any) -> Any:
    """`dataclasses.replace` with a clear error for unknown fields."""
    names = {f.name for f in dataclasses.fields(hparams)}
    unknown = set(changes) - names
    if unknown:
        raise ValueError(f"unknown hyperparameter(s) {sorted(unknown)} for {type(hparams).__name__}; "
                         f"known: {sorted(names)}")
    return dataclasses.replace(hparams, **changes)


def stack(hparams_list: Sequence[Any]) -> Any:
    """Stack a list of hyperparameter pytrees along a new leading axis, for `vmap`."""
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x, jnp.float32) for x in xs]), *hparams_list)


def check_positive(hparams: Any, *names: str) -> None:
    """Raise ValueError naming the first field in `names` that is not > 0 (host-side, concrete values)."""
    for n in names:
        v = getattr(hparams, n)
        if isinstance(v, jax.core.Tracer):
            continue
        if not bool(np.all(np.asarray(v) > 0)):
            raise ValueError(f"hyperparameter {n} must be > 0, got {v}")


def check_range(hparams: Any, name: str, low: float, high: float) -> None:
    """Raise ValueError unless low <= hparams.name <= high (host-side)."""
    v = getattr(hparams, name)
    if isinstance(v, jax.core.Tracer):
        return
    arr = np.asarray(v)
    if not bool(np.all((arr >= low) & (arr <= high))):
        raise ValueError(f"hyperparameter {name} must lie in [{low}, {high}], got {v}")
