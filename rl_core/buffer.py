"""A device-resident trajectory replay buffer as pure functions, usable inside `lax.scan`.

Storage is time-major: every leaf has shape [capacity, num_envs, ...], row `t` holding the
transitions that all environments produced at one vectorised step. Keeping that structure (rather
than a flat ring) means column `e` is environment e's trajectory in time order, so contiguous
segments of one episode can be sampled; preference learning needs that. Each item also stores its
`episode_step` (index within its episode). Deliberately left out: prioritised sampling.

    buffer = make_trajectory_buffer(capacity, num_envs)
    state = buffer.init(example_transition)       # example has no batch axes
    state = buffer.add(state, transitions)        # leaves [num_envs, ...]
    batch = buffer.sample(state, key, batch_size) # leaves [batch_size, ...]
"""
from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class BufferState:
    """Ring storage [capacity, num_envs, ...] plus the write position and the number of rows filled."""

    data: Any
    episode_step: jax.Array  # [capacity, num_envs] int32, step of the item within its episode
    insert_row: jax.Array  # [] int32, row the next add writes
    rows_filled: jax.Array  # [] int32, min(rows added, capacity)


class Segments(NamedTuple):
    """Contiguous pieces of single trajectories, leaves [batch, length, ...]."""

    data: Any
    mask: jax.Array  # [batch, length] bool, False after the episode ended inside the segment
    env_index: jax.Array  # [batch] int32
    start_step: jax.Array  # [batch] int32 episode_step of the first item
    valid: jax.Array  # [batch] bool: the whole window lies inside one episode (no boundary inside)
    start_row: jax.Array  # [batch] int32 buffer row of the first item (row t + i holds item i, mod capacity)


class TrajectoryBuffer(NamedTuple):
    init: Callable[[Any], BufferState]
    add: Callable[..., BufferState]
    sample: Callable[[BufferState, jax.Array, int], Any]
    sample_segments: Callable[[BufferState, jax.Array, int, int], Segments]
    sample_episode_segments: Callable[..., Segments]
    can_sample: Callable[[BufferState, int], jax.Array]
    size: Callable[[BufferState], jax.Array]
    sample_recent: Callable[[BufferState, jax.Array, int, int], Any]


