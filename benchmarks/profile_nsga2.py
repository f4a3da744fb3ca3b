"""Where one NSGA-II generation's time goes: a JAX profiler trace, summed by XLA op and source line.

    python -m benchmarks.profile_nsga2 --batch 4096 --generations 100 [--out DIR] [--hlo FILE] [--top 25]
        [--no-command-buffers]

Compiles the batch solver used by ``jaxgrasp sweep`` (seed-1 picking stage, population
120), runs it once to warm up, traces one more call, and sums the device time of every
XLA op (GPU kernels; on CPU, XLA's thunks) by op name and by the Python source line the
op came from (read from the compiled HLO's metadata). Prints one JSON line per row of
the top-N tables. This names the largest remaining cost in the roofline of
docs/performance.md.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import shutil
import tempfile
import time
from collections import defaultdict

import jax
import numpy as np

from benchmarks.nsga2_throughput import scenarios
from jaxgrasp.model import problem as P
from jaxgrasp.pipeline.solve import Settings, batch_solver, scenario_keys

_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?metadata=\{([^}]*)\}")
_OPNAME = re.compile(r'op_name="([^"]*)"')
_FRAME = re.compile(r"stack_frame_id=(\d+)")
_FILE = re.compile(r'source_file="([^"]*)"')
_LINE = re.compile(r"source_line=(\d+)")


def _tables(hlo_text: str):
    """The module's FileNames / FunctionNames / FileLocations / StackFrames tables (newer XLA):
    each a header line, then numbered entries, ended by the first line that is not one."""
    names, funcs, locs, frames, table = {}, {}, {}, {}, None
    for line in hlo_text.splitlines():
        head = line.strip()
        if head in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            table = head
            continue
        if not head[:1].isdigit():
            table = None
            continue
        if table is None:
            continue
        idx, rest = head.split(" ", 1)
        i = int(idx)
        if table == "FileNames":
            names[i] = rest.strip('"')
        elif table == "FunctionNames":
            funcs[i] = rest.strip('"')
        elif table == "FileLocations":
            kv = dict(re.findall(r"(\w+)=(\d+)", rest))
            locs[i] = (int(kv["file_name_id"]), int(kv["function_name_id"]), int(kv["line"]))
        else:
            kv = dict(re.findall(r"(\w+)=(\d+)", rest))
            frames[i] = (int(kv["file_location_id"]), int(kv.get("parent_frame_id", 0)))
    return names, funcs, locs, frames


def _frame_source(fid, names, funcs, locs, frames, want=("jaxgrasp/", "benchmarks/")):
    """Innermost frame of the stack that lies in this project's code, as 'file:line (function)'."""
    seen = set()
    first = None
    while fid in frames and fid not in seen:
        seen.add(fid)
        loc, parent = frames[fid]
        fname, func, line = locs.get(loc, (0, 0, 0))
        path = names.get(fname, "?")
        label = f"{'/'.join(path.split('/')[-2:])}:{line} ({funcs.get(func, '?')})"
        first = first or label
        if any(w in path for w in want):
            return label
        fid = parent
    return first or "?"


def hlo_sources(hlo_text: str) -> dict:
    """HLO instruction name -> (op_name, 'file:line (function)') from the compiled module's metadata."""
    tables = _tables(hlo_text)
    out = {}
    for line in hlo_text.splitlines():
        m = _INSTR.match(line)
        if not m:
            continue
        meta = m.group(2)
        op = _OPNAME.search(meta)
        fr, f, ln = _FRAME.search(meta), _FILE.search(meta), _LINE.search(meta)
        if fr:
            src = _frame_source(int(fr.group(1)), *tables)
        elif f and ln:
            src = f"{'/'.join(f.group(1).split('/')[-2:])}:{ln.group(1)}"
        else:
            src = "?"
        out[m.group(1)] = (op.group(1) if op else "?", src)
    return out


def gpu_op_events(plane) -> tuple[list, str]:
    """(op name, seconds) of every op executed on a GPU plane, and which lines they came from.

    Where the plane has an ``XLA Ops`` line (derived per op), its events; otherwise (jax 0.11's
    raw traces) the kernels on the stream lines, each named by its ``hlo_op`` stat (the HLO
    instruction that launched it). A kernel replayed from one of XLA's command buffers (a CUDA
    graph of several fusions) has the command buffer as its ``hlo_op``; it, and a kernel without
    that stat, is named by the event's own name: the kernel's (its fusion's name with '.' as '_')
    where the trace gives it. ``--no-command-buffers`` launches every fusion on its own."""
    lines = {ln.name: ln for ln in plane.lines}
    if "XLA Ops" in lines and any(True for _ in lines["XLA Ops"].events):
        return [(ev.name, ev.duration_ns * 1e-9) for ev in lines["XLA Ops"].events], "gpu XLA Ops"
    streams = [ln for name, ln in lines.items() if name.startswith("Stream")] or list(lines.values())
    out = []
    for ln in streams:
        for ev in ln.events:
            stats = {st[0]: st[1] for st in ev.stats}
            op = str(stats.get("hlo_op") or "")
            out.append((ev.name if not op or op.startswith("command_buffer") else op, ev.duration_ns * 1e-9))
    return out, "gpu kernels on lines " + ",".join(ln.name for ln in streams)


