"""A hand description as MJCF: the same TOML drives the POE model and the simulator.

Product-of-exponentials data (space-frame screws ``S_j = (ω_j, −ω_j × q_j)`` at the zero
configuration, home pose M) map onto a MuJoCo body chain with no further parameters:

* finger j's joint ``j`` lives in a body whose frame, at zero, has the finger base's
  orientation and sits at ``q_j⊥ = ω_j × v_j`` (the point of the axis nearest the base
  origin); its hinge axis is ``ω_j``. A chain of such bodies is exactly
  ``e^{[S₁]θ₁}⋯e^{[Sₙ]θₙ} M``;
* the fingertip is a site (and a sphere of the pad radius) at M, in the last body;
* links are capsules between consecutive axis points, for collision;
* an actuator ``θ_j = c_j θ_a + o_j`` becomes a fixed tendon ``Σ c_j θ_j`` driven by a
  ``motor`` (joint torques ``τ_j = c_j e_a``, the transpose of the effort map jaxgrasp
  uses), with equality constraints enforcing the coupling, and joint ranges from the
  actuator's range.

``tests/test_hand.py`` checks that MuJoCo's forward kinematics of the generated model
match :func:`jaxgrasp.model.kinematics.fk_space` at random actuator values.
"""

from __future__ import annotations

import numpy as np

from ..model.hand import Hand


def _quat(R: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).ravel())
    return q


def _v(x) -> str:
    return " ".join(f"{float(a):.12g}" for a in np.ravel(x))


def hand_mjcf(hand: Hand, T_world_hand: np.ndarray | None = None, *, link_radius_scale: float = 0.6,
              fruit: dict | None = None, sim=None) -> str:
    """MJCF of ``hand`` placed at ``T_world_hand`` (4 × 4; the hand frame in the world/fruit frame).

    ``fruit`` (optional: ``radius``, ``mass``, ``friction``, and ``semi_axes`` or ``mesh`` for a fruit that
    is not a sphere, :func:`jaxgrasp.sim.scene.fruit_xml`) adds the fruit as a free body at
    the world origin (the first body, so ``qpos[:7]`` is the fruit's); the hand's geoms then
    take the fruit's friction, since MuJoCo uses the larger of two geoms' coefficients.
    ``sim`` (a :class:`jaxgrasp.sim.validate.SimOptions`) sets timestep, cone, impratio,
    solref and solimp; without it the defaults below. Joint ``{finger}_j{k}``, tip site
    ``{finger}_tip``, pad geom ``{finger}_pad``, links ``{finger}_link{k}``, tendon/actuator
    ``{finger}_{actuator}``.
    """
    T = np.eye(4) if T_world_hand is None else np.asarray(T_world_hand, float)
    fr = f' friction="{float(fruit["friction"]):.6g} 0 0"' if fruit is not None else ""
    bodies, tendons, equalities, actuators = [], [], [], []
    for f, name in enumerate(hand.finger_names):
        n = int(hand.joint_count[f])
        S = hand.joint_screw[f, :n]
        w, v = S[:, :3], S[:, 3:]
        q = np.cross(w, v)  # the axis point nearest the finger base's origin
        M = hand.home[f]
        pad = float(hand.pad_radius[f])
        lr = max(pad * link_radius_scale, 1e-3)
        xml = ""
        close = ""
        prev = np.zeros(3)
        for j in range(n):
            a = int(np.argmax(np.abs(hand.coupling[f][:, j])))
            c, o = float(hand.coupling[f][a, j]), float(hand.joint_offset[f, j])
            rng = sorted([c * hand.act_lower[f, a] + o, c * hand.act_upper[f, a] + o])
            nxt = q[j + 1] if j + 1 < n else M[:3, 3]
            seg = nxt - q[j]
            link = (f'<geom name="{name}_link{j + 1}" type="capsule" fromto="0 0 0 {_v(seg)}" size="{lr:.6g}" '
                    f'contype="2" conaffinity="1" mass="0.005"{fr}/>' if np.linalg.norm(seg) > 1e-9 else "")
            xml += (f'<body name="{name}_l{j + 1}" pos="{_v(q[j] - prev)}">'
                    f'<joint name="{name}_j{j + 1}" type="hinge" axis="{_v(w[j])}" range="{rng[0]:.9g} {rng[1]:.9g}" '
                    f'damping="0.01"/>{link}')
            close += "</body>"
            prev = q[j]
        tip = M[:3, 3] - prev
        xml += (f'<site name="{name}_tip" pos="{_v(tip)}" quat="{_v(_quat(M[:3, :3]))}" size="{max(pad, 1e-3):.6g}"/>'
                + (f'<geom name="{name}_pad" type="sphere" pos="{_v(tip)}" size="{pad:.6g}" contype="2" '
                   f'conaffinity="1" mass="0.002"{fr}/>' if pad > 0 else ""))
        base = hand.finger_base[f]
        bodies.append(f'<body name="{name}_base" pos="{_v(base[:3, 3])}" quat="{_v(_quat(base[:3, :3]))}">'
                      + xml + close + "</body>")
        for ai, aname in enumerate(hand.actuator_names[f]):
            joints = [j for j in range(n) if abs(hand.coupling[f][ai, j]) > 0]
            if not joints:
                continue
            coefs = [float(hand.coupling[f][ai, j]) for j in joints]
            tendons.append(f'<fixed name="{name}_{aname}">' + "".join(
                f'<joint joint="{name}_j{j + 1}" coef="{c:.9g}"/>' for j, c in zip(joints, coefs)) + "</fixed>")
            d, cd = joints[0], coefs[0]
            od = float(hand.joint_offset[f, d])
            for j, c in zip(joints[1:], coefs[1:]):
                r = c / cd  # θ_j = r θ_d + (o_j − r o_d)
                oj = float(hand.joint_offset[f, j])
                equalities.append(f'<joint joint1="{name}_j{j + 1}" joint2="{name}_j{d + 1}" '
                                  f'polycoef="{oj - r * od:.9g} {r:.9g} 0 0 0" solref="0.001 1" solimp="0.99 0.999 0.0001"/>')
            lim = float(hand.effort_limit[f, ai])
            ctrl = f' ctrllimited="true" ctrlrange="{-lim:.6g} {lim:.6g}"' if np.isfinite(lim) else ""
            actuators.append(f'<motor name="{name}_{aname}" tendon="{name}_{aname}"{ctrl}/>')
    asset, fruit_body = "", ""
    if fruit is not None:
        from .scene import fruit_xml

        asset, fruit_body = fruit_xml(fruit["radius"], fruit["mass"], fruit["friction"], fruit.get("semi_axes"),
                                      fruit.get("mesh"))
    ts, cone, imp = (sim.timestep, sim.cone, sim.impratio) if sim is not None else (0.0005, "elliptic", 10.0)
    sr, si = (sim.solref, sim.solimp) if sim is not None else ((0.002, 1.0), (0.95, 0.99, 0.001))
    return f"""<mujoco model="{hand.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{ts:g}" gravity="0 0 0" cone="{cone}" impratio="{imp:g}" integrator="implicitfast"/>
  <default><geom condim="3" solref="{_v(sr)}" solimp="{_v(si)}"/></default>
  {asset}
  <worldbody>
    {fruit_body}
    <body name="hand" pos="{_v(T[:3, 3])}" quat="{_v(_quat(T[:3, :3]))}">{''.join(bodies)}</body>
  </worldbody>
  <tendon>{''.join(tendons)}</tendon>
  <equality>{''.join(equalities)}</equality>
  <actuator>{''.join(actuators)}</actuator>
</mujoco>"""
