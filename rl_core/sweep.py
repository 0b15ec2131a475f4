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
import os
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


# ----------------------------------------------------------------------------- sharding over devices
# A sweep's runs are independent, so the run axis (configurations x seeds) can be split over every
# device with no communication at all: each device keeps its slice of the carries (agents, buffers,
# environment states) and steps it with the vmapped step. `shard_map` makes that explicit (each
# device runs `vmap(step)` on its local runs), and `NamedSharding` places the slices. Works across
# hosts after `jax.distributed.initialize()` (see `initialize_distributed`), since the mesh is
# built from the global device list and arrays are assembled from per-device pieces.

RUN_AXIS = "runs"


def shard_map_unchecked(fn: Callable, mesh: jax.sharding.Mesh, in_specs, out_specs) -> Callable:
    """`shard_map` without replication checking, on both jax versions we support: `jax.shard_map`
    with `check_vma`, or the older `jax.experimental.shard_map` with `check_rep`."""
    if hasattr(jax, "shard_map"):
        smap = jax.shard_map
    else:
        from jax.experimental.shard_map import shard_map as smap
    try:
        return smap(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)
    except TypeError:
        return smap(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_rep=False)


def select_devices(requested: int) -> list:
    """The first `requested` devices (0 = all of them), with a clear error past the machine's count."""
    devices = jax.devices()
    n = len(devices) if requested == 0 else requested
    if not 1 <= n <= len(devices):
        raise ValueError(f"--devices {requested}: this machine has {len(devices)} device(s)")
    return devices[:n]


def run_mesh(devices: Sequence | None = None, axis: str = RUN_AXIS) -> jax.sharding.Mesh:
    """A 1-d mesh over `devices` (default: every device of every process) named `axis`."""
    devs = np.asarray(list(devices) if devices is not None else jax.devices())
    return jax.sharding.Mesh(devs, (axis,))


def padded_runs(num_runs: int, mesh: jax.sharding.Mesh) -> int:
    """The smallest multiple of the mesh size that holds `num_runs` runs."""
    d = mesh.devices.size
    return -(-num_runs // d) * d


def pad_runs(tree: Any, num_runs: int) -> Any:
    """Repeat the last run along the leading axis until there are `num_runs` (padding is dropped later)."""
    def pad(x):
        x = jnp.asarray(x)
        extra = num_runs - x.shape[0]
        if extra < 0:
            raise ValueError(f"cannot pad {x.shape[0]} runs down to {num_runs}")
        return x if extra == 0 else jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)])
    return jax.tree.map(pad, tree)


def _spec(tree: Any, shared: Sequence[str], axis: str):
    from jax.sharding import PartitionSpec as P
    specs = jax.tree.map(lambda _: P(axis), tree)
    if shared:
        specs = specs.replace(**{f: jax.tree.map(lambda _: P(), getattr(tree, f)) for f in shared})
    return specs


def shard_runs(tree: Any, mesh: jax.sharding.Mesh, shared: Sequence[str] = (), axis: str = RUN_AXIS) -> Any:
    """Place a batched pytree (leading axis = runs) so that each device holds only its slice.

    The run count must divide evenly over the mesh (`pad_runs` first). Fields named in `shared`
    (unbatched, e.g. the `iteration` of `vmap_runs`) are replicated. Multi-host safe: every process
    passes the same full values and each device takes its own piece.
    """
    from jax.sharding import NamedSharding
    specs = _spec(tree, shared, axis)
    d = mesh.devices.size

    def place(x, spec):
        x = np.asarray(x)
        if spec and x.shape[0] % d:
            raise ValueError(f"{x.shape[0]} runs do not split evenly over {d} devices; pad them with "
                             f"pad_runs(tree, padded_runs({x.shape[0]}, mesh)) first")
        sharding = NamedSharding(mesh, spec)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])
    return jax.tree.map(place, tree, specs)


def sharded_step(step: Callable, mesh: jax.sharding.Mesh, example_carry: Any, shared: Sequence[str] = (),
                 axis: str = RUN_AXIS) -> Callable:
    """`step` (already vmapped over runs: carry -> (carry, metrics)) run by every device on its own
    runs via `shard_map`. Nothing is communicated between devices; outputs stay sharded."""
    from jax.sharding import PartitionSpec as P
    specs = _spec(example_carry, shared, axis)
    return shard_map_unchecked(step, mesh, in_specs=(specs,), out_specs=(specs, P(axis)))


def first_local_value(x: Any):
    """The first element of `x` that this process holds, e.g. a counter every run shares (a sharded
    array of several hosts cannot be read whole on one)."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        x = x.addressable_shards[0].data
    return np.asarray(x).reshape(-1)[0]


def host_value(x: Any) -> np.ndarray:
    """The whole value of one array on this host, also of one spread over several processes' devices
    (gathered from them); a value the host already has (NumPy, a scalar) is returned as it is, never
    concatenated with the other processes' copies."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(jax.device_get(x))


def gather_runs(tree: Any) -> Any:
    """Host copies of (possibly sharded, possibly multi-host) arrays, for logging and reports."""
    if jax.process_count() > 1:
        return jax.tree.map(host_value, tree)
    return jax.device_get(tree)


DISTRIBUTED_ENV = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def initialize_distributed(enabled: bool) -> None:
    """`jax.distributed.initialize()` for multi-host runs. The coordinator address, process count and
    process id come from the environment variables JAX_COORDINATOR_ADDRESS (host:port of process 0),
    JAX_NUM_PROCESSES and JAX_PROCESS_ID where set (JAX itself reads only the first, so the other two
    are passed on here), and otherwise from the cluster JAX detects (SLURM, Open MPI, ...)."""
    if not enabled or getattr(jax.distributed, "is_initialized", lambda: False)():
        return
    kwargs = {}
    for name, arg in (("JAX_NUM_PROCESSES", "num_processes"), ("JAX_PROCESS_ID", "process_id")):
        text = os.environ.get(name)
        if text is not None:
            try:
                kwargs[arg] = int(text)
            except ValueError:
                raise ValueError(f"--distributed: the environment variable {name} must be an integer, "
                                 f"got {text!r}") from None
    n, i = kwargs.get("num_processes"), kwargs.get("process_id")
    if n is not None and n < 1 or i is not None and not 0 <= i < (n if n is not None else i + 1):
        raise ValueError(f"--distributed: JAX_PROCESS_ID ({i}) must be in [0, JAX_NUM_PROCESSES) and "
                         f"JAX_NUM_PROCESSES ({n}) at least 1")
    jax.distributed.initialize(**kwargs)
