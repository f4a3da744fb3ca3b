"""Sharding a sweep over devices and processes, with JAX's own runtime.

* ``--devices all|N``: a chunk of rows is split over N local devices along a one-axis
  mesh ``("scenarios",)`` with ``shard_map``: each device runs the same vmapped solver on
  its ``chunk / N`` rows (padded with copies of the last row when N does not divide
  the chunk), and the results come back in row order. Because a row's answer depends
  only on its key ``fold_in(seed, i)`` and its data, the table equals the one-device table.
* several processes (``--coordinator HOST:PORT --num-processes P --process-id I``, or
  ``--distributed`` under SLURM, where JAX reads the launcher's environment): every
  process calls :func:`jax.distributed.initialize`, solves the chunks ``c`` with
  ``c mod P = I`` of what is left to do, and the P chunks of each round are saved as one
  orbax checkpoint of global arrays laid out ``(process, row, …)``, each process writing
  its own shard (``ocdbt.process_I``). ``jaxgrasp sweep CONFIG --out DIR --merge``, one
  process, verifies that every chunk is present and writes the tables. Chunks of a process
  that died are missing from the merge and are redone by ``--resume``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from .config import ConfigError


def local_devices(devices) -> list:
    """``None``/1 → the default device; ``"all"`` → every local device; N → the first N."""
    avail = jax.local_devices()
    if devices in (None, 1, "1"):
        return avail[:1]
    if devices == "all":
        return avail
    try:
        n = int(devices)
    except (TypeError, ValueError):
        raise ConfigError(f"--devices {devices!r}: allowed 'all' or a whole number 1–{len(avail)}") from None
    if not 1 <= n <= len(avail):
        raise ConfigError(f"--devices {n}: this process sees {len(avail)} {avail[0].platform} device(s); "
                          f"allowed 1–{len(avail)} or 'all'")
    return avail[:n]


@functools.lru_cache(maxsize=16)
def _sharded(fn, devices: tuple, options: tuple):
    mesh = Mesh(np.array(devices), ("scenarios",))
    spec = P("scenarios")
    # check_vma off: the solver's while_loops and sorts carry no cross-device values at all.
    # The solver's own jit is unwrapped: JAX takes compile options on the outermost jit only,
    # so this one carries them (``compiler_options``) for the whole sharded program.
    body = jax.shard_map(getattr(fn, "__wrapped__", fn), mesh=mesh, in_specs=(spec, spec), out_specs=spec, check_vma=False)
    return jax.jit(body, compiler_options=dict(options)), NamedSharding(mesh, spec)


def runner(fn, devices: list, compiler_options: dict | None = None):
    """Wrap a compiled ``(keys, scenarios) -> result`` so that its batch is split over ``devices``.

    ``compiler_options``: those ``fn`` was compiled with (its jit is replaced by the sharded one's)."""
    if len(devices) == 1:
        return fn
    n = len(devices)
    sharded, sharding = _sharded(fn, tuple(devices), tuple(sorted((compiler_options or {}).items())))

    def run(keys, scenarios):
        b = keys.shape[0]
        pad = (-b) % n
        idx = np.minimum(np.arange(b + pad), b - 1)
        keys, scenarios = jax.tree.map(lambda a: jax.device_put(jnp.asarray(a)[idx], sharding), (keys, scenarios))
        out = sharded(keys, scenarios)
        return jax.tree.map(lambda a: a[:b], out)

    return run


def initialize(coordinator: str | None, num_processes: int | None, process_id: int | None, auto: bool) -> None:
    """Start JAX's distributed runtime (explicit address, or the cluster launcher's environment)."""
    given = [coordinator is not None, num_processes is not None, process_id is not None]
    if any(given) and not all(given):
        raise ConfigError("--coordinator, --num-processes and --process-id: give all three (or --distributed "
                          "alone under SLURM)")
    if all(given):
        if num_processes < 1 or not 0 <= process_id < num_processes:
            raise ConfigError(f"--process-id {process_id}: allowed 0–{num_processes - 1} for --num-processes "
                              f"{num_processes}")
        if ":" not in coordinator:
            raise ConfigError(f"--coordinator {coordinator!r}: expected HOST:PORT")
        jax.distributed.initialize(coordinator, num_processes, process_id)
    elif auto:
        jax.distributed.initialize()


def process_mesh():
    """A ``(process, local)`` mesh over every device of every process, and the sharding by process."""
    P_ = jax.process_count()
    grid = [[d for d in jax.devices() if d.process_index == p] for p in range(P_)]
    L = min(len(g) for g in grid)
    mesh = Mesh(np.array([g[:L] for g in grid]), ("process", "local"))
    return NamedSharding(mesh, P("process"))


def save_round(path, arrays: dict) -> None:
    """Collective: every process passes its own chunk's arrays; one checkpoint of (process, …) arrays."""
    import orbax.checkpoint as ocp

    sh = process_mesh()
    Pn = jax.process_count()
    with jax.enable_x64(True):  # float64 arrays (the certificates) stay float64
        glob = {k: jax.make_array_from_process_local_data(sh, np.asarray(v)[None], (Pn,) + np.shape(v))
                for k, v in arrays.items()}
        ck = ocp.StandardCheckpointer()
        ck.save(path, glob, force=True)
        ck.wait_until_finished()


def load_round(path) -> dict:
    """A round checkpoint as NumPy arrays ``(process, row, …)``; one process reads every slot."""
    import orbax.checkpoint as ocp

    ck = ocp.StandardCheckpointer()
    meta = ck.metadata(path)
    tree = getattr(meta, "item_metadata", meta)
    target = {k: np.zeros(v.shape, v.dtype) for k, v in tree.items()}
    with jax.enable_x64(True):
        return {k: np.asarray(v) for k, v in ck.restore(path, target).items()}
