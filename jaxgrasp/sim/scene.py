"""The fingertip scene in MuJoCo MJX (SPEC §10): models, batched rollouts and a row's outcome.

Scene (generated from the same data the optimiser uses): the fruit is a free sphere
(or ellipsoid) with its size, mass and friction; one spherical fingertip of the pad radius per
contact, on a slide joint aimed at the fruit centre and placed touching the fruit at
the planned contact point; a ``motor`` actuator on each slide whose control is the
planned normal force f_z. Gravity is off in the model: the stage wrench w (gravity
already in it when the stage asks) is applied to the fruit as the external load
−w through ``xfrc_applied``, ramped in after the grip settles. Fingertips collide
only with the fruit. The simulated normal force of finger i is the constraint force
on its slide joint (friction acts across the slide axis and does not enter it).

Success (``held``): the fruit's centre moves less than ``slip_tol_mm`` and it turns
less than ``rot_tol_deg`` over the rollout.

Contact defaults and why (``tests/test_validate.py`` holds a fruit with a known
Coulomb margin and drops it below): elliptic cones, condim 3 (point contact with
friction, as in the optimiser's model), ``impratio = 10`` so that the soft
tangential constraint approaches the hard Coulomb cone, ``solref = (0.002, 1)`` and
``solimp = (0.95, 0.99, 0.001)`` for a stiff, barely penetrating contact, timestep
0.5 ms. Soft contacts still creep under tangential load, so forces on the cone's edge
(the min-Ψ solutions sit on it, Φ ≈ 0) slip; robust plans (:mod:`jaxgrasp.solvers.robust`)
keep them inside.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ..numerics import bucket
from ..programs import Program
from . import import_mjx

MIN_CONTROL_N = 1e-3  # planned normal forces below this are simulated as a resting finger (see validate_rows)


@dataclass(frozen=True)
class SimOptions:
    timestep: float = 0.0005
    settle_s: float = 0.05
    ramp_s: float = 0.05
    hold_s: float = 0.2
    impratio: float = 10.0
    solref: tuple = (0.002, 1.0)
    solimp: tuple = (0.95, 0.99, 0.001)
    cone: str = "elliptic"
    tip_mass: float = 0.01
    tip_damping: float = 2.0
    pad_radius: float = 0.005
    slip_tol_mm: float = 2.0
    rot_tol_deg: float = 5.0

    @property
    def steps(self) -> int:
        return int(round((self.settle_s + self.ramp_s + self.hold_s) / self.timestep))


def fruit_xml(radius: float, mass: float, friction: float, semi_axes=None, mesh=None, pos=(0.0, 0.0, 0.0)):
    """MJCF ``(asset, body)`` of the fruit, a free body named ``fruit`` at ``pos``: a sphere of ``radius``,
    the ellipsoid of ``semi_axes``, or ``mesh`` (a :class:`~jaxgrasp.model.mesh.FruitMesh`) scaled by
    ``radius``, each with its solid inertia at ``mass``; it collides with geoms of contype 2."""
    if mesh is None:
        ax = np.full(3, radius) if semi_axes is None else np.asarray(semi_axes, float)
        inertia = 0.2 * mass * (np.sum(ax**2) - ax**2)  # a solid ellipsoid's principal moments (sphere: 0.4 m r²)
        body_inertia = f'diaginertia="{inertia[0]:.9g} {inertia[1]:.9g} {inertia[2]:.9g}"'
        geom = f'type="sphere" size="{float(radius)}"' if semi_axes is None else \
            'type="ellipsoid" size="' + " ".join(f"{a:.9g}" for a in ax) + '"'
        asset = ""
    else:
        I = mesh.inertia * mass * radius**2  # noqa: E741  the unit mesh's, per unit mass
        body_inertia = "fullinertia=\"" + " ".join(f"{v:.9g}" for v in (I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2],
                                                                      I[1, 2])) + "\""
        geom, asset = 'type="mesh" mesh="fruit"', (
            '<asset><mesh name="fruit" vertex="' + " ".join(f"{v:.9g}" for v in (mesh.vertices * radius).ravel())
            + '" face="' + " ".join(str(int(f)) for f in mesh.faces.ravel()) + '"/></asset>')
    p = np.asarray(pos, float)
    body = (f'<body name="fruit" pos="{p[0]:.9g} {p[1]:.9g} {p[2]:.9g}"><freejoint/>'
            f'<geom {geom} contype="1" conaffinity="2" friction="{float(friction)} 0.0 0.0"/>'
            f'<inertial pos="0 0 0" mass="{float(mass)}" {body_inertia}/></body>')
    return asset, body


def scene_xml(radius: float, mass: float, friction: float, contact_normals, opt: SimOptions = SimOptions(),
              centre=None, semi_axes=None, points=None, mesh=None, tips=None) -> str:
    """MJCF of one validation scene; ``contact_normals (k, 3)`` outward unit normals.

    ``centre`` (m) puts the fruit off the origin that the fingers aim at (a placement
    error): each fingertip still moves along its planned axis and starts touching the fruit.
    ``semi_axes`` (m): the fruit is that ellipsoid (geom ``ellipsoid``, its own inertia), each
    fingertip touching it at ``points (k, 3)`` and pressing along the surface normal there.
    ``mesh``: the fruit is that :class:`~jaxgrasp.model.mesh.FruitMesh` scaled to ``radius``, with the
    points as for an ellipsoid; MuJoCo collides a mesh's convex hull, so a contact in a concave
    part of the surface is simulated on the hull above it. An ellipsoid or a mesh off the aim
    point (``centre``) needs ``tips (k, 3)``: where each pad, closing along its planned axis, first
    touches it (:func:`jaxgrasp.model.layout.displaced_layout`).
    """
    n = np.asarray(contact_normals, float)
    c = np.zeros(3) if centre is None else np.asarray(centre, float)
    surface = semi_axes is not None or mesh is not None
    if surface and centre is not None and tips is None:
        raise ValueError("an ellipsoid or a mesh off the aim point needs the pads' touching positions (tips)")
    bodies = []
    for i, ni in enumerate(n):
        if tips is not None:
            pos = np.asarray(tips[i], float)
        elif surface:  # the pad's centre on the normal through the contact point
            pos = np.asarray(points[i], float) + opt.pad_radius * ni
        else:  # the point t·n on the planned axis at distance r + pad from the fruit's centre
            b = float(ni @ c)
            disc = b * b - float(c @ c) + (radius + opt.pad_radius) ** 2
            if disc <= 0:
                raise ValueError(f"finger {i + 1}'s axis misses the fruit (centre offset {np.linalg.norm(c) * 1e3:.1f} mm)")
            pos = (b + math.sqrt(disc)) * ni
        axis = -ni
        bodies.append(
            f'<body name="tip{i}" pos="{pos[0]:.9g} {pos[1]:.9g} {pos[2]:.9g}">'
            f'<joint name="slide{i}" type="slide" axis="{axis[0]:.9g} {axis[1]:.9g} {axis[2]:.9g}" '
            f'damping="{opt.tip_damping}"/>'
            f'<geom type="sphere" size="{opt.pad_radius}" mass="{opt.tip_mass}" contype="2" conaffinity="1" '
            f'friction="{friction} 0.0 0.0"/></body>')
    acts = "".join(f'<motor joint="slide{i}" gear="1"/>' for i in range(len(n)))
    asset, fruit = fruit_xml(radius, mass, friction, semi_axes, mesh, c)
    return f"""<mujoco>
  <option timestep="{opt.timestep}" gravity="0 0 0" cone="{opt.cone}" impratio="{opt.impratio}"
          integrator="implicitfast"/>
  <default><geom condim="3" solref="{opt.solref[0]} {opt.solref[1]}"
           solimp="{opt.solimp[0]} {opt.solimp[1]} {opt.solimp[2]}"/></default>
  {asset}
  <worldbody>
    {fruit}
    {''.join(bodies)}
  </worldbody>
  <actuator>{acts}</actuator>
