import json
import os

import h5py
import numpy as np
import pytest

from rl_core import datasets
from rl_core.datasets import DatasetError, OfflineDataset
from rl_core.types import EnvSpec

SPEC = EnvSpec("toy", observation_size=3, action_size=2)


def _ds(n=20, obs_dim=3, act_dim=2, **over):
    rng = np.random.default_rng(0)
    arrs = dict(observations=rng.normal(size=(n, obs_dim)).astype(np.float32),
                actions=rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
                rewards=rng.normal(size=n).astype(np.float32), terminals=np.zeros(n, bool),
                timeouts=np.zeros(n, bool), next_observations=rng.normal(size=(n, obs_dim)).astype(np.float32))
    arrs["terminals"][9] = True
    arrs["timeouts"][-1] = True
    arrs.update(over)
    return OfflineDataset(**arrs, metadata={"env": "toy", "ref_min_score": 0.0, "ref_max_score": 10.0})


def test_round_trip_keeps_arrays_and_metadata(tmp_path):
    path = tmp_path / "d.h5"
    ds = _ds()
    datasets.save(str(path), ds)
    back = datasets.load(str(path), SPEC)
    for k in datasets.KEYS:
        np.testing.assert_array_equal(back.arrays()[k], ds.arrays()[k])
    assert back.metadata == ds.metadata
    assert back.normalized_score(5.0) == pytest.approx(50.0)
    np.testing.assert_allclose(back.episode_returns(), [ds.rewards[:10].sum(), ds.rewards[10:].sum()], rtol=1e-5)
    assert [p for p in os.listdir(tmp_path) if p.startswith(".tmp")] == []


def test_failed_write_leaves_existing_file_untouched(tmp_path):
    path = str(tmp_path / "d.h5")
    datasets.save(path, _ds())
    before = open(path, "rb").read()
    with pytest.raises(DatasetError, match="rewards"):
        datasets.save(path, _ds(rewards=np.full(20, np.nan, np.float32)))
    assert open(path, "rb").read() == before


@pytest.mark.parametrize("over, field", [
    (dict(actions=np.zeros((19, 2), np.float32)), "actions"),
    (dict(observations=np.zeros((20, 3), np.int32)), "observations"),
    (dict(rewards=np.where(np.arange(20) == 4, np.inf, 0.0).astype(np.float32)), "rewards"),
    (dict(observations=np.where(np.arange(60).reshape(20, 3) == 7, np.nan, 0).astype(np.float32)), "observations"),
    (dict(actions=np.full((20, 2), 1.5, np.float32)), "actions"),
    (dict(terminals=np.full(20, 3)), "terminals"),
])
def test_validation_names_the_field(over, field):
    with pytest.raises(DatasetError, match=f"'{field}'"):
        datasets.validate(_ds(**over), SPEC)


def test_observation_and_action_size_must_match_the_environment(tmp_path):
    path = str(tmp_path / "d.h5")
    datasets.save(path, _ds())
    with pytest.raises(DatasetError, match="'observations' has size 3 but environment 'big' observes 5"):
        datasets.load(path, EnvSpec("big", 5, 2))
    with pytest.raises(DatasetError, match="'actions' has shape"):
        datasets.load(path, EnvSpec("toy", 3, 4))


def test_truncated_and_corrupt_files_fail_clearly(tmp_path):
    path = str(tmp_path / "d.h5")
    datasets.save(path, _ds(n=5000))
    data = open(path, "rb").read()
    cut = str(tmp_path / "cut.h5")
    open(cut, "wb").write(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="truncated or corrupt"):
        datasets.load(cut)
    junk = str(tmp_path / "junk.h5")
    open(junk, "wb").write(b"not an hdf5 file at all" * 10)
    with pytest.raises(DatasetError, match="not a readable HDF5"):
        datasets.load(junk)
    with pytest.raises(DatasetError, match="does not exist"):
        datasets.load(str(tmp_path / "missing.h5"))


def test_missing_field_and_bad_metadata(tmp_path):
    path = str(tmp_path / "m.h5")
    with h5py.File(path, "w") as f:
        f["observations"] = np.zeros((4, 3), np.float32)
        f["rewards"] = np.zeros(4, np.float32)
        f["terminals"] = np.zeros(4, bool)
    with pytest.raises(DatasetError, match="missing field 'actions'"):
        datasets.load(path)
    with h5py.File(path, "a") as f:
        f["actions"] = np.zeros((4, 2), np.float32)
        f.attrs["format"] = datasets.FORMAT
        f.attrs["metadata"] = "{not json"
    with pytest.raises(DatasetError, match="metadata"):
        datasets.load(path)


