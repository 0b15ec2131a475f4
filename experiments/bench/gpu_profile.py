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
import re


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


# --- which matrix product a gemm kernel of the profile is, read from the compiled module's HLO text ---
_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s+\(.*\)\s+->\s+.*\{\s*$")
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(\([^()]*\)|\S+)\s+([\w\-]+)\((.*)$")  # shape: a tuple or one
_TILING = re.compile(r'"(triton_gemm_config|block_level_fusion_config|gemm_backend_config)":(\{[^{}]*(?:\{[^{}]*\}[^{}]*)*\})')


def kernel_key(name: str) -> str:
    """The profile's kernel name and the HLO instruction's name in one spelling ("gemm_fusion_dot.231" and
    "gemm_fusion_dot_231" are the same kernel)."""
    return re.sub(r"[.\-]", "_", name)


def _operands(args: str) -> list[str]:
    """The operand names of an instruction's argument text ("%a.1, %b.1), lhs_batch_dims=..." -> [a.1, b.1])."""
    depth, out, cur = 0, [], ""
    for ch in args:
        if ch == "(":
            depth += 1
        elif ch == ")":
            if depth == 0:
                break
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(cur)
            cur = ""
            continue
        cur += ch
    out.append(cur)
    return [tok.split()[-1].lstrip("%") for tok in (o.strip() for o in out) if tok]


def _shape(text: str) -> str:
    return re.sub(r"\{[^}]*\}", "", text)  # drop the layout


def gemm_table(hlo_text: str) -> dict[str, dict]:
    """Every GEMM kernel of an optimised HLO module (a Triton gemm fusion or a cuBLAS custom call), keyed by
    `kernel_key` of its instruction name: its dot ("bf16[2,7936,256] x bf16[2,256,256] -> ..." with the
    contracting and batch dimensions), the jax operation it came from (metadata op_name: a "transpose(jvp(...))"
    there marks a backward product) and the tiling the compiler chose (block sizes, split_k), when printed."""
    comps: dict[str, dict[str, tuple[str, str, str, str]]] = {}
    current = None
    for line in hlo_text.splitlines():
        m = _COMPUTATION.match(line)
        if m:
            current = comps.setdefault(m.group(1), {})
            continue
        if line.startswith("}"):
            current = None
            continue
        m = _INSTRUCTION.match(line)
        if m and current is not None:
            current[m.group(1)] = (m.group(2), m.group(3), m.group(4), line)

    def describe_dot(comp: dict, name: str) -> str:
        shape, _, args, line = comp[name]
        ops = [_shape(comp[o][0]) if o in comp else o for o in _operands(args)]
        dims = " ".join(f"{k}={v}" for k, v in re.findall(r"(lhs_batch_dims|lhs_contracting_dims|rhs_batch_dims|"
                                                         r"rhs_contracting_dims)=(\{[^}]*\})", line))
        return f"{' x '.join(ops)} -> {_shape(shape)} {dims}".strip()

    table = {}
    for comp in comps.values():
        for name, (shape, opcode, args, line) in comp.items():
            called = re.search(r"calls=%?([\w.\-]+)", line)
            is_gemm_fusion = opcode == "fusion" and ("gemm" in name or "__triton_gemm" in line)
            is_gemm_call = opcode == "custom-call" and re.search(r'custom_call_target="__cublas', line)
            if not (is_gemm_fusion or is_gemm_call):
                continue
            dot = ""
            body = comps.get(called.group(1), {}) if called else {}
            for inner, (_, inner_op, _, _) in body.items():
                if inner_op == "dot":
                    dot = describe_dot(body, inner)
                    break
            if is_gemm_call:
                dot = describe_dot(comp, name)
            op_name = re.search(r'op_name="([^"]*)"', line)
            if not op_name and body:  # a fusion's metadata may sit on its root only
                for _, _, _, inner_line in body.values():
                    op_name = re.search(r'op_name="([^"]*)"', inner_line)
                    if op_name and "dot_general" in op_name.group(1):
                        break
            tiling = _TILING.search(line)
            table[kernel_key(name)] = {"name": name, "dot": dot, "op_name": op_name.group(1) if op_name else "",
                                       "tiling": tiling.group(2) if tiling else ""}
    return table


def print_gemms(label: str, summary: dict, table: dict[str, dict]) -> None:
    """The profile's busiest kernels that are GEMMs, each with its dot, source op and tiling."""
    rows = [r for r in summary.get("top", []) if kernel_key(r["name"]) in table]
    print(f"[gemm] {label}: {len(table)} GEMM kernels in the module, {len(rows)} among the profile's busiest", flush=True)
    for r in rows:
        g = table[kernel_key(r["name"])]
        op = g["op_name"]
        print(f"[gemm]   {r['us_per_unit']:8.2f} us x{r['calls_per_unit']:5.1f}  {r['name']}: {g['dot']}", flush=True)
        print(f"[gemm]            from {'backward ' if 'transpose(' in op else ''}{op[-140:]}", flush=True)
        if g["tiling"]:
            print(f"[gemm]            tiling {short_tiling(g['tiling'])}", flush=True)


_TILING_KEYS = {"block_m": "bm", "block_n": "bn", "block_k": "bk", "split_k": "split_k", "num_stages": "stages",
                "num_warps": "nw", "num_ctas": "ctas"}


def short_tiling(tiling: str) -> str:
    """The tiling's block sizes, split_k, stages, warps and output tiles, as `bm64 bn128 ... nw4 tiles 1x128x128`:
    the GPU scripts' log filter drops any line with "warp" in it, so the other keys (is_warp_specialization_allowed
    among them) are left out."""
    pairs = re.findall(r'"(\w+)":"?([^",{}\[\]]*)"?', tiling)
    parts = [f"{_TILING_KEYS[k]}{v}" for k, v in pairs if k in _TILING_KEYS]
    tiles = re.findall(r'"sizes":\[([^\]]*)\]', tiling)
    parts += [f"tiles {'x'.join(re.findall(r'[0-9]+', t))}" for t in tiles]
    return " ".join(parts)[:200]
