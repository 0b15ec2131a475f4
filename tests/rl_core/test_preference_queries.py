"""Query files and the append-only answer log of human labelling."""
import json

import jax.numpy as jnp
import numpy as np
import pytest

from rl_core import preference_data
from rl_core import preference_queries as pq
from rl_core.datasets import DatasetError
from rl_core.types import PreferenceBatch, RankingBatch, Segment

GIF = b"GIF89a" + bytes(20)  # only the signature is checked by the loader


def _segment(n, lead=(), h=4, obs=3, act=2, seed=0):
    rng = np.random.default_rng(seed)
    shape = (n,) + lead + (h,)
    return Segment(obs=jnp.asarray(rng.normal(size=shape + (obs,)), jnp.float32),
                   action=jnp.asarray(rng.uniform(-1, 1, shape + (act,)), jnp.float32),
                   next_obs=jnp.asarray(rng.normal(size=shape + (obs,)), jnp.float32),
                   reward=jnp.asarray(rng.normal(size=shape), jnp.float32))


def make_pairs(path, n=4):
    batch = PreferenceBatch(a=_segment(n, seed=1), b=_segment(n, seed=2), label=jnp.zeros(n), weight=jnp.ones(n))
    clips = [[GIF + bytes([i, 0]), GIF + bytes([i, 1])] for i in range(n)]
    pq.save_queries(str(path), batch, clips, render=(np.zeros((n, 4, 5)), np.ones((n, 4, 5))),
                    query_ids=np.arange(n) + 100, metadata={"env": "point_mass"})
    return pq.load_queries(str(path))


def make_rankings(path, n=2, k=3):
    batch = RankingBatch(segments=_segment(n, (k,)), order=jnp.tile(jnp.arange(k), (n, 1)), weight=jnp.ones(n))
    clips = [[GIF + bytes([i, j]) for j in range(k)] for i in range(n)]
    pq.save_queries(str(path), batch, clips, metadata={"env": "point_mass"})
    return pq.load_queries(str(path))


def test_query_file_round_trip(tmp_path):
    q = make_pairs(tmp_path / "q.h5")
    assert q.kind == "pairs" and len(q) == 4 and q.slots == 2
    assert q.query_ids.tolist() == [100, 101, 102, 103]
    assert q.clips[2][1] == GIF + bytes([2, 1])
    assert q.render[1].shape == (4, 4, 5) and q.metadata["env"] == "point_mass"
    r = make_rankings(tmp_path / "r.h5")
    assert r.kind == "rankings" and r.slots == 3 and r.clips[1][2] == GIF + bytes([1, 2])


def test_answers_become_labels_and_cant_tell_gets_no_row(tmp_path):
    q = make_pairs(tmp_path / "q.h5")
    log = pq.AnswerLog(str(tmp_path / "a.jsonl"), q)
    for qid, ans in [(100, "left"), (101, "right"), (102, "equal"), (103, "cant_tell")]:
        log.record({"query_id": qid, "answer": ans})
    log.close()
    batch = pq.to_preferences(q, log.answers)
    np.testing.assert_array_equal(np.asarray(batch.label), [1.0, 0.0, 0.5, 0.5])
    np.testing.assert_array_equal(np.asarray(batch.weight), [1, 1, 1, 0])
    assert pq.export(q, log.answers, str(tmp_path / "p.h5")) == 3
    loaded, meta = preference_data.load(str(tmp_path / "p.h5"))
    np.testing.assert_array_equal(np.asarray(loaded.label), [1.0, 0.0, 0.5])
    np.testing.assert_allclose(np.asarray(loaded.a.obs), np.asarray(q.batch.a.obs)[:3])
    assert meta["labelled_by"] == "human"