def op_times(xplane: str, counts: dict | None = None) -> tuple[dict, str]:
    """Summed duration (s) per op name from the device plane (or, on CPU, XLA's host thunks).

    ``counts``, if given, receives the number of executions of each op (kernel launches on GPU)."""
    from jax.profiler import ProfileData

    pd = ProfileData.from_file(xplane)
    gpu = [p for p in pd.planes if p.name.startswith("/device:GPU")]
    times = defaultdict(float)
    counts = {} if counts is None else counts
    if gpu:
        events, where = gpu_op_events(gpu[0])
        for name, sec in events:
            times[name] += sec
            counts[name] = counts.get(name, 0) + 1
        return times, where
    skip = ("$", "ThunkExecutor", "PjRt", "Execute", "jit_", "while.", "conditional.", "call.")
    for p in pd.planes:
        if p.name != "/host:CPU":
            continue
        for line in p.lines:
            if not line.name.startswith("tf_XLAEigen"):
                continue
            for ev in line.events:
                if not ev.name.startswith(skip):
                    times[ev.name] += ev.duration_ns * 1e-9
                    counts[ev.name] = counts.get(ev.name, 0) + 1
    return times, "cpu thunks"


def profile(batch: int, generations: int, top: int = 25, out_dir: str | None = None, hlo_path: str | None = None,
            selection: str = "auto"):
    st = Settings(population=120, generations=generations, refine=False, selection=selection)
    scs = scenarios(batch)
    keys = scenario_keys(0, np.arange(batch))
    # Compiled once, ahead of time: the runs, the HLO and the trace all use this one program.
    t = time.perf_counter()
    compiled = batch_solver(P.Spec(num_contacts=3), st).lower(keys, scs).compile()
    t_compile = time.perf_counter() - t
    t = time.perf_counter()
    jax.block_until_ready(compiled(keys, scs))
    first = t_compile + time.perf_counter() - t
    print(json.dumps({"batch": batch, "generations": generations, "selection": selection, "first_call_s": first,
                      "compile_s": t_compile}),
          flush=True)
    t = time.perf_counter()
    jax.block_until_ready(compiled(scenario_keys(1, np.arange(batch)), scs))
    wall = time.perf_counter() - t
    hlo = compiled.as_text()
    if hlo_path:
        with open(hlo_path, "w") as f:
            f.write(hlo)
    # Products XLA hands to a library (cuBLAS on GPU) rather than fusing: one launch each per generation.
    calls = defaultdict(int)
    for target in re.findall(r'custom_call_target="([^"]+)"', hlo):
        calls[target] += 1
    print(json.dumps({"custom_calls": dict(calls), "dots": len(re.findall(r"\bdot\(", hlo)),
                      "fusions": len(re.findall(r"\bfusion\(", hlo))}), flush=True)
    src = hlo_sources(hlo)
    # Kernels without an hlo_op stat carry the instruction's name with '.' and '-' as '_'.
    src.update({re.sub(r"[.\-]", "_", k): v for k, v in list(src.items())})
    d = out_dir or tempfile.mkdtemp(prefix="jaxgrasp_prof_")
    with jax.profiler.trace(d):
        jax.block_until_ready(compiled(scenario_keys(2, np.arange(batch)), scs))
    xp = glob.glob(f"{d}/**/*.xplane.pb", recursive=True)[0]
    counts = {}
    times, where = op_times(xp, counts)
    if out_dir is None:
        shutil.rmtree(d, ignore_errors=True)
    total = sum(times.values())
    # op_time_s well below wall_s: the device idles between ops (launches, while-loop predicates
    # read back by the host); many launches a generation with short ops say the same.
    print(json.dumps({"batch": batch, "generations": generations, "wall_s": wall, "op_time_s": total,
                      "source": where, "ms_per_generation": 1e3 * wall / generations,
                      "ops_per_generation": sum(counts.values()) / generations}), flush=True)
    by_line, by_kind = defaultdict(float), defaultdict(float)
    for name, s in times.items():
        op, line = src.get(name, ("?", "?"))
        by_line[line] += s
        by_kind[re.sub(r"[.\d]+$", "", name)] += s
    for label, table in (("op", times), ("source_line", by_line), ("op_kind", by_kind)):
        for name, s in sorted(table.items(), key=lambda x: -x[1])[:top]:
            rec = {"table": label, "name": name, "s": s, "share": s / total}
            if label == "op":
                rec["calls"] = counts.get(name, 0)
                rec["op_name"], rec["source"] = src.get(name, ("?", "?"))
                rec["op_name"] = rec["op_name"][-160:]
            print(json.dumps(rec), flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--generations", type=int, default=100)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--out", help="keep the trace in this folder")
    ap.add_argument("--hlo", help="write the compiled HLO text to this file")
    ap.add_argument("--no-command-buffers", action="store_true",
                    help="GPU: launch every kernel on its own rather than from XLA's command buffers (CUDA "
                         "graphs), so that the trace times each fusion apart (compare its ms_per_generation with a run "
                         "without this flag before reading its times as the program's)")
    ap.add_argument("--selection", default="auto", choices=("auto", "xla"),
                    help="NSGA-II's selection: the kernel on an NVIDIA GPU (auto) or the XLA form")
    a = ap.parse_args()
    if a.no_command_buffers:  # read when the backend starts, which is after this
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_gpu_enable_command_buffer=").strip()
    profile(a.batch, a.generations, a.top, a.out, a.hlo, a.selection)


if __name__ == "__main__":
    main()
