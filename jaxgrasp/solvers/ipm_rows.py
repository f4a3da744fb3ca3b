"""The host-side row API of the fixed-layout interior point: rows of NumPy inputs certified in batches.

:func:`certify_rows` pads a batch of rows to one of few sizes (:func:`bucket`; on a CPU, blocks of at most
:data:`CPU_BLOCK` rows, :func:`block_size`), builds their cone
programs (:func:`jaxgrasp.solvers.ipm.build`), solves them (:func:`solve_rows`: phase II alone, the
few left unconverged again with phase I) and returns each row's verdict, Ψ*, reason and certificate
(:data:`PROOF_FIELDS`). An infeasible row's reason is the first relaxation of the chain (range(G),
friction, bruise limits, f_min, actuator limits) that is still proven infeasible, as a code of
:data:`jaxgrasp.solvers.certificate.REASONS` (as :func:`jaxgrasp.solvers.certificate.certify` finds it).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..numerics import bucket
from .certificate import CODE
from .conic import COMPACT_SHARE, to_float64
from .ipm import Problem, Solution, build, solve_batch

LOOSE = 1e3  # N: stands for "no limit" in the relaxations that name an infeasibility's reason
CPU_BLOCK = 1024  # rows a CPU certifies a call: a larger batch runs in blocks of this one compiled program


def block_size(S: int) -> int:
    """How many rows :func:`certify_rows` certifies a call: :func:`bucket` ``(S)``, on a CPU at most
    :data:`CPU_BLOCK`. A CPU's time a row is the same in a block of 1,024 as in one of 16,384, so a sweep's
    large chunks, its small ones and the infeasible rows' relaxations share one program there."""
    b = bucket(S)
    return min(b, CPU_BLOCK) if jax.default_backend() == "cpu" else b


@functools.partial(jax.jit, static_argnames=("actuators",))
def _build_rows(G, wrench, radius, friction, fg, fm, fmin, weights, effort_map, effort_limit, actuators: bool):
    one = lambda *a: build(*a[:8], *((a[8], a[9]) if actuators else (None, None)))  # noqa: E731
    return jax.vmap(one)(G, wrench, radius, friction, fg, fm, fmin, weights, effort_map, effort_limit)


