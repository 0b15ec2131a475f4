"""Offline datasets: the container, validation, our HDF5 format, and D4RL / Minari loaders.

## Our format (`.h5`, format "rl-offline-v1")
One HDF5 file. Root datasets use D4RL's keys, one row per transition, in trajectory order:
  observations [N, obs_dim] float32, actions [N, act_dim] float32 (or [N] int32 for discrete),
  rewards [N] float32, terminals [N] bool (s' is terminal), timeouts [N] bool (a time limit or the
  end of collection cut the episode at s'), next_observations [N, obs_dim] float32.
Root attribute `format` = "rl-offline-v1" and `metadata` = a JSON object with at least: env,
backend, versions (package -> version), policy (how the data was made), policy_returns, and
ref_min_score / ref_max_score (random and expert reference returns for the normalised score
100 (R - R_random) / (R_expert - R_random)).

The compact variant (format "rl-offline-v1-compact", `save(..., compact=True)`) holds the same
arrays but next_observations: in its place `next_observations_rows` [M] int64 (ascending, ending at
N-1) lists the rows whose s' is not the next row's observation (bitwise; episode ends and the last
row), and `next_observations_at_rows` [M, obs_dim] their s'. Loading rebuilds next_observations to
the same bytes. Earlier versions of this code refuse it by its format name.

Files are written to a temporary name beside the target and renamed into place, so a crash never
leaves a half-written dataset under the final name. Nothing is ever unpickled: HDF5 holds plain
arrays and the metadata is JSON. D4RL HDF5 files with the same keys load as they are; where
next_observations is absent it is taken from the next row, and the rows whose successor is unknown
(cut by a time limit) are dropped. Minari datasets stored locally (`<dir>/data/main_data.hdf5` with
one group per episode) load without the minari package.
"""
from __future__ import annotations

import json
import os
import tempfile
from typing import Any

import jax.numpy as jnp
import numpy as np
from flax import struct

from rl_core.types import EnvSpec, Transition

FORMAT = "rl-offline-v1"
# the same arrays with next_observations kept only where a row's successor is not the next row's observation
# (episode ends): lossless, about 40% smaller (walker2d medium-replay: 22.3 MB to 13.1 MB); older versions of
# this code refuse it by its name rather than misread it
COMPACT_FORMAT = "rl-offline-v1-compact"
KEYS = ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations")


class DatasetError(ValueError):
    """A dataset is corrupt, mismatched or malformed; the message names the field."""


@struct.dataclass
class OfflineDataset:
    """Flat transitions [N, ...] plus JSON-serialisable metadata (static)."""

    observations: Any
    actions: Any
    rewards: Any
    terminals: Any
    timeouts: Any
    next_observations: Any
    metadata: dict = struct.field(pytree_node=False, default_factory=dict)

    @property
    def size(self) -> int:
        return int(self.rewards.shape[0])

    def as_transitions(self) -> Transition:
        """The dataset as one batched `Transition` on the device."""
        return Transition(obs=jnp.asarray(self.observations), action=jnp.asarray(self.actions),
                          reward=jnp.asarray(self.rewards), next_obs=jnp.asarray(self.next_observations),
                          terminated=jnp.asarray(self.terminals, bool), truncated=jnp.asarray(self.timeouts, bool))

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(getattr(self, k)) for k in KEYS}

    def fingerprint(self) -> str:
        """SHA-256 of every array (its name, dtype, shape and bytes): a resumed run checks that it trains on
        the data it started on (`driver.check_settings`), whatever the file is called."""
        import hashlib
        h = hashlib.sha256()
        for k, v in self.arrays().items():
            v = np.ascontiguousarray(v)
            h.update(f"{k}:{v.dtype.str}:{v.shape};".encode())
            h.update(v.tobytes())
        return h.hexdigest()

    def normalized_score(self, episode_return):
        """100 (R - R_random) / (R_expert - R_random), from the metadata's reference returns."""
        lo, hi = self.metadata.get("ref_min_score"), self.metadata.get("ref_max_score")
        if lo is None or hi is None:
            raise DatasetError("metadata lacks ref_min_score / ref_max_score, so no normalised score exists")
        return 100.0 * (np.asarray(episode_return) - lo) / (hi - lo)

    def episode_returns(self) -> np.ndarray:
        """Undiscounted return of every complete episode (ended by a terminal or timeout)."""
        ends = np.flatnonzero(np.logical_or(self.terminals, self.timeouts))
        sums = np.cumsum(np.asarray(self.rewards, np.float64))
        starts = np.concatenate([[-1], ends[:-1]])
        return sums[ends] - np.where(starts >= 0, sums[np.maximum(starts, 0)], 0.0)


