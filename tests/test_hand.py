"""Hand files, IK and effort maps."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxgrasp.model import kinematics as K
from jaxgrasp.model.hand import SHIPPED_HANDS, inverse_kinematics, load_hand, pad_position

pytestmark = pytest.mark.usefixtures("x64")


@pytest.mark.parametrize("name", SHIPPED_HANDS)
def test_shipped_hands_load(name):
    h = load_hand(name)
    assert len(h.finger_names) >= 3
    w = h.joint_screw[..., :3]
    real = np.linalg.norm(w, axis=-1) > 0
    assert np.allclose(np.linalg.norm(w, axis=-1)[real], 1.0)


def test_rh56_index_pad_matches_table_at_zero_and_coupling():
    h = load_hand("rh56dfx")
    i = h.finger_index("index")
    assert np.allclose(np.asarray(pad_position(h, i, jnp.array([0.0]))),
                       [-0.006449 + 0.0, -0.212033, -0.028889], atol=2e-3)  # intermediate offset −0.045 rad
    th = np.asarray(h.joint_angles(i, jnp.array([1.0])))
    assert np.allclose(th[:2], [1.0, 1.06399 - 0.04545]) and h.joint_count[i] == 2


def test_seed_hand_link_lengths_are_parameters():
    a = load_hand("seed_three_finger")
    b = load_hand("seed_three_finger", L2=0.06)
    ta = np.asarray(pad_position(a, 0, jnp.zeros(4)))
    tb = np.asarray(pad_position(b, 0, jnp.zeros(4)))
    assert np.linalg.norm(ta - tb) == pytest.approx(0.015)


def test_ik_reaches_reachable_points_and_reports_unreachable():
    h = load_hand("seed_three_finger")
    rng = np.random.default_rng(0)
    acts = rng.uniform(h.act_lower[1], h.act_upper[1], size=(6, 4)) * 0.8
    targets = np.asarray(pad_position(h, 1, jnp.asarray(acts)))
    act, err, ok = inverse_kinematics(h, 1, jnp.asarray(targets))
    assert np.all(np.asarray(ok)) and np.asarray(err).max() < 1e-4
    assert np.allclose(np.asarray(pad_position(h, 1, act)), targets, atol=1e-4)
    lo, hi = h.act_lower[1], h.act_upper[1]
    assert np.all(np.asarray(act) >= lo - 1e-12) and np.all(np.asarray(act) <= hi + 1e-12)
    _, err, ok = inverse_kinematics(h, 1, jnp.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.5]]))  # 1 m away
    assert not np.any(np.asarray(ok)) and np.asarray(err).min() > 0.3


def test_layout_effort_maps_batched_equal_one_layout_at_a_time():
    from jaxgrasp.model.hand import layout_effort_maps
    from jaxgrasp.model.kinematics import rpy_matrix

    h = load_hand("seed_three_finger")
    fingers = ["thumb", "index", "middle"]
    T = np.eye(4)
    T[:3, :3] = rpy_matrix(np.deg2rad([0.0, 0.0, 180.0]))
    T[:3, 3] = [0.0, 0.0, 0.08]
    radius = np.array([0.03, 0.035, 0.04])
    lat = np.deg2rad([[0.0, 0.0, 0.0], [5.0, -5.0, 0.0], [-10.0, 0.0, 10.0]])
    lon = np.deg2rad([[0.0, 120.0, 240.0], [10.0, 125.0, 235.0], [0.0, 120.0, 240.0]])
    batched = [np.asarray(a) for a in layout_effort_maps(h, fingers, T, radius, lat, lon)]
    assert batched[0].shape == (3, 3, h.act_lower.shape[1], 3) and batched[1].shape == (3, 3, h.act_lower.shape[1])
    for b in range(3):
        one = [np.asarray(a) for a in layout_effort_maps(h, fingers, T, radius[b], lat[b], lon[b])]
        for x, y in zip(batched, one):
            np.testing.assert_allclose(x[b], y, rtol=1e-9, atol=1e-12)
    assert batched[3][:2].all() and not batched[3][2].all()  # one pad cannot reach 10° above the equator


def test_effort_map_matches_virtual_work(tmp_path):
    from jaxgrasp.model.hand import finger_effort_map

    h = load_hand("rh56dfx")
    i = h.finger_index("thumb")
    act = jnp.array([0.5, 0.3])
    R = jnp.eye(3)
    A = np.asarray(finger_effort_map(h, i, act, R, R))  # contact frame = base frame here
    f = np.array([0.3, -1.0, 2.0])
    # The force acts at the contact point: one pad radius from the pad centre along the contact
    # z axis (here the base frame's z), a point fixed on the last link.
    from jaxgrasp.model.kinematics import fk_space

    def tip(x):
        return np.asarray(fk_space(jnp.asarray(h.joint_screw[i]), jnp.asarray(h.home[i]), h.joint_angles(i, x)))

    T0 = tip(act)
    c_link = np.linalg.solve(T0, np.r_[T0[:3, 3] + h.pad_radius[i] * np.array([0, 0, 1.0]), 1.0])
    eps = 1e-6
    for a in range(2):
        d = np.zeros(2)
        d[a] = eps
        dp = ((tip(act + d) @ c_link)[:3] - (tip(act - d) @ c_link)[:3]) / (2 * eps)
        assert (A @ f)[a] == pytest.approx(f @ dp, abs=1e-7)


BAD = """
name = "bad"
[[actuators]]
name = "a"
lower = 0.0
upper = 1.0
effort_limit = 1.0
[[fingers]]
name = "f1"
joint_axes = [AXIS]
joint_points = [[0, 0, 0]]
home_rot = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
home_pos = [0, 0, 0.1]
actuators = ["a"]
joint_actuator = [0]
joint_coeff = [1.0]
[[fingers]]
name = "f2"
joint_axes = [[0, 0, 1]]
joint_points = [[0, 0, 0]]
home_rot = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
home_pos = [0, 0, 0.1]
actuators = ["a"]
joint_actuator = [0]
joint_coeff = [1.0]
"""


@pytest.mark.parametrize("axis,match", [("[0, 0, 2]", "unit vector"), ("[0, 0]", "list of 3"),
                                        ('[0, 0, "nan"]', "expression|finite|unknown")])
def test_bad_hand_file_names_the_field(tmp_path, axis, match):
    p = tmp_path / "h.toml"
    p.write_text(BAD.replace("AXIS", axis))
    with pytest.raises(ValueError, match=match) as e:
        load_hand(p)
    assert "joint_axes" in str(e.value)


def test_hand_file_missing_key(tmp_path):
    p = tmp_path / "h.toml"
    p.write_text(BAD.replace("AXIS", "[0, 0, 1]").replace('home_pos = [0, 0, 0.1]\nactuators = ["a"]\njoint_actuator = [0]\njoint_coeff = [1.0]\n[[fingers]]', '[[fingers]]', 1))
    with pytest.raises(ValueError, match="missing key 'home_pos'"):
        load_hand(p)


def test_unknown_hand_name():
    with pytest.raises(ValueError, match="hand.model"):
        load_hand("no_such_hand")


def test_adjoint_used_for_base_transform():
    h = load_hand("seed_three_finger")
    T = h.finger_base[1]
    assert np.allclose(np.asarray(K.inverse_transform(jnp.asarray(T))) @ T, np.eye(4), atol=1e-12)


@pytest.mark.parametrize("name", SHIPPED_HANDS)
def test_generated_mjcf_matches_poe_kinematics(name, x64):
    """One description, two models: MuJoCo's FK of the generated MJCF equals fk_space."""
    import mujoco

    from jaxgrasp.sim.hand_mjcf import hand_mjcf

    h = load_hand(name)
    T = np.asarray(K.make_transform(jnp.asarray(np.eye(3)), jnp.asarray([0.01, -0.02, 0.03])))
    m = mujoco.MjModel.from_xml_string(hand_mjcf(h, T, fruit=dict(radius=0.03, mass=0.1, friction=0.5)))
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    assert m.nu == sum(len(a) for a in h.actuator_names)
    for _ in range(5):
        for f, fname in enumerate(h.finger_names):
            act = rng.uniform(h.act_lower[f], h.act_upper[f])
            th = np.asarray(h.joint_angles(f, jnp.asarray(act)))
            for j in range(int(h.joint_count[f])):
                d.qpos[m.jnt_qposadr[m.joint(f"{fname}_j{j + 1}").id]] = th[j]
        mujoco.mj_kinematics(m, d)
        for f, fname in enumerate(h.finger_names):
            n = int(h.joint_count[f])
            th = np.array([d.qpos[m.jnt_qposadr[m.joint(f"{fname}_j{j + 1}").id]] for j in range(n)])
            pose = T @ np.asarray(h.finger_base[f]) @ np.asarray(
                K.fk_space(jnp.asarray(h.joint_screw[f, :n]), jnp.asarray(h.home[f]), jnp.asarray(th)))
            site = m.site(f"{fname}_tip").id
            assert np.allclose(d.site_xpos[site], pose[:3, 3], atol=1e-9), (fname, d.site_xpos[site], pose[:3, 3])
            # the files give rotations to ~1e-8 (checked orthonormal to 1e-5); MuJoCo renormalises them
            assert np.allclose(d.site_xmat[site].reshape(3, 3), pose[:3, :3], atol=1e-6)


def test_generated_mjcf_coupling_and_tendon_efforts():
    """Coupled joints follow their actuator in simulation; tendon moment arms are the coupling."""
    import mujoco

    from jaxgrasp.sim.hand_mjcf import hand_mjcf

    h = load_hand("rh56dfx")
    m = mujoco.MjModel.from_xml_string(hand_mjcf(h))
    d = mujoco.MjData(m)
    f = h.finger_index("index")
    d.ctrl[m.actuator("index_" + h.actuator_names[f][0]).id] = 0.02
    for _ in range(400):
        mujoco.mj_step(m, d)
    q = [d.qpos[m.jnt_qposadr[m.joint(f"index_j{j}").id]] for j in (1, 2)]
    c = h.coupling[f][0]
    o = h.joint_offset[f]
    assert abs(q[0]) > 1e-3  # it moved
    assert abs(q[1] - (c[1] / c[0] * (q[0] - o[0]) + o[1])) < 1e-3  # and the coupling held
    mujoco.mj_forward(m, d)
    t = m.tendon("index_" + h.actuator_names[f][0]).id
    assert np.isclose(d.ten_length[t], c[0] * q[0] + c[1] * q[1])  # the tendon is Σ c_j θ_j: τ_j = c_j e_a
