"""Queries waiting for a person, and the answers they give.

Two files per feedback round, next to the answered preference file of `rl_core.preference_data`:

**Query file** ("rl-preference-queries-v1", HDF5, written atomically). Attributes: `format`, `kind`
("pairs" or "rankings") and `metadata` (JSON: environment, segment length, round, ...). Datasets,
with Q queries, segment length H, k segments per ranking and D the render-state size:

kind = "pairs"
    query_id                       int64 [Q]  unique
    obs_a, actions_a, next_obs_a   float32 [Q, H, ...], and the same for b
    rewards_a, rewards_b           float32 [Q, H]  optional: hidden true rewards, never shown
    render_a, render_b             float32 [Q, H, D]  optional: the states the clips were drawn from
    clip_a, clip_b                 vlen uint8 [Q]  each an animated GIF
kind = "rankings"
    query_id [Q]; obs, actions, next_obs [Q, k, H, ...]; rewards [Q, k, H]; render [Q, k, H, D]
    clips                          vlen uint8 [Q, k]

**Answer log** ("rl-preference-answers-v1", JSON lines, append-only). The first line is a header
`{"format": ..., "kind": ..., "queries_sha256": ...}` naming the query file's content hash, so a
log is never applied to the wrong queries. Then one line per answer, written and `fsync`ed before
the answer is acknowledged:

    {"query_id": 7, "answer": "left"}            pairs: left | right | equal | cant_tell
    {"query_id": 3, "order": [2, 0, 1]}          rankings: slot indices, best first
    {"query_id": 4, "answer": "cant_tell"}       rankings without a usable answer

A query is answered at most once. A crash can at worst leave a last line without its newline. That
answer was never acknowledged, so reopening the log drops it. Nothing acknowledged is lost, and
labelling resumes at the first unanswered query.

`to_preferences` turns queries plus answers into the `rl-preferences-v1` batch used for training:
left is P(a ≻ b) = 1, right is 0 and equal is 0.5. Answers of "can't tell" get no row.
"""
from __future__ import annotations

import hashlib
import json
import os
import threading
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from rl_core import preference_data
from rl_core.datasets import DatasetError, _atomic_h5, _open_h5, _read
from rl_core.types import PreferenceBatch, RankingBatch, Segment

QUERY_FORMAT = "rl-preference-queries-v1"
ANSWER_FORMAT = "rl-preference-answers-v1"
PAIR_ANSWERS = ("left", "right", "equal", "cant_tell")
PAIR_LABELS = {"left": 1.0, "right": 0.0, "equal": 0.5}


class AnswerError(ValueError):
    """A submitted answer was rejected; nothing was written."""


class QuerySet(NamedTuple):
    kind: str  # "pairs" or "rankings"
    query_ids: np.ndarray  # [Q] int64
    batch: PreferenceBatch | RankingBatch  # labels/orders are placeholders until answered
    clips: list  # pairs: [Q][2] bytes; rankings: [Q][k] bytes
    render: tuple | np.ndarray | None
    metadata: dict
    sha256: str

    @property
    def slots(self) -> int:
        return 2 if self.kind == "pairs" else int(self.batch.order.shape[1])

    def __len__(self) -> int:
        return int(self.query_ids.shape[0])


def _vlen(blobs) -> np.ndarray:
    out = np.empty(len(blobs), dtype=object)
    for i, b in enumerate(blobs):
        out[i] = np.frombuffer(bytes(b), np.uint8)
    return out


