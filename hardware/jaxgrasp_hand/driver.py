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

from . import protocol as P
from .safety import HARD_CEILING_N, Calibration, SafetyError, check_forces

try:  # pyserial on POSIX lets termios errors through (e.g. a pty whose other end closed)
    from termios import error as _TermiosError
except ImportError:  # pragma: no cover - Windows
    class _TermiosError(Exception):
        pass


class CommError(Exception):
    """The hand did not answer correctly within the retries."""


class GraspError(Exception):
    """A grasp did not complete; no further closing command was sent."""


class RH56:
    """An Inspire RH56 hand on a serial port (or pyserial URL)."""

    def __init__(self, port=None, *, hand_id: int = 1, baudrate: int = 115200, timeout: float = 0.1,
                 retries: int = 3, dry_run: bool = False, out=None):
        if baudrate not in P.BAUD_CODES.values():
            raise ValueError(f"baudrate = {baudrate}: allowed {sorted(P.BAUD_CODES.values())}")
        P._check_id(hand_id)
        self.hand_id = hand_id
        self.retries = int(retries)
        self.dry_run = dry_run
        self.out = out or sys.stdout
        self.sent = []  # every frame written, in order (dry run: what would be sent)
        self._serial = None
        if not dry_run:
            import serial

            if port is None:
                raise ValueError("port: needed unless dry_run=True")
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
            print(f"[dry-run] would send: {request.hex(' ')}", file=self.out)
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
            except (P.ReplyTimeout, P.BadChecksum, P.BadLength, P.BadHeader, P.WrongAddress, P.WrongId) as e:
                last = e
                self._reader.buffer.clear()
        raise CommError(f"no valid reply after {self.retries + 1} tries: {last}")

    def read_bytes(self, addr: int, nbytes: int):
        req = P.read_request(self.hand_id, addr, nbytes)
        return self._transact(req, lambda r: P.check_read_reply(r, self.hand_id, addr, nbytes))

    def read_int16(self, addr: int, count: int = 6):
        data = self.read_bytes(addr, 2 * count)
        return None if data is None else [int(v) for v in P.unpack_int16(data)]

    def write(self, addr: int, data: bytes) -> None:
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
        self.write(P.CLEAR_ERROR, b"\x01")

    def set_speed(self, values):
        self.write(P.SPEED_SET, self._six(values, 0, 1000, "speed"))

    def set_angles(self, values):
        self.write(P.ANGLE_SET, self._six(values, 0, 1000, "angle", allow_hold=True))

    def _set_force_units(self, values):
        # Private: public force commands go through grasp()'s interlocks.
        self.write(P.FORCE_SET, self._six(values, 0, 1000, "force"))

    def set_force_thresholds(self, forces_n: dict, calibration: Calibration, grasp_limit_n: float,
                             hard_ceiling_n: float = HARD_CEILING_N):
        """Set FORCE_SET from newtons per channel, through every interlock."""
        units = check_forces(forces_n, calibration, grasp_limit_n, hard_ceiling_n)
        current = [0] * 6 if self.dry_run else (self.read_int16(P.FORCE_SET) or [0] * 6)
        for ch, u in units.items():
            current[P.CHANNELS.index(ch)] = u
        self._set_force_units(current)
        return units

    # ------------------------------------------------------------ grasp
    def grasp(self, forces_n: dict, calibration: Calibration, grasp_limit_n: float, *,
              hard_ceiling_n: float = HARD_CEILING_N, speed: int = 25, close_to: int = 0,
              timeout_s: float = 10.0, poll_s: float = 0.02):
        """Close the named channels until each reaches its force threshold.

        1. Every force passes the interlocks (:func:`~jaxgrasp_hand.safety.check_forces`)
           before anything is sent; a violation raises :class:`SafetyError`.
        2. SPEED_SET (slow: overshoot grows with speed), then FORCE_SET, then ANGLE_SET
           toward ``close_to`` for the commanded channels (others hold, −1).
        3. STATUS is polled until every commanded channel reads "force reached", or
           ``timeout_s`` passes (:class:`GraspError`). On a communication fault after the
           closing command, nothing more is sent and :class:`GraspError` is raised.

        Returns the measured forces in newtons per channel (None in a dry run).
        """
        if not 0 < speed <= 1000 or not isinstance(speed, int):
            raise SafetyError(f"speed = {speed!r}: must be an integer in 1..1000")
        if not forces_n:
            raise SafetyError("grasp: no channel to command")
        units = check_forces(forces_n, calibration, grasp_limit_n, hard_ceiling_n)
        idx = [P.CHANNELS.index(ch) for ch in units]
        speeds = [speed if i in idx else 0 for i in range(6)]
        # Channels outside the grasp get threshold 0: whatever they do, they cannot squeeze.
        thresholds = [units[P.CHANNELS[i]] if i in idx else 0 for i in range(6)]
        targets = [close_to if i in idx else -1 for i in range(6)]
        try:
            self.set_speed(speeds)
            self._set_force_units(thresholds)
        except CommError as e:
            raise GraspError(f"communication fault before closing; nothing closed: {e}") from None
        try:
            self.set_angles(targets)
        except CommError as e:
            raise GraspError(f"communication fault on the closing command; no further command sent: {e}") from None
        if self.dry_run:
            return None
        t0 = time.monotonic()
        while True:
            try:
                st = self.status()
            except CommError as e:
                raise GraspError(f"communication fault while closing; no further command sent: {e}") from None
            if all(st[i] == P.STATUS_FORCE_REACHED for i in idx):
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
        return {P.CHANNELS[i]: calibration.channels[P.CHANNELS[i]].to_newton(raw[i]) for i in idx}
