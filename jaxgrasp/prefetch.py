"""The modules a run needs after its first compiled call, imported in a thread while that call compiles.

Importing runs Python and holds the GIL, but the first seconds of a run are mostly XLA compiling or loading
its programs and the device solving, which do not: the imports fill that time. A module that the run itself
reaches while it is being imported here waits for that import to finish (Python's per-module import locks),
so the run is the same, only sooner. An import that fails here is left for the run to meet and report. On a host
of fewer than four cores nothing is imported ahead: there XLA's compilation already keeps every core busy.
"""

from __future__ import annotations

import importlib
import threading

from .plot_workers import available_cpus

# What a sweep imports after its solver: the checkpoints (orbax-checkpoint), the Parquet writer, the layout
# quality's hulls (SciPy's Qhull) and the robust plans' sparse programs.
AFTER_THE_SOLVER = ("orbax.checkpoint", "pyarrow.parquet", "scipy.spatial", "scipy.sparse")


def _run(names) -> None:
    for name in names:
        try:
            importlib.import_module(name)
        except Exception:  # noqa: BLE001  (met where the run imports it)
            pass
    try:  # Arrow's first table of NumPy columns imports pandas where it is installed
        import numpy as np
        import pyarrow as pa

        pa.table({"x": np.zeros(1)})
    except Exception:  # noqa: BLE001
        pass


def start(names=AFTER_THE_SOLVER) -> threading.Thread | None:
    """Import ``names`` in a daemon thread, started now; returns the thread (None on fewer than four cores)."""
    if available_cpus() < 4:
        return None
    t = threading.Thread(target=_run, args=(tuple(names),), name="jaxgrasp-prefetch", daemon=True)
    t.start()
    return t
