import json
import os

import numpy as np

import envs
from experiments import collect
from rl_core import datasets


def test_collect_writes_all_five_d4rl_style_datasets(tmp_path):
    out = str(tmp_path / "data")
    summary = collect.main(["--env", "inverted_pendulum", "--backend", "generalized", "--sac-steps", "2400",
                            "--size", "800", "--num-envs", "4", "--updates-per-step", "4", "--hidden", "32", "32",
                            "--batch-size", "64", "--lr", "1e-3", "--warmup", "100", "--chunk", "100",
                            "--eval-envs", "4", "--out", out, "--no-progress"])
    spec = envs.make("inverted_pendulum", 1, backend="generalized").spec
    loaded = {k: datasets.load(os.path.join(out, f"inverted_pendulum-{k}.h5"), spec) for k in collect.KINDS}
    for kind, ds in loaded.items():
        meta = ds.metadata
        assert meta["env"] == "inverted_pendulum" and meta["backend"] == "generalized"
        assert {"jax", "brax", "mujoco"} <= set(meta["versions"])
        assert meta["ref_min_score"] == summary["R_random"] and meta["ref_max_score"] == summary["R_expert_eval"]
        assert "policy_returns" in meta and meta["policy"]
    assert loaded["random"].size == loaded["medium"].size == loaded["expert"].size == 800
    assert loaded["medium-expert"].size == 1600
    np.testing.assert_array_equal(loaded["medium-expert"].observations[:800], loaded["medium"].observations)
    # SAC improved over random, and the medium snapshot sits between random and expert
    assert summary["R_expert_eval"] > 3 * summary["R_random"]
    assert summary["R_random"] <= summary["R_medium_eval"] <= summary["R_expert_eval"]
    # every trajectory is closed by a terminal or a timeout
    for ds in loaded.values():
        assert ds.terminals[-1] or ds.timeouts[-1]
    assert json.load(open(os.path.join(out, "inverted_pendulum-summary.json")))["env"] == "inverted_pendulum"
