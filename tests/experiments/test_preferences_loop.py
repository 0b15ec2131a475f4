import jax
import numpy as np
import pytest

from experiments.preferences import PrefLoopConfig, make_preference_loop, make_preference_rl
from rl_core import driver

SMALL = dict(env="point_mass", num_envs=8, buffer_rows=300, warmup_steps=30, segment_length=10, feedback_every=20,
             queries_per_round=8, budget=36, reward_updates=5, reward_batch=16, heldout_pairs=32, sac_hidden=(32, 32),
             reward_hidden=(32, 32), sac_batch_size=32)
# the end-to-end test runs on MJX; the ranking and AI-labeller tests use the closed-form point mass
# (backend "jax"), which compiles in a fraction of MJX's time


def test_preference_loop_runs_end_to_end_compiles_once_and_respects_the_budget():
    init, step, _, _ = make_preference_rl(PrefLoopConfig(**SMALL))
    carry = jax.jit(init)(jax.random.PRNGKey(0))
    res = driver.run(step, carry, driver.DriverConfig(num_iterations=160, chunk_size=80, progress=False))
    assert res.trace_count == 1
    c, last = res.carry, res.history[-1]
    # rounds at iterations 30, 50, 70, 90, 110: 5 x 8 = 40 asked, capped at the budget of 36
    assert int(c.queries_used) == 36 and last["queries_used_total"] == 36
    assert 0 < int(c.stored) <= 36
    stored = np.asarray(c.store.weight) > 0
    assert stored[:int(c.stored)].all() and not stored[int(c.stored):].any()
    labels = np.asarray(c.store.label)[:int(c.stored)]
    assert set(labels.tolist()) <= {0.0, 0.5, 1.0}
    # stored oracle labels agree with the hidden rewards of the stored segments
    ra = np.asarray(c.store.a.reward).sum(-1)[:int(c.stored)]
    rb = np.asarray(c.store.b.reward).sum(-1)[:int(c.stored)]
    np.testing.assert_array_equal(labels, (ra > rb).astype(np.float32))
    assert all(np.isfinite(v) for v in last.values())
    assert int(c.rm.step) == 5 * 5  # reward_updates per round


def test_bad_loop_settings_fail_clearly():
    with pytest.raises(ValueError, match="queries_per_round"):
        make_preference_rl(PrefLoopConfig(**{**SMALL, "queries_per_round": 50}))
    with pytest.raises(ValueError, match="segment_length"):
        make_preference_rl(PrefLoopConfig(**{**SMALL, "segment_length": 0}))
    with pytest.raises(ValueError, match="reward_output"):
        make_preference_rl(PrefLoopConfig(**{**SMALL, "reward_output": "relu"}))
    with pytest.raises(ValueError, match="val_fraction"):
        make_preference_rl(PrefLoopConfig(**{**SMALL, "val_fraction": 1.0}))


def test_validation_queries_are_measured_and_never_trained_on():
    config = PrefLoopConfig(**{**SMALL, "backend": "jax", "budget": 100, "val_fraction": 0.25})
    loop = make_preference_loop(config)
    carry = jax.jit(loop.init)(jax.random.PRNGKey(2))
    res = driver.run(loop.step, carry, driver.DriverConfig(num_iterations=60, chunk_size=60, progress=False))
    assert res.trace_count == 1
    c, last = res.carry, res.history[-1]
    # rounds at iterations 30 and 50 ask queries 0..15; every 4th (3, 7, 11, 15) is a validation query
    n = int(c.stored)
    val = np.asarray(c.store_val)[:n]
    assert int(c.queries_used) == 16 and last["val_labels_total"] == val.sum() == 4 and n == 16
    assert 0.0 <= last["reward_val_accuracy"] <= 1.0 and np.isfinite(last["reward_val_loss"])

    # one more round of 8 answered queries (16..23: 19 and 23 are validation queries). Flipping the
    # validation answers leaves the trained reward model bit for bit the same and changes only the
    # validation loss; flipping a training answer changes the model.
    asked, _, _ = jax.jit(loop.propose, static_argnums=1)(c, 2)
    answered = asked.weight > 0
    assert bool(answered.all())
    is_val = np.isin(np.arange(16, 24), [19, 23])
    labels = np.ones(8, np.float32)
    ingest = jax.jit(loop.ingest, static_argnums=1)

    def learn(lab):
        return ingest(c, 2, asked.replace(label=jax.numpy.asarray(lab), weight=jax.numpy.ones(8)), answered)
    base, val_flipped, train_flipped = learn(labels), learn(np.where(is_val, 0.0, labels)), learn(
        np.where(np.arange(8) == 0, 0.0, labels))
    np.testing.assert_array_equal(np.asarray(base.store_val)[16:24], is_val)
    same = jax.tree.map(lambda x, y: bool((np.asarray(x) == np.asarray(y)).all()), base.rm.params,
                        val_flipped.rm.params)
    assert all(jax.tree.leaves(same))
    assert float(base.feedback["reward_val_loss"]) != float(val_flipped.feedback["reward_val_loss"])
    diff = jax.tree.map(lambda x, y: bool((np.asarray(x) != np.asarray(y)).any()), base.rm.params,
                        train_flipped.rm.params)
    assert any(jax.tree.leaves(diff))