def solve_rows(pr: Problem, n: int, polish: bool = False, compact: bool = False) -> Solution:
    """:func:`solve_batch` of a batch (NumPy out); of its first ``n`` scenarios, those it leaves
    unconverged in phase II alone are solved again with phase I, then phase II, in sub-batches of
    one size per batch size (``B /`` :data:`COMPACT_SHARE`, at least 8: one more compilation).
    ``polish``: float32 problems polished in float64 (:func:`solve_batch`), the few left solved again
    in float64; their float32 LU is rolled (``solve_batch(rolled=True)``: the polished program compiles in half
    the time for 14 % more run time on a CPU, and on a GPU in a third, 2026-12-24, docs/performance.md)."""
    sol = jax.tree.map(np.asarray, solve_batch(pr, polish=polish, rolled=polish, compact=compact))
    again = np.flatnonzero(sol.status[:n] == 2)
    m = max(8, sol.status.shape[0] // COMPACT_SHARE)
    full = to_float64(pr) if polish and len(again) else pr
    for c0 in range(0, len(again), m):
        part = again[c0:c0 + m]
        sel = part[np.minimum(np.arange(m), len(part) - 1)]
        redo = jax.tree.map(np.asarray, solve_batch(jax.tree.map(lambda a: a[sel], full), phase_one=True,
                                                    compact=compact))
        sol = jax.tree.map(lambda a, b: _put(a, part, b[:len(part)]), sol, redo)
    return sol


def _put(a, idx, b):
    a = np.array(a)
    a[idx] = b
    return a


def _row_args(G, wrench, radius, friction, grasp_limit, manipulation_limit, min_normal, weights, effort_map,
              effort_limit, size: int | None = None):
    """The rows' inputs (float64), padded to ``size`` rows (:func:`bucket`'s size by default), and whether any
    actuator limit is finite."""
    S = G.shape[0]
    idx = np.minimum(np.arange(size or bucket(S)), S - 1)
    elim = np.asarray(effort_limit, float)
    return ([np.asarray(a, float)[idx] for a in (G, wrench, radius, friction, grasp_limit, manipulation_limit,
                                                 min_normal, weights, effort_map, elim)],
            bool(np.isfinite(elim).any()))


def problem_rows(G, wrench, radius, friction, grasp_limit, manipulation_limit, min_normal, weights, effort_map,
                 effort_limit) -> Problem:
    """The cone-program data of a batch of rows (NumPy in, a :class:`Problem` of NumPy float64 arrays out,
    leading axis S), as :func:`certify_rows` solves them."""
    S = G.shape[0]
    args, actuators = _row_args(G, wrench, radius, friction, grasp_limit, manipulation_limit, min_normal, weights,
                                effort_map, effort_limit)
    with jax.enable_x64(True):
        pr = _build_rows(*jax.device_put([np.asarray(a, np.float64) for a in args]), actuators=actuators)
        return jax.tree.map(lambda a: np.asarray(a)[:S], pr)


class RowCertificates(NamedTuple):
    """:func:`certify_rows`' answer, NumPy arrays with leading axis S."""

    status: np.ndarray  # str: "optimal", "infeasible" or "error" (not converged)
    psi_star: np.ndarray  # Ψ* of an optimal row, NaN otherwise
    reason: np.ndarray  # int8 reason codes (:data:`jaxgrasp.solvers.certificate.REASONS`), 0 when optimal
    residual: np.ndarray  # the wrench's distance from range(G) (N), what a "range" reason quotes
    proof: dict  # the rows' certificates (:data:`PROOF_FIELDS`)


def certify_rows(G, wrench, radius, friction, grasp_limit, manipulation_limit, min_normal, weights,
                 effort_map, effort_limit, precision: str | None = None) -> RowCertificates:
    """Certify a batch of fixed-layout rows (NumPy inputs, leading axis S) with the interior point.

    Returns :class:`RowCertificates`; ``proof``: the rows' certificates (NumPy, float64:
    :class:`Solution`'s ``x, y, z_l, z_q``, the dual point of an optimal row, the Farkas ray of an
    infeasible one): ``"optimal"`` with Ψ* proven by the dual bound,
    ``"infeasible"`` with a Farkas certificate and the reason's code (the relaxation chain of
    :func:`jaxgrasp.solvers.certificate.certify`: range(G), friction, bruise limits, f_min,
    actuator limits, every infeasible row's relaxations in the certificate's own blocks; worded by
    :func:`~jaxgrasp.solvers.certificate.reason_text`), or ``"error"`` (code ``unconverged``) when the
    method did not converge within :data:`~jaxgrasp.solvers.conic.ITERATIONS`.
    ``precision``: ``"float64"`` (the default) or ``"float32"`` (float32 iterations, then a float64 polish of
    each, :func:`polish`, so that verdicts and Ψ* are float64's: for an accelerator whose float64 is slow). On an
    H100 float64 compiles in far less time: the 16,464-row certified sweep's certificate phase took 13.5 s cold
    in float64 against 42.0 s in float32 polished, its verdicts the same (2026-12-24, docs/performance.md).
    """
    precision = precision or "float64"
    if precision not in ("float32", "float64"):
        raise ValueError(f"precision = {precision!r}: allowed 'float32', 'float64'")
    S = G.shape[0]
    if S == 0:
        return RowCertificates(np.zeros(0, "<U10"), np.zeros(0), np.zeros(0, np.int8), np.zeros(0), {})
    block = block_size(S)
    size = -(-S // block) * block
    args, actuators = _row_args(G, wrench, radius, friction, grasp_limit, manipulation_limit, min_normal, weights,
                                effort_map, effort_limit, size)
    with jax.enable_x64(True):
        dt = jnp.float64 if precision == "float64" else jnp.float32
        sols = [solve_rows(_build_rows(*jax.device_put([np.asarray(a[lo:lo + block], dt) for a in args]), actuators=actuators),
                           min(block, S - lo), polish=precision == "float32") for lo in range(0, size, block)]
        sol = sols[0] if len(sols) == 1 else jax.tree.map(lambda *a: np.concatenate(a), *sols)
        code = np.asarray(sol.status[:S])
        status = np.select([code == 0, code == 1], ["optimal", "infeasible"], "error")
        psi = np.where(code == 0, np.asarray(sol.psi[:S], np.float64), np.nan)
        reasons = np.where(code == 1, CODE["infeasible"], np.where(code == 0, CODE[""], CODE["unconverged"]))
        bad = np.flatnonzero(code == 1)
        if len(bad):
            reasons[bad] = _reason_codes(args, bad, sol, dt, block)
    proof = {k: np.asarray(getattr(sol, k)[:S], np.float64) for k in PROOF_FIELDS}
    return RowCertificates(status, psi, reasons.astype(np.int8), np.asarray(sol.range_residual[:S], np.float64), proof)


PROOF_FIELDS = ("x", "y", "z_l", "z_q")  # a row's certificate, as :class:`Solution` holds it


def precompile(S: int, k: int, a: int, actuators: bool) -> None:
    """Compile (or load from the compilation cache) the program :func:`certify_rows` runs on ``S`` float64 rows of
    ``k`` contacts and ``a`` actuator rows a contact (``actuators``: whether any limit is finite), without solving:
    a caller overlaps it with other work (a sweep, with its solver's compilation). Its relaxations and the phase-I
    sub-batches compile where they are needed."""
    B = block_size(S)
    shapes = [(B, 6, 3 * k), (B, 6), (B,), (B,), (B,), (B,), (B,), (B, k), (B, k, a, 3), (B, k, a)]
    with jax.enable_x64(True):
        pr = _build_rows(*jax.device_put([np.ones(sh, np.float64) for sh in shapes]), actuators=actuators)
        solve_batch.compile(pr, polish=False, rolled=False)


def _reason_codes(args, bad, sol, dt, block: int):
    """The first relaxation that is still infeasible names the reason (as the Clarabel certificate): each
    relaxation of every infeasible row, in blocks of the certificate's own ``block`` rows (its compiled program:
    the padded rows of a block cost less than a compilation)."""
    G, w, r, mu, fg, fm, fmin, q, E, lim = args
    bad = np.asarray(bad)
    n_bad = len(bad)
    loose = np.full(G.shape[0], LOOSE)

    def infeasible(fg_, fm_, fmin_):
        out = np.zeros(n_bad, bool)
        for c0 in range(0, n_bad, block):
            m = min(block, n_bad - c0)
            sel = bad[np.minimum(np.arange(c0, c0 + block), n_bad - 1)]
            cols = (G, w, r, mu, fg_, fm_, fmin_, q, E, lim)
            pr = _build_rows(*jax.device_put([np.asarray(c[sel], dt) for c in cols]), actuators=False)
            out[c0:c0 + m] = solve_rows(pr, m, polish=dt == jnp.float32).status[:m] == 1
        return out

    outside = sol.range_residual[bad] > 1e-6 * (1.0 + np.linalg.norm(w[bad], axis=-1))  # float64's test
    return np.select([outside, infeasible(loose, loose, -loose), infeasible(fg, fm, -loose), infeasible(fg, fm, fmin)],
                     [CODE["range"], CODE["friction"], CODE["bruise"], CODE["min_normal"]], CODE["actuator"])