def make_trajectory_buffer(capacity: int, num_envs: int) -> TrajectoryBuffer:
    """Build the pure functions of a buffer holding `capacity` vectorised steps of `num_envs` envs."""
    if capacity <= 0 or num_envs <= 0:
        raise ValueError(f"capacity and num_envs must be positive, got capacity={capacity}, num_envs={num_envs}")

    def init(example: Any) -> BufferState:
        data = jax.tree.map(lambda x: jnp.zeros((capacity, num_envs) + jnp.shape(x), jnp.asarray(x).dtype), example)
        return BufferState(data=data, episode_step=jnp.zeros((capacity, num_envs), jnp.int32),
                           insert_row=jnp.zeros((), jnp.int32), rows_filled=jnp.zeros((), jnp.int32))

    def add(state: BufferState, items: Any, episode_step: jax.Array | None = None) -> BufferState:
        """Write one vectorised step (leaves [num_envs, ...]) at the insert row, overwriting the oldest."""
        row = state.insert_row
        data = jax.tree.map(lambda buf, x: jax.lax.dynamic_update_index_in_dim(buf, x.astype(buf.dtype), row, 0),
                            state.data, items)
        if episode_step is None:
            episode_step = jnp.zeros((num_envs,), jnp.int32)
        steps = jax.lax.dynamic_update_index_in_dim(state.episode_step, episode_step.astype(jnp.int32), row, 0)
        return BufferState(data=data, episode_step=steps, insert_row=(row + 1) % capacity,
                           rows_filled=jnp.minimum(state.rows_filled + 1, capacity))

    def size(state: BufferState) -> jax.Array:
        return state.rows_filled * num_envs

    def can_sample(state: BufferState, batch_size: int) -> jax.Array:
        return size(state) >= batch_size

    def sample(state: BufferState, key: jax.Array, batch_size: int) -> Any:
        """Uniform sample with replacement over the filled items."""
        flat = jax.random.randint(key, (batch_size,), 0, jnp.maximum(size(state), 1))
        rows, envs = flat // num_envs, flat % num_envs
        return jax.tree.map(lambda x: x[rows, envs], state.data)

    def sample_recent(state: BufferState, key: jax.Array, batch_size: int, rows: int) -> Any:
        """Uniform sample with replacement over the items of the last `rows` rows written (all envs);
        over every filled item while fewer rows are filled."""
        if rows <= 0:
            raise ValueError(f"rows must be positive, got {rows}")
        if rows > capacity:
            raise ValueError(f"rows ({rows}) is more than the buffer holds ({capacity} rows)")
        k_row, k_env = jax.random.split(key)
        window = jnp.maximum(jnp.minimum(rows, state.rows_filled), 1)
        back = jax.random.randint(k_row, (batch_size,), 0, window)  # 0 = the newest row
        r = (state.insert_row - 1 - back) % capacity
        e = jax.random.randint(k_env, (batch_size,), 0, num_envs)
        return jax.tree.map(lambda x: x[r, e], state.data)

    def sample_segments(state: BufferState, key: jax.Array, batch_size: int, length: int) -> Segments:
        """Sample `batch_size` windows of `length` consecutive steps of one environment each.

        A window never crosses the ring's write position. `mask` is False after the first item
        whose `done` is set, so segments that run into a new episode can be cut by the caller;
        `valid` says whether the whole window is one piece of one episode.
        """
        k_row, k_env = jax.random.split(key)
        oldest = jnp.where(state.rows_filled < capacity, 0, state.insert_row)
        num_starts = jnp.maximum(state.rows_filled - length + 1, 1)
        offset = jax.random.randint(k_row, (batch_size,), 0, num_starts)
        envs = jax.random.randint(k_env, (batch_size,), 0, num_envs)
        rows = (oldest + offset[:, None] + jnp.arange(length)[None, :]) % capacity  # [batch, length]
        seg = jax.tree.map(lambda x: x[rows, envs[:, None]], state.data)
        steps = state.episode_step[rows, envs[:, None]]  # [batch, length]
        contiguous = jnp.all(steps[:, 1:] == steps[:, :-1] + 1, axis=1)  # no auto-reset inside
        if hasattr(seg, "done"):
            done = seg.done
            ended_before = jnp.cumsum(done, axis=1) - done  # dones strictly before each position
            mask = ended_before == 0
            contiguous = jnp.logical_and(contiguous, ~jnp.any(done[:, :-1], axis=1))
        else:
            mask = jnp.ones((batch_size, length), bool)
        enough = state.rows_filled >= length
        return Segments(data=seg, mask=mask, env_index=envs, start_step=steps[:, 0],
                        valid=jnp.logical_and(contiguous, enough), start_row=rows[:, 0].astype(jnp.int32))

    def sample_episode_segments(state: BufferState, key: jax.Array, batch_size: int, length: int,
                                oversample: int = 4) -> Segments:
        """Like `sample_segments`, but every returned window lies inside a single episode.

        Draws `oversample * batch_size` candidate windows and keeps valid ones first (in random
        order). If fewer than `batch_size` candidates are valid (episodes shorter than `length`,
        or too little data), the rest come back with `valid=False`; callers must mask them out.
        A segment may end with its episode's final step, never run past it.
        """
        k_seg, k_order = jax.random.split(key)
        cand = sample_segments(state, k_seg, oversample * batch_size, length)
        score = cand.valid.astype(jnp.float32) + 0.5 * jax.random.uniform(k_order, cand.valid.shape)
        _, idx = jax.lax.top_k(score, batch_size)
        return jax.tree.map(lambda x: x[idx], cand)

    return TrajectoryBuffer(init=init, add=add, sample=sample, sample_segments=sample_segments,
                            sample_episode_segments=sample_episode_segments, can_sample=can_sample, size=size,
                            sample_recent=sample_recent)


def sample_from_arrays(data: Any, key: jax.Array, batch_size: int) -> Any:
    """Uniformly sample `batch_size` items (with replacement) from a pytree of flat arrays [N, ...]."""
    n = jax.tree.leaves(data)[0].shape[0]
    idx = jax.random.randint(key, (batch_size,), 0, n)
    return jax.tree.map(lambda x: x[idx], data)


def _packable(leaf) -> bool:
    """Whether float32 holds every value of `leaf` exactly (bools, floats of <= 32 bits, small integers)."""
    dt = jnp.dtype(leaf.dtype)
    if dt == jnp.bool_ or (jnp.issubdtype(dt, jnp.floating) and dt.itemsize <= 4):
        return True
    if jnp.issubdtype(dt, jnp.integer) and not isinstance(leaf, jax.core.Tracer):
        return leaf.size == 0 or int(np.abs(np.asarray(leaf)).max()) < 2**24
    return False


def _flat_leaves(data: Any, name: str):
    leaves, treedef = jax.tree.flatten(data)
    if not leaves:
        raise ValueError(f"{name}: data has no arrays")
    n = leaves[0].shape[0]
    for i, leaf in enumerate(leaves):
        if leaf.ndim == 0 or leaf.shape[0] != n:
            raise ValueError(f"{name}: leaf {i} has shape {leaf.shape}, expected a leading axis of {n}")
    return leaves, treedef, n


