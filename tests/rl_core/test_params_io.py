import os

import jax.numpy as jnp
import numpy as np
import pytest

from rl_core import params_io


def _params():
    return {"dense": {"kernel": np.arange(6, dtype=np.float32).reshape(2, 3), "bias": np.ones(3, np.float32)},
            "log_alpha": np.float32(-0.5)}


def test_parameters_and_metadata_round_trip_and_no_temporary_file_is_left(tmp_path):
    path = str(tmp_path / "agent.msgpack")
    params_io.save_params(path, _params(), {"kind": "toy", "hidden_sizes": [4, 4]})
    assert os.listdir(tmp_path) == ["agent.msgpack"]
    template = {"dense": {"kernel": jnp.zeros((2, 3)), "bias": jnp.zeros(3)}, "log_alpha": jnp.zeros(())}
    loaded, meta = params_io.load_params(path, template, {"kind": "toy", "hidden_sizes": (4, 4)})
    np.testing.assert_array_equal(loaded["dense"]["kernel"], _params()["dense"]["kernel"])
    assert float(loaded["log_alpha"]) == -0.5 and meta == {"kind": "toy", "hidden_sizes": [4, 4]}
    assert params_io.read_meta(path)["kind"] == "toy"


def test_bad_files_fail_with_the_file_and_the_field(tmp_path):
    path = str(tmp_path / "agent.msgpack")
    params_io.save_params(path, _params(), {"kind": "toy"})
    template = {"dense": {"kernel": np.zeros((2, 3)), "bias": np.zeros(3)}, "log_alpha": np.zeros(())}
    with pytest.raises(ValueError, match="metadata field 'kind' is 'toy', expected 'sac-agent'"):
        params_io.load_params(path, template, {"kind": "sac-agent"})
    with pytest.raises(ValueError, match="metadata has no field 'env'"):
        params_io.load_params(path, template, {"env": "hopper"})
    wide = {"dense": {"kernel": np.zeros((2, 4)), "bias": np.zeros(3)}, "log_alpha": np.zeros(())}
    with pytest.raises(ValueError, match=r"\['dense'\]\['kernel'\] has shape \(2, 3\), expected \(2, 4\)"):
        params_io.load_params(path, wide, {})
    with pytest.raises(ValueError, match="do not match the expected structure"):
        params_io.load_params(path, {"other": np.zeros(3)}, {})
    bad = _params()
    bad["dense"]["bias"][1] = np.nan
    params_io.save_params(path, bad, {"kind": "toy"})
    with pytest.raises(ValueError, match=r"\['dense'\]\['bias'\] holds NaN"):
        params_io.load_params(path, template)
    corrupt = tmp_path / "corrupt.msgpack"
    corrupt.write_bytes(b"\x93not a parameter file")
    with pytest.raises(ValueError, match="corrupt.msgpack: not a parameter file"):
        params_io.read_meta(str(corrupt))
    with pytest.raises(ValueError, match="cannot read"):
        params_io.read_meta(str(tmp_path / "missing.msgpack"))
