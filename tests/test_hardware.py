"""The RH56 driver against the emulated hand on a pseudo-terminal (NumPy + pyserial only)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from jaxgrasp_hand import protocol as P
from jaxgrasp_hand.driver import RH56, CommError, GraspError
from jaxgrasp_hand.emulator import EmulatedHand, Faults
from jaxgrasp_hand.safety import Calibration, SafetyError, check_forces
from jaxgrasp_hand.table import ForceTable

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
        hand.set_speed([1000] * 6)
        hand.set_angles([-1, -1, -1, 900, -1, -1])
        import time

        time.sleep(0.3)
        assert hand.angles()[3] == 900 and hand.status()[3] == 2


def test_grasp_reaches_forces_and_reports_newtons(emulated):
    with RH56(emulated.port, timeout=0.2) as hand:
        measured = hand.grasp(FORCES, CAL, grasp_limit_n=7.5, speed=25, timeout_s=10)
    for ch, f in FORCES.items():
        # the emulator overshoots by ~5 % at speed 25, as reported for the real hand
        assert measured[ch] == pytest.approx(f, rel=0.12)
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
    cal = Calibration.from_dict({"channels": {"index": {"newton_per_unit": 0.02, "offset_N": 0.0}}})
    with pytest.raises(SafetyError, match="hard ceiling"):
        check_forces({"index": 12.0}, cal, grasp_limit_n=50.0, hard_ceiling_n=100.0)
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
    # requests: 0 speed, 1 force, 2 close, 3.. status polls -> the line drops at the first poll
    with EmulatedHand(contact_angle=[600] * 6, faults=Faults(disconnect_after=3)) as emu:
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


def test_dry_run_prints_exact_bytes(capsys):
    hand = RH56(dry_run=True)
    assert hand.grasp(FORCES, CAL, grasp_limit_n=7.5) is None
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 3 and all(line.startswith("[dry-run] would send: eb 90 01") for line in out)
    assert bytes.fromhex(out[1].split(": ")[1]) == hand.sent[1]
    units = P.unpack_int16(hand.sent[1][7:-1])
    assert units[3] == round((2.0 + 0.41) / 0.00748)


def table_file(tmp_path):
    t = {"format": "jaxgrasp-force-table/1", "provenance": {"config_sha256": "x"}, "fingers": ["thumb", "index", "middle"],
         "channels": ["thumb_bend", "index", "middle"], "limits": {"grasp_limit": 7.5, "manipulation_limit": 3.5},
         "rows": [{"radius": 0.03, "stage": "picking", "status": "feasible", "normal_force_N": [2.0, 1.0, 1.0]},
                  {"radius": 0.05, "stage": "picking", "status": "feasible", "normal_force_N": [3.0, 2.0, 1.0]},
                  {"radius": 0.07, "stage": "picking", "status": "infeasible", "reason": "bruise limits",
                   "normal_force_N": [0, 0, 0]}]}
    p = tmp_path / "table.json"
    p.write_text(json.dumps(t))
    return p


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
    assert r.stdout.count("would send") == 3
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
       slope=st.floats(1e-4, 0.05), offset=st.floats(-2.0, 2.0), lo=st.integers(0, 999), span=st.integers(1, 1000),
       grasp_limit=st.floats(0.01, 100.0), ceiling=st.floats(0.01, 100.0))
def test_no_input_makes_the_driver_send_force_above_limits(forces, slope, offset, lo, span, grasp_limit, ceiling):
    hi = min(1000, lo + span)
    cal = Calibration.from_dict({"channels": {c: {"newton_per_unit": slope, "offset_N": offset, "min_units": lo,
                                                  "max_units": hi} for c in P.CHANNELS}})
    hand = RH56(dry_run=True, out=open(os.devnull, "w"))
    try:
        hand.grasp(forces, cal, grasp_limit, hard_ceiling_n=ceiling)
    except (SafetyError, ValueError):
        assert hand.sent == []  # refused before anything was sent
        return
    force_frames = [f for f in hand.sent if f[5:7] == P.FORCE_SET.to_bytes(2, "little")]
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
    angle = [f for f in hand.sent if f[5:7] == P.ANGLE_SET.to_bytes(2, "little")][0]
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
