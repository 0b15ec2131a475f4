import json
import os

import jax
import numpy as np
import pytest

import envs
from experiments import collect
from rl_core import datasets


def test_collect_writes_all_five_d4rl_style_datasets(tmp_path):
    # The closed-form point mass: the command is under test, and SAC learns there in seconds (on
    # inverted_pendulum with Brax's generalized pipeline this test took 148 s, nearly all compiling).
    # Its reward is minus the distance to the goal, so returns are negative.
    out = str(tmp_path / "data")
    cmd = ["--env", "point_mass", "--backend", "jax", "--sac-steps", "6000", "--size", "800", "--num-envs", "4",
           "--updates-per-step", "4", "--hidden", "32", "32", "--batch-size", "64", "--lr", "1e-3", "--warmup", "100",
           "--chunk", "100", "--eval-envs", "4", "--episode-length", "50", "--no-progress", "--checkpoint-minutes", "0"]
    summary = collect.main(cmd + ["--out", out])
    spec = envs.make("point_mass", 1, backend="jax").spec
    loaded = {k: datasets.load(os.path.join(out, f"point_mass-{k}.h5"), spec) for k in collect.KINDS}
    for kind, ds in loaded.items():
        meta = ds.metadata
        assert meta["env"] == "point_mass" and meta["backend"] == "jax"
        assert {"jax", "brax", "mujoco"} <= set(meta["versions"])
        assert meta["hardware"]["device"] and meta["hardware"]["cpu"]  # the CPU model shapes the data too
        assert summary["files"][kind]["sha256"] == ds.fingerprint()  # the file as written, read back
        assert meta["ref_min_score"] == summary["R_random"] and meta["ref_max_score"] == summary["R_expert_eval"]
        assert "policy_returns" in meta and meta["policy"]
    assert loaded["random"].size == loaded["medium"].size == loaded["expert"].size == 800
    assert loaded["medium-expert"].size == 1600
    np.testing.assert_array_equal(loaded["medium-expert"].observations[:800], loaded["medium"].observations)
    # SAC improved over random (seeds 0 to 2: about -15 to -4), and the medium snapshot sits between
    assert summary["R_expert_eval"] - summary["R_random"] > 0.5 * abs(summary["R_random"])
    assert summary["R_random"] <= summary["R_medium_eval"] <= summary["R_expert_eval"]
    # every trajectory is closed by a terminal or a timeout
    for ds in loaded.values():
        assert ds.terminals[-1] or ds.timeouts[-1]
    assert json.load(open(os.path.join(out, "point_mass-summary.json")))["env"] == "point_mass"
    # a copy of the datasets without medium-expert (the largest) gets the same file back
    import shutil
    copy = tmp_path / "copy"
    copy.mkdir()
    for k in ("medium", "expert"):
        shutil.copy(os.path.join(out, f"point_mass-{k}.h5"), copy)
    collect.main(["--env", "point_mass", "--out", str(copy), "--rebuild-medium-expert", "--compact"])
    again = datasets.load(str(copy / "point_mass-medium-expert.h5"), spec)
    import h5py
    with h5py.File(copy / "point_mass-medium-expert.h5") as f:  # --compact: the same arrays, the smaller format
        assert f.attrs["format"] == datasets.COMPACT_FORMAT
    assert again.metadata == loaded["medium-expert"].metadata
    for key, arr in loaded["medium-expert"].arrays().items():
        np.testing.assert_array_equal(again.arrays()[key], arr)
    with pytest.raises(FileExistsError, match="medium-expert.h5 exists"):
        collect.main(["--env", "point_mass", "--out", str(copy), "--rebuild-medium-expert"])
    os.remove(copy / "point_mass-medium-expert.h5")
    other = datasets.load(os.path.join(out, "point_mass-expert.h5"))
    other.metadata["seed"] = 7
    datasets.save(str(copy / "point_mass-expert.h5"), other)
    with pytest.raises(ValueError, match="not of one generation: their 'seed' differ"):
        collect.main(["--env", "point_mass", "--out", str(copy), "--rebuild-medium-expert"])
    os.remove(copy / "point_mass-expert.h5")
    with pytest.raises(FileNotFoundError, match="needs .*point_mass-expert.h5"):
        collect.main(["--env", "point_mass", "--out", str(copy), "--rebuild-medium-expert"])
    # killed after the SAC run's last chunk was logged but before its checkpoint: --resume continues from the
    # checkpoint before, takes the earlier snapshots' returns from the log and its medium policy from disk, and
    # writes the same datasets
    run = os.path.join(out, f"point_mass{collect.RUN_DIR_SUFFIX}")
    assert len(summary["snapshots"]) == 15 and len(os.listdir(os.path.join(run, "snapshots"))) == 15
    cut = str(tmp_path / "cut")
    shutil.copytree(run, os.path.join(cut, f"point_mass{collect.RUN_DIR_SUFFIX}"))
    shutil.rmtree(os.path.join(cut, f"point_mass{collect.RUN_DIR_SUFFIX}", "checkpoints", "1500"))
    with pytest.raises(ValueError, match="already holds a checkpoint"):  # a fresh run would replace it
        collect.main(cmd + ["--out", cut])
    resumed = collect.main(cmd + ["--out", cut, "--resume"])
    assert resumed["snapshots"] == summary["snapshots"] and resumed["R_medium_eval"] == summary["R_medium_eval"]
    for kind, ds in loaded.items():
        again = datasets.load(os.path.join(cut, f"point_mass-{kind}.h5"), spec)
        for name in ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations"):
            np.testing.assert_array_equal(getattr(again, name), getattr(ds, name), err_msg=f"{kind} {name}")
    with pytest.raises(ValueError, match=r"started with other settings \(lr was 0.001, now 0.002\)"):
        collect.main([a if a != "1e-3" else "2e-3" for a in cmd] + ["--out", cut, "--resume"])
    # datasets of a generation that left no checkpoint are not replaced by another SAC run's
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(os.path.join(out, "point_mass-medium.h5"), other / "point_mass-medium.h5")
    for resume in ([], ["--resume"]):
        with pytest.raises(ValueError, match=r"point_mass-medium.h5 already exists, from an earlier generation"):
            collect.main(cmd + ["--out", str(other)] + resume)
    assert sorted(os.listdir(other)) == ["point_mass-medium.h5"]
    # the expert SAC agent is saved beside the datasets, and its critic is an AI labeller (RLAIF): on
    # medium-replay the reward it implies, sum Q(s,a) - γ V(s'), agrees with the oracle on 0.889 of 2,000
    # pairs of 10-step segments (seed 0; the advantage score: 0.774), well above chance (0.5)
    from experiments import offline_preferences as op
    assert summary["files"]["expert-sac"]["path"] == os.path.join(out, "point_mass-expert-sac.msgpack")
    log = str(tmp_path / "critic")
    pref = op.main(["--env", "point_mass", "--backend", "jax", "--data-dir", out, "--dataset", "medium-replay",
                    "--teacher", "critic", "--queries", "600", "--segment-length", "10", "--reward-updates", "100",
                    "--reward-batch", "32", "--reward-eval-every", "50", "--heldout-queries", "300", "--reward-only",
                    "--no-progress", "--log-dir", log])
    critic = pref["ai_labeller"]
    assert critic["kind"] == "critic" and critic["score"] == "reward"
    assert critic["expert_eval_return"] == summary["R_expert_eval"]
    assert critic["agreement_untied"] > 0.75
    # the benchmark that compares the critic's scores draws the same pairs; per step, the implied reward
    # of point_mass's well-fitted critic follows the true one (correlation 0.83, seed 0)
    from experiments.bench import critic_labeller
    bench = critic_labeller.main(["--env", "point_mass", "--backend", "jax", "--data-dir", out, "--datasets",
                                  "medium-replay", "--queries", "600", "--segment-length", "10",
                                  "--out", str(tmp_path / "bench")])["datasets"]["medium-replay"]
    assert bench["reward"]["agreement"] == pytest.approx(critic["agreement"])
    assert bench["per_step"]["correlation"] > 0.6
    with pytest.raises(ValueError, match="the critic is of env 'point_mass', not --env 'reacher'"):
        op.critic_labeller_from_file(critic["critic"], envs.make("reacher", 1, backend="positional").spec,
                                     "reacher", "reward", jax.random.PRNGKey(0))
