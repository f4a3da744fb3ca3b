"""Problem assembly: one scenario-stage as arrays, its decision vector and evaluation.

A *scenario* is one fruit (radius, mass, friction, limits), one contact layout (or
its search bounds) and one stage wrench. Scenarios are :class:`Scenario` pytrees of
arrays; stack them along a leading axis and ``jax.vmap`` every function here.

Decision vectors (``Spec.formulation``):

* ``"nullspace"`` (default, exact): ``x = λ``, the internal forces, and
  ``f = G⁺ w + N λ`` satisfies ``G f = w`` to rounding for every individual. With a
  searched layout N is made continuous in the layout (:func:`continuous_null_basis`).
* ``"penalty"`` (seed 1's literal formulation, for comparison): ``x = f``, the 3k
  contact-force components inside the box of the contact model; equilibrium enters
  as six constraints ``|G f − w|_j − tol ≤ 0``. Seed 1 wrote it ``F_p − F_e ≤ 0``;
  a componentwise inequality on signed wrench components has no physical meaning, so
  it is treated as this equality with a tolerance.

With ``Spec.search_layout`` the vector starts with the contact coordinates
``(lat_1..k, lon_1..k)`` (rad) inside their bounds, and the grasp matrix, its null
space and the separation constraints are computed per individual.

Objectives ``(Ψ, Φ)`` and constraints ``g ≤ 0`` follow SPEC §4–§5 (see
:mod:`jaxgrasp.model.objectives`); actuator limits ``|A_i f_i| ≤ e_max`` enter through
the effort maps that :func:`jaxgrasp.model.hand.layout_effort_maps` computes from the hand's IK
and Jacobians at a fixed layout.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..numerics import HIGHEST, host_floats, mm, traced
from . import objectives as obj
from .contact import (
    angular_separation,
    contact_normal,
)
from .grasp import (
    Equilibrium,
    continuous_equilibrium,
    equilibrium,
    fixed_directions,
    generic_rank,
    grasp_matrix,
    internal_forces,
    sphere_layouts_batch_last,
)
from .layout import layout_grasp, surface_layout
from .uncertainty import SEARCH_SAMPLES, robust_constraints

GRAVITY = 9.81
SHAPES = ("sphere", "ellipsoid", "mesh")  # the fruit surfaces the model holds (SPEC §3, §12)


@dataclass(frozen=True)
class Spec:
    """Static settings of a problem (hashable; changing one recompiles).

    Attributes:
      num_contacts: k.
      num_actuators: actuators per finger in the effort maps (1 when no hand).
      search_layout: search contact coordinates as well as forces.
      formulation: ``"nullspace"`` or ``"penalty"``.
      equilibrium_tol: per-component tolerance of the penalty formulation (N, N·m).
      range_tol: allowed ``‖G G⁺ w − w‖`` before a wrench counts as outside range(G).
      robust: a :class:`jaxgrasp.model.uncertainty.RobustSpec`, or None: the commanded normal forces
        must also hold every realisation of its uncertainty
        (:func:`jaxgrasp.model.uncertainty.robust_constraints`, 3k + 1 more constraints).
      shape: ``"sphere"`` (the radius alone), ``"ellipsoid"`` (semi-axes ``radius · axis_scale``) or
        ``"mesh"`` (``mesh`` scaled by ``radius · axis_scale``): :func:`fruit_layout`.
    """

    num_contacts: int
    num_actuators: int = 1
    search_layout: bool = False
    formulation: str = "nullspace"
    equilibrium_tol: float = 1e-3
    range_tol: float = 1e-4
    robust: object = None
    shape: str = "sphere"
    mesh: object = None  # the :class:`jaxgrasp.model.mesh.FruitMesh` of shape "mesh"

    def __post_init__(self):
        generic_rank(self.num_contacts)
        if self.formulation not in ("nullspace", "penalty"):
            raise ValueError(f"formulation = {self.formulation!r}: allowed 'nullspace', 'penalty'")
        if self.shape not in SHAPES:
            raise ValueError(f"shape = {self.shape!r}: allowed {', '.join(map(repr, SHAPES))}")
        if (self.shape == "mesh") != (self.mesh is not None):
            raise ValueError("shape = 'mesh' goes with a mesh, and only it")

    @property
    def surface(self):
        """What :func:`fruit_layout` takes: ``"sphere"``, ``"ellipsoid"`` or the mesh."""
        return self.mesh if self.shape == "mesh" else self.shape

    @property
    def null_dim(self) -> int:
        return 3 * self.num_contacts - generic_rank(self.num_contacts)

    @property
    def num_vars(self) -> int:
        k = self.num_contacts
        return self.num_force_vars + (2 * k if self.search_layout else 0)

    @property
    def num_force_vars(self) -> int:
        return self.null_dim if self.formulation == "nullspace" else 3 * self.num_contacts

    @property
    def num_constraints(self) -> int:
        k = self.num_contacts
        n = 4 * k + k * self.num_actuators + 2  # contacts, actuators, range, degenerate
        if self.formulation == "penalty":
            n += 6
        if self.search_layout:
            n += k * (k - 1) // 2
        if self.robust is not None:
            n += 3 * k + 1
        return n


class Scenario(NamedTuple):
    """One scenario-stage (add leading axes for a batch). SI units, radians.

    ``wrench`` is the net wrench the contacts exert on the fruit in {O}, gravity
    already added when the stage asks for it (:func:`stage_wrench`).
    """

    radius: jnp.ndarray  # () the sphere's radius; for other shapes the radius of the sphere of equal volume
    mass: jnp.ndarray  # ()
    friction: jnp.ndarray  # ()
    grasp_limit: jnp.ndarray  # () f_g
    manipulation_limit: jnp.ndarray  # () f_m
    min_normal: jnp.ndarray  # () f_min
    weights: jnp.ndarray  # (k,) diagonal of Q
    wrench: jnp.ndarray  # (6,)
    lat: jnp.ndarray  # (k,) fixed layout (ignored when searching)
    lon: jnp.ndarray  # (k,)
    lat_lower: jnp.ndarray  # (k,) search bounds
    lat_upper: jnp.ndarray
    lon_lower: jnp.ndarray
    lon_upper: jnp.ndarray
    min_separation: jnp.ndarray  # () rad
    effort_map: jnp.ndarray  # (k, a, 3) actuator effort per unit contact force (contact frame)
    effort_limit: jnp.ndarray  # (k, a)
    axis_scale: jnp.ndarray  # (3,) an ellipsoid's semi-axes over ``radius`` (product 1; ones: the sphere)


def stage_wrench(wrench, mass, include_gravity):
    """``w ← w + (0, 0, m g, 0, 0, 0)`` when gravity is included (z up, SPEC §3), in JAX's float dtype (float32 unless
    x64 is on): NumPy on the host (no device call), JAX arrays where traced."""
    if traced(wrench, mass, include_gravity):
        w = jnp.asarray(wrench, dtype=float)
        g = jnp.asarray(include_gravity, dtype=w.dtype) * jnp.asarray(mass) * GRAVITY
        return w.at[..., 2].add(g)
    w = np.array(host_floats(wrench))
    dt = w.dtype  # each product rounded to it, as JAX's float32 ops round
    g = (np.asarray(include_gravity, dt) * host_floats(mass)).astype(dt) * dt.type(GRAVITY)
    w[..., 2] += g.astype(dt)
    return w


def make_scenario(*, radius, mass, friction, grasp_limit, manipulation_limit, wrench, lat, lon,
                  min_normal=0.0, weights=None, include_gravity=False, lat_bounds=None, lon_bounds=None,
                  min_separation=0.0, effort_map=None, effort_limit=None, axis_scale=None) -> Scenario:
    """Build one unbatched :class:`Scenario` from plain numbers (radians): NumPy arrays in JAX's float dtype (a
    config's scenarios are built on the host, without a device call each), JAX arrays where traced (a vmapped
    builder)."""
    xp = jnp if traced(radius, mass, friction, grasp_limit, manipulation_limit, wrench, lat, lon, min_normal, weights,
                       lat_bounds, lon_bounds, min_separation, effort_map, effort_limit, axis_scale) else np
    dt = jax.dtypes.canonicalize_dtype(float)
    f = lambda v: xp.asarray(v, dtype=dt)  # noqa: E731
    lat = f(lat)
    lon = f(lon)
    k = lat.shape[-1]
    lat_lo, lat_hi = lat_bounds if lat_bounds is not None else (lat, lat)
    lon_lo, lon_hi = lon_bounds if lon_bounds is not None else (lon, lon)
    full = lambda v: xp.array(xp.broadcast_to(f(v), (k,)))  # noqa: E731
    return Scenario(
        radius=f(radius), mass=f(mass), friction=f(friction), grasp_limit=f(grasp_limit),
        manipulation_limit=f(manipulation_limit), min_normal=f(min_normal),
        weights=f(xp.ones(k) if weights is None else weights),
        wrench=stage_wrench(wrench, mass, include_gravity),
        lat=lat, lon=lon,
        lat_lower=full(lat_lo), lat_upper=full(lat_hi), lon_lower=full(lon_lo), lon_upper=full(lon_hi),
        min_separation=f(min_separation),
        effort_map=f(xp.zeros((k, 1, 3)) if effort_map is None else effort_map),
        effort_limit=f(xp.full((k, 1), xp.inf) if effort_limit is None else effort_limit),
        axis_scale=f(xp.ones(3) if axis_scale is None else axis_scale),
    )


def continuous_null_basis(basis: jnp.ndarray) -> jnp.ndarray:
    """An orthonormal basis of span(``basis``) that varies continuously with it.

    QR of ``N Nᵀ E`` with R's diagonal made positive, E a fixed generic matrix (a
    seeded random orthonormal one): unique, hence continuous wherever ``Nᵀ E`` stays
    invertible, unlike the SVD's columns. ``(*, 3k, d) -> (*, 3k, d)``.
    """
    n, d = basis.shape[-2:]
    E = fixed_directions(n, d)
    Q, R = jnp.linalg.qr(mm(basis, mm(jnp.swapaxes(basis, -1, -2), jnp.asarray(E, dtype=basis.dtype))))
    sign = jnp.where(jnp.diagonal(R, axis1=-2, axis2=-1) < 0, -1.0, 1.0)
    return Q * sign[..., None, :]


def fruit_layout(sc: Scenario, lat, lon, shape="sphere"):
    """:func:`layout_grasp` on the scenario's fruit: :func:`surface_layout` of ``sc.radius`` and
    ``sc.axis_scale``."""
    if isinstance(shape, str) and shape == "sphere":
        return layout_grasp(sc.radius, lat, lon)
    pos, frame = surface_layout(sc.radius, sc.axis_scale, lat, lon, shape)
    return pos, frame, grasp_matrix(pos, frame)


def prepare(sc: Scenario, shape="sphere") -> Equilibrium:
    """Exact-equilibrium data of a fixed layout (compute once, outside the solver loop)."""
    _, _, G = fruit_layout(sc, sc.lat, sc.lon, shape)
    return equilibrium(G, sc.wrench)


def force_scale(sc: Scenario) -> jnp.ndarray:
    """Largest contact-force vector norm the limits allow, over all contacts (N)."""
    k = sc.lat.shape[-1]
    return jnp.sqrt(k * (sc.grasp_limit**2 + sc.manipulation_limit**2))


def bounds(sc: Scenario, spec: Spec):
    """Box bounds ``(lower, upper)`` of the decision vector, ``(D,)`` each.

    λ lies in ``[−s, s]`` with ``s = √(k (f_g² + f_m²))``: ``‖f‖² = ‖G⁺w‖² + ‖λ‖²`` for an
    orthonormal N, so no feasible force lies outside. Penalty forces lie in the
    contact model's box ``|f_x|, |f_y| ≤ f_m``, ``0 ≤ f_z ≤ f_g``.
    """
    k = spec.num_contacts
    if spec.formulation == "nullspace":
        s = force_scale(sc)
        lo = -jnp.full((spec.num_force_vars,), 1.0) * s
        hi = -lo
    else:
        fm, fg = sc.manipulation_limit, sc.grasp_limit
        lo = jnp.tile(jnp.stack([-fm, -fm, 0.0 * fg]), k)
        hi = jnp.tile(jnp.stack([fm, fm, fg]), k)
    if spec.search_layout:
        lo = jnp.concatenate([sc.lat_lower, sc.lon_lower, lo])
        hi = jnp.concatenate([sc.lat_upper, sc.lon_upper, hi])
    return lo, hi


class Evaluation(NamedTuple):
    objectives: jnp.ndarray  # (2,) Ψ, Φ
    constraints: jnp.ndarray  # (m,) g ≤ 0
    cv: jnp.ndarray  # () Σ max(0, g)
    force_contact: jnp.ndarray  # (k, 3) in contact frames
    force_fruit: jnp.ndarray  # (k, 3) in the fruit frame
    lat: jnp.ndarray  # (k,)
    lon: jnp.ndarray  # (k,)
    residual: jnp.ndarray  # () ‖G f − w‖


@functools.partial(jax.jit, static_argnames=("spec",))
def evaluate(x: jnp.ndarray, sc: Scenario, eq: Equilibrium, spec: Spec, layout_eq=None, layout=None) -> Evaluation:
    """Objectives, constraints and forces of one decision vector ``x (D,)``.

    Jitted: a solver's program calls it about a dozen times (the search, the refinement's barrier and
    Newton steps), traced once per argument shape.

    ``eq`` is :func:`prepare`'s result (used for fixed layouts; ignored when searching).
    ``layout_eq``: with a searched layout and k ≥ 3, :func:`continuous_equilibrium` of this
    individual's layout when already computed (as :func:`evaluate_population` does, batched);
    ``layout``: its :func:`fruit_layout` ``(pos, frame, G)`` likewise.
    """
    k = spec.num_contacts
    if spec.search_layout:
        lat, lon, xf = x[:k], x[k : 2 * k], x[2 * k :]
    else:
        lat, lon, xf = sc.lat, sc.lon, x
    pos, frame, G = fruit_layout(sc, lat, lon, spec.surface) if layout is None else layout
    if spec.search_layout and spec.formulation == "nullspace":
        # The SVD's basis N flips sign and order as the layout moves, so the same λ
        # would mean unrelated forces for neighbouring layouts. A basis continuous in
        # the layout: orthonormalise the projection N Nᵀ E of a fixed generic E.
        if k >= 3:  # full row rank: closed form, no per-individual SVD (grasp.continuous_equilibrium)
            part, basis, range_res, degenerate = (continuous_equilibrium(G, sc.wrench) if layout_eq is None
                                                  else layout_eq)
        else:
            eq = equilibrium(G, sc.wrench)
            part, basis, range_res, degenerate = eq.particular, continuous_null_basis(eq.basis), eq.residual, eq.degenerate
        f = part + mm(basis, xf)
    elif spec.formulation == "nullspace":
        f = eq.particular + mm(eq.basis, xf)
        range_res, degenerate = eq.residual, eq.degenerate
    else:
        f = xf
    wrench_err = mm(G, f) - sc.wrench
    residual = jnp.linalg.norm(wrench_err)
    fc = f.reshape(k, 3)
    g_contact = obj.contact_violations(fc, sc.friction, sc.manipulation_limit, sc.grasp_limit, sc.min_normal)
    effort = jnp.einsum("kaj,kj->ka", sc.effort_map, fc, precision=HIGHEST)
    g_act = jnp.abs(effort) - sc.effort_limit
    g_act = jnp.where(jnp.isinf(sc.effort_limit), -1.0, g_act)  # padding actuators: no constraint
    parts = [g_contact.reshape(-1), g_act.reshape(-1)]
    scale = 1.0 + jnp.linalg.norm(sc.wrench)
    if spec.formulation == "nullspace":
        parts.append((range_res - spec.range_tol * scale)[None])
        parts.append(jnp.where(degenerate, 1.0, -1.0)[None])
    else:
        parts.append((jnp.abs(wrench_err) - spec.equilibrium_tol).reshape(-1))
        parts.append(jnp.array([-1.0]))
        parts.append(jnp.where(equilibrium(G, sc.wrench).degenerate, 1.0, -1.0)[None]
                     if spec.search_layout else jnp.array([-1.0]))
    if spec.search_layout:
        sep = angular_separation(contact_normal(lat, lon))
        iu = jnp.triu_indices(k, 1)
        parts.append(sc.min_separation - sep[iu])
    if spec.robust is not None:
        parts.append(robust_constraints(fc[:, 2], sc.radius, lat, lon, sc.wrench, sc.friction, sc.manipulation_limit,
                                        sc.grasp_limit, spec.robust, spec.range_tol,
                                        SEARCH_SAMPLES if spec.search_layout else None,
                                        spec.surface, sc.axis_scale))
    g = jnp.concatenate(parts)
    psi = obj.grasping_force(fc, sc.weights)
    phi = obj.stability(fc, sc.friction)
    force_fruit = jnp.einsum("kij,kj->ki", frame, fc, precision=HIGHEST)
    # CV part by part: a sum over the concatenation made XLA evaluate each g element through
    # the concatenate's selection, one at a time, inside the reduction.
    cv = sum(obj.total_violation(p) for p in parts)
    return Evaluation(jnp.stack([psi, phi]), g, cv, fc, force_fruit, lat, lon, residual)


def decision_vector(force: jnp.ndarray, lat, lon, sc: Scenario, spec: Spec) -> jnp.ndarray:
    """The decision vector ``x (D,)`` whose :func:`evaluate` gives contact forces ``force (k, 3)``.

    Null-space formulation: ``λ = Nᵀ (f − f_p)`` in the basis :func:`evaluate` uses (the
    continuous one when the layout is searched), i.e. ``f`` projected onto exact equilibrium.
    Penalty formulation: the forces themselves. ``lat, lon`` are ignored for a fixed layout.
    """
    f = jnp.reshape(force, (-1,))
    k = spec.num_contacts
    if spec.formulation == "nullspace":
        _, _, G = fruit_layout(sc, lat, lon, spec.surface) if spec.search_layout else \
            fruit_layout(sc, sc.lat, sc.lon, spec.surface)
        if spec.search_layout and k >= 3:
            part, basis, _, _ = continuous_equilibrium(G, sc.wrench)
        else:
            eq = equilibrium(G, sc.wrench)
            part, basis = eq.particular, (continuous_null_basis(eq.basis) if spec.search_layout else eq.basis)
        f = mm(jnp.swapaxes(basis, -1, -2), f - part)
    return jnp.concatenate([lat, lon, f]) if spec.search_layout else f


def evaluate_population(X: jnp.ndarray, sc: Scenario, eq: Equilibrium, spec: Spec) -> Evaluation:
    """:func:`evaluate` over a population ``X (N, D)`` of one scenario.

    With a searched layout (k ≥ 3) the equilibrium data of every individual's layout are
    computed in one batch-last pass (:func:`continuous_equilibrium`), where the population's
    vectors are contiguous; that halves the cost of an evaluation on CPU.
    """
    k = spec.num_contacts
    if not (spec.search_layout and spec.formulation == "nullspace" and k >= 3):
        return jax.vmap(lambda x: evaluate(x, sc, eq, spec))(X)
    if spec.shape == "sphere":
        # Batch-last from one table; with three contacts the null space in closed form, the
        # squeeze forces between them (sharing the table: 6 % of a seed-2 JADE run).
        G, span = sphere_layouts_batch_last(sc.radius, X[:, :k].T, X[:, k : 2 * k].T)
        part, basis, res, degen = continuous_equilibrium(G, sc.wrench[:, None], batch_last=True, null_span=span)
        layout_eq = (jnp.moveaxis(part, -1, 0), jnp.moveaxis(basis, -1, 0), res, degen)
    else:  # the population's contacts on the surface at once; for three, the squeeze forces between them
        layout = fruit_layout(sc, X[:, :k], X[:, k : 2 * k], spec.surface)
        layout_eq = continuous_equilibrium(layout[2], sc.wrench,
                                           null_span=internal_forces(*layout[:2]) if k == 3 else None)
        return jax.vmap(lambda x, le, lay: evaluate(x, sc, eq, spec, le, lay))(X, layout_eq, layout)
    return jax.vmap(lambda x, le: evaluate(x, sc, eq, spec, le))(X, layout_eq)


def psi_upper_bound(sc: Scenario) -> jnp.ndarray:
    """Ψ of any feasible force is at most ``Σ Q f_g²``; used to scalarise Deb's rules."""
    return jnp.sum(sc.weights) * sc.grasp_limit**2


def scalar_fitness(ev: Evaluation, sc: Scenario) -> jnp.ndarray:
    """Deb's (2000) feasibility rules as one scalar to minimise.

    Feasible: Ψ. Infeasible: ``Ψ_max + CV``, with Ψ_max = :func:`psi_upper_bound`, so
    every feasible point beats every infeasible one and infeasible points compare by
    violation: exactly Deb's ordering, usable by any scalar minimiser (evosax's DE,
    scipy's ``differential_evolution``, the adaptive DE here).
    """
    return jnp.where(ev.cv <= 0.0, ev.objectives[..., 0], psi_upper_bound(sc) + 1.0 + ev.cv)