</mujoco>"""


def batch_models(rows, opt: SimOptions, xml=None, read: bool = True):
    """Stacked MJX models and their initial data ``(mx, dx)``, leading axis len(rows).

    Each row: ``radius``, ``mass``, ``friction``, ``normals (k, 3)`` and optionally ``centre``
    (the fruit's offset from where the fingers aim, see :func:`scene_xml`), or ``semi_axes`` and
    the contact ``points (k, 3)`` of an ellipsoid. ``xml(row)`` builds
    another scene instead (the hand's, :mod:`jaxgrasp.sim.validate_hand`); its models must differ
    only in values, not in structure. Each row's model is read from its ``MjModel``
    (:func:`_stacked_like`) where it can be; ``read=False`` puts every one through ``mjx.put_model``.
    """
    import mujoco
    mjx = import_mjx()

    xml = xml or (lambda r: scene_xml(r["radius"], r["mass"], r["friction"], r["normals"], opt, centre=r.get("centre"),
                                      semi_axes=r.get("semi_axes"), points=r.get("points"), mesh=r.get("mesh"),
                                      tips=r.get("tips")))
    # Models are converted and stacked on the host, then sent to the device once: per-row
    # device arrays and a device-side stack of every leaf cost about 4x more (CPU, 256 rows).
    models = [mujoco.MjModel.from_xml_string(xml(r)) for r in rows]
    with jax.default_device(jax.devices("cpu")[0]):
        first = _hfield_free(mjx.put_model(models[0], impl="jax"))
        mx = _stacked_like(first, models) if read else None
        if mx is None:  # every model through put_model: meshes and tendon wraps, whose MJX fields it computes
            mxs = [first] + [_hfield_free(mjx.put_model(m, impl="jax")) for m in models[1:]]
            # A mesh's vertices, normals, graph and position are static metadata too: MJX reads them only in put_model,
            # to build the convex hull it collides (mesh_convex, device arrays), and to cast rays, which
            # nothing here does. Meshes of other sizes then stack, provided their hulls have one structure.
            if first.nmesh:
                hull = [jax.tree.map(np.shape, m._impl.mesh_convex) for m in mxs]
                if any(h != hull[0] for h in hull):
                    raise ValueError("the fruit mesh's convex hull has another structure at another size; "
                                     "simulate these rows in batches of one size")
                static = ("mesh_vert", "mesh_normal", "mesh_graph", "mesh_pos")
                mxs = [m.replace(**{f: np.zeros_like(getattr(m, f)) for f in static}) for m in mxs]
            mx = jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]), *mxs)
        dx0 = mjx.make_data(first, impl="jax")
    mx = jax.device_put(mx)
    # every row's initial data broadcast on the host and sent once (an eager broadcast compiles a program per leaf)
    return mx, jax.device_put(jax.tree.map(lambda a: np.broadcast_to(np.asarray(a), (len(rows),) + a.shape), dx0))


def _hfield_free(mx):
    """MJX keeps geom_rbound_hfield as static (hashed) metadata: models of different radii would
    neither stack nor share a compiled rollout with the next batch. It only bounds height-field
    collisions, and these scenes have none: one constant for every model."""
    return mx.replace(_impl=mx._impl.replace(geom_rbound_hfield=np.zeros_like(mx._impl.geom_rbound_hfield)))


def _stacked_like(first, models):
    """The MJX models of ``models`` stacked on a leading axis, read straight from each ``MjModel``
    by the names of ``first``'s leaves (``first``: ``put_model(models[0])``), or None where that
    would not be what ``put_model`` gives: a model with meshes or tendon wraps (whose MJX fields
    put_model computes), a leaf of ``first`` that is not its ``MjModel``'s field of that name,
    or a model whose static (hashed) fields differ from the first's (another structure).

    ``put_model`` converts every field to a device array and back, 15–23 ms a model on the 2-core
    CPU; read this way, a model costs about 2.5 ms, most of it its XML's compilation
    (``python -m benchmarks.mjx_throughput --models 256``).
    """
    m0 = models[0]
    if m0.nmesh or m0.nwrap:
        return None
    flat, treedef = jax.tree_util.tree_flatten_with_path(first)
    names = [tuple(k.name for k in path if k.name != "_impl") for path, _ in flat]

    def read(m, name, leaf):
        v = m
        for n in name:
            v = getattr(v, n)
        return np.asarray(v, dtype=leaf.dtype).reshape(leaf.shape)

    if not all(np.array_equal(read(m0, n, leaf), np.asarray(leaf)) for n, (_, leaf) in zip(names, flat)):
        return None
    static = {f.name: getattr(first, f.name) for f in dataclasses.fields(first)
              if f.name not in ("opt", "stat", "_impl") and not isinstance(getattr(first, f.name), jax.Array)}
    impl = first._impl
    for m in models[1:]:
        if any(hasattr(m, f) and not np.array_equal(np.asarray(getattr(m, f)), np.asarray(v)) for f, v in static.items()):
            return None
        if not (np.array_equal(m.dof_frictionloss > 0, impl.dof_hasfrictionloss)
                and np.array_equal(m.tendon_frictionloss > 0, impl.tendon_hasfrictionloss)):
            return None
    return jax.tree_util.tree_unflatten(treedef, [np.stack([read(m, n, leaf) for m in models])
                                                  for n, (_, leaf) in zip(names, flat)])


def rotation_deg(quat):
    """Rotation angle (deg) of unit quaternions ``(*, 4)``, w first."""
    return np.degrees(2 * np.arccos(np.clip(np.abs(quat[..., 0]), 0, 1)))


@functools.lru_cache(maxsize=8)
def rollout_fn(opt: SimOptions, k: int):
    """Compiled ``(models, data, ctrl (B,k), load (B,6)) -> per-row traces``, vmapped over B.

    One compiled function per timing, shared by calls and batches, and its lowering by later runs
    (:class:`~jaxgrasp.programs.Program`).
    """
    mjx = import_mjx()

    steps = opt.steps
    n_settle = int(round(opt.settle_s / opt.timestep))
    n_ramp = max(1, int(round(opt.ramp_s / opt.timestep)))

    def one(mx, dx, ctrl, load):
        dx = dx.replace(ctrl=ctrl)

        def step(dx, i):
            s = jnp.clip((i - n_settle) / n_ramp, 0.0, 1.0)
            xfrc = dx.xfrc_applied.at[1].set(s * load)
            dx = mjx.step(mx, dx.replace(xfrc_applied=xfrc))
            normal = -dx.qfrc_constraint[6:6 + k]  # slide dofs follow the fruit's 6
            return dx, (dx.qpos[:7], normal)

        dx, (qpos, normal) = jax.lax.scan(step, dx, jnp.arange(steps))
        return qpos, normal

    return Program(jax.vmap(one), "scene.rollout", (opt, k))


def validate_rows(rows, opt: SimOptions = SimOptions(), batch: int = 256, log=None):
    """Simulate each row: dicts with radius, mass, friction, normals (k, 3), fz (k,), wrench (6,).

    Returns one dict per row: held, slip_mm, rotation_deg, sim_fz (k,), fz_error (k,), peak_fz.
    """

    out = []
    if not rows:
        return out
    k = len(rows[0]["fz"])
    fn = rollout_fn(opt, k)
    # every batch padded to one of few sizes (numerics.bucket): runs of other row counts share the compiled rollout
    size = batch if len(rows) > batch else min(batch, bucket(len(rows)))
    for b0 in range(0, len(rows), batch):
        part = rows[b0:b0 + batch]
        pad = part + [part[-1]] * (size - len(part))
        mx, dx = batch_models(pad, opt)
        # Normal forces below 1 mN are simulated as a resting finger (0): vmapped MJX steps
        # produced NaN for such controls (seen with 1e-6 N and with 4.1e-4 N, a zero-wrench
        # stage's plan; 0 and 1e-3 N were fine). One NaN row also keeps the whole batch's
        # constraint solver at its iteration limit: the 1,008-row validation took 417 s, not 158 s.
        fz = np.asarray([np.asarray(r["fz"], float) for r in pad])
        ctrl = jax.device_put(np.where(fz < MIN_CONTROL_N, 0.0, fz).astype(np.float32))
        load = jax.device_put(-np.asarray([np.asarray(r["wrench"], float) for r in pad], np.float32))
        qpos, normal = jax.block_until_ready(fn(mx, dx, ctrl, load))
        qpos, normal = np.asarray(qpos), np.asarray(normal)
        for j, r in enumerate(part):
            out.append(row_outcome(qpos[j], normal[j], np.asarray(r["fz"], float), opt))
        if log:
            log(f"  validated {min(b0 + batch, len(rows))}/{len(rows)} rows")
    return out


def row_outcome(qpos, normal, planned, opt: SimOptions) -> dict:
    """One row's result from its traces: fruit ``qpos (T, 7)``, per-finger ``normal (T, k)``.

    ``held``: finite, moved less than ``slip_tol_mm`` and turned less than ``rot_tol_deg``; the
    simulated normal force is the mean over the last fifth of the rollout.
    """
    p = qpos[:, :3]
    slip = float(np.max(np.linalg.norm(p - p[0], axis=1))) * 1e3
    rot = float(rotation_deg(qpos[:, 3:7]).max())
    sim = normal[-max(1, len(normal) // 5):].mean(axis=0)
    held = bool(np.all(np.isfinite(p)) and slip < opt.slip_tol_mm and rot < opt.rot_tol_deg)
    peak = float(np.nanmax(normal)) if np.isfinite(normal).any() else math.nan
    return dict(held=held, slip_mm=slip, rotation_deg=rot, sim_fz=sim, fz_error=sim - planned, planned_fz=planned,
                peak_fz=peak)