def from_transitions(tr: Transition, metadata: dict | None = None) -> OfflineDataset:
    """Build a dataset from a flat `Transition` [N, ...]."""
    return OfflineDataset(observations=np.asarray(tr.obs, np.float32), actions=np.asarray(tr.action),
                          rewards=np.asarray(tr.reward, np.float32), terminals=np.asarray(tr.terminated, bool),
                          timeouts=np.asarray(tr.truncated, bool), next_observations=np.asarray(tr.next_obs, np.float32),
                          metadata=dict(metadata or {}))


def concatenate(datasets: list[OfflineDataset], metadata: dict) -> OfflineDataset:
    """Join datasets end to end (e.g. medium + expert = medium-expert)."""
    arrs = {k: np.concatenate([d.arrays()[k] for d in datasets]) for k in KEYS}
    return OfflineDataset(**arrs, metadata=metadata)


def validate(ds: OfflineDataset, spec: EnvSpec | None = None, source: str = "dataset") -> OfflineDataset:
    """Check shapes, dtypes, finiteness and bounds; raise DatasetError naming the field."""
    arrs = ds.arrays()
    n = arrs["rewards"].shape[0] if arrs["rewards"].ndim else -1
    if arrs["rewards"].ndim != 1:
        raise DatasetError(f"{source}: field 'rewards' must be 1-D [N], got shape {arrs['rewards'].shape}")
    if n == 0:
        raise DatasetError(f"{source}: field 'rewards' is empty; the dataset has no transitions")
    for k in KEYS:
        a = arrs[k]
        if a.shape[:1] != (n,):
            raise DatasetError(f"{source}: field {k!r} has {a.shape[0] if a.ndim else 0} rows, expected {n} "
                               f"(the length of 'rewards')")
    for k in ("observations", "next_observations", "rewards"):
        if not np.issubdtype(arrs[k].dtype, np.floating):
            raise DatasetError(f"{source}: field {k!r} must be floating point, got dtype {arrs[k].dtype}")
    for k in ("terminals", "timeouts"):
        a = arrs[k]
        if a.ndim != 1 or not (a.dtype == bool or np.isin(a, (0, 1)).all()):
            raise DatasetError(f"{source}: field {k!r} must be a 1-D array of booleans (0/1)")
    if arrs["observations"].ndim != 2 or arrs["next_observations"].shape != arrs["observations"].shape:
        raise DatasetError(f"{source}: fields 'observations' {arrs['observations'].shape} and 'next_observations' "
                           f"{arrs['next_observations'].shape} must both be [N, obs_dim]")
    for k in ("observations", "actions", "rewards", "next_observations"):
        a = arrs[k]
        if np.issubdtype(a.dtype, np.floating):
            bad = ~np.isfinite(a)
            if bad.any():
                row = int(np.argwhere(bad)[0][0])
                raise DatasetError(f"{source}: field {k!r} contains NaN or inf (first at row {row})")
    if spec is not None:
        if arrs["observations"].shape[1] != spec.observation_size:
            raise DatasetError(f"{source}: field 'observations' has size {arrs['observations'].shape[1]} but "
                               f"environment {spec.name!r} observes {spec.observation_size}")
        a = arrs["actions"]
        if spec.discrete:
            if a.ndim != 1 or not np.issubdtype(a.dtype, np.integer):
                raise DatasetError(f"{source}: field 'actions' must be integer [N] for discrete env {spec.name!r}")
            if a.min() < 0 or a.max() >= spec.action_size:
                raise DatasetError(f"{source}: field 'actions' has values outside [0, {spec.action_size})")
        else:
            if a.ndim != 2 or a.shape[1] != spec.action_size:
                raise DatasetError(f"{source}: field 'actions' has shape {a.shape} but environment {spec.name!r} "
                                   f"takes actions of size {spec.action_size}")
            tol = 1e-5
            if a.min() < spec.action_low - tol or a.max() > spec.action_high + tol:
                raise DatasetError(f"{source}: field 'actions' has values in [{a.min():.4g}, {a.max():.4g}], outside "
                                   f"the action bounds [{spec.action_low}, {spec.action_high}]")
    return ds


