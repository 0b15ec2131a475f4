"""Shared vocabulary of every learner: types, networks, buffers, datasets, losses, loops, sweeps.

Nothing here knows about a particular agent; agents import from here, never the other way round.
"""
