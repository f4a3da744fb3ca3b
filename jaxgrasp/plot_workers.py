"""Processes that draw a run's figures side by side.

matplotlib lays out text and encodes PNGs in one thread, so a sweep's four figures are drawn one after another:
1–4 s at the end of a run. On a host with cores to spare, :class:`PlotWorkers` starts a few Python processes when
the run starts, which import matplotlib and load its fonts while the run computes; at the end each draws and writes
figures. A job whose process fails (it died, it could not start, the job raised there) is run in the calling
process instead, so the files written are the same either way, and a job's own error is raised where it is called.

The processes speak over their standard input and output: each message is a pickle after its length. They are
this package's own: they unpickle only what the calling process sent them.
"""

from __future__ import annotations

import os
import pickle
import queue
import struct
import subprocess
import sys
import threading
import weakref

_HEADER = struct.Struct("<Q")


def available_cpus() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def default_count() -> int:
    """How many drawing processes a run starts: none on fewer than four cores (the run's own work needs them),
    else up to four, leaving two cores to the run."""
    cpus = available_cpus()
    return 0 if cpus < 4 else min(4, cpus - 2)


def _send(stream, obj) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_HEADER.pack(len(data)) + data)
    stream.flush()


def _read(stream) -> bytes:
    head = stream.read(_HEADER.size)
    if len(head) < _HEADER.size:
        raise EOFError("the stream ended")
    size = _HEADER.unpack(head)[0]
    data = stream.read(size)
    if len(data) < size:
        raise EOFError("the stream ended")
    return data


def _receive(stream):
    return pickle.loads(_read(stream))


class PlotWorkers:
    """``count`` drawing processes, started now (module docstring). ``run(jobs)`` runs each ``(function, args)``
    job in one of them and returns the results in the jobs' order; ``close()`` ends the processes."""

    def __init__(self, count: int):
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p),
                   JAX_PLATFORMS="cpu")  # the figures are NumPy and matplotlib: the accelerator stays the run's
        self._procs = []
        for _ in range(count):
            try:
                self._procs.append(subprocess.Popen([sys.executable, "-m", __name__], stdin=subprocess.PIPE,
                                                    stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env))
            except OSError:  # no process to be had: the jobs are run here
                break
        self._finalizer = weakref.finalize(self, _close, self._procs)  # a run that stops early ends them too

    @classmethod
    def start(cls, count: int | None = None) -> PlotWorkers | None:
        """Processes for a run's figures (:func:`default_count` of them unless given), or None where there are none."""
        count = default_count() if count is None else count
        return cls(count) if count > 0 else None

    def __len__(self) -> int:
        return len(self._procs)

    def run(self, jobs: list[tuple]) -> list:
        todo: queue.SimpleQueue = queue.SimpleQueue()
        for i in range(len(jobs)):
            todo.put(i)
        results: list = [None] * len(jobs)
        here: list[int] = []  # the jobs to run in this process

        def serve(proc):
            while True:
                try:
                    i = todo.get_nowait()
                except queue.Empty:
                    return
                try:
                    _send(proc.stdin, jobs[i])
                    ok, value = _receive(proc.stdout)
                except Exception:  # noqa: BLE001  (a broken pipe, a reply cut short or unreadable: run it here)
                    ok, value = False, None
                if not ok:  # this process is no longer trusted with jobs
                    here.append(i)
                    return
                results[i] = value

        threads = [threading.Thread(target=serve, args=(p,), daemon=True) for p in self._procs if p.poll() is None]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        while not todo.empty():  # no process left to take them
            here.append(todo.get_nowait())
        for i in sorted(here):
            fn, args = jobs[i]
            results[i] = fn(*args)
        return results

    def close(self) -> None:
        self._finalizer()


def _close(procs) -> None:
    for p in procs:
        try:
            p.stdin.close()  # the process ends at the end of its input
        except OSError:
            pass
    procs.clear()


def _warm_up() -> None:
    """What every figure needs first: matplotlib's modules, the package's plots and a font laid out and drawn."""
    import io

    from matplotlib.figure import Figure

    from . import plots  # noqa: F401  (the jobs' functions)

    fig = Figure(figsize=(1, 1))
    ax = fig.subplots()
    ax.set_title("Ψ [N²] μ")
    ax.plot([0, 1], [0, 1], label="x")
    ax.legend()
    fig.tight_layout()
    fig.savefig(io.BytesIO(), format="png", dpi=50)


def _serve() -> None:
    """A drawing process: jobs from standard input, ``(ok, result)`` to standard output, until its input ends."""
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # what a job prints goes to the process's (discarded) error stream, not into the replies
    source = sys.stdin.buffer
    try:
        _warm_up()
    except Exception:  # noqa: BLE001  (each job then fails here and runs in the calling process)
        pass
    while True:
        try:
            data = _read(source)
        except EOFError:
            return
        try:
            fn, args = pickle.loads(data)
            reply = (True, fn(*args))
        except Exception:  # noqa: BLE001  (run again where it was called, which raises it there)
            reply = (False, None)
        _send(out, reply)


if __name__ == "__main__":
    _serve()
