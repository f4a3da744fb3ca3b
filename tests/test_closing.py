"""The closing hand (jaxgrasp_hand.closing): the gate checked against the emulated finger's peak force,
the emulator against SPEC §9's public points, and the driver's checks around a closing."""

import math

import numpy as np
import pytest
from jaxgrasp_hand import closing
from jaxgrasp_hand import protocol as P
from jaxgrasp_hand.closing import Finger
from jaxgrasp_hand.driver import RH56, UnderForce
from jaxgrasp_hand.emulator import EmulatedHand, Faults
from jaxgrasp_hand.safety import Calibration, SafetyError, gate

PUBLIC = Calibration.from_dict({"channels": {
    "index": {"newton_per_unit": 0.00748, "offset_N": -0.41},
    "middle": {"newton_per_unit": 0.00645, "offset_N": 0.02},
    "thumb_bend": {"newton_per_unit": 0.01255, "offset_N": 0.38}}})
LIMIT = 7.5


def close_finger(threshold: int, speed: int, drift: float, stiffness: float = 50.0, dt: float = 0.002) -> float:
    """The true peak (units) of an emulated finger closing from just before a stiff object to its threshold."""
    f = Finger(contact=995, stiffness=stiffness)
    f.command(0, drift)
    for _ in range(200000):
        f.step(dt, speed, threshold)
        if f.status in (2, 3):
            return f.peak
    raise AssertionError("the finger never stopped")


def largest_accepted(ch: str, speed: int):
    """The largest force (to 1 mN) the gate accepts for ``ch`` at ``speed``, and its units (None: none)."""
    lo, hi = max(PUBLIC.channels[ch].force_range[0], 0.0) + 1e-6, LIMIT
    try:
        gate({ch: lo}, PUBLIC, LIMIT, speed=speed)
    except SafetyError:
        return None
    while hi - lo > 1e-3:
        mid = (lo + hi) / 2
        try:
            gate({ch: mid}, PUBLIC, LIMIT, speed=speed)
            lo = mid
        except SafetyError:
            hi = mid
    return lo, gate({ch: lo}, PUBLIC, LIMIT, speed=speed)[ch]


def test_the_emulated_finger_peaks_at_spec_9s_two_public_points():
    # a threshold of 500 peaked at 1556 at speed 1000 and at 524 at speed 25 (the sensor without drift)
    assert close_finger(500, 1000, 0.0) == pytest.approx(1556, abs=0.5)
    assert close_finger(500, 25, 0.0) == pytest.approx(524, abs=0.5)
    # a sensor reading 30 units low lets the finger press 30 units harder; one reading high, less
    assert close_finger(500, 25, -30.0) == pytest.approx(554, abs=0.5)
    assert close_finger(500, 25, 30.0) == pytest.approx(494, abs=0.5)


def test_the_public_api_refuses_the_commands_that_overshoot_past_the_limit():
    # threshold newtons that a gate scaling newtons (offset included) would pass; each peaks above 7.5 N in units
    for force, speed in ((2.41, 1000), (3.31, 600), (4.59, 300)):
        with pytest.raises(SafetyError, match="above the limit 7.5 N"):
            gate({"index": force}, PUBLIC, LIMIT, speed=speed)
        u = round(PUBLIC.channels["index"].to_units(force))
        assert PUBLIC.channels["index"].to_newton(close_finger(u, speed, 0.0)) > LIMIT


