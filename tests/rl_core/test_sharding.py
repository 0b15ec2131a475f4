"""Sweeps sharded over devices: same results as on one device, each device holding only its runs.
The checks run in a fresh process with 8 virtual CPU devices (the flag must precede JAX's start)."""
import os
import subprocess
import sys

import pytest


@pytest.mark.parametrize("part", ["core", "command"])
def test_sharded_sweeps_match_unsharded_and_keep_each_shard_on_its_device(tmp_path, part):
    # core: sharded vmapped CQL equals unsharded, shard placement, gradient averaging, data-parallel
    # online SAC; command: `experiments.sweep --devices 3` (with padding) equals `--devices 1`
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=8", "JAX_PLATFORMS": "cpu"}
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    proc = subprocess.run([sys.executable, "-m", "tests.rl_core.sharding_worker", str(tmp_path), part], cwd=root,
                          env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    assert f"sharding checks passed: {part}" in proc.stdout
