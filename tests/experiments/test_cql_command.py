import json
import os
import re
import shutil

import jax
import numpy as np
import pytest

import envs
from envs.collection import collect_dataset, uniform_policy
from experiments import cql as cql_cmd
from rl_core import datasets, driver
from rl_core.datasets import DatasetError

TINY = ["--env", "inverted_pendulum", "--backend", "generalized", "--steps", "60", "--seeds", "2",
        "--eval-every", "30", "--eval-episodes", "2", "--episode-length", "50", "--hidden", "16", "16",
        "--num-sampled-actions", "2", "--batch-size", "32", "--no-progress"]


@pytest.fixture(scope="module")
def dataset_path(tmp_path_factory):
    env = envs.make("inverted_pendulum", 4, backend="generalized", max_episode_steps=50)
    ds = collect_dataset(env, uniform_policy(env), jax.random.PRNGKey(0), 400,
                         {"env": "inverted_pendulum", "ref_min_score": 5.0, "ref_max_score": 50.0})
    path = str(tmp_path_factory.mktemp("data") / "ip.h5")
    datasets.save(path, ds)
    return path


@pytest.mark.parametrize("algo", ["cql", "bc", "sac", "iql"])
def test_command_runs_end_to_end_and_writes_report(dataset_path, tmp_path, algo):
    log = str(tmp_path / algo)
    summary = cql_cmd.main(TINY + ["--dataset-path", dataset_path, "--algo", algo, "--log-dir", log])
    assert summary["compiled_step_traces"] == 1
    final = summary["final"]
    assert np.isfinite(final["normalized_score_mean"]) and final["return_mean"] > 0
    assert ("q_s0" in final) == (algo != "bc")
    per_seed = summary["final_per_seed"]  # the last evaluation's value for each of the 2 seeds
    assert len(per_seed["normalized_score"]) == 2
    assert np.mean(per_seed["normalized_score"]) == pytest.approx(final["normalized_score_mean"], rel=1e-5)
    assert np.std(per_seed["return"]) == pytest.approx(final["return_std"], rel=1e-4, abs=1e-6)
    curve = summary["per_seed_curve"]  # every evaluation's value for each seed, from metrics.csv's seed columns
    assert curve["updates"] == [30, 60] and np.shape(curve["normalized_score"]) == (2, 2)
    assert curve["normalized_score"][-1] == pytest.approx(per_seed["normalized_score"], rel=1e-6)
    assert "normalized_score_seed0" not in final
    for f in ("curves.png", "results.md", "results.json", "metrics.csv"):
        assert os.path.exists(os.path.join(log, f))
    assert json.load(open(os.path.join(log, "results.json")))["algo"] == algo


