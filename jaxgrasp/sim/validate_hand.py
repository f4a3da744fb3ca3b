"""Hand-in-the-loop validation: the plan's own hand, as MJCF, posed by IK and driven by efforts.

When the run's configuration has a ``[hand]``, ``jaxgrasp validate`` simulates the hand
rather than free fingertips: one hand description drives the POE model that planned the
forces and the simulator that checks them (:func:`jaxgrasp.sim.hand_mjcf.hand_mjcf`).

Per row of ``forces.csv``:

1. the fruit (radius, mass, friction of the row; its shape, :func:`jaxgrasp.sim.scene.fruit_xml`)
   is a free body at the origin and the hand sits at the configuration's pose ``T_OH``;
2. each contact finger is posed by the same IK that built the effort maps
   (:func:`jaxgrasp.model.hand.layout_postures`): its pad touches the fruit at the planned
   point. Fingers that hold no contact stay at the bottom of their actuator ranges;
3. each actuator's tendon motor is driven by the planned effort ``e_i = A_i f_i``, with
   ``A_i`` the effort map at that posture and ``f_i`` the planned force in its contact
   frame. Nothing else holds the fingers: the
   contact forces that result are the physics' answer to the plan's efforts;
4. the stage wrench is ramped in on the fruit through ``xfrc_applied``, as in the
   fingertip scene (:mod:`jaxgrasp.sim.scene`).

The simulated normal force of finger i sums the normal forces of every contact between
the fruit and that finger's geoms (pad and links); a link touching the fruit at the start
makes the row an error (the IK posture would push the fruit before any force is applied).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..model.kinematics import rpy_matrix
from ..numerics import bucket
from ..programs import Program
from . import import_mjx
from .scene import SimOptions, batch_models, row_outcome


class HandSetup:
    """The hand, its pose in the fruit frame and the contact fingers of a run's configuration."""

    def __init__(self, source: dict):
        from ..model.hand import load_hand
        from ..pipeline.config import parse_config

        cfg = parse_config(source)
        if cfg.hand is None:
            raise ValueError("the configuration has no [hand]")
        self.hand = load_hand(cfg.hand.model, **dict(cfg.hand.parameters))
        self.fingers = tuple(cfg.hand.fingers)
        self.index = [self.hand.finger_index(f) for f in self.fingers]
        T = np.eye(4)
        T[:3, :3] = rpy_matrix(np.deg2rad(cfg.hand.rpy_deg))
        T[:3, 3] = cfg.hand.position
        self.pose = T
        import mujoco

        from .hand_mjcf import hand_mjcf

        m = mujoco.MjModel.from_xml_string(hand_mjcf(self.hand, T, fruit=dict(radius=0.03, mass=0.1, friction=0.5)))
        self.fruit_geom = int(np.flatnonzero(m.geom_bodyid == mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "fruit"))[0])
        # geom -> contact index (the finger holding contact i), -1 for the fruit and idle fingers
        owner = -np.ones(m.ngeom, int)
        for i, f in enumerate(self.fingers):
            for g in range(m.ngeom):
                name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
                if name.startswith(f + "_"):
                    owner[g] = i
        self.geom_owner = owner
        self.link_geoms = np.array([g for g in range(m.ngeom)
                                    if "_link" in (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "")])
        self.nq, self.nu = m.nq, m.nu
        # qpos address of each finger's joints, and ctrl index of each (finger, actuator)
        self.qadr = {}
        self.ctrl_index = {}
        for f, name in enumerate(self.hand.finger_names):
            n = int(self.hand.joint_count[f])
            self.qadr[f] = [int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{name}_j{j + 1}")])
                            for j in range(n)]
            for a, an in enumerate(self.hand.actuator_names[f]):
                u = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{name}_{an}")
                if u >= 0:
                    self.ctrl_index[(f, a)] = u

    def xml(self, row, opt: SimOptions) -> str:
        from .hand_mjcf import hand_mjcf

        return hand_mjcf(self.hand, self.pose, sim=opt,
                         fruit=dict(radius=row["radius"], mass=row["mass"], friction=row["friction"],
                                    semi_axes=row.get("semi_axes"), mesh=row.get("mesh")))


