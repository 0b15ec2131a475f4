"""Checkpoints of whole training carries with orbax.

A carry (agent, env, buffer, PRNG key, counters) is saved as one pytree of arrays at a chunk
boundary. Orbax writes each checkpoint into a temporary folder and renames it when complete, so an
interrupted save never replaces a good one. Restoring needs a template carry of the same structure
(build it with the same config), which also checks that the shapes match the run being resumed.
"""
from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp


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

    def save(self, step: int, carry: Any) -> None:
        """Write `carry` as the checkpoint of iteration `step` (blocking)."""
        carry = jax.tree.map(np.asarray, carry)
        self._manager.save(step, args=ocp.args.StandardSave(carry), force=True)
        self._manager.wait_until_finished()

    def restore(self, template: Any, step: int | None = None) -> tuple[int, Any]:
        """Restore the checkpoint at `step` (default: newest) into the structure of `template`."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint in {self.directory}")
        abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype), template)
        try:
            restored = self._manager.restore(step, args=ocp.args.StandardRestore(abstract))
        except Exception as e:  # orbax raises several types for structure/shape mismatches
            raise CheckpointError(f"checkpoint {step} in {self.directory} does not match this run's "
                                  f"configuration: {e}") from e
        return step, jax.tree.map(jax.numpy.asarray, restored)

    def close(self) -> None:
        self._manager.close()
