"""Checkpoints of whole training carries with orbax.

A carry (agent, env, buffer, PRNG key, counters) is saved as one pytree of arrays at a chunk
boundary, stored as its flat list of leaves. Zero-size leaves (MJX `Data` has some, e.g. `act` for
models without actuator state), which orbax refuses to write, are left out and rebuilt from the
template on restore. Orbax writes each checkpoint into a temporary folder and renames it when complete, so an
interrupted save never replaces a good one. Restoring needs a template carry of the same structure
(build it with the same config), which also checks that the shapes match the run being resumed.
"""
from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from rl_core.sweep import host_value


class CheckpointError(RuntimeError):
    """A checkpoint could not be restored into the requested structure."""


class Checkpointer:
    """Save and restore carries under `directory`, keeping the newest `max_to_keep`."""

    def __init__(self, directory: str, max_to_keep: int = 2):
        self.directory = os.path.abspath(directory)
        os.makedirs(self.directory, exist_ok=True)
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, enable_async_checkpointing=False,
                                               create=True)
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def latest_step(self) -> int | None:
        """The iteration of the newest complete checkpoint, or None."""
        return self._manager.latest_step()

    @staticmethod
    def _payload(leaves: list) -> dict:
        out = {f"leaf_{i:05d}": x for i, x in enumerate(leaves) if np.size(x) > 0}
        out["num_leaves"] = np.asarray(len(leaves), np.int64)
        return out

    def save(self, step: int, carry: Any) -> None:
        """Write `carry` as the checkpoint of iteration `step` (blocking). With several processes every
        one calls it: each leaf is gathered whole (`sweep.host_value`) and orbax's primary process writes it."""
        payload = self._payload([host_value(x) for x in jax.tree.leaves(carry)])
        self._manager.save(step, args=ocp.args.StandardSave(payload), force=True)
        self._manager.wait_until_finished()

    def restore(self, template: Any, step: int | None = None) -> tuple[int, Any]:
        """Restore the checkpoint at `step` (default: newest) into the structure of `template`."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint in {self.directory}")
        leaves, treedef = jax.tree.flatten(template)
        abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.dtype(x.dtype) if hasattr(x, "dtype")
                                                         else np.asarray(x).dtype), self._payload(leaves))
        try:
            restored = self._manager.restore(step, args=ocp.args.StandardRestore(abstract))
        except Exception as e:  # orbax raises several types for structure/shape mismatches
            raise CheckpointError(f"checkpoint {step} in {self.directory} does not match this run's "
                                  f"configuration: {e}") from e
        def place(value, like):  # keep the template's placement (e.g. runs sharded over devices)
            sharding = getattr(like, "sharding", None)
            if sharding is not None and len(sharding.device_set) > 1:
                return jax.make_array_from_callback(np.shape(value), sharding, lambda idx: np.asarray(value)[idx])
            return jax.numpy.asarray(value)
        out = [place(restored[f"leaf_{i:05d}"], x) if np.size(x) > 0 else jax.numpy.asarray(x)
               for i, x in enumerate(leaves)]
        return step, jax.tree.unflatten(treedef, out)

    def close(self) -> None:
        self._manager.close()