def test_bad_inputs_fail_clearly(dataset_path, tmp_path, capsys):
    with pytest.raises(ValueError, match="larger than the dataset"):
        cql_cmd.main(TINY + ["--dataset-path", dataset_path, "--batch-size", "100000", "--log-dir", str(tmp_path)])
    # impossible numbers are refused before a missing dataset would be generated (minutes to hours of SAC)
    missing = ["--data-dir", str(tmp_path / "no-data"), "--log-dir", str(tmp_path / "bad")]
    for bad, message in ((["--cql-alpha", "-1"], "--cql-alpha must be at least 0, got -1.0"),
                         (["--batch-size", "0"], "--batch-size must be at least 1, got 0"),
                         (["--hidden", "16", "0"], "--hidden must be at least 1, got 16 0"),
                         (["--num-sampled-actions", "0"], "--num-sampled-actions must be at least 1"),
                         (["--discount", "nan"], r"--discount must be in \[0, 1\], got nan"),
                         (["--algo", "sac", "--critic-lr", "0"], "--critic-lr must be a positive number, got 0.0"),
                         (["--algo", "iql", "--actor-lr", "-1"], "--actor-lr must be a positive number")):
        with pytest.raises(SystemExit):
            cql_cmd.main(TINY + missing + bad)
        assert re.search(message, capsys.readouterr().err), bad
    # the same for a sweep's grid: every configuration is checked by the agent's init before the data
    from experiments import sweep as sweep_cmd
    for grid, message in (("discount=0.9,2", r"discount must lie in \[0.0, 1.0\], got 2.0"),
                          ("cql_alpha=1,1", "cql_alpha: a value is given twice"),
                          ("lr=0.1", r"unknown hyperparameter\(s\) \['lr'\] for CQLHparams")):
        with pytest.raises(ValueError, match=message):
            sweep_cmd.main(TINY + missing + ["--grid", grid])
    with pytest.raises(ValueError, match=r"tau must lie in \[0.0, 1.0\]"):  # offline SAC checks its own too
        sweep_cmd.main(TINY + missing + ["--algo", "sac", "--grid", "tau=2"])
    assert not os.path.exists(tmp_path / "no-data")
    wrong = datasets.load(dataset_path)
    wrong = datasets.OfflineDataset(**{**wrong.arrays(), "actions": np.zeros((wrong.size, 3), np.float32)},
                                    metadata=wrong.metadata)
    wpath = str(tmp_path / "wrong.h5")
    datasets.save(wpath, wrong)
    with pytest.raises(DatasetError, match="'actions' has shape .* takes actions of size 1"):
        cql_cmd.main(TINY + ["--dataset-path", wpath, "--log-dir", str(tmp_path)])
    other = datasets.load(dataset_path)
    other = other.replace(metadata={**other.metadata, "backend": "positional"})
    opath = str(tmp_path / "positional.h5")
    datasets.save(opath, other)
    with pytest.raises(ValueError, match="collected with backend 'positional' .* --backend is 'generalized'"):
        cql_cmd.main(TINY + ["--dataset-path", opath, "--log-dir", str(tmp_path)])


def test_critic_dtype_reaches_the_critics_of_cql_and_sac_only(tmp_path):
    from rl_core.types import EnvSpec
    spec = EnvSpec("inverted_pendulum", observation_size=4, action_size=1)
    obs = jax.random.normal(jax.random.PRNGKey(1), (64, spec.observation_size))
    act = jax.random.uniform(jax.random.PRNGKey(2), (64, 1), minval=-1.0, maxval=1.0)
    for algo in ("cql", "sac"):
        q = {}
        for dtype in ("float32", "bfloat16"):
            args = cql_cmd.parse(TINY + ["--algo", algo, "--critic-dtype", dtype, "--log-dir", str(tmp_path)])
            agent, hp, q_fn = cql_cmd.build_agent(args)
            state = agent.init(jax.random.PRNGKey(0), spec, hp)
            # parameters stay float32 either way
            assert {p.dtype for p in jax.tree_util.tree_leaves(state.critic_params)} == {np.dtype("float32")}
            q[dtype] = np.asarray(jax.jit(q_fn)(state, obs, act), np.float32)
        # same parameters, bf16 arithmetic in the critic (and in the logged Q diagnostic): close, not equal
        assert not np.array_equal(q["float32"], q["bfloat16"])
        np.testing.assert_allclose(q["bfloat16"], q["float32"], rtol=0.05, atol=0.02)
    with pytest.raises(SystemExit):
        cql_cmd.parse(TINY + ["--algo", "bc", "--critic-dtype", "bfloat16"])


