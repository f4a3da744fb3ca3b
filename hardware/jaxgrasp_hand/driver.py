"""The RH56 hand API over pyserial: reads, writes, and a safe ``grasp``.

Every transaction sends one request and waits for one reply with a timeout; a
timeout or a malformed reply is retried up to ``retries`` times (the reader
resynchronises past garbage), then :class:`CommError` is raised.

``dry_run=True`` opens no port: every request is printed as the exact bytes it
would send, and reads return nothing.
"""

from __future__ import annotations

import sys
import time

from . import closing
from . import protocol as P
from .safety import HARD_CEILING_N, UNIT_CAP, Calibration, ChannelCalibration, SafetyError, gate

try:  # pyserial on POSIX lets termios errors through (e.g. a pty whose other end closed)
    from termios import error as _TermiosError
except ImportError:  # pragma: no cover - Windows
    class _TermiosError(Exception):
        pass


class CommError(Exception):
    """The hand did not answer correctly within the retries."""


class GraspError(Exception):
    """A grasp did not complete; no further closing command was sent."""


class OverForce(GraspError):
    """A finger's measured force exceeded its limit after closing; the hand was opened."""


class UnderForce(GraspError):
    """A finger's measured force is below its plan after closing: the fruit may slip. The grip is kept
    (opening would drop the fruit)."""


# What :meth:`RH56.write` lets through, by register: (bytes, allowed values). Anything else, the
# registers that move or load a finger included, is refused; FORCE_CALIBRATE only through
# :meth:`RH56.calibrate_force_sensors`, which checks that the hand is empty first.
ALLOWED_WRITES = {P.CLEAR_ERROR: (1, {1}), P.HAND_ID: (1, set(range(1, 255))), P.BAUD: (1, set(P.BAUD_CODES)),
                  P.SAVE: (1, {1})}
# A hand is empty enough to zero its force sensors: every finger open and reading within its drift.
CALIBRATE_MAX_UNITS = 2 * closing.SENSOR_NOISE_UNITS
CALIBRATE_MIN_ANGLE = 950


