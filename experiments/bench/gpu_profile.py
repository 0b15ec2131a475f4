"""Where a compiled loop spends its device time: kernels from a `jax.profiler` trace, summed by name.

    with jax.profiler.trace(d): fn(...); jax.block_until_ready(...)
    summary = kernel_summary(d, units=updates)   # per-unit microseconds of the busiest kernels

Reads the trace's XSpace with `jax.profiler.ProfileData` (part of jaxlib; no TensorFlow or
TensorBoard needed). On a GPU the device planes ("/device:GPU:k") hold one event per kernel; the
summary gives the total kernel time, the span from the first kernel's start to the last one's end,
and their ratio (`busy`): a loop with busy far below 1 waits on launches and host synchronisation,
not on arithmetic or memory. Planes of other platforms (CPU) have no kernel events, so the summary
says so instead of inventing numbers.
"""
from __future__ import annotations

import collections
import glob
import os


def _stats(event) -> dict:
    try:
        return {k: v for k, v in event.stats}
    except Exception:  # noqa: BLE001 - stats are optional metadata
        return {}


def is_kernel_line(name: str) -> bool:
    """Whether a device plane's line holds kernels: a stream that computes.

    "XLA Modules"/"XLA Ops" lines duplicate the kernels as spans, and a stream named only for copies
    ("Stream #3(MemcpyH2D)") overlaps the compute streams, so both are left out. A stream that both
    copies and computes ("Stream #14(MemcpyD2D,Compute)", the only stream of a one-seed CQL loop on an
    H200) is kept: before 2026-12-21 it was dropped, and that loop's profile came out empty.
    """
    n = name.lower()
    return "stream" in n and ("compute" in n or "memcpy" not in n)


def kernel_summary(trace_dir: str, units: int = 1, top: int = 25) -> dict:
    """Aggregate device kernel time in the newest trace under `trace_dir`, per `units` (e.g. updates)."""
    from jax.profiler import ProfileData

    files = sorted(glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True), key=os.path.getmtime)
    if not files:
        return {"error": f"no .xplane.pb under {trace_dir}"}
    data = ProfileData.from_file(files[-1])
    by_name: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0])
    total_ns, first, last, planes, line_names = 0.0, None, None, [], set()
    for plane in data.planes:
        if not plane.name.startswith("/device:"):
            continue
        planes.append(plane.name)
        for line in plane.lines:
            line_names.add(line.name)
            if not is_kernel_line(line.name):
                continue
            for ev in line.events:
                # the kernel's own name: inside a CUDA graph the `hlo_op` stat names the command buffer
                name = ev.name
                d = float(ev.duration_ns)
                by_name[str(name)][0] += d
                by_name[str(name)][1] += 1
                total_ns += d
                s = float(ev.start_ns)
                first = s if first is None else min(first, s)
                last = s + d if last is None else max(last, s + d)
    if not by_name:
        return {"error": "no device kernel events (not a GPU trace?)", "planes": planes, "lines": sorted(line_names)}
    span = (last - first) if first is not None else float("nan")
    rows = sorted(by_name.items(), key=lambda kv: -kv[1][0])
    kernels = sum(c for _, c in by_name.values())
    return {
        "kernels_per_unit": kernels / units,
        "kernel_us_per_unit": total_ns / 1e3 / units,
        "span_us_per_unit": span / 1e3 / units,
        "busy": total_ns / span if span else float("nan"),
        "top": [{"name": n[:120], "us_per_unit": t / 1e3 / units, "calls_per_unit": c / units,
                 "share": t / total_ns} for n, (t, c) in rows[:top]],
    }


def print_summary(label: str, summary: dict) -> None:
    if "error" in summary:
        print(f"[profile] {label}: {summary['error']}", flush=True)
        return
    print(f"[profile] {label}: {summary['kernels_per_unit']:.0f} kernels, {summary['kernel_us_per_unit']:.1f} us of "
          f"kernels in a {summary['span_us_per_unit']:.1f} us span per unit (busy {summary['busy']:.2f})", flush=True)
    for r in summary["top"]:
        print(f"[profile]   {r['us_per_unit']:8.2f} us  x{r['calls_per_unit']:5.1f}  {100 * r['share']:5.1f}%  {r['name']}",
              flush=True)