def _atomic_h5(path: str, write) -> None:
    import h5py
    path = os.path.abspath(path)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".h5", dir=os.path.dirname(path))
    os.close(fd)
    try:
        with h5py.File(tmp, "w") as f:
            write(f)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def save(path: str, ds: OfflineDataset, compact: bool = False) -> None:
    """Validate, then write `ds` atomically in our HDF5 format.

    `compact=True` writes COMPACT_FORMAT: `next_observations` only at the rows whose successor is not the
    next row's observation (`next_observations_rows`, ascending, and `next_observations_at_rows`), the
    rest being rebuilt from `observations` on loading, to the same bytes (and fingerprint)."""
    validate(ds, source=path)
    arrays = ds.arrays()
    if compact:
        obs, nxt = arrays["observations"], arrays.pop("next_observations")
        follows = np.zeros(len(obs), bool)
        def as_bytes(x):  # compared bitwise, so that -0.0 and 0.0 stay apart
            return np.ascontiguousarray(x).view(np.uint8).reshape(len(x), -1)
        follows[:-1] = np.all(as_bytes(nxt[:-1]) == as_bytes(obs[1:]), axis=1)
        rows = np.flatnonzero(~follows)
        arrays["next_observations_rows"], arrays["next_observations_at_rows"] = rows.astype(np.int64), nxt[rows]

    def write(f):
        for k, v in arrays.items():
            f.create_dataset(k, data=v, compression="gzip", compression_opts=4, shuffle=True)  # shuffle: 12% smaller
        f.attrs["format"] = COMPACT_FORMAT if compact else FORMAT
        f.attrs["metadata"] = json.dumps(ds.metadata)
    _atomic_h5(path, write)


def _next_observations_from_rows(f, obs: np.ndarray, path: str) -> np.ndarray:
    """A COMPACT_FORMAT file's next_observations: the next row's observation, except at its listed rows."""
    rows, at = _read(f, "next_observations_rows", path), _read(f, "next_observations_at_rows", path)
    n = len(obs)
    if rows.ndim != 1 or not np.issubdtype(rows.dtype, np.integer):
        raise DatasetError(f"{path}: field 'next_observations_rows' must be a 1-D integer array, got {rows.dtype}"
                           f"{list(rows.shape)}")
    if n and (rows.size == 0 or rows[-1] != n - 1 or rows.min() < 0 or np.any(np.diff(rows) <= 0)):
        raise DatasetError(f"{path}: field 'next_observations_rows' must ascend strictly within [0, {n}) and end at "
                           f"the last row {n - 1} (whose successor no row holds)")
    if at.shape != (rows.size,) + obs.shape[1:]:
        raise DatasetError(f"{path}: field 'next_observations_at_rows' has shape {at.shape}, expected "
                           f"{(rows.size,) + obs.shape[1:]} (one observation per listed row)")
    nxt = np.empty_like(obs)
    nxt[:-1] = obs[1:]
    nxt[rows] = at.astype(obs.dtype)
    return nxt


def _open_h5(path: str):
    import h5py
    if not os.path.exists(path):
        raise DatasetError(f"dataset file {path!r} does not exist")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise DatasetError(f"{path}: not a readable HDF5 file (truncated or corrupt?): {e}") from e


def _read(f, key: str, path: str) -> np.ndarray:
    import h5py
    if key not in f:
        raise DatasetError(f"{path}: missing field {key!r}")
    if not isinstance(f[key], h5py.Dataset):
        raise DatasetError(f"{path}: field {key!r} is an HDF5 group, not an array")
    try:
        return np.asarray(f[key][()])
    except (OSError, ValueError, KeyError) as e:
        raise DatasetError(f"{path}: field {key!r} could not be read (truncated or corrupt?): {e}") from e


def load(path: str, spec: EnvSpec | None = None) -> OfflineDataset:
    """Load our format, a D4RL HDF5 file, or a local Minari dataset folder; then validate."""
    if os.path.isdir(path):
        return load_minari(path, spec)
    with _open_h5(path) as f:
        fmt = f.attrs.get("format")
        if isinstance(fmt, bytes):
            fmt = fmt.decode()
        if fmt is not None and fmt not in (FORMAT, COMPACT_FORMAT):
            raise DatasetError(f"{path}: unknown dataset format {fmt!r}; expected {FORMAT!r} or {COMPACT_FORMAT!r}")
        if fmt is None and any(k.startswith("episode_") for k in f.keys()):
            return _load_minari_file(f, path, {}, spec)
        meta: dict = {}
        if fmt in (FORMAT, COMPACT_FORMAT):
            try:
                meta = json.loads(f.attrs["metadata"])
            except (KeyError, json.JSONDecodeError) as e:
                raise DatasetError(f"{path}: attribute 'metadata' is missing or not valid JSON: {e}") from e
        else:
            meta = {"source": "d4rl-hdf5"}
        arrs = {k: _read(f, k, path) for k in ("observations", "actions", "rewards", "terminals")}
        arrs["timeouts"] = _read(f, "timeouts", path) if "timeouts" in f else np.zeros_like(arrs["terminals"], bool)
        if fmt == COMPACT_FORMAT:
            arrs["next_observations"] = _next_observations_from_rows(f, arrs["observations"], path)
        elif "next_observations" in f:
            arrs["next_observations"] = _read(f, "next_observations", path)
        else:
            arrs, dropped = _successors_from_next_rows(arrs, path)
            meta["rows_dropped_without_successor"] = dropped
    arrs["terminals"] = np.asarray(arrs["terminals"], bool)
    arrs["timeouts"] = np.asarray(arrs["timeouts"], bool)
    for k in ("observations", "next_observations", "rewards"):
        if np.issubdtype(arrs[k].dtype, np.floating):
            arrs[k] = arrs[k].astype(np.float32)
    if np.issubdtype(arrs["actions"].dtype, np.floating):
        arrs["actions"] = arrs["actions"].astype(np.float32)
    return validate(OfflineDataset(**arrs, metadata=meta), spec, source=path)