def _pack(leaves, n: int, packed: list[int]):
    """The packed leaves as one float32 matrix [n, F], and the others ({index: array})."""
    matrix = jnp.concatenate([jnp.asarray(leaves[i]).reshape(n, -1).astype(jnp.float32) for i in packed], axis=1)
    return matrix, {i: jnp.asarray(leaf) for i, leaf in enumerate(leaves) if i not in packed}


def _unpack(rows, loose_rows, leaves, packed, widths, treedef, batch_size: int):
    out, start = [None] * len(leaves), 0
    for i, w in zip(packed, widths):
        out[i] = rows[:, start:start + w].reshape((batch_size,) + leaves[i].shape[1:]).astype(leaves[i].dtype)
        start += w
    for i, v in loose_rows.items():
        out[i] = v
    return jax.tree.unflatten(treedef, out)


def make_packed_sampler(data: Any) -> Callable[[jax.Array, int], Any]:
    """`sample(key, batch_size)`, equal to `sample_from_arrays(data, key, batch_size)`, from one gather.

    The leaves of `data` (flat arrays [N, ...]) are packed once into a float32 matrix [N, F], so a
    batch is a single row gather instead of one per leaf (six for a `Transition`); on a GPU each
    gather is a separate kernel. Booleans and integers come back with their own dtype and value.
    Leaves that float32 cannot hold exactly (float64, integers beyond 2^24) are gathered on their own.
    """
    leaves, treedef, n = _flat_leaves(data, "make_packed_sampler")
    packed = [i for i, leaf in enumerate(leaves) if _packable(leaf)]
    widths = [int(math.prod(leaves[i].shape[1:])) for i in packed]
    matrix, loose = _pack(leaves, n, packed)

    def sample(key: jax.Array, batch_size: int) -> Any:
        idx = jax.random.randint(key, (batch_size,), 0, n)
        return _unpack(matrix[idx], {i: leaf[idx] for i, leaf in loose.items()}, leaves, packed, widths, treedef,
                       batch_size)

    return sample


def make_stacked_sampler(datasets: list[Any]) -> Callable[[jax.Array, int, jax.Array], Any]:
    """`sample(key, batch_size, which)`: a batch from dataset `which` (an int, traced or not) of several.

    The datasets (pytrees of one structure whose leaves have the same shape past the leading axis,
    of any lengths) are packed as `make_packed_sampler` packs one, zero-padded to the longest and
    stacked, so a vmap over runs can train each run on its own dataset in one program. A batch from
    dataset d is the one `make_packed_sampler(datasets[d])` draws with the same key: the index is
    drawn below that dataset's own length, so the padding is never sampled.
    """
    if not datasets:
        raise ValueError("make_stacked_sampler: no datasets")
    flat = [_flat_leaves(d, f"make_stacked_sampler: dataset {j}") for j, d in enumerate(datasets)]
    leaves, treedef, _ = flat[0]
    for j, (other, tdef, _) in enumerate(flat[1:], 1):
        if tdef != treedef:
            raise ValueError(f"make_stacked_sampler: dataset {j} has another structure than dataset 0 "
                             f"({tdef} against {treedef})")
        for i, (a, b) in enumerate(zip(leaves, other)):
            if a.shape[1:] != b.shape[1:] or jnp.dtype(a.dtype) != jnp.dtype(b.dtype):
                raise ValueError(f"make_stacked_sampler: leaf {i} of dataset {j} is {b.dtype}{list(b.shape[1:])} "
                                 f"per row, dataset 0's is {a.dtype}{list(a.shape[1:])}")
    sizes = [n for _, _, n in flat]
    longest = max(sizes)
    packed = [i for i in range(len(leaves)) if all(_packable(f[0][i]) for f in flat)]
    widths = [int(math.prod(leaves[i].shape[1:])) for i in packed]

    def padded(x, n):
        return jnp.concatenate([x, jnp.zeros((longest - n,) + x.shape[1:], x.dtype)]) if n < longest else x

    mats, looses = zip(*(_pack(lv, n, packed) for lv, _, n in flat))
    matrix = jnp.stack([padded(m, n) for m, n in zip(mats, sizes)])  # [D, longest, F]
    loose = {i: jnp.stack([padded(lo[i], n) for lo, n in zip(looses, sizes)]) for i in looses[0]}
    size = jnp.asarray(sizes, jnp.int32)

    def sample(key: jax.Array, batch_size: int, which) -> Any:
        idx = jax.random.randint(key, (batch_size,), 0, size[which])
        return _unpack(matrix[which, idx], {i: v[which, idx] for i, v in loose.items()}, leaves, packed, widths,
                       treedef, batch_size)

    return sample
