"""The RH56 driver against the emulated hand on a pseudo-terminal (NumPy + pyserial only)."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from jaxgrasp_hand import protocol as P
from jaxgrasp_hand.driver import RH56, CommError, GraspError
from jaxgrasp_hand.emulator import EmulatedHand, Faults
from jaxgrasp_hand.safety import Calibration, SafetyError, check_forces
from jaxgrasp_hand.table import ForceTable
from tables import make_table, write_table

CAL = Calibration.from_dict({"channels": {
    "index": {"newton_per_unit": 0.00748, "offset_N": -0.41, "min_units": 60},
    "middle": {"newton_per_unit": 0.00645, "offset_N": 0.02},
    "thumb_bend": {"newton_per_unit": 0.01255, "offset_N": 0.38, "max_units": 500}}})
FORCES = {"thumb_bend": 2.5, "index": 2.0, "middle": 1.5}


def test_frame_encoding_matches_the_protocol_by_hand():
    # Read 12 bytes of ANGLE_ACT (1546 = 0x060A) from hand 1: EB 90 01 04 11 0A 06 0C sum
    req = P.read_request(1, P.ANGLE_ACT, 12)
    body = bytes([0x01, 0x04, 0x11, 0x0A, 0x06, 0x0C])
    assert req == b"\xeb\x90" + body + bytes([sum(body) & 0xFF])
    w = P.write_request(1, P.FORCE_SET, P.pack_int16([500, -1, 0, 0, 0, 0]))
    assert w[4] == 0x12 and w[3] == 1 + 2 + 12 and w[7:9] == b"\xf4\x01" and w[9:11] == b"\xff\xff"
    assert P.unpack_int16(b"\xff\xff\x10\x00").tolist() == [-1, 16]


def test_strict_parsing_names_each_fault():
    good = P.frame(1, P.CMD_READ, b"\x0a\x06" + bytes(12), header=P.REPLY_HEADER)
    r = P.parse_frame(good)
    assert P.check_read_reply(r, 1, P.ANGLE_ACT, 12) == bytes(12)
    with pytest.raises(P.BadChecksum):
        P.parse_frame(good[:-1] + bytes([good[-1] ^ 1]))
    with pytest.raises(P.BadHeader):
        P.parse_frame(b"\xeb\x90" + good[2:])
    with pytest.raises(P.BadLength):
        P.parse_frame(good[:-2] + good[-1:])
    with pytest.raises(P.WrongId):
        P.check_read_reply(r, 2, P.ANGLE_ACT, 12)
    with pytest.raises(P.WrongAddress):
        P.check_read_reply(r, 1, P.FORCE_ACT, 12)
    with pytest.raises(P.WriteRejected):
        P.check_write_ack(P.parse_frame(P.frame(1, P.CMD_WRITE, b"\xda\x05\x00", header=P.REPLY_HEADER)), 1, 1498)


def test_reader_resynchronises_past_garbage():
    good = P.frame(1, P.CMD_READ, b"\x0a\x06" + bytes(2), header=P.REPLY_HEADER)
    stream = bytearray(b"\x00\x90\x13\x90\xeb\x01" + good)
    reader = P.FrameReader(lambda n: bytes([stream.pop(0)]) if stream else b"")
    # "90 EB 01 90 …" is a false header with a bogus length: skipped, the real frame follows.
    assert reader.next_frame().payload == b"\x0a\x06\x00\x00"
    assert reader.skipped == 6
    # A frame with a corrupted checksum is reported, and the next good one is still found.
    bad = bytearray(good)
    bad[-1] ^= 0xFF
    stream[:] = bytes(bad) + good
    with pytest.raises(P.BadChecksum):
        reader.next_frame()
    assert reader.next_frame().payload == b"\x0a\x06\x00\x00"


@pytest.fixture
def emulated():
    with EmulatedHand(contact_angle=[600] * 6) as hand:
        yield hand


def test_reads_and_status_255_until_commanded(emulated):
    with RH56(emulated.port, timeout=0.2) as hand:
        assert hand.angles() == [1000] * 6
        assert hand.status() == [255] * 6
        assert hand.temperatures() == [32] * 6
        hand.clear_errors()
        assert hand.errors() == [0] * 6
        hand.set_force_thresholds({"index": 2.0}, CAL, grasp_limit_n=7.5)  # a finger closes only once armed
        hand.set_speed([1000] * 6)
        hand.set_angles([-1, -1, -1, 900, -1, -1])
        import time

        time.sleep(0.3)
        assert hand.angles()[3] == 900 and hand.status()[3] == 2


def test_grasp_reaches_forces_and_reports_newtons(emulated):
    with RH56(emulated.port, timeout=0.2) as hand:
        measured = hand.grasp(FORCES, CAL, grasp_limit_n=7.5, speed=25, timeout_s=10)
    for ch, f in FORCES.items():
        # the emulator's true peak: the threshold's units × 524/500 at speed 25 (SPEC §9), through the calibration
        cal, i = CAL.channels[ch], P.CHANNELS.index(ch)
        u = round(cal.to_units(f))
        # (the threshold stops on the sensor's reading, which drifts by up to ±30 units)
        assert abs(emulated.peak[i] - u * 524 / 500) <= 30
        # the reading: the threshold's units × 524/500
        assert measured[ch] == pytest.approx(cal.to_newton(u * 524 / 500), abs=0.5 * cal.newton_per_unit)
    assert emulated.regs[P.STATUS + 3] == P.STATUS_FORCE_REACHED


@pytest.mark.parametrize("forces,why", [
    ({"index": float("nan")}, "not a finite"),
    ({"index": -1.0}, "negative"),
    ({"index": 8.0}, "non-destructive grasp limit"),
    ({"thumb_bend": 7.4}, "calibrated range"),
    ({"ring": 1.0}, "not in the calibration"),
    ({"index": 0.0}, "calibrated range"),
])
def test_interlocks_refuse_and_send_nothing(emulated, forces, why):
    with RH56(emulated.port, timeout=0.2) as hand:
        with pytest.raises(SafetyError, match=why):
            hand.grasp(forces, CAL, grasp_limit_n=7.5)
        assert hand.sent == []
    assert emulated.requests == 0


def test_hard_ceiling_cannot_be_raised_by_input():
    cal = Calibration.from_dict({"channels": {"index": {"newton_per_unit": 0.0148, "offset_N": 0.0}}})
    with pytest.raises(SafetyError, match="hard ceiling"):
        check_forces({"index": 12.0}, cal, grasp_limit_n=50.0, hard_ceiling_n=100.0)
    with pytest.raises(SafetyError, match="hard ceiling"):
        check_forces({"index": 12.0}, cal, grasp_limit_n=50.0)
    with pytest.raises(SafetyError, match="hard ceiling"):
        check_forces({"index": 5.0}, cal, grasp_limit_n=50.0, hard_ceiling_n=4.0)


def test_retries_survive_dropped_corrupted_and_garbled_replies():
    faults = Faults(drop_replies={0}, corrupt_replies={2}, garbage_before={4})
    with EmulatedHand(faults=faults) as emu, RH56(emu.port, timeout=0.1, retries=3) as hand:
        assert hand.angles() == [1000] * 6  # request 0 dropped, request 1 answered
        assert hand.angles() == [1000] * 6  # request 2 corrupted, request 3 answered
        assert hand.angles() == [1000] * 6  # request 4 preceded by garbage: resynchronised


def test_persistent_silence_is_a_comm_error():
    with EmulatedHand(faults=Faults(drop_replies=set(range(100)))) as emu, RH56(emu.port, timeout=0.05, retries=2) as hand:
        with pytest.raises(CommError, match="no valid reply after 3 tries"):
            hand.angles()


def test_disconnect_mid_grasp_sends_no_further_closing_command():
    # requests: 0 force, 1 its read-back, 2 speed, 3 its read-back, 4 close, 5.. status polls
    # -> the line drops at the first poll
    with EmulatedHand(contact_angle=[600] * 6, faults=Faults(disconnect_after=5)) as emu:
        hand = RH56(emu.port, timeout=0.05, retries=1)
        with pytest.raises(GraspError, match="no further command"):
            hand.grasp(FORCES, CAL, grasp_limit_n=7.5)
        closing = [f for f in hand.sent if f[4] == P.CMD_WRITE and f[5:7] == P.ANGLE_SET.to_bytes(2, "little")]
        assert len(closing) == 1
        hand.close()


def test_stuck_finger_times_out():
    with EmulatedHand(contact_angle=[600] * 6, faults=Faults(stuck_channels={3})) as emu, \
            RH56(emu.port, timeout=0.1) as hand:
        with pytest.raises(GraspError, match="index"):
            hand.grasp(FORCES, CAL, grasp_limit_n=7.5, timeout_s=1.0)


def test_dry_run_prints_exact_bytes_and_decodes_them(capsys):
    hand = RH56(dry_run=True)
    assert hand.grasp(FORCES, CAL, grasp_limit_n=7.5) is None
    out = capsys.readouterr().out.strip().splitlines()
    # FORCE_SET, its read-back, SPEED_SET, its read-back, ANGLE_SET
    assert len(out) == 5 and all(line.startswith("[dry-run] would send: eb 90 01") for line in out)
    assert "read FORCE_SET (12 bytes)" in out[1] and "read SPEED_SET (12 bytes)" in out[3]
    out = [out[0], out[2], out[4]]
    assert bytes.fromhex(out[0].split(": ")[1].split("  (")[0]) == hand.sent[0]
    units = P.unpack_int16(hand.sent[0][7:-1])
    assert units[3] == round((2.0 + 0.41) / 0.00748)
    # decoded: register, channel, value, and the newtons of the thresholds
    assert f"write FORCE_SET: little 0, ring 0, middle {units[2]}, index {units[3]}" in out[0]
    import re

    newtons = dict(re.findall(r"(\w+) (\d+\.\d{3})", out[0].split("N: ")[1]))
    assert {ch: float(v) for ch, v in newtons.items()} == pytest.approx(FORCES, abs=0.01)
    assert "write SPEED_SET: little 0, ring 0, middle 25, index 25, thumb_bend 25, thumb_rotation 0" in out[1]
    assert "write ANGLE_SET:" in out[2] and "index 0" in out[2] and "little -1" in out[2]


def table_file(tmp_path):
    return write_table(tmp_path / "table.json", [
        {"radius": 0.03, "stage": "picking", "normal_force_N": [2.0, 1.0, 1.0]},
        {"radius": 0.05, "stage": "picking", "normal_force_N": [3.0, 2.0, 1.0]},
        {"radius": 0.07, "stage": "picking", "status": "infeasible", "reason": "bruise limits"}])


def test_force_table_rows_by_radius(tmp_path):
    t = ForceTable.load(table_file(tmp_path))
    assert t.forces_for(0.04, "picking") == pytest.approx({"thumb_bend": 2.5, "index": 1.5, "middle": 1.0})
    assert t.forces_for(0.041, "picking", "nearest")["thumb_bend"] == 3.0
    with pytest.raises(ValueError, match="outside the table's range"):
        t.forces_for(0.02, "picking")
    with pytest.raises(ValueError, match="infeasible"):
        t.forces_for(0.06, "picking")
    with pytest.raises(ValueError, match="not in the table"):
        t.forces_for(0.04, "carry")


def test_cli_dry_run_from_a_table(tmp_path):
    cal = Path(__file__).resolve().parents[1] / "hardware" / "jaxgrasp_hand" / "examples" / "calibration_public_fit.json"
    r = subprocess.run([sys.executable, "-m", "jaxgrasp_hand.cli", "grasp", str(table_file(tmp_path)), "--radius", "0.04",
                        "--stage", "picking", "--calibration", str(cal), "--dry-run"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("would send") == 5  # thresholds, speeds (each read back), the closing command
    r = subprocess.run([sys.executable, "-m", "jaxgrasp_hand.cli", "grasp", str(table_file(tmp_path)), "--radius", "0.2",
                        "--stage", "picking", "--calibration", str(cal), "--dry-run"], capture_output=True, text=True)
    assert r.returncode == 2 and "outside the table's range" in r.stderr


def test_driver_does_not_import_jax():
    code = "import sys, jaxgrasp_hand.driver, jaxgrasp_hand.emulator, jaxgrasp_hand.cli; print('jax' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"


# ------------------------------------------------------------------ properties (hypothesis)

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

finite_or_not = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(forces=st.dictionaries(st.sampled_from(P.CHANNELS), finite_or_not, min_size=1, max_size=6),
       slope=st.floats(1e-3, 0.03), offset=st.floats(-2.0, 2.0), lo=st.integers(0, 999), span=st.integers(1, 1000),
       grasp_limit=st.floats(0.01, 100.0), ceiling=st.floats(0.01, 100.0))
def test_no_input_makes_the_driver_send_force_above_limits(forces, slope, offset, lo, span, grasp_limit, ceiling):
    hi = min(1000, lo + span)
    try:
        cal = Calibration.from_dict({"channels": {c: {"newton_per_unit": slope, "offset_N": offset, "min_units": lo,
                                                      "max_units": hi} for c in P.CHANNELS}})
    except ValueError as e:
        assert "implausible" in str(e) or "units range" in str(e)
        return  # refused at load: nothing can be sent with it
    hand = RH56(dry_run=True, out=open(os.devnull, "w"))
    try:
        hand.grasp(forces, cal, grasp_limit, hard_ceiling_n=ceiling)
    except (SafetyError, ValueError):
        assert hand.sent == []  # refused before anything was sent
        return
    force_frames = [f for f in hand.sent if f[4] == P.CMD_WRITE and f[5:7] == P.FORCE_SET.to_bytes(2, "little")]
    assert len(force_frames) == 1
    units = P.unpack_int16(force_frames[0][7:-1])
    limit_n = min(grasp_limit, ceiling, 10.0)
    for i, ch in enumerate(P.CHANNELS):
        if ch in forces:
            assert lo <= units[i] <= hi
            # the newton value commanded (through the calibration) never exceeds any limit, to rounding
            assert slope * units[i] + offset <= limit_n + slope / 2 + 1e-9
        else:
            assert units[i] == 0  # channels outside the grasp cannot squeeze, and are not closed
    angle = [f for f in hand.sent if f[4] == P.CMD_WRITE and f[5:7] == P.ANGLE_SET.to_bytes(2, "little")][0]
    targets = P.unpack_int16(angle[7:-1])
    assert all((targets[i] == -1) == (ch not in forces) for i, ch in enumerate(P.CHANNELS))


@settings(max_examples=500, deadline=None)
@given(stream=st.binary(max_size=400))
def test_parser_never_crashes_with_foreign_exceptions(stream):
    data = bytearray(stream)
    reader = P.FrameReader(lambda n: bytes([data.pop(0)]) if data else b"")
    for _ in range(50):
        try:
            reader.next_frame()
        except P.ReplyTimeout:
            break
        except P.ProtocolError:
            continue


# ------------------------------------------------------------------ the attack table (issue: nothing unsafe reaches the hand)

from jaxgrasp_hand.driver import OverForce  # noqa: E402
from jaxgrasp_hand.safety import UNIT_CAP, gate, overshoot  # noqa: E402

PUBLIC_CAL = Path(__file__).resolve().parents[1] / "hardware" / "jaxgrasp_hand" / "examples" / "calibration_public_fit.json"


def hand_cli(*args):
    return subprocess.run([sys.executable, "-m", "jaxgrasp_hand.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=60)


def frames_to(hand, register):
    """``(first channel, values)`` of every write the driver sent into ``register``'s six-channel array."""
    out = []
    for f in hand.sent:
        if f[4] != P.CMD_WRITE:
            continue
        addr = int.from_bytes(f[5:7], "little")
        if register <= addr < register + 12:
            out.append(((addr - register) // 2, [int(v) for v in P.unpack_int16(f[7:-1])]))
    return out


def test_fast_closing_that_would_overshoot_the_limit_is_refused_before_a_byte_is_sent(emulated):
    forces = {"index": 6.9}
    with RH56(emulated.port, timeout=0.2) as hand:
        # 6.9 N is 977 units; × 3.112 at speed 1000 and 30 units of drift is 3070 units, 22.5 N on the calibration
        with pytest.raises(SafetyError, match=r"overshoots to 3070 units, about 22\.5\d N.*use --speed \d+ or lower"):
            hand.grasp(forces, CAL, grasp_limit_n=7.5, speed=1000)
        assert hand.sent == []
        measured = hand.grasp(forces, CAL, grasp_limit_n=7.5, speed=25)  # at most 977 × 1.048 + 30 units: 7.47 N
    assert emulated.peak[3] <= 977 * 524 / 500 + 30
    assert CAL.channels["index"].to_newton(emulated.peak[3]) <= 7.5
    assert measured["index"] <= 7.5
    assert overshoot(1000) == pytest.approx(1556 / 500) and overshoot(25) == pytest.approx(524 / 500)


def test_a_finger_above_its_limit_after_closing_opens_the_hand_and_fails():
    # The hand's FORCE_ACT replies say the index presses at 1200 units (8.6 N on the calibration).
    faults = Faults(read_values={P.FORCE_ACT: P.pack_int16([0, 0, 0, 1200, 0, 0])})
    with EmulatedHand(contact_angle=[600] * 6, faults=faults) as emu, RH56(emu.port, timeout=0.2) as hand:
        with pytest.raises(OverForce, match=r"index 8\.5\d N.*the hand was opened"):
            hand.grasp({"index": 2.0}, CAL, grasp_limit_n=7.5)
        last = frames_to(hand, P.ANGLE_SET)[-1][1]
        assert last[3] == 1000 and last[0] == -1  # the pressing finger opened, the others left alone


def test_implausible_calibration_slopes_are_refused():
    with pytest.raises(ValueError, match=r"index.newton_per_unit = 0.0025 N/unit is implausible"):
        Calibration.from_dict({"channels": {"index": {"newton_per_unit": 0.0025, "offset_N": 0.0}}})
    with pytest.raises(ValueError, match="implausible"):
        Calibration.from_dict({"channels": {"thumb_bend": {"newton_per_unit": 0.05, "offset_N": 0.0}}})


def test_set_force_thresholds_writes_only_the_named_channels_and_reads_them_back(emulated):
    emulated.regs[P.FORCE_SET:P.FORCE_SET + 12] = P.pack_int16([1000] * 6)  # whatever the hand holds
    with RH56(emulated.port, timeout=0.2) as hand:
        units = hand.set_force_thresholds({"index": 2.0}, CAL, grasp_limit_n=7.5)
        assert [f[4] for f in hand.sent] == [P.CMD_WRITE, P.CMD_READ]  # one write, then its read-back
        assert frames_to(hand, P.FORCE_SET) == [(3, [units["index"]])]
    assert P.unpack_int16(bytes(emulated.regs[P.FORCE_SET:P.FORCE_SET + 12])).tolist() == \
        [1000, 1000, 1000, units["index"], 1000, 1000]  # the others untouched, never rewritten from a reply


def test_set_angles_cannot_close_a_finger_the_gate_has_not_armed(emulated):
    with RH56(emulated.port, timeout=0.2) as hand:
        with pytest.raises(SafetyError, match="index would close with no force threshold"):
            hand.set_angles([-1, -1, -1, 0, -1, -1])
        hand.set_angles([1000] * 6)  # opening is always allowed
        hand.set_force_thresholds({"index": 2.0}, CAL, grasp_limit_n=7.5)
        with pytest.raises(SafetyError, match="speed not set"):
            hand.set_angles([-1, -1, -1, 0, -1, -1])
        hand.set_force_thresholds({"index": 6.9}, CAL, grasp_limit_n=7.5)
        with pytest.raises(SafetyError, match="overshoot"):
            hand.set_speed([0, 0, 0, 1000, 0, 0])  # × 3.1 of 6.9 N
        hand.set_speed([0, 0, 0, 25, 0, 0])
        hand.set_angles([-1, -1, -1, 0, -1, -1])
        with pytest.raises(SafetyError, match="not allowed"):
            hand.write(P.FORCE_SET + 6, P.pack_int16([1000]))


def test_the_ceiling_can_only_be_lowered_and_zero_is_an_error(tmp_path):
    with pytest.raises(SafetyError, match="--ceiling 0"):
        gate({"index": 1.0}, CAL, 7.5, hard_ceiling_n=0)
    with pytest.raises(SafetyError, match="can only be lowered"):
        gate({"index": 1.0}, CAL, 7.5, hard_ceiling_n=12.0)
    r = hand_cli("grasp", table_file(tmp_path), "--radius", 0.04, "--stage", "picking", "--calibration", PUBLIC_CAL,
                 "--dry-run", "--ceiling", 0)
    assert r.returncode == 2 and "--ceiling 0" in r.stderr and "Traceback" not in r.stderr


def swept_table(tmp_path, rows=None, **edit):
    rows = rows or [{"radius": r, "friction": mu, "mass": 0.1, "stage": "picking", "normal_force_N": [f, f, f]}
                    for r, f0 in ((0.03, 2.0), (0.05, 3.0)) for mu, f in ((0.41, f0 + 1), (0.61, f0))]
    return write_table(tmp_path / "swept.json", rows, **({"keys": ["radius", "friction"]} | edit))


def test_a_table_swept_over_friction_needs_the_measured_friction_and_never_blends_it(tmp_path):
    t = ForceTable.load(swept_table(tmp_path))
    with pytest.raises(ValueError, match=r"--friction: the table varies friction \(0.41, 0.61\)"):
        t.forces_for(0.04, "picking")
    assert t.forces_for(0.04, "picking", friction=0.41)["index"] == pytest.approx(3.5)
    assert t.forces_for(0.04, "picking", friction=0.61)["index"] == pytest.approx(2.5)
    with pytest.raises(ValueError, match="neither blends nor extrapolates"):
        t.forces_for(0.04, "picking", friction=0.51)
    r = hand_cli("grasp", swept_table(tmp_path), "--radius", 0.04, "--stage", "picking", "--calibration", PUBLIC_CAL,
                 "--dry-run", "--friction", 0.61)
    assert r.returncode == 0, r.stderr
    assert "index 2.500" in r.stdout


def test_a_table_swept_over_an_ellipsoids_shape_needs_its_measured_shape(tmp_path):
    rows = [{"radius": r, "friction": 0.6, "mass": 0.1, "aspect_ratio": q, "equatorial_ratio": 1.0, "stage": "picking",
             "normal_force_N": [f * q] * 3} for r, f in ((0.03, 2.0), (0.05, 3.0)) for q in (0.8, 1.25)]
    path = swept_table(tmp_path, rows=rows, keys=["radius", "aspect_ratio"], shape="ellipsoid")
    t = ForceTable.load(path)
    with pytest.raises(ValueError, match=r"--aspect-ratio: the table varies aspect_ratio \(0.8, 1.25\)"):
        t.forces_for(0.04, "picking")
    assert t.forces_for(0.04, "picking", aspect_ratio=1.25)["index"] == pytest.approx(2.5 * 1.25)
    assert t.forces_for(0.04, "picking", aspect_ratio=1.26)["index"] == pytest.approx(2.5 * 1.25)  # within 2 %
    with pytest.raises(ValueError, match="neither blends nor extrapolates"):
        t.forces_for(0.04, "picking", aspect_ratio=1.0)
    # What a caliper gives: the equatorial and stem-axis half-widths; the table maps them to its keys.
    a, c = 0.04 / 1.25 ** (1 / 3), 0.04 * 1.25 ** (2 / 3)  # a spheroid of c / a = 1.25 and equal-volume radius 4 cm
    r = hand_cli("grasp", path, "--semi-axes", f"{a},{c}", "--stage", "picking", "--calibration", PUBLIC_CAL,
                 "--dry-run")
    assert r.returncode == 0, r.stderr
    assert f"index {2.5 * 1.25:.3f}" in r.stdout
    r = hand_cli("grasp", path, "--radius", 0.04, "--stage", "picking", "--calibration", PUBLIC_CAL, "--dry-run",
                 "--aspect-ratio", 1.25)
    assert r.returncode == 2 and "give --semi-axes" in r.stderr
    r = hand_cli("grasp", path, "--semi-axes", "4.1,3.7", "--stage", "picking", "--calibration", PUBLIC_CAL,
                 "--dry-run")
    assert r.returncode == 2 and "centimetres" in r.stderr


@pytest.mark.parametrize("edit,message", [
    (dict(channels=["index", "index", "middle"]), r"channels \['index'\] appear more than once"),
    (dict(limits="none"), "limits must be an object"),
    (dict(limits={"grasp_limit": 7.5}), "limits needs 'manipulation_limit'"),
    (dict(limits={"grasp_limit": 10.0, "manipulation_limit": 3.5}), "disagrees with its rows' strictest grasp_limit"),
    (dict(stage=["picking"]), "stage = \\['picking'\\]: not one of stages"),
    (dict(friction=None), "friction = None: must be a finite number"),
    (dict(friction=[0.5]), "friction = \\[0.5\\]: must be a finite number"),
    (dict(normal_force_N=["2", 1, 1]), r"normal_force_N\[0\] = '2': must be a finite number"),
    (dict(validation="unvalidated"), "not exported with --allow-unvalidated"),
    (dict(robust=False), "not exported with --allow-non-robust"),
    (dict(keys=["friction"]), "'radius' first"),
])
def test_damaged_tables_are_one_line_errors(tmp_path, edit, message):
    rows = [{"radius": r, "friction": mu, "mass": 0.1, "stage": "picking", "normal_force_N": [2.0, 1.0, 1.0]}
            for r in (0.03, 0.05) for mu in (0.41, 0.61)]
    table = {k: v for k, v in edit.items() if k in ("channels", "limits", "keys")}
    row = {k: v for k, v in edit.items() if k not in table}
    rows[0].update(row)
    p = write_table(tmp_path / "bad.json", rows, **({"keys": ["radius", "friction"]} | table))
    with pytest.raises(ValueError, match=message):
        ForceTable.load(p)
    r = hand_cli("grasp", p, "--radius", 0.04, "--stage", "picking", "--calibration", PUBLIC_CAL, "--dry-run",
                 "--friction", 0.61)
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_a_table_changed_after_export_is_refused_whatever_the_field(tmp_path):
    """The digest covers the whole table: raising its limit, renaming a channel, a finger or a key is refused."""
    good = make_table([{"radius": r, "stage": "picking", "normal_force_N": [2.0, 1.0, 1.0]} for r in (0.03, 0.05)])
    for edit in (lambda t: t["limits"].update(grasp_limit=10.0), lambda t: t["channels"].reverse(),
                 lambda t: t["fingers"].reverse(), lambda t: t["keys"].append("friction"),
                 lambda t: t["rows"][0].update(psi_star=0.0), lambda t: t["allowed"].update(non_robust=True),
                 lambda t: t["provenance"].update(config_sha256="y")):
        t = json.loads(json.dumps(good))
        edit(t)
        p = tmp_path / "t.json"
        p.write_text(json.dumps(t))
        with pytest.raises(ValueError, match="do not match its digest"):
            ForceTable.load(p)
    old = dict(good, format="jaxgrasp-force-table/1")
    with pytest.raises(ValueError, match="an older table.*re-export"):
        ForceTable.from_dict(old)


def test_a_random_sweeps_table_is_used_only_at_its_own_rows(tmp_path):
    """Radius and friction both random: no two rows share a friction, so nothing is blended across μ, and a
    friction no row has (or none at all) is refused."""
    rows = [{"radius": 0.03, "friction": 0.723, "stage": "picking", "normal_force_N": [2.0, 1.0, 1.0]},
            {"radius": 0.05, "friction": 0.861, "stage": "picking", "normal_force_N": [3.0, 2.0, 1.0]}]
    t = ForceTable.load(write_table(tmp_path / "t.json", rows, keys=["radius", "friction"]))
    with pytest.raises(ValueError, match="--friction: the table varies friction"):
        t.forces_for(0.04, "picking")
    for mu in (0.45, 5.0):
        with pytest.raises(ValueError, match="neither blends nor extrapolates"):
            t.forces_for(0.04, "picking", friction=mu)
    with pytest.raises(ValueError, match="outside the table's range"):
        t.forces_for(0.04, "picking", friction=0.723)  # one row at μ 0.723: its radius only
    assert t.forces_for(0.03, "picking", friction=0.723)["thumb_bend"] == 2.0


def test_inputs_the_table_does_not_vary_are_checked_against_its_range(tmp_path):
    rows = [{"radius": r, "mass": m, "stage": "picking", "normal_force_N": [2.0, 1.0, 1.0]}
            for r, m in ((0.03, 0.10), (0.05, 0.46))]  # mass set from the radius by a density
    t = ForceTable.load(write_table(tmp_path / "t.json", rows))
    assert t.forces_for(0.04, "picking", mass=0.2)["index"] == 1.0
    with pytest.raises(ValueError, match=r"--mass 0.6: outside the table's mass \(\[0.1, 0.46\]\)"):
        t.forces_for(0.04, "picking", mass=0.6)
    with pytest.raises(ValueError, match="--friction: the table does not record friction"):
        t.forces_for(0.04, "picking", friction=0.5)
    with pytest.raises(ValueError, match="above 0.3 m.*--radius 0.04"):
        t.forces_for(4.0, "picking")


@pytest.mark.parametrize("row,flag,message", [
    ({"validation": "dropped", "validation_failure": "slip 503 mm ≥ 2 mm"}, None, "did not hold the fruit.*slip 503"),
    ({"validation": "not simulated"}, None, "could not be simulated"),
    ({"validation": "unvalidated"}, "--allow-unvalidated", "not validated in simulation"),
    ({"robust": False}, "--allow-non-robust", "not a robust one"),
])
def test_only_validated_robust_rows_reach_the_hand_unless_both_sides_allow_it(tmp_path, row, flag, message):
    allowed = {"unvalidated": flag == "--allow-unvalidated", "non_robust": flag == "--allow-non-robust"}
    rows = [{"radius": 0.03, "stage": "picking", "normal_force_N": [2.0, 1.0, 1.0], **row},
            {"radius": 0.05, "stage": "picking", "normal_force_N": [3.0, 2.0, 1.0]}]
    p = write_table(tmp_path / "t.json", rows, allowed=allowed)
    args = ["grasp", p, "--radius", 0.04, "--stage", "picking", "--calibration", PUBLIC_CAL, "--dry-run"]
    r = hand_cli(*args)
    assert r.returncode == 2 and re.search(message, r.stderr) and "would send" not in r.stdout
    if flag:
        r = hand_cli(*args, flag)
        assert r.returncode == 0 and "would send" in r.stdout, r.stderr
    assert hand_cli(*args[:2], "--radius", 0.05, *args[4:]).returncode == 0  # the other row is fine


def pick_table(tmp_path, hold=1.5, pull=3.0, carry=2.0):
    stages = (("hold", hold), ("twist_and_pull", pull), ("carry", carry))
    rows = [{"radius": r, "stage": name, "normal_force_N": [f + 0.5, f, f]} for r in (0.03, 0.05) for name, f in stages]
    return write_table(tmp_path / "pick.json", rows)


def test_a_whole_pick_applies_every_stage_in_order_without_letting_go(tmp_path, emulated):
    """hold → twist-and-pull → carry on the emulator: each stage's thresholds reached from the grip of the one
    before (the fingers never open), every stage checked, the true peak within the limit throughout."""
    t = ForceTable.load(pick_table(tmp_path))
    sels = [t.select(0.04, s) for s in t.stages()]
    assert [s.stage for s in sels] == ["hold", "twist_and_pull", "carry"]
    seen = []
    cal = Calibration.load(PUBLIC_CAL)
    with RH56(emulated.port, timeout=0.2) as hand:
        def between(done, nxt):
            seen.append((done, nxt, list(emulated.fingers[i].angle for i in range(6)),
                         [f.force for f in emulated.fingers]))

        measured = hand.pick([(s.stage, s.forces, s.grasp_limit) for s in sels], cal, speed=25, between=between)
    assert [(d, n) for d, n, *_ in seen] == [("hold", "twist_and_pull"), ("twist_and_pull", "carry")]
    idx = [P.CHANNELS.index(ch) for ch in t.channels]
    for stage_sel, m in zip(sels, measured):
        for ch, f in stage_sel.forces.items():  # each stage's checks held: at least its plan, within the limit
            assert m[ch] >= f - 31 * cal.channels[ch].newton_per_unit and m[ch] <= 7.5
    # the pull's grip is kept into the carry: no finger opened (angles never rose) and none pressed less
    (_, _, a_hold, f_hold), (_, _, a_pull, f_pull) = seen
    assert all(a_pull[i] <= a_hold[i] for i in idx) and all(f_pull[i] >= f_hold[i] for i in idx)
    assert all(emulated.fingers[i].angle <= a_pull[i] + 1e-9 for i in idx)
    # the true peak, through the calibration, within the limit at every stage
    for i in idx:
        ch = P.CHANNELS[i]
        assert cal.channels[ch].to_newton(emulated.peak[i]) <= 7.5


def test_a_pick_with_a_stage_the_gate_refuses_sends_nothing(tmp_path, emulated):
    path = pick_table(tmp_path, pull=7.4)  # the thumb's 7.9 N at the pull is above the limit
    r = hand_cli("pick", path, "--radius", 0.04, "--calibration", PUBLIC_CAL, "--port", emulated.port)
    assert r.returncode == 2 and "stage 'twist_and_pull'" in r.stderr and "nothing was sent" in r.stderr
    assert emulated.requests == 0
    r = hand_cli("pick", pick_table(tmp_path), "--radius", 0.04, "--calibration", PUBLIC_CAL, "--port", emulated.port,
                 "--release")
    assert r.returncode == 0, r.stderr
    assert [line.split(":")[0] for line in r.stdout.splitlines() if "measured" in line] == [
        "stage hold", "stage twist_and_pull", "stage carry"]
    assert all(f.angle == 1000 for f in emulated.fingers) or all(f.target == 1000 for f in emulated.fingers)


def test_a_radius_just_above_the_top_row_and_a_missing_port_are_one_line_errors(tmp_path):
    r = hand_cli("grasp", table_file(tmp_path), "--radius", 0.0700001, "--stage", "picking", "--calibration", PUBLIC_CAL,
                 "--dry-run")
    assert r.returncode == 2 and "outside the table's range" in r.stderr and "Traceback" not in r.stderr
    r = hand_cli("grasp", table_file(tmp_path), "--radius", 0.04, "--stage", "picking", "--calibration", PUBLIC_CAL)
    assert r.returncode == 2 and "--port" in r.stderr and "--dry-run" in r.stderr and "Traceback" not in r.stderr


def test_a_reply_with_a_wrong_command_byte_is_retried_then_a_one_line_error():
    with EmulatedHand(faults=Faults(wrong_command={0})) as emu, RH56(emu.port, timeout=0.1, retries=2) as hand:
        assert hand.angles() == [1000] * 6  # the bad reply is retried
    with EmulatedHand(faults=Faults(wrong_command=set(range(50)))) as emu:
        r = hand_cli("status", "--port", emu.port)
    assert r.returncode == 2 and "command 0x51, expected 0x11" in r.stderr and "Traceback" not in r.stderr


def test_status_labels_every_channel_with_its_name_and_unit(emulated):
    r = hand_cli("status", "--port", emulated.port)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert "angle (0 closed … 1000 open)" in lines[0] and "temperature (°C)" in lines[0] and "current (mA)" in lines[0]
    assert [ln.split()[0] for ln in lines[1:]] == list(P.CHANNELS)
    assert "not commanded" in lines[1]


# Every public write path, in any order, with any inputs: the force a finger can reach never passes the limit.
OPS = st.one_of(
    st.tuples(st.just("thresholds"), st.dictionaries(st.sampled_from(P.CHANNELS), st.floats(-1, 12), max_size=6)),
    st.tuples(st.just("speed"), st.lists(st.integers(0, 1000), min_size=6, max_size=6)),
    st.tuples(st.just("angles"), st.lists(st.sampled_from([-1, 0, 300, 999, 1000]), min_size=6, max_size=6)),
    st.tuples(st.just("grasp"), st.tuples(st.dictionaries(st.sampled_from(P.CHANNELS), st.floats(0, 12), min_size=1,
                                                          max_size=6), st.integers(1, 1000))),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=st.lists(OPS, max_size=8), limit=st.floats(0.5, 9.0), ceiling=st.floats(0.5, 10.0))
def test_no_sequence_of_calls_lets_a_finger_reach_past_its_limit(ops, limit, ceiling):
    hand = RH56(dry_run=True, out=open(os.devnull, "w"))
    for op, arg in ops:
        try:
            if op == "thresholds":
                hand.set_force_thresholds(arg, CAL, limit, ceiling)
            elif op == "speed":
                hand.set_speed(arg)
            elif op == "angles":
                hand.set_angles(arg)
            else:
                hand.grasp(arg[0], CAL, limit, hard_ceiling_n=ceiling, speed=arg[1])
        except (SafetyError, ValueError):
            pass
    # Replay what was sent into an emulated hand whose every finger touches a stiff object just past open,
    # and let each command run to its end: the emulator's true peak force stays within the limits.
    emu = EmulatedHand(contact_angle=[990] * 6, stiffness=50.0)
    try:
        for f in hand.sent:
            emu._handle(P.parse_frame(f, P.REQUEST_HEADER))
            for _ in range(4000):
                emu._step(0.002)
                if not any(g.moving or g.start_in < float("inf") for g in emu.fingers):
                    break
        for i, ch in enumerate(P.CHANNELS):
            if ch in CAL.channels:
                assert CAL.channels[ch].to_newton(emu.peak[i]) <= min(limit, ceiling) + 1e-6 or emu.peak[i] == 0
            else:
                assert emu.peak[i] == 0  # a finger without a calibration never presses
    finally:
        emu.stop()


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(status=st.binary(min_size=6, max_size=6), force=st.binary(min_size=12, max_size=12),
       drops=st.sets(st.integers(0, 8), max_size=3), corrupt=st.sets(st.integers(0, 8), max_size=3))
def test_arbitrary_replies_never_lead_to_a_second_closing_command(status, force, drops, corrupt):
    faults = Faults(read_values={P.STATUS: status, P.FORCE_ACT: force}, drop_replies=drops, corrupt_replies=corrupt)
    with EmulatedHand(contact_angle=[600] * 6, faults=faults) as emu, RH56(emu.port, timeout=0.05, retries=1) as hand:
        try:
            measured = hand.grasp(FORCES, CAL, grasp_limit_n=7.5, timeout_s=0.3, poll_s=0.01)
            assert all(v <= 7.5 for v in measured.values())
        except (GraspError, SafetyError):
            pass
        closing = [v for _, v in frames_to(hand, P.ANGLE_SET) if any(x not in (-1, 1000) for x in v)]
        assert len(closing) <= 1
        for _, v in frames_to(hand, P.FORCE_SET):
            assert all(0 <= u <= UNIT_CAP[ch] for u, ch in zip(v, P.CHANNELS))


def test_a_calibration_that_is_not_an_object_is_a_one_line_error(tmp_path):
    (tmp_path / "cal.json").write_text("[1, 2, 3]")
    r = hand_cli("grasp", table_file(tmp_path), "--radius", 0.04, "--stage", "picking", "--calibration",
                 tmp_path / "cal.json", "--dry-run")
    assert r.returncode == 2 and "needs a 'channels' object" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
