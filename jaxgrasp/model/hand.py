"""Hand descriptions (data, loaded from TOML) and batched inverse kinematics.

A hand file lists fingers and actuators. Per finger: its base pose in the hand
frame, joint axes ω and axis points q (space = finger-base frame, zero
configuration, SPEC §2), the home fingertip transform M (pad centre), the pad
radius, and how each joint follows an actuator (``θ_j = c_j θ_a + offset_j``).
Per actuator: its range (rad), effort limit (N·m) and hardware channel. Any number
may be an arithmetic expression over the file's ``[parameters]`` table (used for the
seed hand's link lengths), and parameters can be overridden at load time.

Arrays are padded to the largest finger so that every finger shares one shape
(``n_joints`` joints, ``n_act`` actuators): padding joints have zero screws (their
exponential is the identity) and padding actuators a zero range and infinite limit.
"""

from __future__ import annotations

import ast
import functools
import math
import operator
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..numerics import HIGHEST, mm, solve_small
from .contact import contact_frame, contact_normal
from .kinematics import (
    actuator_efforts,
    fk_space,
    inverse_transform,
    joint_torques,
    make_transform,
    point_jacobian,
    revolute_screw,
    space_jacobian,
)

SHIPPED_HANDS = ("seed_three_finger", "rh56dfx")

_OPS = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv,
        ast.USub: operator.neg, ast.UAdd: operator.pos, ast.Pow: operator.pow}


def _eval_number(value, params: dict, field: str) -> float:
    """A float, int, or an arithmetic expression string over ``params``."""
    if isinstance(value, bool):
        raise ValueError(f"{field} = {value!r}: must be a number")
    if isinstance(value, (int, float)):
        return float(value)
    if not isinstance(value, str):
        raise ValueError(f"{field} = {value!r}: must be a number or an expression string")

    def ev(node):
        if isinstance(node, ast.Expression):
            return ev(node.body)
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)):
            return float(node.value)
        if isinstance(node, ast.Name):
            if node.id in params:
                return float(params[node.id])
            if node.id == "pi":
                return math.pi
            raise ValueError(f"{field} = {value!r}: unknown parameter {node.id!r} (known: {sorted(params)})")
        if isinstance(node, ast.BinOp) and type(node.op) in _OPS:
            return _OPS[type(node.op)](ev(node.left), ev(node.right))
        if isinstance(node, ast.UnaryOp) and type(node.op) in _OPS:
            return _OPS[type(node.op)](ev(node.operand))
        raise ValueError(f"{field} = {value!r}: only numbers, parameters and + - * / ** are allowed")

    try:
        tree = ast.parse(value, mode="eval")
    except SyntaxError as e:
        raise ValueError(f"{field} = {value!r}: not a valid expression ({e.msg})") from None
    return ev(tree)


def _vector(value, n: int, params, field: str) -> np.ndarray:
    if not isinstance(value, list) or len(value) != n:
        raise ValueError(f"{field} = {value!r}: must be a list of {n} numbers")
    out = np.array([_eval_number(v, params, f"{field}[{i}]") for i, v in enumerate(value)])
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{field} = {value!r}: must be finite")
    return out


def _rotation(value, params, field: str) -> np.ndarray:
    if not isinstance(value, list) or len(value) != 3:
        raise ValueError(f"{field}: must be a 3 × 3 rotation matrix given as 3 rows")
    R = np.stack([_vector(row, 3, params, f"{field}[{i}]") for i, row in enumerate(value)])
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
        raise ValueError(f"{field} = {R.tolist()}: must be a proper rotation (RᵀR = I to 1e-5, det = +1)")
    return R


