import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rl_core import preference_data as pd
from rl_core.datasets import DatasetError
from rl_core.types import PreferenceBatch, RankingBatch, Segment


def _seg(key, shape, h=4):
    k1, k2, k3, k4 = jax.random.split(key, 4)
    return Segment(obs=jax.random.normal(k1, shape + (h, 3)), action=jax.random.uniform(k2, shape + (h, 2)),
                   next_obs=jax.random.normal(k3, shape + (h, 3)), reward=jax.random.normal(k4, shape + (h,)))


def _pairs(n=6):
    return PreferenceBatch(a=_seg(jax.random.PRNGKey(0), (n,)), b=_seg(jax.random.PRNGKey(1), (n,)),
                           label=jnp.array([1.0, 0.0, 0.5, 1.0, 0.0, 1.0])[:n], weight=jnp.ones(n).at[1].set(0.0))


def test_pairs_round_trip_drops_unanswered_rows(tmp_path):
    path = str(tmp_path / "prefs.h5")
    batch = _pairs()
    pd.save_pairs(path, batch, {"env": "hopper", "labeller": "test"})
    loaded, meta = pd.load(path, obs_dim=3, action_dim=2)
    keep = np.asarray(batch.weight) > 0
    np.testing.assert_allclose(loaded.a.obs, np.asarray(batch.a.obs)[keep])
    np.testing.assert_allclose(loaded.b.reward, np.asarray(batch.b.reward)[keep])
    np.testing.assert_array_equal(loaded.label, np.asarray(batch.label)[keep])
    assert meta["env"] == "hopper" and loaded.label.shape == (5,)


def test_rankings_round_trip(tmp_path):
    path = str(tmp_path / "ranks.h5")
    order = jnp.array([[2, 0, 1], [0, 1, 2]], jnp.int32)
    batch = RankingBatch(segments=_seg(jax.random.PRNGKey(2), (2, 3)), order=order, weight=jnp.ones(2))
    pd.save_rankings(path, batch)
    loaded, _ = pd.load(path)
    np.testing.assert_array_equal(loaded.order, order)
    np.testing.assert_allclose(loaded.segments.obs, batch.segments.obs)


def _write_raw(path, arrays, kind="pairs", fmt=pd.FORMAT):
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v)
        f.attrs["format"] = fmt
        f.attrs["kind"] = kind
        f.attrs["metadata"] = "{}"


def _raw_pairs(n=4, h=4):
    rng = np.random.default_rng(0)
    out = {}
    for s in ("a", "b"):
        out[f"obs_{s}"] = rng.normal(size=(n, h, 3)).astype(np.float32)
        out[f"actions_{s}"] = rng.uniform(size=(n, h, 2)).astype(np.float32)
        out[f"next_obs_{s}"] = rng.normal(size=(n, h, 3)).astype(np.float32)
    out["labels"] = np.array([1, 0, 0.5, 1], np.float32)[:n]
    return out


@pytest.mark.parametrize("mutate, match", [
    (lambda a: a.update(labels=np.array([1, 0, 0.7, 2], np.float32)), "labels.*0, 0.5 or 1"),
    (lambda a: a.update(obs_b=a["obs_b"][:, :3], actions_b=a["actions_b"][:, :3], next_obs_b=a["next_obs_b"][:, :3]),
     "unequal length"),
    (lambda a: a.update(actions_a=a["actions_a"][:3]), "actions_a"),
    (lambda a: a.update(obs_a=a["obs_a"][..., 0]), "obs_a"),
    (lambda a: a.pop("labels"), "missing field 'labels'"),
    (lambda a: a["obs_b"].__setitem__((0, 0, 0), np.nan), "obs_b.*NaN"),
    (lambda a: a.update(actions_a=a["actions_a"][:, :, :1], actions_b=a["actions_b"][:, :, :1]), "action size"),
])
def test_bad_pair_files_fail_naming_the_field(tmp_path, mutate, match):
    arrays = _raw_pairs()
    mutate(arrays)
    path = str(tmp_path / "bad.h5")
    _write_raw(path, arrays)
    with pytest.raises(DatasetError, match=match):
        pd.load(path, obs_dim=3, action_dim=2)


def test_bad_rankings_wrong_format_and_corrupt_files_fail_clearly(tmp_path):
    rng = np.random.default_rng(0)
    ranks = {"obs": rng.normal(size=(2, 3, 4, 3)), "actions": rng.normal(size=(2, 3, 4, 2)),
             "next_obs": rng.normal(size=(2, 3, 4, 3)), "order": np.array([[0, 0, 1], [0, 1, 2]])}
    path = str(tmp_path / "r.h5")
    _write_raw(path, ranks, kind="rankings")
    with pytest.raises(DatasetError, match="order.*permutation"):
        pd.load(path)
    _write_raw(path, {**ranks, "order": np.zeros((2, 1), np.int32), "obs": ranks["obs"][:, :1],
                      "actions": ranks["actions"][:, :1], "next_obs": ranks["next_obs"][:, :1]}, kind="rankings")
    with pytest.raises(DatasetError, match="ranks 1 segment.*at least 2"):
        pd.load(path)
    _write_raw(path, _raw_pairs())
    with h5py.File(path, "a") as f:
        f.create_group("notes")  # an entry the format does not have, and not an array
    with pytest.raises(DatasetError, match="field 'notes' is an HDF5 group"):
        pd.load(path)
    _write_raw(path, _raw_pairs(), fmt="something-else")
    with pytest.raises(DatasetError, match="format"):
        pd.load(path)
    _write_raw(path, _raw_pairs())
    with pytest.raises(DatasetError, match="observation size"):
        pd.load(path, obs_dim=5)
    good = str(tmp_path / "g.h5")
    pd.save_pairs(good, _pairs())
    data = open(good, "rb").read()
    with open(good, "wb") as f:
        f.write(data[: len(data) // 2])  # truncated
    with pytest.raises(DatasetError, match="truncated or corrupt"):
        pd.load(good)
