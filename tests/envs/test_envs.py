import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.brax_env import brax_env_fns
from envs.collection import flatten_time_major, rollout
from envs.goals import GOAL_TASKS, make_goal_task
from envs.gym_adapter import GymnasiumEnv, GymnasiumVectorEnv, evaluate_in_gymnasium

REQUIRED = ("inverted_pendulum", "reacher", "pusher", "hopper", "halfcheetah", "walker2d", "ant")


def test_unknown_environment_and_backend_fail_clearly():
    with pytest.raises(ValueError, match="unknown environment 'hoper'"):
        envs.make("hoper")
    with pytest.raises(ValueError, match="unknown backend 'warp'"):
        envs.make("hopper", backend="warp")
    with pytest.raises(ValueError, match="num_envs"):
        envs.make("point_mass", 0)
    with pytest.raises(ValueError, match="backend 'jax' exists only for point_mass"):
        envs.make("hopper", backend="jax")


def test_closed_form_point_mass_follows_mjx_and_stops_at_the_walls():
    mjx_fns, jax_fns = envs.registry.make_fns("point_mass", "mjx"), envs.registry.make_fns("point_mass", "jax")
    assert jax_fns.spec == mjx_fns.spec

    def roll(fns, actions):  # reset and step jitted apart, and stepped from Python: quick to compile
        reset, step = jax.jit(fns.reset), jax.jit(fns.step)
        state, obs0 = reset(jax.random.PRNGKey(5))
        first, out = state, []
        for a in actions:
            state, obs, reward, _ = step(state, a)
            out.append((obs, reward))
        return first, obs0, np.stack([o for o, _ in out]), np.stack([r for _, r in out])

    # small pushes keep the mass inside the square, where the two must agree to float precision
    actions = 0.3 * jax.random.uniform(jax.random.PRNGKey(1), (60, 2), minval=-1.0, maxval=1.0)
    s_m, o0_m, obs_m, r_m = roll(mjx_fns, actions)
    s_j, o0_j, obs_j, r_j = roll(jax_fns, actions)
    np.testing.assert_array_equal(o0_j, o0_m)
    assert np.abs(obs_m[:, :2]).max() < 0.29 and np.abs(obs_m[:, 2:4]).max() > 0.05  # it moved
    np.testing.assert_allclose(obs_j, obs_m, atol=1e-6)
    np.testing.assert_allclose(r_j, r_m, atol=1e-6)
    from envs.render import render_state_fn  # frames are drawn from either state alike
    draw = render_state_fn("point_mass")
    np.testing.assert_array_equal(draw(s_j), draw(s_m))
    # full force into a corner: the closed form stops dead at ±0.3 (MuJoCo's soft limit lets it sink in)
    _, _, obs, _ = roll(jax_fns, jnp.tile(jnp.array([1.0, -1.0]), (100, 1)))
    np.testing.assert_allclose(obs[-1, :4], [0.3, -0.3, 0.0, 0.0], atol=1e-6)


@pytest.mark.parametrize("name", REQUIRED)
def test_required_brax_environments_build_on_mjx(name):
    fns = brax_env_fns(name, backend="mjx")
    assert fns.spec.observation_size > 0 and fns.spec.action_size > 0


def test_hopper_steps_on_mjx_and_terminates_when_it_falls():
    env = envs.make("hopper", 2, backend="mjx")
    traj = jax.jit(lambda s: rollout(env, lambda o, k: jnp.ones((2, env.spec.action_size)), jax.random.PRNGKey(1),
                                     150))(jax.random.PRNGKey(0))
    assert traj.obs.shape == (150, 2, 11) and env.spec.observation_size == 11  # the spec's size is traced, not run
    assert bool(traj.terminated.any()) and not bool(traj.truncated.any())
    assert np.isfinite(np.asarray(traj.reward)).all()


def test_mjx_fast_is_mjx_with_the_solver_loops_brax_gives_ant():
    """"mjx-fast": the same model but 1 solver iteration and 4 line-search ones, so another physics."""
    import mujoco
    from brax import envs as brax_envs
    from envs.brax_env import FAST_MJX_SOLVER
    assert FAST_MJX_SOLVER == {"opt.iterations": 1, "opt.ls_iterations": 4}
    ant = brax_envs.get_environment("ant", backend="mjx").sys.opt  # the settings copied
    assert (int(ant.iterations), int(ant.ls_iterations)) == (1, 4) and int(ant.solver) == mujoco.mjtSolver.mjSOL_NEWTON
    actions = jnp.tile(jnp.linspace(-1.0, 1.0, 3), (2, 1))
    obs = {}
    for backend in ("mjx", "mjx-fast"):
        env = envs.make("hopper", 2, backend=backend)
        traj = jax.jit(lambda k: rollout(env, lambda o, k: actions, k, 40))(jax.random.PRNGKey(0))
        obs[backend] = np.asarray(traj.obs)
    assert np.isfinite(obs["mjx-fast"]).all()
    np.testing.assert_array_equal(obs["mjx"][0], obs["mjx-fast"][0])  # same model, same reset
    assert not np.array_equal(obs["mjx"], obs["mjx-fast"])  # but the solver stops earlier
    np.testing.assert_allclose(obs["mjx-fast"], obs["mjx"], atol=0.5)  # a close physics, not another robot
    with pytest.raises(ValueError, match="unknown backend 'mjx_fast'"):
        envs.make("hopper", 1, backend="mjx_fast")


