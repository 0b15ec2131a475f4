"""Preference datasets on disk: pairs or rankings of segments with labels (format "rl-preferences-v1").

One HDF5 file, written atomically (temporary file, fsync, rename). Attributes: `format`
("rl-preferences-v1"), `kind` ("pairs" or "rankings") and `metadata` (JSON: environment, segment
length, who labelled, ...). Datasets, with N queries, segment length H, k segments per ranking:

kind = "pairs"
    obs_a, obs_b           float32 [N, H, obs_dim]
    actions_a, actions_b   float32 [N, H, action_dim]
    next_obs_a, next_obs_b float32 [N, H, obs_dim]
    labels                 float32 [N]  P(a ≻ b): 1 = a preferred, 0 = b preferred, 0.5 = equal
    rewards_a, rewards_b   float32 [N, H]  optional: hidden true rewards, for evaluation only
kind = "rankings"
    obs, actions, next_obs [N, k, H, ...]
    order                  int32 [N, k]  segment indices, best first (a permutation of 0..k-1)
    rewards                float32 [N, k, H]  optional

"Can't tell" answers are not stored: a query without a usable answer has no row. The loader
validates every field and raises `DatasetError` naming the file and the field: missing fields,
mismatched shapes, segments of unequal length, labels outside {0, 0.5, 1}, orders that are not
permutations, NaN/inf, observation or action sizes different from the environment's. Nothing is
unpickled.
"""
from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np

from rl_core.datasets import DatasetError, _atomic_h5, _open_h5, _read
from rl_core.types import PreferenceBatch, RankingBatch, Segment

FORMAT = "rl-preferences-v1"
LABELS = (0.0, 0.5, 1.0)


def _segment_arrays(seg: Segment, suffix: str) -> dict[str, np.ndarray]:
    out = {f"obs{suffix}": np.asarray(seg.obs, np.float32), f"actions{suffix}": np.asarray(seg.action, np.float32),
           f"next_obs{suffix}": np.asarray(seg.next_obs, np.float32)}
    if seg.reward is not None:
        out[f"rewards{suffix}"] = np.asarray(seg.reward, np.float32)
    return out


def validate_pairs(arrays: dict[str, np.ndarray], source: str = "preferences", obs_dim: int | None = None,
                   action_dim: int | None = None) -> None:
    """Check a dict of "pairs" arrays; raises DatasetError naming the field."""
    for k in ("obs_a", "obs_b", "actions_a", "actions_b", "next_obs_a", "next_obs_b", "labels"):
        if k not in arrays:
            raise DatasetError(f"{source}: missing field {k!r}")
    labels = arrays["labels"]
    if labels.ndim != 1:
        raise DatasetError(f"{source}: field 'labels' must be [N], got shape {labels.shape}")
    n = labels.shape[0]
    for side in ("a", "b"):
        o, a, no = arrays[f"obs_{side}"], arrays[f"actions_{side}"], arrays[f"next_obs_{side}"]
        for name, x in ((f"obs_{side}", o), (f"actions_{side}", a), (f"next_obs_{side}", no)):
            if x.ndim != 3 or x.shape[0] != n:
                raise DatasetError(f"{source}: field {name!r} must be [N={n}, H, dim], got shape {x.shape}")
        if no.shape != o.shape:
            raise DatasetError(f"{source}: field 'next_obs_{side}' has shape {no.shape}, 'obs_{side}' {o.shape}")
        if a.shape[1] != o.shape[1]:
            raise DatasetError(f"{source}: field 'actions_{side}' has segment length {a.shape[1]}, "
                               f"'obs_{side}' {o.shape[1]}")
    if arrays["obs_a"].shape[1] != arrays["obs_b"].shape[1]:
        raise DatasetError(f"{source}: segments of unequal length: 'obs_a' has H={arrays['obs_a'].shape[1]}, "
                           f"'obs_b' has H={arrays['obs_b'].shape[1]}")
    if arrays["obs_a"].shape[2] != arrays["obs_b"].shape[2] or arrays["actions_a"].shape[2] != arrays["actions_b"].shape[2]:
        raise DatasetError(f"{source}: fields 'obs_a'/'obs_b' or 'actions_a'/'actions_b' differ in size")
    bad = ~np.isin(labels, LABELS)
    if bad.any():
        raise DatasetError(f"{source}: field 'labels' must hold only 0, 0.5 or 1; row {int(np.argmax(bad))} is "
                           f"{labels[np.argmax(bad)]!r}")
    for side in ("a", "b"):
        r = arrays.get(f"rewards_{side}")
        if r is not None and r.shape != arrays[f"obs_{side}"].shape[:2]:
            raise DatasetError(f"{source}: field 'rewards_{side}' must be [N, H] = {arrays[f'obs_{side}'].shape[:2]}, "
                               f"got {r.shape}")
    _check_common(arrays, source, obs_dim, action_dim, ("obs_a", "obs_b", "next_obs_a", "next_obs_b"),
                  ("actions_a", "actions_b"))