def test_sweep_command_trains_a_grid_in_one_program(dataset_path, tmp_path):
    from experiments import sweep as sweep_cmd
    summary = sweep_cmd.main(TINY + ["--dataset-path", dataset_path, "--grid", "cql_alpha=0,5", "--log-dir",
                                     str(tmp_path)])
    assert summary["runs"] == 4 and summary["compiled_step_traces"] == 1 and summary["seed_list"] == [0, 1]
    assert [r["cql_alpha"] for r in summary["configs"]] == [0.0, 5.0]
    assert all(np.isfinite(r["normalized_score_mean"]) for r in summary["configs"])
    for r in summary["configs"]:  # the per-seed values behind each row's mean, at every evaluation
        assert len(r["per_seed"]["normalized_score"]) == 2
        np.testing.assert_allclose(np.mean(r["per_seed"]["normalized_score"]), r["normalized_score_mean"], rtol=1e-5)
        curve = r["per_seed_curve"]
        assert curve["updates"] == [30, 60] and np.shape(curve["normalized_score"]) == (2, 2)
        np.testing.assert_allclose(curve["normalized_score"][-1], r["per_seed"]["normalized_score"], rtol=1e-6)
    assert summary["grid"] == ["cql_alpha"]
    # the sweep's configurations compare seed by seed
    from experiments import compare_seeds
    cmp = compare_seeds.main([str(tmp_path), "--last", "2"])
    assert [g["label"] for g in cmp["groups"]] == ["cql_alpha=0", "cql_alpha=5"] and cmp["evaluations"] == [30, 60]
    np.testing.assert_allclose(cmp["groups"][1]["values"],
                               np.mean(summary["configs"][1]["per_seed_curve"]["normalized_score"], axis=0))
    # the penalty makes the critic more conservative at the start states
    assert summary["configs"][1]["q_s0"] < summary["configs"][0]["q_s0"]
    # each configuration's own training metrics; the logged CSV row is their mean over all runs
    import csv
    last = list(csv.DictReader(open(tmp_path / "metrics.csv")))[-1]
    for name in ("cql_gap", "alpha_prime", "critic_loss"):
        per_cfg = [r["training"][name] for r in summary["configs"]]
        assert all(len(t["per_seed"]) == 2 and t["mean"] == pytest.approx(np.mean(t["per_seed"])) for t in per_cfg)
        assert np.mean([t["mean"] for t in per_cfg]) == pytest.approx(float(last[name]), rel=1e-4, abs=1e-6)
    gaps = [r["training"]["cql_gap"]["mean"] for r in summary["configs"]]
    assert gaps[1] < gaps[0]  # the penalty shrinks the gap it penalises
    assert "cql_gap (last chunk)" in (tmp_path / "sweep.md").read_text()
    assert (tmp_path / "sweep.png").exists() and (tmp_path / "sweep.md").exists()
    os.remove(tmp_path / "sweep.json")  # killed while writing its report: --resume rebuilds it from metrics.csv
    rebuilt = sweep_cmd.main(TINY + ["--dataset-path", dataset_path, "--grid", "cql_alpha=0,5", "--log-dir",
                                     str(tmp_path), "--resume"])
    for r, again in zip(summary["configs"], rebuilt["configs"]):
        np.testing.assert_allclose(again["per_seed_curve"]["normalized_score"], r["per_seed_curve"]["normalized_score"],
                                   rtol=1e-6)
        np.testing.assert_allclose(again["per_seed"]["normalized_score"], r["per_seed"]["normalized_score"], rtol=1e-6)
        # and the per-configuration training metrics from the driver's per-run history (run_history.npz)
        for name, t in r["training"].items():
            np.testing.assert_allclose(again["training"][name]["per_seed"], t["per_seed"], rtol=1e-6)
    # the grid's values are traced into the checkpoint, where no shape shows them: a resume must name the same
    with pytest.raises(ValueError,
                       match=r"grid was \{\"cql_alpha\": \[0.0, 5.0\]\}, now \{\"cql_alpha\": \[0.0, 6.0\]\}"):
        sweep_cmd.main(TINY + ["--dataset-path", dataset_path, "--grid", "cql_alpha=0,6", "--log-dir", str(tmp_path),
                               "--resume"])
    with pytest.raises(ValueError, match="cql_alpha"):
        sweep_cmd.main(TINY + ["--dataset-path", dataset_path, "--grid", "cql_alpha=-1,2", "--log-dir", str(tmp_path)])
    with pytest.raises(SystemExit, match="alpha_prime_lr acts in cql's Lagrange mode only"):
        sweep_cmd.main(TINY + ["--dataset-path", dataset_path, "--grid", "alpha_prime_lr=1e-4", "--log-dir",
                               str(tmp_path)])


