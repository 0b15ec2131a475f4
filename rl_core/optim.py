"""Optimisers whose learning rate is a traced value, so learning-rate sweeps `vmap`.

`optax.inject_hyperparams` keeps the learning rate in the optimiser state; `apply_updates` writes
the current (possibly batched) value there before every step, so the agent's hyperparameter
pytree stays the one source of truth.
"""
from __future__ import annotations

import contextlib
from typing import Any

import jax
import optax

_GRAD_AXES: list[str] = []  # mesh axes to average gradients over, set while tracing a data-parallel step


@contextlib.contextmanager
def average_gradients_over(axis_name: str):
    """While a step is traced inside this context (under `shard_map` with a mesh axis `axis_name`),
    every `apply_updates` first averages its gradients over that axis with `lax.pmean`. Every agent
    applies its gradients through `apply_updates`, so data parallelism needs no change to any agent.
    With equal per-device batches this is the gradient of the loss on the union of the batches."""
    _GRAD_AXES.append(axis_name)
    try:
        yield
    finally:
        _GRAD_AXES.pop()


def adam(weight_decay: float | None = None) -> optax.GradientTransformation:
    """Adam (or AdamW when `weight_decay` is given) with an injectable learning rate."""
    if weight_decay is None:
        return optax.inject_hyperparams(optax.adam)(learning_rate=0.0)
    return optax.inject_hyperparams(optax.adamw)(learning_rate=0.0, weight_decay=weight_decay)


def set_learning_rate(opt_state: Any, learning_rate: jax.Array) -> Any:
    """Return `opt_state` with its injected learning rate replaced."""
    hp = dict(opt_state.hyperparams)
    hp["learning_rate"] = jax.numpy.asarray(learning_rate, hp["learning_rate"].dtype)
    return opt_state._replace(hyperparams=hp)


def apply_updates(tx: optax.GradientTransformation, grads: Any, opt_state: Any, params: Any,
                  learning_rate: jax.Array) -> tuple[Any, Any]:
    """One optimiser step at `learning_rate`; returns (new_params, new_opt_state)."""
    for axis in _GRAD_AXES:
        grads = jax.lax.pmean(grads, axis)
    opt_state = set_learning_rate(opt_state, learning_rate)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def polyak(target: Any, online: Any, tau: jax.Array) -> Any:
    """target ← (1 - τ) target + τ online."""
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)