def prepare_rows(setup: HandSetup, rows, opt: SimOptions):
    """Postures and efforts for validation rows (from :func:`jaxgrasp.sim.validate.rows_from_table`,
    which also carry ``lat``, ``lon`` (rad) and ``F (k, 3)`` in the fruit frame).

    Adds ``qpos0 (nq,)`` and ``ctrl (nu,)`` to each row; returns ``{row index: error}`` for rows
    that cannot be simulated (a finger that cannot reach its point).
    """
    from ..model.contact import contact_frame
    from ..model.hand import finger_effort_map, layout_postures

    hand = setup.hand
    errors = {}
    if not rows:
        return errors
    lat = np.array([r["lat"] for r in rows])
    lon = np.array([r["lon"] for r in rows])
    radius = np.array([r["radius"] for r in rows])
    surface = "frames" in rows[0]  # a fruit that is not a sphere: its rows' points and frames (rows_from_table)
    frames = (np.array([r["frames"] for r in rows]) if surface else
              np.asarray(contact_frame(jnp.asarray(lat), jnp.asarray(lon))))  # (R, k, 3, 3) R_OC
    points = np.array([r["points"] for r in rows]) if surface else np.zeros(frames.shape[:-1])
    F = np.array([r["F"] for r in rows])  # (R, k, 3) fruit frame
    f = np.einsum("rkji,rkj->rki", frames, F)  # contact frames
    qpos = np.zeros((len(rows), setup.nq))
    qpos[:, 3] = 1.0  # the fruit's quaternion
    ctrl = np.zeros((len(rows), setup.nu))
    for fi in range(len(hand.finger_names)):  # idle fingers open: bottom of their ranges
        if fi not in setup.index:
            th = np.asarray(hand.joint_angles(fi, jnp.asarray(hand.act_lower[fi])))
            qpos[:, setup.qadr[fi]] = th[: len(setup.qadr[fi])]
    # The planner's own IK (jaxgrasp.model.hand.layout_postures), over every row at once.
    acts, errs, oks, rots = (np.asarray(v) for v in jax.vmap(
        lambda r_, a_, b_, p_, R_: layout_postures(hand, setup.fingers, setup.pose, r_, a_, b_,
                                                   (p_, R_) if surface else None))(
        jnp.asarray(radius), jnp.asarray(lat), jnp.asarray(lon), jnp.asarray(points), jnp.asarray(frames)))
    for i, fi in enumerate(setup.index):
        act, err, ok = acts[:, i], errs[:, i], oks[:, i]
        A = np.asarray(jax.vmap(lambda a_, R_, c_: finger_effort_map(hand, fi, a_, R_, c_))(  # noqa: B023
            jnp.asarray(act), jnp.asarray(rots[:, i]), jnp.asarray(frames[:, i])))  # (R, a, 3)
        e = np.einsum("raj,rj->ra", A, f[:, i])
        th = np.asarray(hand.joint_angles(fi, jnp.asarray(act)))
        qpos[:, setup.qadr[fi]] = th[:, : len(setup.qadr[fi])]
        for a in range(act.shape[1]):
            if (fi, a) in setup.ctrl_index:
                ctrl[:, setup.ctrl_index[(fi, a)]] = e[:, a]
        for r in np.flatnonzero(~ok):
            errors.setdefault(int(r), []).append(f"{setup.fingers[i]} cannot reach contact {i + 1} "
                                                 f"({1e3 * float(err[r]):.1f} mm short)")
    for j, r in enumerate(rows):
        r["qpos0"], r["ctrl"], r["fz_cmd"] = qpos[j], ctrl[j], f[j, :, 2]
    _check_links(setup, rows, opt, errors)
    return {r: "; ".join(v) for r, v in errors.items()}


def _check_links(setup: HandSetup, rows, opt, errors, tol_m: float = 5e-4):
    """A link (not a pad) inside the fruit at the start posture makes the row an error."""
    import mujoco

    for j, r in enumerate(rows):
        if j in errors:
            continue
        m = mujoco.MjModel.from_xml_string(setup.xml(r, opt))
        d = mujoco.MjData(m)
        d.qpos[:] = r["qpos0"]
        mujoco.mj_forward(m, d)
        for c in d.contact[: d.ncon]:
            g = int(c.geom1) if int(c.geom2) == setup.fruit_geom else int(c.geom2)
            if g in setup.link_geoms and c.dist < -tol_m:
                name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
                errors.setdefault(j, []).append(f"link {name} starts {1e3 * -c.dist:.1f} mm inside the fruit")
                break