def test_a_teacher_ablation_vmaps_over_teacher_parameters_in_one_program():
    from envs import teachers as T
    from rl_core import sweep
    from agents.preference import SELECTIONS
    loop = make_preference_loop(PrefLoopConfig(**{**SMALL, "backend": "jax"}))
    # the same key for three runs: the oracle and a teacher that flips every decided label, both selecting
    # by disagreement, and the oracle selecting uniformly (the query selection rides in the carry too)
    params = jax.tree.map(lambda *x: jax.numpy.stack(x), T.TeacherParams(), T.TeacherParams(eps=1.0),
                          T.TeacherParams())
    select = jax.numpy.asarray([SELECTIONS.index(m) for m in ("disagreement", "disagreement", "uniform")])
    keys = jax.numpy.stack([jax.random.PRNGKey(0)] * 3)
    carry = sweep.share(jax.jit(jax.vmap(lambda k, t, m: loop.init(k, teacher_params=t, selection=m)))(
        keys, params, select))
    res = driver.run(sweep.vmap_runs(loop.step), carry,
                     driver.DriverConfig(num_iterations=40, chunk_size=40, progress=False))
    assert res.trace_count == 1
    c = res.carry
    # one round (iteration 30), before SAC's first update: the first two runs were asked the same 8 pairs,
    # the uniformly selecting one others from the same pool
    assert np.asarray(c.stored).tolist() == [8, 8, 8]
    asked = np.asarray(c.store.a.reward)
    np.testing.assert_array_equal(asked[0], asked[1])
    assert not np.array_equal(asked[0, :8], asked[2, :8])
    oracle, flipped = np.asarray(c.store.label)[:2, :8]
    decided = oracle != 0.5
    assert decided.any()
    np.testing.assert_array_equal(flipped[decided], 1.0 - oracle[decided])
    np.testing.assert_array_equal(flipped[~decided], oracle[~decided])
    agreement = np.asarray(c.feedback["labeller_agreement"])  # the last round's, per run
    assert agreement[0] == agreement[2] == 1.0 and agreement[1] == pytest.approx(1.0 - decided.mean())
    with pytest.raises(ValueError, match="teacher_params sets a synthetic teacher: this loop asks an AI labeller"):
        labeller = T.Labeller(lambda key, a, b, *rest: (jax.numpy.zeros(a.reward.shape[0]),) * 2)
        make_preference_loop(PrefLoopConfig(**{**SMALL, "backend": "jax"}), None, labeller).init(
            jax.random.PRNGKey(0), teacher_params=T.TeacherParams())
    with pytest.raises(ValueError, match="selection must be one of"):
        loop.init(jax.random.PRNGKey(0), selection="random")