def test_time_limit_truncates_and_autoreset_keeps_true_final_obs():
    env = envs.make("point_mass", 3, max_episode_steps=5, autoreset="full")
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    total = np.zeros(3)
    for t in range(5):
        prev = state
        state, tr, info = step(state, jnp.ones((3, 2)))
        total += np.asarray(tr.reward)
        np.testing.assert_array_equal(tr.obs, prev.obs)
        np.testing.assert_array_equal(info.episode_step, t)
    assert bool(tr.truncated.all()) and not bool(tr.terminated.any())
    np.testing.assert_allclose(info.episode_return, total, rtol=1e-5)
    assert not np.allclose(tr.next_obs, state.obs)  # the policy sees the new episode ...
    np.testing.assert_array_equal(state.episode_step, 0)  # ... which starts from step 0
    # goal drawn afresh at the full reset
    assert not np.allclose(state.obs[:, 4:6], prev.obs[:, 4:6])


def test_termination_is_not_truncation():
    env = envs.make("inverted_pendulum", 2, backend="generalized", max_episode_steps=1000)
    traj = jax.jit(lambda k: rollout(env, lambda o, k: jnp.ones((2, 1)), k, 20))(jax.random.PRNGKey(0))
    assert bool(traj.terminated.any()) and not bool(traj.truncated.any())
    cached = envs.make("inverted_pendulum", 2, backend="generalized", autoreset="cached")
    s0 = jax.jit(cached.reset)(jax.random.PRNGKey(0))
    traj2 = jax.jit(lambda s: jax.lax.scan(lambda s, _: (lambda r: (r[0], r[0].obs))(cached.step(s, jnp.ones((2, 1)))),
                                           s, None, length=20))(s0)
    first_done = int(np.argmax(np.asarray(traj.terminated[:, 0])))
    np.testing.assert_allclose(traj2[1][first_done, 0], s0.obs[0])  # cached mode restarts from the first state


def test_observation_normalisation_tracks_running_statistics():
    env = envs.make("point_mass", 64, normalize_obs=True, backend="jax", max_episode_steps=20)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    for _ in range(10):
        state, tr, _ = step(state, jax.random.uniform(jax.random.PRNGKey(_), (64, 2), minval=-1, maxval=1))
    assert abs(float(state.obs.mean())) < 1.0 and float(state.obs_stats.count) > 600
    np.testing.assert_allclose(state.obs, state.obs_stats.normalize(state.raw_obs), rtol=1e-5)


@pytest.mark.parametrize("task_name", GOAL_TASKS)
def test_goal_task_success_examples_are_successes_and_resets_are_not(task_name):
    task = make_goal_task(task_name, backend="generalized")
    assert hasattr(task.sample_success_examples, "lower")  # jitted: op by op, MJX's samplers take a minute
    ex = task.sample_success_examples(jax.random.PRNGKey(0), 32)
    env = envs.make(task.env_name, 32, backend="generalized")
    assert ex.shape == (32, env.spec.observation_size)
    assert bool(task.success(ex).all())
    assert float(task.success(jax.jit(env.reset)(jax.random.PRNGKey(1)).obs).mean()) < 0.2
    assert float(jnp.std(ex, axis=0).max()) > 0.01  # examples are spread out, not one state
    if task.state_at_distance is not None:  # near misses just inside and outside the success radius
        d = jnp.array([0.5, 0.9, 1.1, 3.0]) * task.threshold
        obs = jax.jit(jax.vmap(task.state_at_distance))(jax.random.split(jax.random.PRNGKey(2), 4), d)
        np.testing.assert_array_equal(task.success(obs), [True, True, False, False])