def test_an_interrupted_run_resumes_to_the_same_result(dataset_path, tmp_path, capsys):
    own = str(tmp_path / "data.h5")  # this test's copy, changed at its end
    shutil.copy(dataset_path, own)
    base = TINY + ["--dataset-path", own, "--algo", "cql"]
    whole = cql_cmd.main(base + ["--log-dir", str(tmp_path / "whole")])
    assert whole["seed_list"] == [0, 1]  # --seed 0, --seeds 2: what compare_seeds checks pooled runs against
    # the same run stopped after its first chunk (30 updates, checkpointed), then resumed to 60
    cql_cmd.main([a if a != "60" else "30" for a in base] + ["--log-dir", str(tmp_path / "cut")])
    resumed = cql_cmd.main(base + ["--log-dir", str(tmp_path / "cut"), "--resume"])
    for k, v in whole["final"].items():
        assert resumed["final"][k] == pytest.approx(v, rel=1e-6, abs=1e-6), k
    # the per-seed curve's first evaluation was logged before the interruption and read back from metrics.csv
    assert resumed["per_seed_curve"]["updates"] == [30, 60]
    np.testing.assert_allclose(resumed["per_seed_curve"]["normalized_score"],
                               whole["per_seed_curve"]["normalized_score"], rtol=1e-6, atol=1e-6)
    rows = open(tmp_path / "cut" / "metrics.csv").read().splitlines()
    assert len(rows) == len(open(tmp_path / "whole" / "metrics.csv").read().splitlines())
    # killed mid-run: --checkpoint-minutes 0 checkpoints after every chunk, so the run continues from 30
    cql_cmd.main(base + ["--log-dir", str(tmp_path / "killed"), "--checkpoint-minutes", "0"])
    shutil.rmtree(tmp_path / "killed" / "checkpoints" / "60")
    (tmp_path / "killed" / "results.json").unlink()  # killed before the end wrote its report
    continued = cql_cmd.main(base + ["--log-dir", str(tmp_path / "killed"), "--resume"])
    for k, v in whole["final"].items():
        assert continued["final"][k] == pytest.approx(v, rel=1e-6, abs=1e-6), k
    with pytest.raises(SystemExit):
        cql_cmd.main(base + ["--checkpoint-minutes", "-1"])
    # resuming the finished run trains nothing, rewrites nothing and returns its saved report
    report = tmp_path / "cut" / "results.json"
    written = report.stat().st_mtime_ns
    again = cql_cmd.main(base + ["--log-dir", str(tmp_path / "cut"), "--resume"])
    assert again["final"] == pytest.approx(resumed["final"], rel=1e-6)
    assert again["final_per_seed"] == resumed["final_per_seed"] and report.stat().st_mtime_ns == written
    # without its report (killed while writing it), the report is rebuilt from the log
    report.unlink()
    rebuilt = cql_cmd.main(base + ["--log-dir", str(tmp_path / "cut"), "--resume"])
    assert rebuilt["final"] == pytest.approx(resumed["final"], rel=1e-6) and report.exists()
    np.testing.assert_allclose(rebuilt["per_seed_curve"]["normalized_score"],
                               resumed["per_seed_curve"]["normalized_score"], rtol=1e-6)
    with pytest.raises(ValueError, match="past --steps 30"):
        cql_cmd.main([a if a != "60" else "30" for a in base] + ["--log-dir", str(tmp_path / "cut"), "--resume"])
    # --steps 50 runs two chunks of 30, so the checkpoint at 60 is that run's end, not past it
    assert cql_cmd.main([a if a != "60" else "50" for a in base] + ["--log-dir", str(tmp_path / "cut"),
                                                                    "--resume"])["final"] == again["final"]
    # a setting the checkpoint's shapes cannot show (a traced penalty weight) must match the recorded one
    with pytest.raises(ValueError, match=r"started with other settings \(cql_alpha was 5.0, now 1.0\)"):
        cql_cmd.main(base + ["--cql-alpha", "1", "--log-dir", str(tmp_path / "cut"), "--resume"])
    # a flag added to the command after the run started (here taken out of its record) may stay at its default
    record = tmp_path / "cut" / driver.SETTINGS_FILE
    record.write_text(json.dumps({k: v for k, v in json.loads(record.read_text()).items() if k != "layer_norm"}))
    with pytest.raises(ValueError, match=r"layer_norm was unset \(the setting is newer than the run; only its "
                                         r"default can continue it\), now true"):
        cql_cmd.main(base + ["--layer-norm", "--log-dir", str(tmp_path / "cut"), "--resume"])
    capsys.readouterr()
    assert cql_cmd.main(base + ["--log-dir", str(tmp_path / "cut"), "--resume"])["final"] == again["final"]
    assert "predates the setting(s) layer_norm: continuing with their defaults (layer_norm=false)" \
        in capsys.readouterr().out
    # nor may the data change under the same file name (regenerated, or relabelled)
    ds = datasets.load(own)
    datasets.save(own, ds.replace(rewards=np.asarray(ds.rewards) + 1.0))
    with pytest.raises(ValueError, match=r"started with other settings \(dataset_sha256 was \"[0-9a-f]{64}\", now"):
        cql_cmd.main(base + ["--log-dir", str(tmp_path / "cut"), "--resume"])