def test_ranking_queries_come_from_one_start_state_and_become_all_their_pairs():
    # k = 3 rollouts per ranking (3 pairs each); 8 pairs per round -> 2 rankings = 6 pairs a round
    config = PrefLoopConfig(**{**SMALL, "ranking_k": 3, "budget": 18, "backend": "jax"})
    init, step, _, _ = make_preference_rl(config)
    carry = jax.jit(init)(jax.random.PRNGKey(1))
    res = driver.run(step, carry, driver.DriverConfig(num_iterations=120, chunk_size=60, progress=False))
    assert res.trace_count == 1
    c = res.carry
    assert int(c.queries_used) == 18 and int(c.stored) == 18  # 3 rounds x 2 rankings x 3 pairs
    n = int(c.stored)
    a, b = c.store.a, c.store.b
    # a pair of one ranking shares its first observation (same reset key), and the oracle puts the
    # higher true return first
    np.testing.assert_allclose(np.asarray(a.obs)[:n, 0], np.asarray(b.obs)[:n, 0])
    assert (np.asarray(a.reward).sum(-1)[:n] >= np.asarray(b.reward).sum(-1)[:n]).all()
    assert (np.asarray(c.store.label)[:n] == 1.0).all()
    # rankings of different groups start in different states
    firsts = np.asarray(a.obs)[:n:3, 0]
    assert len({tuple(np.round(x, 5)) for x in firsts}) > 1


def test_same_start_rollouts_share_the_start_differ_by_noise_and_freeze_after_termination():
    import jax.numpy as jnp

    from envs.collection import same_start_rollouts
    from envs.core import EnvFns
    from rl_core.types import EnvSpec

    def reset(key):  # a 1-d walker: position is the observation, terminates past x = 1
        x = jax.random.uniform(key, (1,), minval=-0.1, maxval=0.1)
        return x, x

    def step(x, a):
        x2 = x + a
        return x2, x2, x2[0], x2[0] > 1.0

    fns = EnvFns(reset=reset, step=step, spec=EnvSpec(name="line", observation_size=1, action_size=1,
                                                      max_episode_steps=100))
    act = lambda obs, key: jnp.full(obs.shape, 0.3)  # noqa: E731
    seg, drawn = same_start_rollouts(fns, act, jax.random.PRNGKey(0), groups=2, k=3, length=6,
                                     noise_scales=jnp.array([0.0, 0.1, 0.2]), render_fn=lambda x: x)
    assert seg.obs.shape == (2, 3, 6, 1) and drawn.shape == (2, 3, 6, 1)
    obs = np.asarray(seg.obs)[..., 0]
    np.testing.assert_allclose(obs[:, :, 0], obs[:, :1, 0].repeat(3, 1))  # one start state per group
    assert obs[0, 0, 0] != obs[1, 0, 0]
    np.testing.assert_allclose(np.diff(obs[:, 0], axis=-1)[:, :3], 0.3, atol=1e-6)  # member 0 has no noise
    assert np.abs(obs[:, 1] - obs[:, 0]).max() > 1e-3  # the noise separates the others
    np.testing.assert_allclose(np.asarray(drawn)[..., 0], obs)  # render states are the pre-step states
    # member 0 passes x = 1 at its 4th step (x0 + 1.2): after that nothing moves and rewards are 0
    rew, nxt = np.asarray(seg.reward)[:, 0], np.asarray(seg.next_obs)[..., 0][:, 0]
    done_at = np.argmax(nxt > 1.0, axis=-1)
    for g in range(2):
        t = done_at[g]
        assert (rew[g, t + 1:] == 0).all() and (nxt[g, t:] == nxt[g, t]).all()
        assert (np.asarray(seg.action)[g, 0, t + 1:] == 0).all()


