"""Does a rerun of the same seeds repeat the run? One preference-loop entry, twice, in one process.

    python -m experiments.bench.gpu_determinism --env walker2d --steps 200000 --seeds 2
    XLA_FLAGS=--xla_gpu_deterministic_ops=true python -m experiments.bench.gpu_determinism ...

Two 4-seed pairs of walker2d's SAC on the true reward, with the same code, seeds, settings and card
type, ended at 1,076.7 and 624.2 (experiments/bench/NOTES.md, sixty-eighth session). This runs one
`preference_bench` entry (`--entry true-reward`, the default, or `budget=N`) twice with the same keys
and prints whether the two runs' per-chunk mean true returns and final per-seed returns are equal to
the bit, the first chunk where they part, the largest gap between the two curves and, beside it, the
spread over seeds: a gap of that size means a single pair's ratio is loose by as much as the seeds
make it. On the CPU XLA's programs repeat exactly (the test); on a GPU, reductions and scatters may
not, which `--xla_gpu_deterministic_ops=true` (XLA_FLAGS, read when jax starts) forbids at some cost
in speed: both runs' wall clocks are in the row (the first's includes compilation; the second
compiles again unless JAX_COMPILATION_CACHE_DIR serves it). `gpu_foundation.sh determinism` runs it
both ways.
"""
from __future__ import annotations

import argparse
import os
from types import SimpleNamespace

import jax
import numpy as np

from experiments.bench import preference_bench
from rl_core.logging import write_json


def compare(a: dict, b: dict) -> dict:
    """Two rows of the same entry and keys: where their curves part, by how much, against the seeds' spread."""
    ca, cb = np.asarray(a["true_return_curve"], np.float64), np.asarray(b["true_return_curve"], np.float64)
    if ca.shape != cb.shape:
        raise ValueError(f"the two runs logged {ca.size} and {cb.size} chunks: not the same run")
    differ = np.flatnonzero(ca != cb)
    finals_a, finals_b = a["true_return_per_seed"], b["true_return_per_seed"]
    return {"identical": bool(differ.size == 0 and finals_a == finals_b),
            "first_differing_chunk": int(differ[0]) if differ.size else None,
            "max_curve_gap": float(np.max(np.abs(ca - cb))) if ca.size else 0.0,
            "final_gap": float(abs(a["true_return_mean"] - b["true_return_mean"])),
            "seed_std": float(np.mean([a["true_return_std"], b["true_return_std"]])),
            "final_per_seed": [finals_a, finals_b], "wall_s": [a["wall_s"], b["wall_s"]]}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="walker2d")
    p.add_argument("--backend", default="mjx")
    p.add_argument("--entry", default="true-reward", help="true-reward, or budget=N (oracle teacher, N queries)")
    p.add_argument("--steps", type=int, default=200_000)
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--num-envs", type=int, default=128)
    p.add_argument("--updates-per-step", type=int, default=32)
    p.add_argument("--segment-length", type=int, default=25)
    p.add_argument("--queries-per-round", type=int, default=50)
    p.add_argument("--results", default="runs/gpu_determinism.json")
    args = p.parse_args(argv)
    kind, _, value = args.entry.partition("=")
    if kind == "true-reward" and not value:
        value = "sac"
    elif kind == "budget" and value.isdigit() and int(value) > 0:
        value = int(value)
    else:
        p.error(f"--entry must be true-reward or budget=N with N > 0, got {args.entry!r}")
    if args.seeds < 2:
        p.error(f"--seeds must be at least 2, so that the gap can be set against the seeds' spread; got {args.seeds}")
    # preference_bench's learned-reward settings at their defaults (the shift: each environment's own)
    knobs = {**preference_bench.KNOBS, "reward_shift": None}
    bench = SimpleNamespace(**vars(args), **knobs, budgets=[value] if kind == "budget" else [1000], ai_labels=0)
    runs = [preference_bench.run_entries(args.env, kind, [value], bench)[0] for _ in range(2)]
    row = {"env": args.env, "entry": args.entry, "env_steps": runs[0]["env_steps"], "seeds": args.seeds,
           "device": jax.devices()[0].device_kind, "xla_flags": os.environ.get("XLA_FLAGS", ""),
           **compare(*runs)}
    write_json(args.results, row)
    where = (f"{row['device']}, XLA_FLAGS={row['xla_flags']!r}, {args.env} {args.entry}, {row['env_steps']} env "
             f"steps x {args.seeds} seeds")
    if row["identical"]:
        print(f"IDENTICAL: both runs' curves and final returns are equal to the bit ({where}; "
              f"{row['wall_s'][0]:.0f} and {row['wall_s'][1]:.0f} s)")
    else:
        print(f"DIFFERENT: the curves part at chunk {row['first_differing_chunk']}; the largest gap between "
              f"them is {row['max_curve_gap']:.1f}, the final one {row['final_gap']:.1f}, against a spread over "
              f"seeds of {row['seed_std']:.1f} ({where}; {row['wall_s'][0]:.0f} and {row['wall_s'][1]:.0f} s)")
    print(f"final returns per seed: {row['final_per_seed'][0]} then {row['final_per_seed'][1]}")
    return row


if __name__ == "__main__":
    main()