def save_queries(path: str, batch: PreferenceBatch | RankingBatch, clips, render=None, query_ids=None,
                 metadata: dict | None = None) -> None:
    """Write a query file. `clips`: per query, one GIF (bytes) per segment (2 for pairs, k for rankings).
    `render`: (render_a, render_b) for pairs or [Q, k, H, D] for rankings, optional."""
    import h5py
    pairs = isinstance(batch, PreferenceBatch)
    q = int((batch.label if pairs else batch.order).shape[0])
    slots = 2 if pairs else int(batch.order.shape[1])
    ids = np.arange(q, dtype=np.int64) if query_ids is None else np.asarray(query_ids, np.int64)
    if ids.shape != (q,) or len(set(ids.tolist())) != q:
        raise ValueError(f"query_ids must be {q} unique integers, got shape {ids.shape}")
    if len(clips) != q or any(len(c) != slots for c in clips):
        raise ValueError(f"clips must hold {slots} clips for each of the {q} queries")
    if pairs:
        arrays = {**preference_data._segment_arrays(batch.a, "_a"), **preference_data._segment_arrays(batch.b, "_b"),
                  "labels": np.full(q, 0.5, np.float32)}
        preference_data.validate_pairs(arrays, path)
        del arrays["labels"]
        if render is not None:
            arrays["render_a"], arrays["render_b"] = (np.asarray(r, np.float32) for r in render)
    else:
        arrays = {**preference_data._segment_arrays(batch.segments, ""),
                  "order": np.tile(np.arange(slots, dtype=np.int32), (q, 1))}
        preference_data.validate_rankings(arrays, path)
        del arrays["order"]
        if render is not None:
            arrays["render"] = np.asarray(render, np.float32)

    def write(f):
        f.attrs["format"] = QUERY_FORMAT
        f.attrs["kind"] = "pairs" if pairs else "rankings"
        f.attrs["metadata"] = json.dumps(metadata or {})
        f.create_dataset("query_id", data=ids)
        for k, v in arrays.items():
            f.create_dataset(k, data=v, compression="gzip", compression_opts=4)
        vlen = h5py.vlen_dtype(np.uint8)
        if pairs:
            for s, name in enumerate(("clip_a", "clip_b")):
                f.create_dataset(name, data=_vlen([c[s] for c in clips]), dtype=vlen)
        else:
            flat = _vlen([b for c in clips for b in c]).reshape(q, slots)
            f.create_dataset("clips", data=flat, dtype=vlen)
    _atomic_h5(path, write)


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_queries(path: str) -> QuerySet:
    """Read and validate a query file; errors name the file and the field."""
    with _open_h5(path) as f:
        fmt = preference_data._attr(f, "format")
        if fmt != QUERY_FORMAT:
            raise DatasetError(f"{path}: attribute 'format' is {fmt!r}, expected {QUERY_FORMAT!r}")
        kind = preference_data._attr(f, "kind")
        try:
            meta = json.loads(preference_data._attr(f, "metadata") or "{}")
        except json.JSONDecodeError as e:
            raise DatasetError(f"{path}: attribute 'metadata' is not valid JSON: {e}") from e
        arrays = {k: _read(f, k, path) for k in f.keys()}
    ids = arrays.pop("query_id", None)
    if ids is None:
        raise DatasetError(f"{path}: missing field 'query_id'")
    if ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer) or len(np.unique(ids)) != ids.shape[0]:
        raise DatasetError(f"{path}: field 'query_id' must be [Q] unique integers, got {ids.dtype} {ids.shape}")
    q = ids.shape[0]

    def clip_list(name, shape):
        if name not in arrays:
            raise DatasetError(f"{path}: missing field {name!r}")
        c = arrays[name]
        if c.shape != shape:
            raise DatasetError(f"{path}: field {name!r} must have shape {shape}, got {c.shape}")
        return c

    if kind == "pairs":
        arrays["labels"] = np.full(q, 0.5, np.float32)
        preference_data.validate_pairs(arrays, path)
        ca, cb = clip_list("clip_a", (q,)), clip_list("clip_b", (q,))
        clips = [[bytes(ca[i]), bytes(cb[i])] for i in range(q)]
        render = (arrays["render_a"], arrays["render_b"]) if "render_a" in arrays else None

        def seg(side):
            return Segment(obs=jnp.asarray(arrays[f"obs_{side}"]), action=jnp.asarray(arrays[f"actions_{side}"]),
                           next_obs=jnp.asarray(arrays[f"next_obs_{side}"]),
                           reward=jnp.asarray(arrays.get(f"rewards_{side}", np.zeros(arrays[f"obs_{side}"].shape[:2]))))
        batch = PreferenceBatch(a=seg("a"), b=seg("b"), label=jnp.full(q, 0.5), weight=jnp.ones(q))
    elif kind == "rankings":
        if "obs" not in arrays or arrays["obs"].ndim != 4:
            raise DatasetError(f"{path}: field 'obs' must be [Q, k, H, obs_dim]")
        k = arrays["obs"].shape[1]
        arrays["order"] = np.tile(np.arange(k, dtype=np.int32), (q, 1))
        preference_data.validate_rankings(arrays, path)
        c = clip_list("clips", (q, k))
        clips = [[bytes(c[i, j]) for j in range(k)] for i in range(q)]
        render = arrays.get("render")
        segs = Segment(obs=jnp.asarray(arrays["obs"]), action=jnp.asarray(arrays["actions"]),
                       next_obs=jnp.asarray(arrays["next_obs"]),
                       reward=jnp.asarray(arrays.get("rewards", np.zeros(arrays["obs"].shape[:3]))))
        batch = RankingBatch(segments=segs, order=jnp.asarray(arrays["order"]), weight=jnp.ones(q))
    else:
        raise DatasetError(f"{path}: attribute 'kind' must be 'pairs' or 'rankings', got {kind!r}")
    for i, cs in enumerate(clips):
        for j, b in enumerate(cs):
            if not b.startswith(b"GIF8"):
                raise DatasetError(f"{path}: clip {j} of query {int(ids[i])} is not a GIF image")
    return QuerySet(kind=kind, query_ids=ids.astype(np.int64), batch=batch, clips=clips, render=render,
                    metadata=meta, sha256=_sha256(path))