def test_ai_labeller_learns_from_oracle_labels_then_answers_the_loop_queries():
    # RLAIF: the labeller is the reward model of a first run on oracle labels; the second run's stored
    # labels are that model's verdicts, and their agreement with the hidden oracle is logged
    from types import SimpleNamespace

    from experiments.preferences import train_ai_labeller
    config = PrefLoopConfig(**{**SMALL, "teacher": "ai", "buffer_rows": 160, "backend": "jax"})
    labeller, summary = train_ai_labeller(config, SimpleNamespace(ai_labels=64, seed=0, no_progress=True))
    assert 0 < summary["oracle_labels"] <= 64 and 0.0 <= summary["heldout_accuracy"] <= 1.0
    init, step, _, _ = make_preference_rl(config, None, labeller)
    res = driver.run(step, jax.jit(init)(jax.random.PRNGKey(0)),
                     driver.DriverConfig(num_iterations=160, chunk_size=80, progress=False))
    c, last = res.carry, res.history[-1]
    assert res.trace_count == 1 and last["queries_used_total"] == 36
    n = int(c.stored)
    a, b = (jax.tree.map(lambda x: x[:n], s) for s in (c.store.a, c.store.b))
    model_label, answered = labeller.label(jax.random.PRNGKey(9), a, b)  # deterministic (beta = inf)
    assert bool(answered.all())
    np.testing.assert_array_equal(np.asarray(c.store.label)[:n], np.asarray(model_label))
    assert 0.0 <= last["labeller_agreement"] <= 1.0


def test_the_default_reward_shift_follows_how_episodes_end():
    import inspect

    from brax import envs as brax_envs

    from envs import registry
    from envs.brax_env import BRAX_ENVS
    from experiments.preferences import default_reward_shift
    assert default_reward_shift("hopper") == default_reward_shift("walker2d") == 1.0  # ending is falling over
    assert default_reward_shift("halfcheetah") == default_reward_shift("point_mass") == 0.0  # time limit only
    # every Brax task that can stop on being unhealthy is listed as ending on failure
    for name in BRAX_ENVS:
        if "terminate_when_unhealthy" in inspect.signature(brax_envs._envs[name].__init__).parameters:
            assert registry.ends_on_failure(name), name
    with pytest.raises(ValueError, match="unknown environment 'cartpole'"):
        registry.ends_on_failure("cartpole")
    # the one rule behind the online (+1) and offline (+3) defaults, for any shift
    assert registry.failure_reward_shift("walker2d", 2.5) == 2.5 and registry.failure_reward_shift("ant", -1) == -1.0
    assert registry.failure_reward_shift("halfcheetah", 2.5) == registry.failure_reward_shift("reacher", 2.5) == 0.0
    with pytest.raises(ValueError, match="unknown environment 'cartpole'"):
        registry.failure_reward_shift("cartpole", 1.0)
    # the loop's own init takes the same default when no reward-model hyperparameters are given
    cfg = PrefLoopConfig(**{**SMALL, "env": "inverted_pendulum", "segment_length": 5})
    init, _, _, _ = make_preference_rl(cfg._replace(backend="positional"))
    assert float(jax.jit(init)(jax.random.PRNGKey(0)).rm.hparams.reward_shift) == 1.0


