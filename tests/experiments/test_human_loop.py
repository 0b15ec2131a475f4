"""Human-in-the-loop preference training: the loop stops at a feedback round, writes rendered
queries, and goes on from its checkpoint once the answers are in."""
import numpy as np

from experiments import preferences
from rl_core import preference_queries as pq

# the closed-form point mass (backend "jax"): it compiles in a fraction of MJX's time, and the loop
# on MJX is tested in test_preferences_loop
ARGS = ["--env", "point_mass", "--backend", "jax", "--teacher", "human", "--steps", "1200", "--num-envs", "4", "--budget", "6",
        "--queries-per-round", "6", "--segment-length", "8", "--feedback-every", "100", "--warmup", "100",
        "--updates-per-step", "1", "--reward-updates", "20", "--hidden", "32", "32", "--chunk", "50",
        "--clip-size", "48", "36", "--no-progress"]


def test_round_trip_through_query_file_and_answers(tmp_path):
    args = ARGS + ["--log-dir", str(tmp_path)]
    first = preferences.main(args)
    assert first["status"] == "waiting_for_labels" and first["round"] == 0 and first["answered"] == 0
    paths = preferences.round_paths(str(tmp_path), 0)
    queries = pq.load_queries(paths["queries"])
    n = len(queries)
    assert 0 < n <= 6 and queries.kind == "pairs"
    # the clips are real renders of the stored segment states, one frame per step
    ra, rb = queries.render
    assert ra.shape == (n, 8, 4) and np.isfinite(ra).all()
    from PIL import Image
    import io
    with Image.open(io.BytesIO(queries.clips[0][0])) as im:
        assert im.size == (48, 36) and im.n_frames == 8
    # the stored goal (last 2 render dims) is the obs's goal: clips show the segment's own episode
    np.testing.assert_allclose(ra[:, :, 2:], np.asarray(queries.batch.a.obs)[:, :, 4:6], atol=1e-6)

    # a person who prefers the segment with the higher true reward, except one "can't tell"
    log = pq.AnswerLog(paths["answers"], queries)
    ret_a = np.asarray(queries.batch.a.reward).sum(1)
    ret_b = np.asarray(queries.batch.b.reward).sum(1)
    for i, qid in enumerate(queries.query_ids.tolist()):
        log.record({"query_id": qid, "answer": "cant_tell" if i == 0 else ("left" if ret_a[i] > ret_b[i] else "right")})
    log.close()

    done = preferences.main(args)
    assert done["status"] == "finished"
    final = done["final"]
    assert final["labels_stored_total"] == n - 1  # "can't tell" is shown but not stored
    assert final["queries_used_total"] == n
    assert final["labeller_agreement"] == 1.0  # these answers follow the true reward
    assert final["env_steps_total"] == 1200


def test_ranking_round_for_a_person(tmp_path):
    # 2 rankings of k = 3 rollouts from one start each; the person orders them by true return. The
    # second ranking (every 2nd) is held out for validation, its 3 pairs together
    args = ARGS + ["--ranking-k", "3", "--reward-val-fraction", "0.5", "--log-dir", str(tmp_path)]
    first = preferences.main(args)
    assert first["status"] == "waiting_for_labels"
    paths = preferences.round_paths(str(tmp_path), 0)
    queries = pq.load_queries(paths["queries"])
    assert queries.kind == "rankings" and len(queries) == 2 and queries.slots == 3
    assert queries.render.shape == (2, 3, 8, 4) and len(queries.clips[1]) == 3
    obs = np.asarray(queries.batch.segments.obs)
    np.testing.assert_allclose(obs[:, 1:, 0], obs[:, :1, 0].repeat(2, 1))  # same start state
    returns = np.asarray(queries.batch.segments.reward).sum(-1)
    log = pq.AnswerLog(paths["answers"], queries)
    for i, qid in enumerate(queries.query_ids.tolist()):
        log.record({"query_id": qid, "order": np.argsort(-returns[i]).tolist()})
    log.close()
    done = preferences.main(args)
    assert done["status"] == "finished"
    assert done["final"]["labels_stored_total"] == 6 and done["final"]["labeller_agreement"] == 1.0
    assert done["final"]["val_labels_total"] == 3 and np.isfinite(done["final"]["reward_val_loss"])