def test_ranking_answers(tmp_path):
    q = make_rankings(tmp_path / "r.h5")
    log = pq.AnswerLog(str(tmp_path / "a.jsonl"), q)
    log.record({"query_id": 0, "order": [2, 0, 1]})
    log.record({"query_id": 1, "answer": "cant_tell"})
    batch = pq.to_preferences(q, log.answers)
    assert np.asarray(batch.order)[0].tolist() == [2, 0, 1] and np.asarray(batch.weight).tolist() == [1, 0]
    assert pq.export(q, log.answers, str(tmp_path / "p.h5")) == 1
    loaded, _ = preference_data.load(str(tmp_path / "p.h5"))
    assert np.asarray(loaded.order).tolist() == [[2, 0, 1]]


@pytest.mark.parametrize("record, message", [
    ({"query_id": 7, "answer": "left"}, "no query with id 7"),
    ({"query_id": "100", "answer": "left"}, "must be an integer"),
    ({"query_id": 100, "answer": "better"}, "must be one of"),
    ({"query_id": 100, "answer": "left", "path": "/etc/passwd"}, "unknown field"),
    ({"query_id": 100, "order": [1, 0]}, "only for rankings"),
    ("left", "JSON object"),
])
def test_invalid_answers_are_rejected_without_touching_the_log(tmp_path, record, message):
    q = make_pairs(tmp_path / "q.h5")
    path = tmp_path / "a.jsonl"
    log = pq.AnswerLog(str(path), q)
    log.record({"query_id": 101, "answer": "left"})
    before = path.read_bytes()
    with pytest.raises(pq.AnswerError, match=message):
        log.record(record)
    with pytest.raises(pq.AnswerError, match="already answered"):
        log.record({"query_id": 101, "answer": "right"})
    assert path.read_bytes() == before


def test_invalid_ranking_orders(tmp_path):
    q = make_rankings(tmp_path / "r.h5")
    log = pq.AnswerLog(str(tmp_path / "a.jsonl"), q)
    for bad in ([0, 1], [0, 0, 1], [0, 1, 3], "012", [0, 1, True]):
        with pytest.raises(pq.AnswerError, match="permutation"):
            log.record({"query_id": 0, "order": bad})


def test_restart_resumes_and_drops_an_unacknowledged_half_line(tmp_path):
    q = make_pairs(tmp_path / "q.h5")
    path = tmp_path / "a.jsonl"
    log = pq.AnswerLog(str(path), q)
    log.record({"query_id": 100, "answer": "left"})
    log.record({"query_id": 101, "answer": "equal"})
    log.close()
    with open(path, "a") as f:  # a crash in the middle of writing the third answer
        f.write('{"query_id": 102, "ans')
    assert pq.read_answers(str(path), q).keys() == {100, 101}  # read-only: the tail stays
    log = pq.AnswerLog(str(path), q)
    assert log.answers.keys() == {100, 101} and log.next_unanswered() == 2
    log.record({"query_id": 102, "answer": "right"})
    log.close()
    lines = path.read_text().splitlines()
    assert json.loads(lines[0])["format"] == pq.ANSWER_FORMAT
    assert [json.loads(x)["query_id"] for x in lines[1:]] == [100, 101, 102]


def test_log_of_other_queries_and_corrupt_files_fail_clearly(tmp_path):
    q = make_pairs(tmp_path / "q.h5")
    other = make_pairs(tmp_path / "q2.h5", n=3)
    path = tmp_path / "a.jsonl"
    pq.AnswerLog(str(path), other).close()
    with pytest.raises(DatasetError, match="queries_sha256"):
        pq.AnswerLog(str(path), q)
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps({"format": pq.ANSWER_FORMAT, "queries_sha256": q.sha256}) + "\n"
                   + json.dumps({"query_id": 100, "answer": "maybe"}) + "\n")
    with pytest.raises(DatasetError, match="line 2"):
        pq.AnswerLog(str(bad), q)
    truncated = tmp_path / "t.h5"
    truncated.write_bytes((tmp_path / "q.h5").read_bytes()[:500])
    with pytest.raises(DatasetError, match="t.h5"):
        pq.load_queries(str(truncated))
    pq.export(q, {100: {"query_id": 100, "answer": "left"}}, str(tmp_path / "p.h5"))
    with pytest.raises(DatasetError, match="attribute 'format'"):  # a preference file is not a query file
        pq.load_queries(str(tmp_path / "p.h5"))