def test_an_expert_critic_labels_the_loop_queries(tmp_path, capsys):
    # RLAIF from a saved SAC agent (here an untrained one: the plumbing is under test; collect's own
    # agent agrees with the oracle on 0.87 of point_mass's pairs, tests/experiments/test_collect.py)
    from agents.sac import SACConfig, SACHparams, load_critic, make_sac, save_agent
    from envs import teachers as teachers_lib
    from experiments import preferences as pref_cmd
    import envs
    spec = envs.make("point_mass", 1, backend="jax").spec
    sac_config = SACConfig(hidden_sizes=(16, 16))
    path = str(tmp_path / "point_mass-expert-sac.msgpack")
    save_agent(path, sac_config, make_sac(sac_config).init(jax.random.PRNGKey(5), spec, SACHparams()))
    q_fn, v_fn, info = load_critic(path, spec, "point_mass", jax.random.PRNGKey(1))
    assert info["critic"] == path and info["discount"] == pytest.approx(0.99)
    labeller = teachers_lib.critic_labeller(q_fn, v_fn, discount=info["discount"])
    with pytest.raises(ValueError, match="not --env 'reacher'"):
        load_critic(path, spec, "reacher", jax.random.PRNGKey(1))
    config = PrefLoopConfig(**{**SMALL, "teacher": "critic", "buffer_rows": 160, "backend": "jax"})
    init, step, _, _ = make_preference_rl(config, None, labeller)
    res = driver.run(step, jax.jit(init)(jax.random.PRNGKey(0)),
                     driver.DriverConfig(num_iterations=160, chunk_size=80, progress=False))
    c = res.carry
    n = int(c.stored)
    assert res.trace_count == 1 and n > 0
    a, b = (jax.tree.map(lambda x: x[:n], s) for s in (c.store.a, c.store.b))
    model_label = labeller.label(jax.random.PRNGKey(9), a, b)[0]  # deterministic (beta = inf)
    np.testing.assert_array_equal(np.asarray(c.store.label)[:n], np.asarray(model_label))
    for flags in (["--teacher", "critic"], ["--critic-path", path]):
        with pytest.raises(SystemExit):
            pref_cmd.main(["--env", "point_mass", "--backend", "jax", *flags])
        assert "--teacher critic needs --critic-path" in capsys.readouterr().err
    for flags, named in ((["--teacher", "ai"], "--teacher ai"), (["--critic-path", path], "--critic-path"),
                         (["--teacher", "critic", "--critic-path", path], "--teacher critic and --critic-path")):
        with pytest.raises(SystemExit):  # the baseline asks no teacher: a named one is a contradiction
            pref_cmd.main(["--env", "point_mass", "--backend", "jax", "--true-reward", *flags])
        assert f"--true-reward asks no teacher: drop {named}" in capsys.readouterr().err


def test_an_ai_labelled_run_saves_its_labeller_and_a_resumed_run_reuses_it(tmp_path, capsys):
    import shutil

    from experiments import preferences as pref_cmd
    args = ["--env", "point_mass", "--backend", "jax", "--teacher", "ai", "--ai-labels", "16", "--steps", "640",
            "--num-envs", "8", "--budget", "16", "--queries-per-round", "8", "--segment-length", "10",
            "--reward-updates", "5", "--hidden", "16", "16", "--warmup", "20", "--no-progress"]
    whole = pref_cmd.main(args + ["--log-dir", str(tmp_path / "whole")])
    assert "AI labeller trained on" in capsys.readouterr().out
    saved = tmp_path / "whole" / pref_cmd.AI_LABELLER_FILE
    assert saved.exists()
    # a fresh run into a used log dir is refused before the labeller trains again
    with pytest.raises(ValueError, match="already holds a checkpoint"):
        pref_cmd.main(args + ["--log-dir", str(tmp_path / "whole")])
    assert "AI labeller trained on" not in capsys.readouterr().out
    # a run killed before its checkpoint (only the labeller saved) resumes with that labeller to the same result
    (tmp_path / "cut").mkdir()
    shutil.copy(saved, tmp_path / "cut" / pref_cmd.AI_LABELLER_FILE)
    with pytest.raises(ValueError, match="holds the AI labeller of an earlier run"):
        pref_cmd.main(args + ["--log-dir", str(tmp_path / "cut")])
    resumed = pref_cmd.main(args + ["--log-dir", str(tmp_path / "cut"), "--resume"])
    out = capsys.readouterr().out
    assert "AI labeller restored from" in out and "AI labeller trained on" not in out
    assert resumed["ai_labeller"] == whole["ai_labeller"]
    for k, v in whole["final"].items():
        if k != "iterations_per_s":  # wall clock
            assert resumed["final"][k] == pytest.approx(v, rel=1e-5, abs=1e-6), k
    # a labeller trained with other settings is not reused
    other = args.copy()
    other[other.index("--ai-labels") + 1] = "32"
    with pytest.raises(ValueError, match="metadata field 'ai_labels' is 16, expected 32"):
        pref_cmd.main(other + ["--log-dir", str(tmp_path / "cut"), "--resume"])
    other = args.copy()
    other[other.index("--reward-updates") + 1] = "6"  # any setting of the labeller's own loop
    with pytest.raises(ValueError, match="metadata field 'loop.reward_updates' is 5, expected 6"):
        pref_cmd.main(other + ["--log-dir", str(tmp_path / "cut"), "--resume"])
