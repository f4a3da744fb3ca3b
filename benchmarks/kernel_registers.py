"""Registers and spills of the selection kernel's forms for an sm_90a GPU, on a machine without one.

    pip install triton          # a separate environment will do; it is not one of jaxgrasp's dependencies
    python -m benchmarks.kernel_registers [--forms looped:16:8,looped:32:8,unrolled:32:16] [--keep DIR]

Pallas lowers ``jaxgrasp.solvers.selection_kernel`` to Triton IR here (no GPU needed); the standalone ``triton``
package compiles that IR for sm_90a, and its bundled ``ptxas -v`` reports the registers a thread uses
and the bytes it spills to local memory. XLA compiles the same IR with the Triton it embeds, whose
version differs, so these are a proxy for the kernel that runs, not its measurement: they choose which
forms are worth a GPU's time. A form is ``looped|unrolled:chunk:warps``, with ``:rn`` for the
correctly rounded division (``ptx_div=True``); ``divisions`` lists the PTX division instructions
(``div.full.f32`` is XLA's own). One JSON line per form.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import tempfile

import jax
import jax.numpy as jnp

FORMS = "looped:8:8,looped:16:8,looped:16:4,looped:32:8,unrolled:32:8,unrolled:32:16"


def triton_ir(chunk: int, looped: bool, n: int = 240, needed: int = 120, ptx_div: bool = False) -> str:
    """The kernel's Triton IR as Pallas lowers it for CUDA (text, without locations)."""
    import jax._src.pallas.triton.pallas_call_registration as registration

    from jaxgrasp.solvers import selection_kernel

    lower = registration.lowering.lower_jaxpr_to_triton_module
    got = []

    def capture(*args, **kwargs):
        result = lower(*args, **kwargs)
        got.append(result.module.operation.get_asm(enable_debug_info=False))
        return result

    registration.lowering.lower_jaxpr_to_triton_module = capture
    try:
        selection_kernel.pallas_call_for.cache_clear()
        F, CV = jnp.zeros((8, n, 2)), jnp.zeros((8, n))
        sel = jax.vmap(lambda F, CV: selection_kernel.select(F, CV, needed, chunk=chunk, looped=looped, on_gpu=True,
                                                                  ptx_div=ptx_div))
        jax.jit(sel).trace(F, CV).lower(lowering_platforms=("cuda",))
    finally:
        registration.lowering.lower_jaxpr_to_triton_module = lower
        selection_kernel.pallas_call_for.cache_clear()
    return got[0]


def ptxas_report(ttir_path: str, warps: int) -> dict:
    import triton
    from triton.backends.compiler import GPUTarget

    os.environ.setdefault("TRITON_DEFAULT_FP_FUSION", "1")
    k = triton.compile(ttir_path, target=GPUTarget("cuda", 90, 32), options={"num_warps": warps, "num_stages": 1})
    ptx = k.asm["ptx"]
    ptxas = os.path.join(os.path.dirname(triton.__file__), "backends", "nvidia", "bin", "ptxas")
    with tempfile.TemporaryDirectory() as d:
        src, out = os.path.join(d, "k.ptx"), os.path.join(d, "k.cubin")
        for _ in range(2):  # Triton may write a newer PTX ISA than its bundled ptxas reads: say that one's
            with open(src, "w") as f:
                f.write(ptx)
            err = subprocess.run([ptxas, "-arch=sm_90a", "-v", src, "-o", out], capture_output=True, text=True)
            newer = re.search(r"Unsupported \.version \S+; current version is '([\d.]+)'", err.stderr)
            if not newer:
                break
            ptx = re.sub(r"^\.version \S+", f".version {newer.group(1)}", ptx, count=1, flags=re.M)
    if err.returncode:
        raise RuntimeError(f"ptxas failed: {err.stderr[-2000:]}")
    num = lambda pattern: int(re.search(pattern, err.stderr).group(1))  # noqa: E731
    return {"registers": num(r"Used (\d+) registers"), "spill_store_bytes": num(r"(\d+) bytes spill stores"),
            "spill_load_bytes": num(r"(\d+) bytes spill loads"), "stack_bytes": num(r"(\d+) bytes stack frame"),
            "ptx_lines": len(ptx.splitlines()), "divisions": sorted(set(re.findall(r"\bdiv\.[a-z0-9.]+", ptx))),
            "shared_bytes": k.metadata.shared, "triton": triton.__version__}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--forms", default=FORMS)
    ap.add_argument("--keep", help="a directory for the Triton IR of each form")
    a = ap.parse_args()
    d = a.keep or tempfile.mkdtemp()
    os.makedirs(d, exist_ok=True)
    for form in a.forms.split(","):
        how, chunk, warps, *div = form.split(":")
        if how not in ("looped", "unrolled") or div not in ([], ["rn"]):
            raise SystemExit(f"--forms: {form!r}: allowed: looped|unrolled:chunk:warps[:rn]")
        path = os.path.join(d, f"{how}_{chunk}{'_rn' if div else ''}.ttir")
        with open(path, "w") as f:
            f.write(triton_ir(int(chunk), how == "looped", ptx_div=bool(div)))
        print(json.dumps({"form": form, "chunk": int(chunk), "warps": int(warps), **ptxas_report(path, int(warps))}),
              flush=True)


if __name__ == "__main__":
    main()
