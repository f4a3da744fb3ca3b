"""EvoX 1.4 NSGA2 (PyTorch, CPU) against jaxgrasp at batch 1, in one process.

Needs torch and evox==1.4.0 next to jaxgrasp: ``python -m benchmarks.evox_cpu``.
"""
import json
from pathlib import Path

from benchmarks.gpu_suite import evox_section
from benchmarks.nsga2_throughput import bench_jaxgrasp

row, _, _ = bench_jaxgrasp(1, 2000, 2)
print(json.dumps(row), flush=True)
d = Path("runs/evox_cpu")
d.mkdir(parents=True, exist_ok=True)
(d / "gpu_suite.jsonl").unlink(missing_ok=True)
evox_section(d, 2000, 2)