def validate_rankings(arrays: dict[str, np.ndarray], source: str = "preferences", obs_dim: int | None = None,
                      action_dim: int | None = None) -> None:
    for k in ("obs", "actions", "next_obs", "order"):
        if k not in arrays:
            raise DatasetError(f"{source}: missing field {k!r}")
    order = arrays["order"]
    if order.ndim != 2:
        raise DatasetError(f"{source}: field 'order' must be [N, k], got shape {order.shape}")
    n, k = order.shape
    if k < 2:
        raise DatasetError(f"{source}: field 'order' ranks {k} segment(s) per query; a ranking needs at least 2")
    for name in ("obs", "actions", "next_obs"):
        x = arrays[name]
        if x.ndim != 4 or x.shape[:2] != (n, k):
            raise DatasetError(f"{source}: field {name!r} must be [N={n}, k={k}, H, dim], got shape {x.shape}")
    if arrays["actions"].shape[2] != arrays["obs"].shape[2] or arrays["next_obs"].shape != arrays["obs"].shape:
        raise DatasetError(f"{source}: fields 'obs', 'actions', 'next_obs' disagree on shape "
                           f"({arrays['obs'].shape}, {arrays['actions'].shape}, {arrays['next_obs'].shape})")
    if not np.issubdtype(order.dtype, np.integer):
        raise DatasetError(f"{source}: field 'order' must hold integers, got {order.dtype}")
    if not (np.sort(order, axis=1) == np.arange(k)[None]).all():
        row = int(np.argmax(~(np.sort(order, axis=1) == np.arange(k)[None]).all(1)))
        raise DatasetError(f"{source}: field 'order' row {row} is not a permutation of 0..{k - 1}: {order[row]}")
    r = arrays.get("rewards")
    if r is not None and r.shape != arrays["obs"].shape[:3]:
        raise DatasetError(f"{source}: field 'rewards' must be [N, k, H] = {arrays['obs'].shape[:3]}, got {r.shape}")
    _check_common(arrays, source, obs_dim, action_dim, ("obs", "next_obs"), ("actions",))


def _check_common(arrays, source, obs_dim, action_dim, obs_keys, act_keys):
    for name, x in arrays.items():
        if np.issubdtype(x.dtype, np.floating) and not np.isfinite(x).all():
            raise DatasetError(f"{source}: field {name!r} contains NaN or inf")
    if obs_dim is not None:
        for name in obs_keys:
            if arrays[name].shape[-1] != obs_dim:
                raise DatasetError(f"{source}: field {name!r} has observation size {arrays[name].shape[-1]}, "
                                   f"the environment's is {obs_dim}")
    if action_dim is not None:
        for name in act_keys:
            if arrays[name].shape[-1] != action_dim:
                raise DatasetError(f"{source}: field {name!r} has action size {arrays[name].shape[-1]}, "
                                   f"the environment's is {action_dim}")


def save_pairs(path: str, batch: PreferenceBatch, metadata: dict | None = None) -> None:
    """Write the answered pairs of `batch` (weight > 0) atomically."""
    keep = np.asarray(batch.weight) > 0
    arrays = {**_segment_arrays(batch.a, "_a"), **_segment_arrays(batch.b, "_b"),
              "labels": np.asarray(batch.label, np.float32)}
    arrays = {k: v[keep] for k, v in arrays.items()}
    validate_pairs(arrays, path)
    _write(path, "pairs", arrays, metadata)


def save_rankings(path: str, batch: RankingBatch, metadata: dict | None = None) -> None:
    keep = np.asarray(batch.weight) > 0
    arrays = {**_segment_arrays(batch.segments, ""), "order": np.asarray(batch.order, np.int32)}
    arrays = {k: v[keep] for k, v in arrays.items()}
    validate_rankings(arrays, path)
    _write(path, "rankings", arrays, metadata)


def _write(path, kind, arrays, metadata):
    def write(f):
        for k, v in arrays.items():
            f.create_dataset(k, data=v, compression="gzip", compression_opts=4)
        f.attrs["format"] = FORMAT
        f.attrs["kind"] = kind
        f.attrs["metadata"] = json.dumps(metadata or {})
    _atomic_h5(path, write)


def _attr(f, name):
    v = f.attrs.get(name)
    return v.decode() if isinstance(v, bytes) else v


def load(path: str, obs_dim: int | None = None, action_dim: int | None = None):
    """Load a preference file: returns (PreferenceBatch or RankingBatch, metadata dict)."""
    with _open_h5(path) as f:
        if _attr(f, "format") != FORMAT:
            raise DatasetError(f"{path}: attribute 'format' is {_attr(f, 'format')!r}, expected {FORMAT!r}")
        kind = _attr(f, "kind")
        try:
            meta = json.loads(_attr(f, "metadata") or "{}")
        except json.JSONDecodeError as e:
            raise DatasetError(f"{path}: attribute 'metadata' is not valid JSON: {e}") from e
        arrays = {k: _read(f, k, path) for k in f.keys()}
    if kind == "pairs":
        validate_pairs(arrays, path, obs_dim, action_dim)

        def seg(side):
            return Segment(obs=jnp.asarray(arrays[f"obs_{side}"]), action=jnp.asarray(arrays[f"actions_{side}"]),
                           next_obs=jnp.asarray(arrays[f"next_obs_{side}"]),
                           reward=jnp.asarray(arrays.get(f"rewards_{side}", np.zeros(arrays[f"obs_{side}"].shape[:2]))))
        labels = jnp.asarray(arrays["labels"], jnp.float32)
        return PreferenceBatch(a=seg("a"), b=seg("b"), label=labels, weight=jnp.ones_like(labels)), meta
    if kind == "rankings":
        validate_rankings(arrays, path, obs_dim, action_dim)
        segs = Segment(obs=jnp.asarray(arrays["obs"]), action=jnp.asarray(arrays["actions"]),
                       next_obs=jnp.asarray(arrays["next_obs"]),
                       reward=jnp.asarray(arrays.get("rewards", np.zeros(arrays["obs"].shape[:3]))))
        order = jnp.asarray(arrays["order"], jnp.int32)
        return RankingBatch(segments=segs, order=order, weight=jnp.ones(order.shape[0])), meta
    raise DatasetError(f"{path}: attribute 'kind' must be 'pairs' or 'rankings', got {kind!r}")