@dataclass(frozen=True, eq=False)
class Hand:
    """A hand as padded NumPy arrays (static data; hashable by identity).

    Attributes (F fingers, n joints, a actuators per finger, after padding):
      finger_names: ``(F,)`` names.
      finger_base: ``(F, 4, 4)`` base pose of each finger in the hand frame.
      joint_screw: ``(F, n, 6)`` screws in the finger-base frame.
      joint_count: ``(F,)`` real joints per finger.
      home: ``(F, 4, 4)`` pad-centre pose at zero in the finger-base frame.
      pad_radius: ``(F,)`` m.
      coupling: ``(F, a, n)`` ``∂θ_j/∂θ_a``; joint_offset ``(F, n)``.
      act_lower, act_upper: ``(F, a)`` actuator ranges (rad).
      effort_limit: ``(F, a)`` N·m (inf on padding).
      actuator_names: per finger, its actuators' names; actuator_channel likewise.
    """

    name: str
    finger_names: tuple
    finger_base: np.ndarray
    joint_screw: np.ndarray
    joint_count: np.ndarray
    home: np.ndarray
    pad_radius: np.ndarray
    coupling: np.ndarray
    joint_offset: np.ndarray
    act_lower: np.ndarray
    act_upper: np.ndarray
    effort_limit: np.ndarray
    actuator_names: tuple
    actuator_channel: tuple
    source: str = ""

    def finger_index(self, name: str) -> int:
        if name not in self.finger_names:
            raise ValueError(f"hand finger {name!r}: unknown; allowed: {list(self.finger_names)}")
        return self.finger_names.index(name)

    def joint_angles(self, finger: int, act) -> jnp.ndarray:
        """Joint angles ``(*, n)`` of ``finger`` from its actuator values ``(*, a)``."""
        return jnp.einsum("...a,an->...n", act, self.coupling[finger], precision=HIGHEST) + self.joint_offset[finger]


def _parse_hand(data: dict, overrides: dict | None, origin: str) -> Hand:
    known_top = {"name", "description", "source", "frame", "parameters", "fingers", "actuators"}
    for key in data:
        if key not in known_top:
            raise ValueError(f"hand file {origin}: unknown key {key!r}; allowed: {sorted(known_top)}")
    params = dict(data.get("parameters", {}))
    for k, v in (overrides or {}).items():
        if k not in params:
            raise ValueError(f"hand parameter {k!r}: unknown; the file defines {sorted(params)}")
        params[k] = v
    for k, v in params.items():
        params[k] = _eval_number(v, {}, f"parameters.{k}")
        if params[k] <= 0 and k.startswith("L"):
            raise ValueError(f"parameters.{k} = {params[k]}: link lengths must be > 0 (m)")

    acts = data.get("actuators")
    if not isinstance(acts, list) or not acts:
        raise ValueError(f"hand file {origin}: needs at least one [[actuators]] table")
    act_by_name = {}
    for i, a in enumerate(acts):
        field = f"actuators[{i}]"
        for key in ("name", "lower", "upper", "effort_limit"):
            if key not in a:
                raise ValueError(f"{field}: missing key {key!r}")
        lo = _eval_number(a["lower"], params, f"{field}.lower")
        hi = _eval_number(a["upper"], params, f"{field}.upper")
        if not lo < hi:
            raise ValueError(f"{field} ({a['name']}): lower = {lo} must be < upper = {hi} (rad)")
        lim = _eval_number(a["effort_limit"], params, f"{field}.effort_limit")
        if not lim > 0:
            raise ValueError(f"{field}.effort_limit = {lim}: must be > 0 (N·m)")
        act_by_name[a["name"]] = (lo, hi, lim, int(a.get("channel", -1)))

    fingers = data.get("fingers")
    if not isinstance(fingers, list) or len(fingers) < 2:
        raise ValueError(f"hand file {origin}: needs at least two [[fingers]] tables")
    parsed = []
    for i, f in enumerate(fingers):
        field = f"fingers[{i}]"
        for key in ("name", "joint_axes", "joint_points", "home_rot", "home_pos", "actuators",
                    "joint_actuator", "joint_coeff"):
            if key not in f:
                raise ValueError(f"{field}: missing key {key!r}")
        n = len(f["joint_axes"])
        if n < 1 or len(f["joint_points"]) != n:
            raise ValueError(f"{field}.joint_points: needs one point per joint axis ({n})")
        axes = np.stack([_vector(v, 3, params, f"{field}.joint_axes[{j}]") for j, v in enumerate(f["joint_axes"])])
        norms = np.linalg.norm(axes, axis=1)
        for j, nrm in enumerate(norms):
            if abs(nrm - 1.0) > 1e-5:
                raise ValueError(f"{field}.joint_axes[{j}] = {axes[j].tolist()}: norm {nrm:.6g}, must be a unit vector (|ω| = 1 ± 1e-5)")
        axes = axes / norms[:, None]
        points = np.stack([_vector(v, 3, params, f"{field}.joint_points[{j}]") for j, v in enumerate(f["joint_points"])])
        base_rot = _rotation(f.get("base_rot", [[1, 0, 0], [0, 1, 0], [0, 0, 1]]), params, f"{field}.base_rot")
        base_pos = _vector(f.get("base_pos", [0, 0, 0]), 3, params, f"{field}.base_pos")
        home_rot = _rotation(f["home_rot"], params, f"{field}.home_rot")
        home_pos = _vector(f["home_pos"], 3, params, f"{field}.home_pos")
        names = list(f["actuators"])
        for a in names:
            if a not in act_by_name:
                raise ValueError(f"{field}.actuators: unknown actuator {a!r}; declared: {sorted(act_by_name)}")
        ja = list(f["joint_actuator"])
        jc = [_eval_number(v, params, f"{field}.joint_coeff[{j}]") for j, v in enumerate(f["joint_coeff"])]
        jo = [_eval_number(v, params, f"{field}.joint_offset[{j}]") for j, v in enumerate(f.get("joint_offset", [0.0] * n))]
        if not (len(ja) == len(jc) == len(jo) == n):
            raise ValueError(f"{field}: joint_actuator, joint_coeff and joint_offset need {n} entries each")
        for j, a in enumerate(ja):
            if not (isinstance(a, int) and 0 <= a < len(names)):
                raise ValueError(f"{field}.joint_actuator[{j}] = {a!r}: must index its actuators (0..{len(names) - 1})")
        pad = _eval_number(f.get("pad_radius", 0.0), params, f"{field}.pad_radius")
        if pad < 0:
            raise ValueError(f"{field}.pad_radius = {pad}: must be >= 0 (m)")
        parsed.append(dict(name=f["name"], axes=axes, points=points, base=(base_rot, base_pos),
                           home=(home_rot, home_pos), act=names, ja=ja, jc=jc, jo=jo, pad=pad))

    F = len(parsed)
    n_max = max(len(p["axes"]) for p in parsed)
    a_max = max(len(p["act"]) for p in parsed)
    screw = np.zeros((F, n_max, 6))
    coupling = np.zeros((F, a_max, n_max))
    offset = np.zeros((F, n_max))
    lo = np.zeros((F, a_max))
    hi = np.zeros((F, a_max))
    lim = np.full((F, a_max), np.inf)
    base = np.zeros((F, 4, 4))
    home = np.zeros((F, 4, 4))
    for fi, p in enumerate(parsed):
        n = len(p["axes"])
        screw[fi, :n] = np.asarray(revolute_screw(jnp.asarray(p["axes"]), jnp.asarray(p["points"])))
        for j in range(n):
            coupling[fi, p["ja"][j], j] = p["jc"][j]
            offset[fi, j] = p["jo"][j]
        for ai, a in enumerate(p["act"]):
            lo[fi, ai], hi[fi, ai], lim[fi, ai], _ = act_by_name[a]
        base[fi] = np.asarray(make_transform(jnp.asarray(p["base"][0]), jnp.asarray(p["base"][1])))
        home[fi] = np.asarray(make_transform(jnp.asarray(p["home"][0]), jnp.asarray(p["home"][1])))
    return Hand(
        name=str(data.get("name", origin)),
        finger_names=tuple(p["name"] for p in parsed),
        finger_base=base, joint_screw=screw,
        joint_count=np.array([len(p["axes"]) for p in parsed]),
        home=home, pad_radius=np.array([p["pad"] for p in parsed]),
        coupling=coupling, joint_offset=offset, act_lower=lo, act_upper=hi, effort_limit=lim,
        actuator_names=tuple(tuple(p["act"]) for p in parsed),
        actuator_channel=tuple(tuple(act_by_name[a][3] for a in p["act"]) for p in parsed),
        source=str(data.get("source", "")),
    )