def test_d4rl_hdf5_without_next_observations_loads(tmp_path):
    # s' is the next row's observation, except after a time limit (rows 9 and 14) and at the file's unfinished
    # end (row 19), where the next row starts another episode: those rows are dropped (as D4RL's
    # qlearning_dataset does) and the row before each one ends its episode by a time limit instead
    path = str(tmp_path / "hopper-medium-v0.hdf5")
    terminals, timeouts = np.zeros(20, bool), np.zeros(20, bool)
    terminals[4], timeouts[[9, 14]] = True, True
    ds = _ds(terminals=terminals, timeouts=timeouts)
    with h5py.File(path, "w") as f:
        for k in ("observations", "actions", "rewards", "terminals", "timeouts"):
            f[k] = ds.arrays()[k]
    back = datasets.load(path, SPEC)
    kept = np.array([i for i in range(20) if i not in (9, 14, 19)])
    np.testing.assert_array_equal(back.observations, ds.observations[kept])
    np.testing.assert_array_equal(back.next_observations, ds.observations[kept + 1])  # every s' is the true one
    np.testing.assert_array_equal(np.flatnonzero(back.terminals), [4])
    np.testing.assert_array_equal(back.observations[np.flatnonzero(back.timeouts)], ds.observations[[8, 13, 18]])
    r = ds.rewards.astype(np.float64)
    np.testing.assert_allclose(back.episode_returns(), [r[0:5].sum(), r[5:9].sum(), r[10:14].sum(), r[15:19].sum()],
                               rtol=1e-6)
    assert back.metadata == {"source": "d4rl-hdf5", "rows_dropped_without_successor": 3}
    # a file whose every episode is one step cut by a time limit has nothing left, and says so
    with h5py.File(path, "w") as f:
        for k in ("observations", "actions", "rewards", "terminals"):
            f[k] = ds.arrays()[k][:2]
        f["timeouts"] = np.ones(2, bool)
    with pytest.raises(DatasetError, match="no row has a known successor"):
        datasets.load(path, SPEC)


def test_minari_folder_loads(tmp_path):
    root = tmp_path / "toy-v0"
    (root / "data").mkdir(parents=True)
    lengths = [3, 5]
    with h5py.File(root / "data" / "main_data.hdf5", "w") as f:
        for i, t in enumerate(lengths):
            g = f.create_group(f"episode_{i}")
            g["observations"] = np.arange((t + 1) * 3, dtype=np.float32).reshape(t + 1, 3)
            g["actions"] = np.zeros((t, 2), np.float32)
            g["rewards"] = np.ones(t, np.float32)
            g["terminations"] = np.arange(t) == t - 1 if i == 0 else np.zeros(t, bool)
            g["truncations"] = np.zeros(t, bool)
    (root / "data" / "metadata.json").write_text(json.dumps({"dataset_id": "toy-v0"}))
    ds = datasets.load(str(root), SPEC)
    assert ds.size == 8 and ds.metadata["dataset_id"] == "toy-v0"
    np.testing.assert_array_equal(ds.next_observations[0], ds.observations[1])
    assert ds.terminals[2] and ds.timeouts[7] and not ds.timeouts[2]
    with pytest.raises(DatasetError, match="not a Minari dataset"):
        datasets.load(str(tmp_path))


def test_compact_format_rebuilds_the_same_arrays_and_refuses_a_corrupt_row_list(tmp_path):
    # a trajectory-ordered set: s' is the next row's observation inside an episode, another one at its ends
    n, rng = 400, np.random.default_rng(1)
    obs = rng.normal(size=(n + 1, 3)).astype(np.float32)
    obs[5, 0] = -0.0  # bitwise: a -0.0 successor of a 0.0 observation is not "the same"
    nxt = obs[1:].copy()
    nxt[4, 0] = 0.0
    ends = [99, 199, 299, n - 1]
    for e in ends[:-1]:
        nxt[e] = rng.normal(size=3)  # the episode's last s'; the next row is a reset
    ds = _ds(n, observations=obs[:n], next_observations=nxt, terminals=np.isin(np.arange(n), ends[:2]),
             timeouts=np.isin(np.arange(n), ends[2:]))
    plain, compact = tmp_path / "plain.h5", tmp_path / "compact.h5"
    datasets.save(str(plain), ds)
    datasets.save(str(compact), ds, compact=True)
    back = datasets.load(str(compact), SPEC)
    assert back.fingerprint() == ds.fingerprint() and back.metadata == ds.metadata
    for k in datasets.KEYS:
        np.testing.assert_array_equal(back.arrays()[k].view(np.uint8), ds.arrays()[k].view(np.uint8))
    with h5py.File(compact) as f:
        assert f.attrs["format"] == datasets.COMPACT_FORMAT and "next_observations" not in f
        assert f["next_observations_rows"][()].tolist() == [4, 99, 199, 299, n - 1]
    assert os.path.getsize(compact) < os.path.getsize(plain)  # (small here: HDF5 overhead; walker2d medium-replay 22.3 -> 13.1 MB)
    for field, bad, message in (("next_observations_rows", np.array([4, 99, 98, 299, n - 1]), "ascend strictly"),
                                ("next_observations_rows", np.array([4, 99, 199, 299, n - 2]), "end at the last row"),
                                ("next_observations_at_rows", np.zeros((5, 2), np.float32), "one observation per")):
        broken = tmp_path / f"broken-{field}.h5"
        with h5py.File(compact) as src, h5py.File(broken, "w") as dst:
            for k in src:
                dst.create_dataset(k, data=bad if k == field else src[k][()])
            dst.attrs.update(dict(src.attrs))
        with pytest.raises(DatasetError, match=f"field '{field}'.*{message}"):
            datasets.load(str(broken))
    # experiments.collect --compact-files rewrites files of ours in place, losing nothing
    from experiments import collect
    got = collect.main(["--compact-files", str(plain)])["compacted"]
    assert got[0]["bytes_after"] < got[0]["bytes_before"] and datasets.load(str(plain)).fingerprint() == ds.fingerprint()
    assert [p for p in os.listdir(tmp_path) if p.startswith(".")] == []
    d4rl = tmp_path / "hopper-medium-v2.hdf5"  # D4RL's readers expect their layout: not rewritten
    with h5py.File(d4rl, "w") as f:
        for k in datasets.KEYS:
            f[k] = ds.arrays()[k]
    with pytest.raises(ValueError, match="not a file of ours \\(source 'd4rl-hdf5'\\)"):
        collect.main(["--compact-files", str(d4rl)])
    assert datasets.load(str(d4rl)).fingerprint() == ds.fingerprint()