def _check_answer(queries: QuerySet, record: dict) -> dict:
    """Validate one submitted answer; returns the normalised record or raises AnswerError."""
    if not isinstance(record, dict):
        raise AnswerError("an answer must be a JSON object")
    unknown = set(record) - {"query_id", "answer", "order"}
    if unknown:
        raise AnswerError(f"unknown field(s) {sorted(unknown)}; allowed: query_id, answer, order")
    qid = record.get("query_id")
    if isinstance(qid, bool) or not isinstance(qid, int):
        raise AnswerError(f"field 'query_id' must be an integer, got {qid!r}")
    if qid not in set(queries.query_ids.tolist()):
        raise AnswerError(f"field 'query_id': no query with id {qid} in this query set")
    answer, order = record.get("answer"), record.get("order")
    if queries.kind == "pairs":
        if order is not None:
            raise AnswerError("field 'order' is only for rankings; pairs take 'answer'")
        if answer not in PAIR_ANSWERS:
            raise AnswerError(f"field 'answer' must be one of {list(PAIR_ANSWERS)}, got {answer!r}")
        return {"query_id": qid, "answer": answer}
    if answer is not None:
        if answer != "cant_tell" or order is not None:
            raise AnswerError("rankings take either 'order' (a permutation, best first) or 'answer': 'cant_tell'")
        return {"query_id": qid, "answer": "cant_tell"}
    k = queries.slots
    if (not isinstance(order, list) or any(isinstance(i, bool) or not isinstance(i, int) for i in order)
            or sorted(order) != list(range(k))):
        raise AnswerError(f"field 'order' must be a permutation of 0..{k - 1} (best first), got {order!r}")
    return {"query_id": qid, "order": order}