def load_hand(model: str | Path, **parameters) -> Hand:
    """Load a shipped hand by name (:data:`SHIPPED_HANDS`) or a hand TOML file by path.

    Keyword arguments override the file's ``[parameters]`` (e.g. ``L2=0.05``).
    """
    model = str(model)
    if model in SHIPPED_HANDS:
        text = resources.files("jaxgrasp.hands").joinpath(f"{model}.toml").read_text()
        origin = model
    else:
        path = Path(model)
        if not path.is_file():
            raise ValueError(f"hand.model = {model!r}: neither a shipped hand {list(SHIPPED_HANDS)} nor a file")
        text, origin = path.read_text(), str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"hand file {origin}: not valid TOML ({e})") from None
    return _parse_hand(data, parameters, origin)


# --------------------------------------------------------------------------- IK


def pad_position(hand: Hand, finger: int, act: jnp.ndarray) -> jnp.ndarray:
    """Pad-centre position in the finger-base frame for actuator values ``(*, a)``."""
    theta = hand.joint_angles(finger, act)
    T = fk_space(jnp.asarray(hand.joint_screw[finger]), jnp.asarray(hand.home[finger]), theta)
    return T[..., :3, 3]


def _ik_one(screws, C, offset, lo, hi, M, target, starts, iters: int, damping: float):
    """Projected damped least squares from several starts; returns best (act, err).

    The finger's data are arguments, not constants, so that one compiled IK serves every
    finger of a hand (fingers are padded to one shape)."""

    def residual(x):
        theta = mm(x, C) + offset
        T = fk_space(screws, M, theta)
        return target - T[:3, 3], theta, T[:3, 3]

    def step(x, _):
        e, theta, p = residual(x)
        J = mm(point_jacobian(space_jacobian(screws, theta), p), C.T)  # (3, a)
        dx = mm(J.T, solve_small(mm(J, J.T) + damping**2 * jnp.eye(3), e))
        return jnp.clip(x + dx, lo, hi), None

    def solve(x0):
        x, _ = jax.lax.scan(step, x0, None, length=iters)
        return x, jnp.linalg.norm(residual(x)[0])

    xs, errs = jax.vmap(solve)(starts)
    best = jnp.argmin(errs)
    return xs[best], errs[best]


