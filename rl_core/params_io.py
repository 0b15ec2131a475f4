"""Network parameters as single files: flax msgpack with a small metadata header, written atomically.

For parameters that outlive a run and are read by another command (the expert SAC agent that
`experiments.collect` saves beside its datasets, read by `experiments.offline_preferences --teacher
critic`). A file holds {"meta": JSON text, "params": flax state dict}. Loading never unpickles: msgpack
holds only arrays, numbers and strings, and the parameters are restored into a template built from the
same configuration, so a file of another shape or kind fails with its path and the field that differs.
Whole training carries (optimiser state, buffers, PRNG keys) are `rl_core.checkpoint`'s job, not this.
"""
from __future__ import annotations

import json

import jax
import numpy as np
from flax import serialization

from rl_core.logging import atomic_path


def save_params(path: str, params, meta: dict) -> None:
    """Write `params` (a pytree of arrays) and the JSON-serialisable `meta` to `path`, atomically."""
    payload = {"meta": json.dumps(meta, sort_keys=True),
               "params": serialization.to_state_dict(jax.device_get(params))}
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(serialization.msgpack_serialize(payload))


def read_meta(path: str) -> dict:
    """The metadata header of a file written by `save_params` (ValueError naming the file otherwise)."""
    return _read(path)[0]


def _read(path: str):
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise ValueError(f"{path}: cannot read the parameter file: {e}") from e
    try:
        payload = serialization.msgpack_restore(raw)
        meta = json.loads(payload["meta"])
        params = payload["params"]
    except Exception as e:  # noqa: BLE001 - any msgpack/JSON/structure error, reported with the file
        raise ValueError(f"{path}: not a parameter file written by rl_core.params_io ({type(e).__name__}: {e})") from e
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: the metadata header is not a JSON object")
    return meta, params


def check_meta(path: str, meta: dict, expect: dict) -> None:
    """ValueError naming the field unless every key of `expect` equals `meta`'s (the header of `path`)."""
    for key, want in expect.items():
        if key not in meta:
            raise ValueError(f"{path}: metadata has no field '{key}' (expected {want!r})")
        got = meta[key]
        if (list(got) if isinstance(got, (list, tuple)) else got) != (list(want) if isinstance(want, (list, tuple))
                                                                       else want):
            raise ValueError(f"{path}: metadata field '{key}' is {got!r}, expected {want!r}")


def load_params(path: str, template, expect: dict | None = None):
    """(params, meta) from `path`, restored into `template`'s structure. Every key of `expect` must
    equal the file's metadata, and every array the template's shape; else ValueError naming the field.
    (`check_meta(path, read_meta(path), expect)` checks the metadata alone, before a template is built.)"""
    meta, raw = _read(path)
    check_meta(path, meta, expect or {})
    try:
        params = serialization.from_state_dict(template, raw)
    except Exception as e:  # noqa: BLE001 - missing or extra leaves
        raise ValueError(f"{path}: the parameters do not match the expected structure: {e}") from e
    flat_t = jax.tree_util.tree_flatten_with_path(template)[0]
    for (p, want), got in zip(flat_t, jax.tree.leaves(params)):
        if np.shape(got) != np.shape(want):
            raise ValueError(f"{path}: parameter {jax.tree_util.keystr(p)} has shape {np.shape(got)}, "
                             f"expected {np.shape(want)}")
        if not np.all(np.isfinite(np.asarray(got, np.float64))):
            raise ValueError(f"{path}: parameter {jax.tree_util.keystr(p)} holds NaN or inf")
    return jax.tree.map(lambda x, t: np.asarray(x, np.asarray(t).dtype), params, template), meta