def test_normalize_reward_scales_the_rewards_and_reports_q_in_true_units(dataset_path):
    from rl_core.offline import make_offline_step
    ds = datasets.load(dataset_path)
    returns = ds.episode_returns()
    assert cql_cmd.reward_scale(ds) == pytest.approx(1000.0 / (returns.max() - returns.min()))
    args = cql_cmd.parse(TINY + ["--dataset-path", dataset_path, "--algo", "iql", "--normalize-reward"])
    scaled, scale = cql_cmd.scale_rewards(args, ds)
    np.testing.assert_allclose(scaled.rewards, ds.rewards * scale, rtol=1e-6)
    np.testing.assert_allclose(scaled.episode_returns().max() - scaled.episode_returns().min(), 1000.0, rtol=1e-4)
    assert cql_cmd.scale_rewards(cql_cmd.parse(TINY + ["--dataset-path", dataset_path]), ds)[1] == 1.0
    # the same critics, evaluated as if trained on rewards x4: Q(s0, π(s0)) is reported divided by 4
    agent, hp, q_fn = cql_cmd.build_agent(args)
    init, _ = make_offline_step(agent, ds.as_transitions(), 32)
    spec = envs.make("inverted_pendulum", 1, backend="generalized", max_episode_steps=50).spec
    carry = jax.vmap(init, in_axes=(0, None, None))(jax.random.split(jax.random.PRNGKey(0), 2), spec, hp)
    out = {s: cql_cmd.make_eval_fn(args, agent, q_fn, ds, lambda r: r, reward_scale=s)(carry) for s in (1.0, 4.0)}
    np.testing.assert_allclose(out[4.0]["q_s0"], out[1.0]["q_s0"] / 4.0, rtol=1e-5)
    np.testing.assert_allclose(out[4.0]["return_mean"], out[1.0]["return_mean"])
    one_episode = ds.replace(terminals=np.zeros_like(ds.terminals), timeouts=np.zeros_like(ds.timeouts))
    with pytest.raises(DatasetError, match="at least two complete episodes"):
        cql_cmd.reward_scale(one_episode)
    flat = ds.replace(rewards=np.ones_like(ds.rewards), terminals=np.zeros_like(ds.terminals),
                      timeouts=(np.arange(ds.size) % 50 == 49))
    with pytest.raises(DatasetError, match="same return"):
        cql_cmd.reward_scale(flat)


def test_actor_learning_rate_defaults_follow_each_algorithms_reference():
    hp = {algo: cql_cmd.build_agent(cql_cmd.parse(TINY + ["--algo", algo]))[1] for algo in cql_cmd.ALGOS}
    assert float(hp["iql"].actor_lr) == pytest.approx(3e-4)  # IQL's paper
    assert [float(hp[a].actor_lr) for a in ("cql", "sac", "bc")] == pytest.approx([1e-4] * 3)
    assert float(cql_cmd.build_agent(cql_cmd.parse(TINY + ["--algo", "iql", "--actor-lr", "1e-3"]))[1].actor_lr) == pytest.approx(1e-3)
    # IQL's reference decays its actor's rate along a cosine over the run; --actor-lr-schedule constant turns it off
    assert float(hp["iql"].actor_lr_decay_steps) == 60.0
    iql_const = cql_cmd.build_agent(cql_cmd.parse(TINY + ["--algo", "iql", "--actor-lr-schedule", "constant"]))[1]
    assert float(iql_const.actor_lr_decay_steps) == 0.0
    with pytest.raises(SystemExit):
        cql_cmd.parse(TINY + ["--algo", "cql", "--actor-lr-schedule", "cosine"])