@functools.partial(jax.jit, static_argnames=("iters", "damping"))
def _ik_batch(screws, C, offset, lo, hi, M, targets, starts, iters: int, damping: float):
    return jax.vmap(lambda t: _ik_one(screws, C, offset, lo, hi, M, t, starts, iters, damping))(targets)


def inverse_kinematics(hand: Hand, finger: int, target_base: jnp.ndarray, iters: int = 60,
                       damping: float = 1e-3, num_starts: int = 8, tol: float = 1e-4):
    """Actuator values that put ``finger``'s pad centre on ``target_base`` (finger-base frame).

    Batched over ``target_base (*, 3)``. Damped least squares in actuator space with
    the coupling and actuator ranges enforced (projection after every step), from
    ``num_starts`` starts spread over the range; the best is kept.

    Returns:
      ``(act (*, a), error (*), reachable (*))``: the error is the remaining distance
      (m); ``reachable`` is ``error <= tol``. An unreachable point is reported as
      such rather than as a wrong posture.
    """
    a = hand.act_lower.shape[1]
    lo, hi = hand.act_lower[finger], hand.act_upper[finger]
    fr = (np.arange(num_starts) + 0.5) / num_starts
    # Spread starts over the range, each actuator with a different permutation.
    starts = np.stack([lo[i] + (hi[i] - lo[i]) * np.roll(fr, 3 * i) for i in range(a)], axis=-1)
    target = jnp.asarray(target_base)
    flat = target.reshape(-1, 3)
    f = finger
    act, err = _ik_batch(jnp.asarray(hand.joint_screw[f]), jnp.asarray(hand.coupling[f]), jnp.asarray(hand.joint_offset[f]),
                         jnp.asarray(hand.act_lower[f]), jnp.asarray(hand.act_upper[f]), jnp.asarray(hand.home[f]),
                         flat, jnp.asarray(starts, flat.dtype), iters=iters, damping=damping)
    batch = target.shape[:-1]
    err = err.reshape(batch)
    return act.reshape(batch + (a,)), err, err <= tol


def finger_effort_map(hand: Hand, finger: int, act: jnp.ndarray, rot_base_fruit: jnp.ndarray,
                      contact_frame_fruit: jnp.ndarray) -> jnp.ndarray:
    """Linear map from a contact force in its contact frame to actuator efforts.

    ``e = A f`` with ``A (*, a, 3)``: the force the finger applies (rotated from the
    contact frame to the fruit frame, then to the finger-base frame) held by the
    joint torques ``τ = J_sᵀ (p × F, F)``, summed onto actuators by virtual work
    (SPEC §2). ``rot_base_fruit (*, 3, 3)`` is ``R_BO``.

    ``p`` is the contact point, on the pad's surface one pad radius from its centre along
    the contact normal (z of the contact frame, into the fruit). A tangential force there
    has a moment ρ f_t about the pad centre; taken at the centre, that moment would be
    missing from the efforts and a finger with a redundant joint would roll its pad on the
    fruit (seen in the hand-in-the-loop validation).
    """
    f = finger
    return _effort_map(jnp.asarray(hand.joint_screw[f]), jnp.asarray(hand.home[f]), jnp.asarray(hand.coupling[f]),
                       jnp.asarray(hand.joint_offset[f]), jnp.asarray(hand.pad_radius[f]), jnp.asarray(act),
                       jnp.asarray(rot_base_fruit), jnp.asarray(contact_frame_fruit))