class RH56:
    """An Inspire RH56 hand on a serial port (or pyserial URL)."""

    def __init__(self, port=None, *, hand_id: int = 1, baudrate: int = 115200, timeout: float = 0.1,
                 retries: int = 3, dry_run: bool = False, out=None):
        if baudrate not in P.BAUD_CODES.values():
            raise ValueError(f"baudrate = {baudrate}: allowed {sorted(P.BAUD_CODES.values())}")
        P.check_id(hand_id)
        self.hand_id = hand_id
        self.retries = int(retries)
        self.dry_run = dry_run
        self.out = out or sys.stdout
        self.sent = []  # every frame written, in order (dry run: what would be sent)
        self._serial = None
        # What this RH56 object has set through the gate and read back from the hand.
        self._armed = {}  # channel -> (units, ChannelCalibration, limit N)
        self._speed = [None] * 6
        self._pending = {}  # newtons of the thresholds being written (for describe)
        if not dry_run:
            import serial

            if port is None:
                raise ValueError("--port: the hand's serial port is needed (or --dry-run to print the frames instead)")
            try:
                self._serial = serial.serial_for_url(port, baudrate=baudrate, bytesize=8, parity="N", stopbits=1,
                                                     timeout=timeout)
            except serial.SerialException as e:
                raise CommError(f"cannot open {port!r}: {e}") from None
            self._reader = P.FrameReader(self._read)

    def close(self):
        if self._serial is not None:
            self._serial.close()
            self._serial = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------ transport
    def _read(self, n: int) -> bytes:
        import serial

        try:
            return self._serial.read(n)
        except (serial.SerialException, OSError, _TermiosError) as e:
            raise CommError(f"serial port failed: {e}") from None

    def _transact(self, request: bytes, check):
        self.sent.append(request)
        if self.dry_run:
            print(f"[dry-run] would send: {request.hex(' ')}  ({self.describe(request)})", file=self.out)
            return None
        import serial

        last = None
        for _ in range(self.retries + 1):
            try:
                self._serial.reset_input_buffer()
                self._serial.write(request)
                self._serial.flush()
            except (serial.SerialException, OSError, _TermiosError) as e:
                raise CommError(f"serial port failed: {e}") from None
            try:
                return check(self._reader.next_frame())
            except P.WriteRejected as e:
                raise CommError(f"the hand refused a write: {e}") from None
            except P.ProtocolError as e:  # timeout, checksum, length, header, address, id, command byte
                last = e
                self._reader.buffer.clear()
        raise CommError(f"no valid reply after {self.retries + 1} tries: {last}")

    def describe(self, request: bytes) -> str:
        """:func:`~jaxgrasp_hand.protocol.describe`, with newtons beside the FORCE_SET thresholds armed."""
        text = P.describe(request)
        if text.startswith("write FORCE_SET") and self._pending:
            text += " (units; N: " + ", ".join(f"{ch} {f:.3f}" for ch, f in self._pending.items()) + ")"
        return text

    def read_bytes(self, addr: int, nbytes: int):
        req = P.read_request(self.hand_id, addr, nbytes)
        return self._transact(req, lambda r: P.check_read_reply(r, self.hand_id, addr, nbytes))

    def read_int16(self, addr: int, count: int = 6):
        data = self.read_bytes(addr, 2 * count)
        return None if data is None else [int(v) for v in P.unpack_int16(data)]

    def write(self, addr: int, data: bytes) -> None:
        """Write raw bytes to a register on the allow-list (:data:`ALLOWED_WRITES`: CLEAR_ERROR, HAND_ID,
        BAUD, SAVE, one byte each, values checked). Everything else is refused here: thresholds, speeds
        and angles go through :meth:`set_force_thresholds`, :meth:`set_speed`, :meth:`set_angles` and
        :meth:`grasp`; FORCE_CALIBRATE through :meth:`calibrate_force_sensors`."""
        data = bytes(data)
        allowed = ALLOWED_WRITES.get(addr)
        if allowed is None:
            raise SafetyError(f"write to register {addr}: not allowed; raw writes may go to "
                              + ", ".join(f"{P.REGISTER_NAMES.get(a, a)} ({a})" for a in ALLOWED_WRITES)
                              + " only (thresholds, speeds, angles and sensor calibration have their own methods)")
        n, values = allowed
        if len(data) != n or data[0] not in values:
            raise SafetyError(f"write to {P.REGISTER_NAMES.get(addr, addr)} ({addr}): {data.hex(' ') or 'no bytes'}: "
                              f"must be {n} byte(s) in {min(values)}..{max(values)}")
        self._write(addr, data)

    def calibrate_force_sensors(self):
        """Zero the force sensors (FORCE_CALIBRATE, about 6 s on the hand), only with the hand empty: every
        finger open (angle ≥ :data:`CALIBRATE_MIN_ANGLE`) and reading at most :data:`CALIBRATE_MAX_UNITS`.
        A sensor zeroed under load would read low ever after and let the fingers press harder than planned."""
        angles, forces = self.angles(), self.force_units()
        if angles is None:  # dry run
            raise SafetyError("calibrate_force_sensors: needs the hand's readings (not in a dry run)")
        loaded = [f"{ch} (angle {a}, force {f} units)" for ch, a, f in zip(P.CHANNELS, angles, forces)
                  if a < CALIBRATE_MIN_ANGLE or abs(f) > CALIBRATE_MAX_UNITS]
        if loaded:
            raise SafetyError("calibrate_force_sensors: the hand must be open and empty; " + ", ".join(loaded))
        self._write(P.FORCE_CALIBRATE, b"\x01")

    def _write(self, addr: int, data: bytes) -> None:
        req = P.write_request(self.hand_id, addr, data)
        self._transact(req, lambda r: P.check_write_ack(r, self.hand_id, addr))

    # ------------------------------------------------------------ reads
    def angles(self):
        return self.read_int16(P.ANGLE_ACT)

    def force_units(self):
        return self.read_int16(P.FORCE_ACT)

    def currents(self):
        return self.read_int16(P.CURRENT)

    def status(self):
        data = self.read_bytes(P.STATUS, 6)
        return None if data is None else list(data)

    def errors(self):
        data = self.read_bytes(P.ERROR, 6)
        return None if data is None else list(data)

    def temperatures(self):
        data = self.read_bytes(P.TEMP, 6)
        return None if data is None else list(data)

    # ------------------------------------------------------------ writes
    @staticmethod
    def _six(values, lo, hi, name, allow_hold=False):
        vals = list(values)
        if len(vals) != 6:
            raise ValueError(f"{name}: needs 6 values (channels {list(P.CHANNELS)}), got {len(vals)}")
        for ch, v in zip(P.CHANNELS, vals):
            if isinstance(v, bool) or not isinstance(v, int):
                raise ValueError(f"{name}[{ch}] = {v!r}: must be an integer")
            if not (lo <= v <= hi or (allow_hold and v == -1)):
                raise ValueError(f"{name}[{ch}] = {v}: allowed {lo}..{hi}{' or -1 (hold)' if allow_hold else ''}")
        return P.pack_int16(vals)

    def clear_errors(self):
        self._write(P.CLEAR_ERROR, b"\x01")

    def _check_closing(self, i: int, speed, what: str):
        ch = P.CHANNELS[i]
        if ch not in self._armed:
            raise SafetyError(f"{what}: {ch} would close with no force threshold set through set_force_thresholds or "
                              "grasp on this connection (the hand may hold its power-on threshold 1000)")
        if speed is None:
            raise SafetyError(f"{what}: {ch} would close at a speed not set on this connection; call set_speed first")
        if speed < 1:
            raise SafetyError(f"{what}: {ch} would close at speed {speed}; a closing speed must be 1..1000 "
                              "(the hand's behaviour at speed 0 is not documented)")
        units, cal, limit = self._armed[ch]
        if cal is None:
            raise SafetyError(f"{what}: {ch} is not in the calibration file; its force cannot be checked, so it "
                              "does not close")
        reached = cal.reached(units, speed)
        if reached > limit + 1e-9:
            raise SafetyError(f"{what}: {ch} closing at speed {speed} would overshoot its {units}-unit threshold to "
                              f"about {reached:.2f} N, above the limit {limit:g} N")

    def set_speed(self, values):
        """SPEED_SET; a channel armed with a force threshold is refused a speed whose overshoot breaks its limit."""
        data = self._six(values, 0, 1000, "speed")
        for i, v in enumerate(values):
            if v > 0 and P.CHANNELS[i] in self._armed:
                self._check_closing(i, v, "set_speed")
        self._speed = [None] * 6  # unknown until written and read back
        self._write(P.SPEED_SET, data)
        back = self.read_int16(P.SPEED_SET)
        if back is not None and back != list(values):
            raise SafetyError(f"set_speed: SPEED_SET reads back {back} after writing {list(values)}; the hand did "
                              "not take the speeds, nothing closed")
        self._speed = list(values)

    def set_angles(self, values):
        """ANGLE_SET. Opening (1000) and holding (−1) are always allowed; any other target may close the
        finger, so it needs a threshold set through the gate on this connection and a known speed."""
        data = self._six(values, 0, 1000, "angle", allow_hold=True)
        for i, v in enumerate(values):
            if v in (-1, 1000):
                continue
            self._check_closing(i, self._speed[i], "set_angles")
        self._write(P.ANGLE_SET, data)

    def _write_thresholds(self, units: dict, newtons: dict, limit: float, calibration: Calibration):
        # The only writer of FORCE_SET: the channels given (one frame for all six, else one per channel),
        # then read back: a channel is armed only once the hand holds the threshold written.
        for ch, u in units.items():
            if not (isinstance(u, int) and 0 <= u <= UNIT_CAP[ch]):
                raise SafetyError(f"{ch}: {u!r} units outside 0..{UNIT_CAP[ch]}")
        for ch in units:
            self._armed.pop(ch, None)  # unknown until the write is acknowledged
        self._pending = {ch: newtons[ch] for ch in units if units[ch]}
        if set(units) == set(P.CHANNELS):
            self._write(P.FORCE_SET, P.pack_int16([units[ch] for ch in P.CHANNELS]))
        else:
            for ch, u in units.items():
                self._write(P.FORCE_SET + 2 * P.CHANNELS.index(ch), P.pack_int16([u]))
        self._pending = {}
        back = self.read_int16(P.FORCE_SET)
        if back is not None:
            wrong = {ch: (u, back[P.CHANNELS.index(ch)]) for ch, u in units.items() if back[P.CHANNELS.index(ch)] != u}
            if wrong:
                raise SafetyError("FORCE_SET reads back " + ", ".join(f"{ch} {b} (written {u})" for ch, (u, b) in
                                                                      wrong.items())
                                  + "; the hand did not take the thresholds, nothing closed")
        for ch, u in units.items():
            self._armed[ch] = (u, calibration.channels.get(ch), limit)  # None: held at 0, never closed

    def set_force_thresholds(self, forces_n: dict, calibration: Calibration, grasp_limit_n: float,
                             hard_ceiling_n: float = HARD_CEILING_N):
        """Set FORCE_SET from newtons per channel, through the gate; only the named channels are written."""
        units = gate(forces_n, calibration, grasp_limit_n, hard_ceiling_n)
        for i, ch in enumerate(P.CHANNELS):
            if ch in units and self._speed[i]:
                # the speed already set must not overshoot the new threshold past the limit
                reached = calibration.channels[ch].reached(units[ch], self._speed[i])
                if reached > min(grasp_limit_n, hard_ceiling_n) + 1e-9:
                    raise SafetyError(f"set_force_thresholds: {ch} at its current speed {self._speed[i]} would "
                                      f"overshoot to about {reached:.2f} N; lower the speed first")
        self._write_thresholds(units, {ch: calibration.channels[ch].to_newton(u) for ch, u in units.items()},
                               min(float(grasp_limit_n), float(hard_ceiling_n)), calibration)
        return units

    # ------------------------------------------------------------ grasp
    def grasp(self, forces_n: dict, calibration: Calibration, grasp_limit_n: float, *,
              hard_ceiling_n: float = HARD_CEILING_N, speed: int = 25, close_to: int = 0,
              timeout_s: float = 10.0, poll_s: float = 0.02):
        """Close the named channels until each reaches its force threshold, and check what they reach.

        1. Every force passes the gate (:func:`~jaxgrasp_hand.safety.gate`) at this closing
           ``speed`` (the overshoot it causes included) before anything is sent; a violation
           raises :class:`SafetyError`.
        2. FORCE_SET (every channel: the others 0) and SPEED_SET (others 0), each read back
           (a hand that did not take them is refused before it closes), then ANGLE_SET toward
           ``close_to`` for the commanded channels (others hold, −1).
        3. STATUS is polled until every commanded channel reads "force reached" *for this
           command*: a channel counts once it has been seen moving since the command, or once
           twice the command latency (:data:`jaxgrasp_hand.closing.COMMAND_LATENCY_S`) has
           passed (a finger already pressing at least its new threshold does not move). A
           status left over from an earlier target is never taken. After ``timeout_s``:
           :class:`GraspError`. On a communication fault after the closing command, nothing
           more is sent and :class:`GraspError` is raised.
        4. The forces reached are read back and checked both ways: any above the limit opens the
           commanded fingers and raises :class:`OverForce`; any below its plan by more than the
           sensor's drift raises :class:`UnderForce` (the grip is kept: the fruit may slip).

        A finger that already holds the fruit keeps it: calling ``grasp`` again with the next
        stage's forces moves each finger from where it is to its new threshold.

        Returns the measured forces in newtons per channel (None in a dry run).
        """
        if not forces_n:
            raise SafetyError("grasp: no channel to command")
        units = gate(forces_n, calibration, grasp_limit_n, hard_ceiling_n, speed=speed)
        limit = min(float(grasp_limit_n), float(hard_ceiling_n))
        idx = [P.CHANNELS.index(ch) for ch in units]
        speeds = [speed if i in idx else 0 for i in range(6)]
        # Channels outside the grasp get threshold 0: whatever they do, they cannot squeeze.
        thresholds = {ch: units.get(ch, 0) for ch in P.CHANNELS}
        newtons = {ch: calibration.channels[ch].to_newton(u) if ch in units else 0.0 for ch, u in thresholds.items()}
        targets = [close_to if i in idx else -1 for i in range(6)]
        try:
            self._write_thresholds(thresholds, newtons, limit, calibration)
            self.set_speed(speeds)
        except CommError as e:
            raise GraspError(f"communication fault before closing; nothing closed: {e}") from None
        try:
            self.set_angles(targets)
        except CommError as e:
            raise GraspError(f"communication fault on the closing command; no further command sent: {e}") from None
        if self.dry_run:
            return None
        t0 = time.monotonic()
        moved = set()
        while True:
            try:
                st = self.status()
            except CommError as e:
                raise GraspError(f"communication fault while closing; no further command sent: {e}") from None
            fresh = time.monotonic() - t0 >= 2 * closing.COMMAND_LATENCY_S
            moved |= {i for i in idx if st[i] in (0, 1)}
            if all(st[i] == P.STATUS_FORCE_REACHED and (fresh or i in moved) for i in idx):
                break
            bad = [P.CHANNELS[i] for i in idx if st[i] in (5, 6, 7)]
            if bad:
                raise GraspError(f"channels {bad} stopped with status "
                                 f"{[P.STATUS_NAMES.get(st[P.CHANNELS.index(b)]) for b in bad]}")
            if time.monotonic() - t0 > timeout_s:
                waiting = [f"{P.CHANNELS[i]} ({P.STATUS_NAMES.get(st[i], st[i])})" for i in idx
                           if st[i] != P.STATUS_FORCE_REACHED]
                raise GraspError(f"force not reached within {timeout_s} s by {waiting}; no further command sent")
            time.sleep(poll_s)
        try:
            raw = self.force_units()
        except CommError as e:
            raise GraspError(f"force reached, but reading the forces failed: {e}") from None
        measured = {P.CHANNELS[i]: calibration.channels[P.CHANNELS[i]].to_newton(raw[i]) for i in idx}
        over = {ch: f for ch, f in measured.items() if f > limit}
        if over:
            try:  # open the fingers that pressed too hard: an opening target needs no threshold
                self.set_angles([1000 if i in idx else -1 for i in range(6)])
                opened = "the hand was opened"
            except CommError as e:
                opened = f"opening the hand failed ({e}): open it by hand"
            raise OverForce("measured force above the limit " + f"{limit:g} N: "
                            + ", ".join(f"{ch} {f:.2f} N" for ch, f in over.items()) + f"; {opened}")
        under = {ch: (f, forces_n[ch], under_tolerance(calibration.channels[ch])) for ch, f in measured.items()
                 if f < forces_n[ch] - under_tolerance(calibration.channels[ch])}
        if under:
            raise UnderForce("measured force below the plan: " + ", ".join(
                f"{ch} {f:.2f} N for {p:.2f} N planned (tolerance {t:.2f} N)" for ch, (f, p, t) in under.items())
                + "; the grip is kept, the fruit may slip")
        return measured


    def pick(self, stages, calibration: Calibration, *, hard_ceiling_n: float = HARD_CEILING_N, speed: int = 25,
             between=None, timeout_s: float = 10.0, poll_s: float = 0.02):
        """A whole pick: :meth:`grasp` for each stage in order, without opening the hand between them.

        ``stages``: ``(name, forces_n, grasp_limit_n)`` per stage, in the order of the pick. Every stage's
        forces pass the gate at ``speed`` *before anything is sent*, so a pick that could not finish
        never starts. Then each stage's thresholds are applied to the fingers as they hold the fruit:
        a finger whose new threshold is above what it presses closes further until it reads it; one
        already pressing at least its new threshold stays where it is (the RH56 stops on a threshold,
        it does not back off), so a finger never presses less than the stage needs. Each stage ends with
        ``grasp``'s checks (force reached for this command, then over and under force); the first failure
        stops the pick with the stage named, and nothing more is sent (over force opens the hand, as in
        ``grasp``). ``between(done, next)`` is called between stages (the robot's motion: the twist, the
        pull); it may raise to stop the pick with the grip kept.

        Returns the measured forces of every stage (None per stage in a dry run).
        """
        stages = list(stages)
        if not stages:
            raise SafetyError("pick: no stage to apply")
        for name, forces, limit in stages:
            try:
                gate(forces, calibration, limit, hard_ceiling_n, speed=speed)
            except SafetyError as e:
                raise SafetyError(f"stage {name!r}: {e}; nothing was sent") from None
        measured = []
        for i, (name, forces, limit) in enumerate(stages):
            try:
                measured.append(self.grasp(forces, calibration, limit, hard_ceiling_n=hard_ceiling_n, speed=speed,
                                           timeout_s=timeout_s, poll_s=poll_s))
            except (GraspError, SafetyError) as e:
                raise type(e)(f"stage {name!r} ({i + 1} of {len(stages)}): {e}") from None
            if between is not None and i + 1 < len(stages):
                between(name, stages[i + 1][0])
        return measured

    def release(self):
        """Open every finger (ANGLE_SET 1000): always allowed, it presses nothing."""
        self.set_angles([1000] * 6)


def under_tolerance(cal: ChannelCalibration) -> float:
    """How far below its plan a finger's reading may be (N): the sensor's drift and one unit of rounding."""
    return (closing.SENSOR_NOISE_UNITS + 1) * cal.newton_per_unit
