"""The benchmark helpers that carry results between machines: saved policies and profile summaries."""
import jax
import numpy as np
import pytest

from agents.sac import SACConfig, make_sac
from experiments.bench import gpu_profile, sac_learning


def test_saved_sac_policy_round_trips_and_bad_files_are_named(tmp_path):
    agent = make_sac(SACConfig(hidden_sizes=sac_learning.HIDDEN))
    state = agent.init(jax.random.PRNGKey(3), sac_learning._spec("hopper"))
    path = str(tmp_path / "policy_hopper.msgpack")
    sac_learning.save_policy(path, state.actor_params)
    loaded = sac_learning.load_policy(path, "hopper")
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(state.actor_params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    bad = tmp_path / "bad.msgpack"
    bad.write_bytes(b"not msgpack")
    with pytest.raises(ValueError, match="bad.msgpack"):
        sac_learning.load_policy(str(bad), "hopper")
    with pytest.raises(ValueError, match="does not match"):
        sac_learning.load_policy(path, "ant")  # ant has another observation and action size


def test_profile_summary_reports_a_trace_without_device_kernels(tmp_path):
    f = jax.jit(lambda x: (x @ x).sum())
    x = jax.numpy.ones((64, 64))
    f(x).block_until_ready()
    with jax.profiler.trace(str(tmp_path)):
        f(x).block_until_ready()
    summary = gpu_profile.kernel_summary(str(tmp_path), units=1)
    assert "no device kernel events" in summary["error"]  # a CPU trace has no GPU planes
    assert "no .xplane.pb" in gpu_profile.kernel_summary(str(tmp_path / "empty"))["error"]