@jax.jit
def _effort_map(screws, M, C, offset, pad, act, rot_base_fruit, contact_frame_fruit):
    theta = mm(act, C) + offset
    T = fk_space(screws, M, theta)
    J = space_jacobian(screws, theta)
    R = mm(rot_base_fruit, contact_frame_fruit)  # contact frame -> finger base
    p = T[..., :3, 3] + pad * R[..., :, 2]

    def effort(col):
        return actuator_efforts(joint_torques(J, p, col), C)

    cols = [effort(R[..., :, c]) for c in range(3)]
    return jnp.stack(cols, axis=-1)


def layout_postures(hand: Hand, fingers, hand_pose, radius, lat, lon, layout=None, **ik_kwargs):
    """IK postures of contact layouts grasped by ``hand`` (see :func:`layout_effort_maps`).

    Batched: ``radius (*)``, ``lat, lon (*, k)``. Returns ``(act (*, k, a), ik_error (*, k),
    reachable (*, k), rot_base_fruit (k, 3, 3))``: finger i's actuator values that put its pad
    centre at ``p_i + ρ_i n_i``, and ``R_BO``. ``layout``: the points and frames ``(pos (*, k, 3),
    R_OC (*, k, 3, 3))`` of a fruit that is not a sphere (:func:`jaxgrasp.model.layout.surface_layout`;
    default the sphere of ``radius``).
    """
    idx = [hand.finger_index(f) for f in fingers]
    if layout is None:
        n = contact_normal(jnp.asarray(lat, dtype=float), jnp.asarray(lon, dtype=float))  # (*, k, 3)
        pos = jnp.asarray(radius, dtype=n.dtype)[..., None, None] * n
    else:
        pos, n = jnp.asarray(layout[0], dtype=float), -jnp.asarray(layout[1], dtype=float)[..., 2]
    T_HO = inverse_transform(jnp.asarray(hand_pose, dtype=float))
    acts, errs, oks, rots = [], [], [], []
    for i, fi in enumerate(idx):
        pad_centre_O = pos[..., i, :] + hand.pad_radius[fi] * n[..., i, :]
        T_BO = mm(inverse_transform(jnp.asarray(hand.finger_base[fi])), T_HO)
        target_B = pad_centre_O @ T_BO[:3, :3].T + T_BO[:3, 3]
        act, err, ok = inverse_kinematics(hand, fi, target_B, **ik_kwargs)
        acts.append(act)
        errs.append(err)
        oks.append(ok)
        rots.append(T_BO[:3, :3])
    return jnp.stack(acts, -2), jnp.stack(errs, -1), jnp.stack(oks, -1), jnp.stack(rots)


def layout_effort_maps(hand: Hand, fingers, hand_pose, radius, lat, lon, layout=None, **ik_kwargs):
    """Effort maps of a fixed contact layout grasped by ``hand``.

    Args:
      hand: the hand.
      fingers: k finger names, one per contact.
      hand_pose: ``(4, 4)`` pose of the hand frame in the fruit frame, ``T_OH``.
      radius, lat, lon: the fruit radius ``(*)`` and contact coordinates ``(*, k)`` (rad).

    The pad centre of finger i must sit at ``p_i + ρ_i n_i`` (the pad of radius ρ_i
    touching the fruit at ``p_i``). Returns ``(effort_map (*, k, a, 3), effort_limit
    (*, k, a), ik_error (*, k), reachable (*, k))`` with ``e = effort_map[i] @ f_i`` for a
    contact force in contact frame i. ``layout``: as for :func:`layout_postures`.
    """
    idx = [hand.finger_index(f) for f in fingers]
    frames = (contact_frame(jnp.asarray(lat, dtype=float), jnp.asarray(lon, dtype=float)) if layout is None
              else jnp.asarray(layout[1], dtype=float))  # (*, k, 3, 3)
    act, errs, oks, rots = layout_postures(hand, fingers, hand_pose, radius, lat, lon, layout, **ik_kwargs)
    batch = errs.shape[:-1]
    flat_act, flat_frames = act.reshape((-1,) + act.shape[-2:]), frames.reshape((-1,) + frames.shape[-3:])
    maps = [jax.vmap(lambda a, fr, fi=fi, i=i: finger_effort_map(hand, fi, a[i], rots[i], fr[i]))(flat_act, flat_frames)
            for i, fi in enumerate(idx)]
    maps = [m.reshape(batch + m.shape[1:]) for m in maps]
    limits = jnp.broadcast_to(jnp.asarray(hand.effort_limit[idx]), errs.shape + hand.effort_limit.shape[1:])
    return jnp.stack(maps, -3), limits, errs, oks
