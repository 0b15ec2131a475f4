"""Hyperparameter sweeps as one vmapped program.

    configs = grid(cql_alpha=[0.5, 1, 2, 5, 10])                  # list of dicts
    hp, keys, index = batch(base_hparams, configs, seeds=8)      # leaves [len(configs) * 8]
    out = jax.jit(jax.vmap(train))(keys, hp)                     # train(key, hparams) -> metrics
    table = gather(out, configs, seeds=8)                        # per-config mean/std over seeds

Only traced hyperparameters (fields of a flax.struct hparams dataclass) can be swept this way;
static ones change the program and need a separate compile.
"""
from __future__ import annotations

import itertools
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from rl_core.hparams import replace, stack


def grid(**values: Sequence[float]) -> list[dict]:
    """Cartesian product of the given values, as a list of {name: value} dicts."""
    names = list(values)
    return [dict(zip(names, combo)) for combo in itertools.product(*(values[n] for n in names))]


def batch(base: Any, configs: Sequence[dict], seeds: int | Sequence[int], seed_offset: int = 0):
    """Stacked hparams and PRNG keys for every (config, seed) pair, config-major.

    Returns (hparams with leading axis C*S, keys [C*S, 2], index [(config_idx, seed)]).
    """
    seed_list = list(range(seed_offset, seed_offset + seeds)) if isinstance(seeds, int) else list(seeds)
    if not configs or not seed_list:
        raise ValueError("a sweep needs at least one configuration and one seed")
    hps, keys, index = [], [], []
    for ci, cfg in enumerate(configs):
        hp = replace(base, **cfg)
        for s in seed_list:
            hps.append(hp)
            keys.append(jax.random.PRNGKey(s))
            index.append((ci, s))
    return stack(hps), jnp.stack(keys), index


def run(train: Callable[[jax.Array, Any], Any], base: Any, configs: Sequence[dict],
        seeds: int | Sequence[int]) -> tuple[Any, list[dict]]:
    """jit(vmap(train)) over every (config, seed); returns (raw outputs, per-config summary rows)."""
    hp, keys, _ = batch(base, configs, seeds)
    out = jax.jit(jax.vmap(train))(keys, hp)
    n_seeds = seeds if isinstance(seeds, int) else len(seeds)
    return out, gather(out, configs, n_seeds)


def gather(outputs: Any, configs: Sequence[dict], seeds: int) -> list[dict]:
    """Per-config mean and std over seeds of every scalar-per-run output leaf."""
    flat = {"/".join(str(getattr(k, "key", getattr(k, "name", k))) for k in path): np.asarray(v)
            for path, v in jax.tree_util.tree_flatten_with_path(outputs)[0]}
    rows = []
    for ci, cfg in enumerate(configs):
        row = dict(cfg)
        for name, v in flat.items():
            per_run = v.reshape(len(configs), seeds, -1)[ci].mean(-1)
            row[f"{name}_mean"] = float(per_run.mean())
            row[f"{name}_std"] = float(per_run.std())
        rows.append(row)
    return rows


def vmap_runs(step: Callable, shared: Sequence[str] = ("iteration",)) -> Callable:
    """`jax.vmap` a loop's `step(carry) -> (carry, metrics)` over runs (seeds, configurations), keeping
    the carry fields named in `shared` unbatched.

    Under a plain `jax.vmap`, a `lax.cond` whose predicate is batched becomes a `select` that runs
    both branches every step, so a "retrain the reward model every K iterations" branch would run
    every iteration. Loops here make such predicates depend only on a schedule counter (for example
    `iteration`), which is the same in every run; passing it through unbatched keeps the conds real.
    Use `share(carry, shared)` on the vmapped initial carry first.
    """
    def axes(c):
        return c.replace(**{f: None for f in shared})

    def batched(c):
        in_axes = jax.tree.map(lambda _: 0, axes(c))
        in_axes = in_axes.replace(**{f: None for f in shared})
        return jax.vmap(step, in_axes=(in_axes,), out_axes=(in_axes, 0))(c)
    return batched


def share(carry: Any, shared: Sequence[str] = ("iteration",)) -> Any:
    """Drop the run axis of the `shared` fields of a vmapped carry (they must agree across runs)."""
    out = {}
    for f in shared:
        v = np.asarray(getattr(carry, f))
        if not (v == v.reshape(v.shape[0], -1)[0].reshape(v.shape[1:])).all():
            raise ValueError(f"carry field {f!r} differs across runs, so it cannot be shared")
        out[f] = getattr(carry, f)[0]
    return carry.replace(**out)