class AnswerLog:
    """The append-only answer log of one query set. Thread-safe; `record` returns after fsync."""

    def __init__(self, path: str, queries: QuerySet, _read_only: bool = False):
        self.path, self.queries = path, queries
        self._read_only = _read_only
        self.answers: dict[int, dict] = {}
        self._lock = threading.Lock()
        header = {"format": ANSWER_FORMAT, "kind": queries.kind, "queries_sha256": queries.sha256}
        if not os.path.exists(path) or os.path.getsize(path) == 0:
            os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
            with open(path, "w") as f:
                f.write(json.dumps(header) + "\n")
                f.flush()
                os.fsync(f.fileno())
        else:
            self._read_existing(header)
        self._file = None if _read_only else open(path, "a")

    def _read_existing(self, header: dict) -> None:
        with open(self.path, "rb") as f:
            raw = f.read()
        complete = raw[:raw.rfind(b"\n") + 1]
        if len(complete) != len(raw) and not self._read_only:  # an unacknowledged, half-written answer: drop it
            with open(self.path, "r+b") as f:
                f.truncate(len(complete))
                f.flush()
                os.fsync(f.fileno())
        lines = complete.decode("utf-8", errors="replace").splitlines()
        try:
            got = json.loads(lines[0]) if lines else {}
        except json.JSONDecodeError as e:
            raise DatasetError(f"{self.path}: line 1 is not a JSON header: {e}") from e
        if got.get("format") != ANSWER_FORMAT:
            raise DatasetError(f"{self.path}: header field 'format' is {got.get('format')!r}, expected {ANSWER_FORMAT!r}")
        if got.get("queries_sha256") != header["queries_sha256"]:
            raise DatasetError(f"{self.path}: header field 'queries_sha256' does not match the query file: this log "
                               "answers a different query set")
        for n, line in enumerate(lines[1:], start=2):
            try:
                rec = _check_answer(self.queries, json.loads(line))
            except (json.JSONDecodeError, AnswerError) as e:
                raise DatasetError(f"{self.path}: line {n} is not a valid answer: {e}") from e
            if rec["query_id"] in self.answers:
                raise DatasetError(f"{self.path}: line {n} answers query {rec['query_id']} a second time")
            self.answers[rec["query_id"]] = rec

    def record(self, record: dict) -> dict:
        """Validate and append one answer; raises AnswerError (and writes nothing) if it is invalid."""
        rec = _check_answer(self.queries, record)
        if self._file is None:
            raise RuntimeError("this answer log was opened read-only")
        with self._lock:
            if rec["query_id"] in self.answers:
                raise AnswerError(f"field 'query_id': query {rec['query_id']} is already answered")
            self._file.write(json.dumps(rec) + "\n")
            self._file.flush()
            os.fsync(self._file.fileno())
            self.answers[rec["query_id"]] = rec
        return rec

    def next_unanswered(self) -> int | None:
        """Index (not id) of the first query without an answer, or None when all are answered."""
        for i, qid in enumerate(self.queries.query_ids.tolist()):
            if qid not in self.answers:
                return i
        return None

    def close(self) -> None:
        if self._file is not None:
            self._file.close()


def read_answers(path: str, queries: QuerySet) -> dict[int, dict]:
    """The answers recorded so far in `path` (empty if it does not exist). Read-only, so it is safe
    while the labelling server is still appending."""
    if not os.path.exists(path) or os.path.getsize(path) == 0:
        return {}
    return AnswerLog(path, queries, _read_only=True).answers


def to_preferences(queries: QuerySet, answers: dict[int, dict]) -> PreferenceBatch | RankingBatch:
    """The answered queries as a training batch: one row per query, weight 0 where unanswered or "can't tell"."""
    ids = queries.query_ids.tolist()
    if queries.kind == "pairs":
        label = np.full(len(ids), 0.5, np.float32)
        weight = np.zeros(len(ids), np.float32)
        for i, qid in enumerate(ids):
            a = answers.get(qid, {}).get("answer")
            if a in PAIR_LABELS:
                label[i], weight[i] = PAIR_LABELS[a], 1.0
        return queries.batch.replace(label=jnp.asarray(label), weight=jnp.asarray(weight))
    order = np.asarray(queries.batch.order).copy()
    weight = np.zeros(len(ids), np.float32)
    for i, qid in enumerate(ids):
        o = answers.get(qid, {}).get("order")
        if o is not None:
            order[i], weight[i] = o, 1.0
    return queries.batch.replace(order=jnp.asarray(order, jnp.int32), weight=jnp.asarray(weight))


def usable_count(queries: QuerySet, answers: dict[int, dict]) -> int:
    """How many of `answers` can train a reward model (not "can't tell")."""
    return int(np.sum(np.asarray(to_preferences(queries, answers).weight) > 0))


def export(queries: QuerySet, answers: dict[int, dict], out_path: str) -> int:
    """Write the usable answers as an `rl-preferences-v1` file (atomically); returns its row count.
    With none usable it writes nothing and returns 0: a file without rows trains nothing."""
    batch = to_preferences(queries, answers)
    if not np.any(np.asarray(batch.weight) > 0):
        return 0
    meta = {**queries.metadata, "labelled_by": "human", "queries_sha256": queries.sha256}
    if queries.kind == "pairs":
        preference_data.save_pairs(out_path, batch, meta)
    else:
        preference_data.save_rankings(out_path, batch, meta)
    return int(np.sum(np.asarray(batch.weight) > 0))