def rollout_fn(opt: SimOptions, setup: HandSetup, k: int):
    """Compiled ``(models, data, ctrl (B, nu), load (B, 6)) -> (fruit qpos (B, T, 7), normal (B, T, k))``.

    One compiled function per timing and hand structure, and its lowering shared by later runs
    (:class:`~jaxgrasp.programs.Program`).
    """
    return _rollout_fn(opt, tuple(int(g) for g in setup.geom_owner), setup.fruit_geom, k)


@functools.lru_cache(maxsize=8)
def _rollout_fn(opt: SimOptions, geom_owner: tuple, fruit: int, k: int):
    mjx = import_mjx()

    steps = opt.steps
    # Efforts and load ramp in together over settle + ramp: G f = w is linear, so at every
    # instant the fingers command s·f against s·w, an equilibrium inside every cone. (The
    # fingertip scene squeezes first, since its normals alone balance; a hand's planned
    # efforts carry the tangential forces too, which without their load would throw the fruit.)
    n_ramp = max(1, int(round((opt.settle_s + opt.ramp_s) / opt.timestep)))
    owner = jnp.asarray(np.array(geom_owner))

    def one(mx, dx, ctrl, load):
        addr = np.asarray(dx._impl.contact.efc_address)

        def step(dx, i):
            s = jnp.clip((i + 1) / n_ramp, 0.0, 1.0)
            dx = mjx.step(mx, dx.replace(ctrl=s * ctrl, xfrc_applied=dx.xfrc_applied.at[1].set(s * load)))
            c = dx._impl.contact
            fn = jnp.where(addr >= 0, dx._impl.efc_force[np.maximum(addr, 0)], 0.0)  # elliptic: row 0 is normal
            g0, g1 = c.geom[:, 0], c.geom[:, 1]
            other = jnp.where(g0 == fruit, g1, g0)
            who = jnp.where((g0 == fruit) | (g1 == fruit), owner[other], -1)
            normal = jax.ops.segment_sum(jnp.where(who >= 0, fn, 0.0), jnp.maximum(who, 0), num_segments=k)
            return dx, (dx.qpos[:7], normal)

        dx, (qpos, normal) = jax.lax.scan(step, dx, jnp.arange(steps))
        return qpos, normal

    return Program(jax.vmap(one), "hand.rollout", (opt, geom_owner, fruit, k))


def validate_rows(setup: HandSetup, rows, opt: SimOptions, batch: int = 64, log=None):
    """Like :func:`jaxgrasp.sim.scene.validate_rows`, with the hand: rows need ``qpos0``, ``ctrl``."""
    out = []
    if not rows:
        return out
    k = len(setup.fingers)
    fn = rollout_fn(opt, setup, k)
    # every batch padded to one of few sizes (numerics.bucket): runs of other row counts share the compiled rollout
    size = batch if len(rows) > batch else min(batch, bucket(len(rows)))
    for b0 in range(0, len(rows), batch):
        part = rows[b0:b0 + batch]
        pad = part + [part[-1]] * (size - len(part))
        mx, dx = batch_models(pad, opt, xml=lambda r: setup.xml(r, opt))
        dx = dx.replace(qpos=jnp.asarray(np.array([r["qpos0"] for r in pad]), dx.qpos.dtype))
        ctrl = jnp.asarray(np.array([r["ctrl"] for r in pad]), jnp.float32)
        load = -jnp.asarray([np.asarray(r["wrench"], float) for r in pad], jnp.float32)
        qpos, normal = jax.block_until_ready(fn(mx, dx, ctrl, load))
        qpos, normal = np.asarray(qpos), np.asarray(normal)
        for j, r in enumerate(part):
            out.append(row_outcome(qpos[j], normal[j], np.asarray(r["fz_cmd"]), opt))
        if log:
            log(f"  validated {min(b0 + batch, len(rows))}/{len(rows)} rows (hand)")
    return out