def test_agent_options_reach_each_algorithms_config_and_the_q_diagnostic(monkeypatch, capsys):
    import jax
    import jax.numpy as jnp

    from envs import make
    configs = []
    real_make_cql = cql_cmd.make_cql
    monkeypatch.setattr(cql_cmd, "make_cql", lambda config: configs.append(config) or real_make_cql(config))
    args = cql_cmd.parse(TINY + ["--algo", "cql", "--layer-norm", "--num-critics", "3", "--max-backup",
                                 "--orthogonal-init", "--backup-entropy", "--next-action-scoring", "next",
                                 "--no-importance-sampling", "--target-entropy-scale", "0"])
    agent, hp, q_fn = cql_cmd.build_agent(args)
    (config,) = configs
    assert (config.layer_norm, config.num_critics, config.max_backup, config.orthogonal, config.backup_entropy,
            config.next_action_scoring, config.importance_sampling) == (True, 3, True, True, True, "next", False)
    cql_cmd.build_agent(cql_cmd.parse(TINY + ["--algo", "cql"]))
    assert configs[1].backup_entropy is False  # CQL's own default when the flag is not given
    assert configs[1].importance_sampling is True
    assert hp.target_entropy_scale == 0.0
    assert float(cql_cmd.build_agent(cql_cmd.parse(TINY + ["--lagrange", "--alpha-prime-lr", "1e-5"]))[1]
                 .alpha_prime_lr) == pytest.approx(1e-5)
    assert cql_cmd.build_agent(cql_cmd.parse(TINY + ["--algo", "sac", "--target-entropy-scale", "0.5"]))[1] \
        .target_entropy_scale == 0.5
    spec = make("inverted_pendulum", 1, backend="generalized").spec
    state = agent.init(jax.random.PRNGKey(0), spec, hp)
    leaves = jax.tree_util.tree_leaves_with_path(state.critic_params)
    assert any("LayerNorm" in jax.tree_util.keystr(p) for p, _ in leaves)
    assert {x.shape[0] for _, x in leaves} == {3}  # three ensemble members
    q = q_fn(state, jnp.zeros((4, spec.observation_size)), jnp.zeros((4, spec.action_size)))
    assert q.shape == (4,)
    for algo in ("sac", "iql", "bc"):
        a, h, qf = cql_cmd.build_agent(cql_cmd.parse(TINY + ["--algo", algo, "--layer-norm"]))
        st = a.init(jax.random.PRNGKey(0), spec, h)
        params = st.critic_params if qf is not None else st.actor_params
        assert any("LayerNorm" in jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(params))
        if qf is not None:
            assert qf(st, jnp.zeros((2, spec.observation_size)), jnp.zeros((2, spec.action_size))).shape == (2,)
    for flag in ("--alpha-prime-lr", "--target-action-gap"):
        with pytest.raises(SystemExit):
            cql_cmd.parse(TINY + [flag, "1e-3"])
        assert f"{flag} acts in Lagrange mode only" in capsys.readouterr().err
    for bad in (["--algo", "bc", "--max-backup"], ["--algo", "iql", "--orthogonal-init"],
                ["--algo", "sac", "--next-action-scoring", "next"], ["--algo", "iql", "--no-importance-sampling"],
                ["--algo", "bc", "--target-entropy-scale", "0"], ["--algo", "iql", "--alpha-prime-lr", "1e-5"],
                ["--algo", "sac", "--lagrange"],
                ["--num-critics", "0"]):
        with pytest.raises(SystemExit):
            cql_cmd.parse(TINY + bad)
        err = capsys.readouterr().err
        named = "--num-critics must be at least 1" if bad[0] == "--num-critics" else f"{bad[2]} is implemented for --algo"
        assert named in err, err
    capsys.readouterr()
    cql_cmd.parse(TINY + ["--algo", "iql", "--cql-alpha", "3"])  # runs, but says the flag does nothing there
    assert "--cql-alpha acts in --algo cql only; iql ignores it" in capsys.readouterr().err