@pytest.mark.parametrize("ch", ["index", "middle", "thumb_bend"])
def test_no_command_the_gate_accepts_at_any_speed_lets_the_emulated_finger_pass_the_limit(ch):
    """Every speed 1..1000 and, at each, every force on a 0.1 N grid and the largest accepted force: an
    accepted command's emulated peak (the sensor drifting its worst, 30 units low) stays within the limit;
    at each speed the next unit up would pass it, so the gate is not refusing more than it must."""
    cal = PUBLIC.channels[ch]
    grid = np.arange(0.0, LIMIT + 1e-9, 0.1)
    peaks = {}  # (units, speed) -> emulated peak (units)
    for speed in range(1, 1001):
        accepted = []
        for f in grid:
            try:
                accepted.append(gate({ch: float(f)}, PUBLIC, LIMIT, speed=speed)[ch])
            except SafetyError:
                pass
        top = largest_accepted(ch, speed)
        if top is None:
            continue
        f_top, u_top = top
        # the emulated finger's peak is monotone in its threshold (checked on the grid below), so the largest
        # accepted command bounds every accepted one at this speed
        assert all(u <= u_top for u in accepted)
        peak = peaks.setdefault((u_top, speed), close_finger(u_top, speed, -closing.SENSOR_NOISE_UNITS))
        assert cal.to_newton(peak) <= LIMIT + 1e-9, (ch, speed, f_top, u_top)
        nxt = close_finger(u_top + 1, speed, -closing.SENSOR_NOISE_UNITS)
        assert cal.to_newton(nxt) > LIMIT or u_top + 1 > 1000 or u_top == 1000, (ch, speed, u_top)
    for speed in (1, 25, 100, 500, 1000):
        p = [close_finger(u, speed, -30.0) for u in range(0, 1001, 50)]
        assert np.all(np.diff(p) >= 0)


@pytest.mark.parametrize("speed", [25, 200, 600])
def test_a_grasp_at_each_speed_keeps_the_emulators_peak_within_the_limit(speed):
    forces, units = {}, {}
    for ch in ("index", "middle", "thumb_bend"):
        forces[ch], units[ch] = largest_accepted(ch, speed)
    with EmulatedHand(contact_angle=[800] * 6, stiffness=20.0, seed=speed) as emu, RH56(emu.port, timeout=0.2) as hand:
        measured = hand.grasp(forces, PUBLIC, LIMIT, speed=speed, timeout_s=10)
        for ch in forces:
            i = P.CHANNELS.index(ch)
            assert PUBLIC.channels[ch].to_newton(emu.peak[i]) <= LIMIT
            assert measured[ch] <= LIMIT
            # the finger stops at the threshold's overshoot, within the sensor's drift
            assert abs(emu.peak[i] - units[ch] * closing.overshoot(speed)) <= 30 + 1e-9


def test_a_hand_that_keeps_its_power_on_thresholds_is_refused_before_it_closes():
    with EmulatedHand(contact_angle=[600] * 6, faults=Faults(ignore_force_set=True)) as emu, \
            RH56(emu.port, timeout=0.2) as hand:
        with pytest.raises(SafetyError, match="FORCE_SET reads back .*1000.*nothing closed"):
            hand.grasp({"thumb_bend": 2.5}, PUBLIC, LIMIT)
        assert not any(f[4] == P.CMD_WRITE and f[5:7] == P.ANGLE_SET.to_bytes(2, "little") for f in hand.sent)
        with pytest.raises(SafetyError, match="no force threshold"):
            hand.set_angles([-1, -1, -1, -1, 0, -1])
    assert max(emu.peak) == 0


def test_speed_zero_never_closes_a_finger():
    with EmulatedHand(contact_angle=[600] * 6) as emu, RH56(emu.port, timeout=0.2) as hand:
        hand.set_force_thresholds({"index": 2.0}, PUBLIC, LIMIT)
        hand.set_speed([0] * 6)
        with pytest.raises(SafetyError, match="speed 0"):
            hand.set_angles([-1, -1, -1, 0, -1, -1])
        hand.set_angles([1000] * 6)  # opening is allowed
    assert max(emu.peak) == 0


def test_raw_writes_pass_an_allow_list_and_the_sensors_are_zeroed_only_with_the_hand_empty():
    with EmulatedHand(contact_angle=[600] * 6) as emu, RH56(emu.port, timeout=0.2) as hand:
        for addr, data in ((P.FORCE_CALIBRATE, b"\x01"), (P.FORCE_SET, P.pack_int16([1000] * 6)),
                           (P.SPEED_SET + 2, P.pack_int16([1000])), (P.ANGLE_SET, P.pack_int16([0] * 6)),
                           (1500, b"\x00\x00"), (P.BAUD, b"\x07")):
            with pytest.raises(SafetyError):
                hand.write(addr, data)
        hand.write(P.CLEAR_ERROR, b"\x01")
        hand.calibrate_force_sensors()  # open and empty: allowed
        assert emu.regs[P.FORCE_CALIBRATE] == 1
        emu.regs[P.FORCE_CALIBRATE] = 0
        hand.grasp({"index": 2.0}, PUBLIC, LIMIT, speed=200)
        with pytest.raises(SafetyError, match="open and empty.*index"):
            hand.calibrate_force_sensors()  # a finger presses the fruit
        assert emu.regs[P.FORCE_CALIBRATE] == 0