@pytest.mark.parametrize("task_name", GOAL_TASKS)
def test_goal_task_velocity_dims_are_the_dims_that_move_with_the_velocities_alone(task_name):
    # same positions, random joint velocities: exactly the velocity dimensions change
    from types import SimpleNamespace
    from envs.brax_env import brax_env
    from envs.goals import OBS_DIMS, VELOCITY_DIMS
    from envs.point_mass import observation
    task = make_goal_task(task_name, backend="generalized")
    assert task.velocity_dims == VELOCITY_DIMS[task_name]
    k_q, k_qd = jax.random.split(jax.random.PRNGKey(3))
    if task_name == "point_mass":
        q, goal = jax.random.normal(k_q, (2,)), jnp.array([0.1, -0.1])
        still = observation(SimpleNamespace(qpos=q, qvel=jnp.zeros(2)), goal)
        moving = observation(SimpleNamespace(qpos=q, qvel=jax.random.normal(k_qd, (2,))), goal)
    else:
        env = brax_env(task_name, "generalized")
        # a pose near the initial one (not env.reset, which runs op by op: 78 s on pusher)
        q = jnp.asarray(env.sys.init_q) + 0.1 * jax.random.normal(k_q, (env.sys.q_size(),))
        qd = jax.random.normal(k_qd, (env.sys.qd_size(),))
        obs = jax.jit(lambda qd: env._get_obs(env.pipeline_init(q, qd)))
        still, moving = obs(jnp.zeros_like(qd)), obs(qd)
    changed = np.flatnonzero(np.abs(np.asarray(moving - still)) > 1e-6)
    assert tuple(changed) == task.velocity_dims
    assert still.shape == (OBS_DIMS[task_name],)


def test_ignore_dims_reads_integers_and_velocity():
    from experiments.goal_classifier import ignore_dims
    assert ignore_dims(["velocity", "0"], "pusher") == (7, 8, 9, 10, 11, 12, 13, 0)
    assert ignore_dims([6, "7"], "reacher") == (6, 7)
    with pytest.raises(ValueError, match="classifier_ignore.*'fast'"):
        ignore_dims(["fast"], "reacher")
    with pytest.raises(ValueError, match="classifier_ignore.*no velocity"):
        ignore_dims(["velocity"], "my_task")
    with pytest.raises(ValueError, match=r"classifier_ignore must be distinct observation dimensions in \[0, 11\), got \(6, 11, -1\)"):
        ignore_dims([6, 11, -1], "reacher")
    with pytest.raises(ValueError, match=r"classifier_ignore must be distinct .* got \(6, 7, 6\)"):
        ignore_dims(["velocity", 6], "reacher")
    assert ignore_dims([40], "my_task") == (40,)  # unknown size: checked when the env is built


@pytest.mark.parametrize("module", ["experiments.goal_classifier", "experiments.goal_compare",
                                    "experiments.bench.classifier_probe"])
def test_a_bad_classifier_ignore_is_a_usage_error_naming_the_flag(module, capsys):
    import importlib
    main = importlib.import_module(module).main
    with pytest.raises(SystemExit) as e:
        main(["--task", "reacher", "--classifier-ignore", "6", "fast"])
    assert e.value.code == 2
    assert "--classifier-ignore: 'fast' is neither an observation dimension nor 'velocity'" in capsys.readouterr().err


def test_flatten_time_major_is_env_major_and_closes_last_episodes():
    env = envs.make("point_mass", 2, backend="jax", max_episode_steps=4)
    traj = jax.jit(lambda k: rollout(env, lambda o, k: jnp.zeros((2, 2)), k, 6))(jax.random.PRNGKey(0))
    flat = flatten_time_major(traj)
    assert flat.obs.shape == (12, 8)
    np.testing.assert_array_equal(flat.obs[:6], np.asarray(traj.obs[:, 0]))
    np.testing.assert_array_equal(flat.truncated, [0, 0, 0, 1, 0, 1] * 2)


def test_gymnasium_adapters_follow_the_api():
    from gymnasium.utils.env_checker import check_env
    single = GymnasiumEnv(envs.make("point_mass", 1, backend="jax", max_episode_steps=10))
    check_env(single, skip_render_check=True)
    vec = GymnasiumVectorEnv(envs.make("point_mass", 4, backend="jax", max_episode_steps=3))
    obs, _ = vec.reset(seed=0)
    assert obs.shape == (4, 8) and vec.action_space.shape == (4, 2)
    for _ in range(3):
        obs, r, term, trunc, info = vec.step(vec.action_space.sample())
    assert trunc.all() and not term.any() and info["_final_obs"].all()


def test_policy_runs_in_gymnasiums_own_mujoco_env():
    # A fixed policy in Gymnasium's independent InvertedPendulum-v5: pushing constantly falls quickly,
    # exactly as in Brax's version of the task.
    rets = evaluate_in_gymnasium(lambda o: np.ones(1), "InvertedPendulum-v5", episodes=2)
    assert rets.shape == (2,) and (rets < 20).all() and (rets >= 1).all()