def _successors_from_next_rows(arrs: dict, path: str) -> tuple[dict, int]:
    """`next_observations` for a D4RL file that lacks them: s' of a row is the next row's observation.

    That holds inside an episode, and a terminal row's s' is never bootstrapped from. A row cut by a time
    limit (`timeouts`), and the file's last row unless it is terminal, has no recorded successor: the next
    row starts another episode. Such rows are dropped, as D4RL's `qlearning_dataset` drops them, and the row
    before each one ends its episode by a time limit instead, with the dropped row's observation as its s'
    (the episode's return loses that last reward). Returns the arrays and the number of rows dropped."""
    n = len(arrs["rewards"])
    for k in ("observations", "actions", "terminals", "timeouts"):
        if len(arrs[k]) != n:
            raise DatasetError(f"{path}: field {k!r} has {len(arrs[k])} rows, expected {n} (the length of 'rewards')")
    term = np.asarray(arrs["terminals"], bool)
    timeouts = np.asarray(arrs["timeouts"], bool).copy()
    unknown = timeouts & ~term
    if n:
        unknown[-1] |= not term[-1]
    before = np.zeros(n, bool)
    before[:-1] = unknown[1:]  # the row just before a dropped one: in the same episode unless it ends one itself
    timeouts[before & ~term & ~unknown] = True
    obs = arrs["observations"]
    out = dict(arrs, next_observations=np.concatenate([obs[1:], obs[-1:]]), terminals=term, timeouts=timeouts)
    keep = ~unknown
    if n and not keep.any():
        raise DatasetError(f"{path}: has no field 'next_observations', and no row has a known successor (every one "
                           "ends an episode by a time limit or ends the file), so not one transition is complete")
    return {k: np.asarray(v)[keep] for k, v in out.items()}, int(unknown.sum())


def load_minari(directory: str, spec: EnvSpec | None = None) -> OfflineDataset:
    """Load a Minari dataset stored locally: `<directory>/data/main_data.hdf5` (+ metadata.json)."""
    data_file = os.path.join(directory, "data", "main_data.hdf5")
    if not os.path.exists(data_file):
        raise DatasetError(f"{directory}: not a Minari dataset folder (no data/main_data.hdf5)")
    meta = {"source": "minari"}
    meta_file = os.path.join(directory, "data", "metadata.json")
    if os.path.exists(meta_file):
        try:
            with open(meta_file) as f:
                meta.update(json.load(f))
        except json.JSONDecodeError as e:
            raise DatasetError(f"{meta_file}: not valid JSON: {e}") from e
    with _open_h5(data_file) as f:
        return _load_minari_file(f, data_file, meta, spec)


def _load_minari_file(f, path: str, meta: dict, spec: EnvSpec | None) -> OfflineDataset:
    names = sorted((k for k in f.keys() if k.startswith("episode_")), key=lambda k: int(k.split("_")[1]))
    if not names:
        raise DatasetError(f"{path}: Minari file has no episode_* groups")
    parts = {k: [] for k in KEYS}
    for name in names:
        g = f[name]
        obs = _read(g, "observations", f"{path}:{name}")
        act = _read(g, "actions", f"{path}:{name}")
        t = act.shape[0]
        if obs.ndim != 2 or obs.shape[0] != t + 1:
            raise DatasetError(f"{path}:{name}: field 'observations' must have {t + 1} rows (actions + 1), "
                               f"got shape {obs.shape}")
        parts["observations"].append(obs[:-1])
        parts["next_observations"].append(obs[1:])
        parts["actions"].append(act)
        parts["rewards"].append(_read(g, "rewards", f"{path}:{name}"))
        parts["terminals"].append(np.asarray(_read(g, "terminations", f"{path}:{name}"), bool))
        trunc = np.asarray(_read(g, "truncations", f"{path}:{name}"), bool).copy()
        trunc[-1] = trunc[-1] or not parts["terminals"][-1][-1]  # an episode's last step always ends it
        parts["timeouts"].append(trunc)
    arrs = {k: np.concatenate(v) for k, v in parts.items()}
    for k in ("observations", "next_observations", "rewards"):
        arrs[k] = arrs[k].astype(np.float32)
    if np.issubdtype(arrs["actions"].dtype, np.floating):
        arrs["actions"] = arrs["actions"].astype(np.float32)
    return validate(OfflineDataset(**arrs, metadata=meta), spec, source=path)