def test_each_stage_of_a_pick_waits_for_its_own_force_and_is_checked_both_ways():
    hold = {"thumb_bend": 1.80, "index": 1.74, "middle": 1.77}
    twist = {"thumb_bend": 3.81, "index": 3.80, "middle": 3.79}
    for seed in range(3):
        with EmulatedHand(contact_angle=[700] * 6, stiffness=20.0, seed=seed) as emu, \
                RH56(emu.port, timeout=0.2) as hand:
            first = hand.grasp(hold, PUBLIC, LIMIT, speed=100)
            # the hold stage's STATUS 3 is still there when the next target goes out: it must not be taken
            second = hand.grasp(twist, PUBLIC, LIMIT, speed=100, poll_s=0.001)
            for ch, f in twist.items():
                cal = PUBLIC.channels[ch]
                assert second[ch] >= f - 31 * cal.newton_per_unit
                assert cal.to_newton(emu.force[P.CHANNELS.index(ch)]) >= f - 31 * cal.newton_per_unit
                assert second[ch] > first[ch]


def test_a_finger_reading_below_its_plan_is_an_error_and_the_grip_is_kept():
    faults = Faults(read_values={P.FORCE_ACT: P.pack_int16([0, 0, 0, 100, 0, 0])})  # index reads 100 units: 0.34 N
    with EmulatedHand(contact_angle=[600] * 6, faults=faults) as emu, RH56(emu.port, timeout=0.2) as hand:
        with pytest.raises(UnderForce, match=r"index 0\.34 N for 2\.00 N planned.*grip is kept"):
            hand.grasp({"index": 2.0}, PUBLIC, LIMIT, speed=200)
        closes = [f for f in hand.sent if f[4] == P.CMD_WRITE and f[5:7] == P.ANGLE_SET.to_bytes(2, "little")]
        assert len(closes) == 1  # not opened
        assert emu.fingers[3].angle < 600


def test_the_closing_model_and_its_headroom():
    assert closing.overshoot(25) == pytest.approx(524 / 500) and closing.overshoot(1000) == pytest.approx(1556 / 500)
    assert closing.overshoot(1) == closing.overshoot(25)  # no figure below 25: never less than measured
    with pytest.raises(ValueError, match="1..1000"):
        closing.overshoot(0)
    for speed in (1, 25, 300, 1000):
        h = closing.headroom(speed, LIMIT, 0.00748)
        # a planned force at the headroom, commanded on a calibration without offset, reaches the limit exactly
        u = (1 - h) * LIMIT / 0.00748
        assert 0.00748 * close_finger(round(u), speed, -30.0) == pytest.approx(LIMIT, abs=0.02)
    assert closing.headroom(25, LIMIT) > closing.headroom(25, LIMIT, 0.00748)  # the steepest slope by default
    assert closing.max_speed_for(closing.overshoot(300)) == 300 and closing.max_speed_for(1.0) == 0
    assert math.isclose(closing.tip_speed(1000) / closing.tip_speed(0), 4050 / 50)


def test_the_driver_refuses_to_close_faster_than_the_table_was_planned_for(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    from tables import write_table

    write_table(tmp_path / "t.json", [{"radius": r, "stage": "picking", "normal_force_N": [2.0, 1.5, 1.5],
                                       "closing_speed": 100} for r in (0.03, 0.04)])
    cal = Path(__file__).resolve().parents[1] / "hardware" / "jaxgrasp_hand" / "examples" / "calibration_public_fit.json"

    def grasp(speed):
        return subprocess.run([sys.executable, "-m", "jaxgrasp_hand.cli", "grasp", str(tmp_path / "t.json"), "--radius",
                               "0.035", "--stage", "picking", "--calibration", str(cal), "--dry-run", "--speed",
                               str(speed)], capture_output=True, text=True, timeout=60)

    r = grasp(200)
    assert r.returncode == 2 and "planned for closing at speed 100" in r.stderr and "would send" not in r.stdout
    r = grasp(100)
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("would send") == 5
