"""Inspire RH56 binary protocol: frames, registers, strict reply parsing (SPEC §9).

Request ``EB 90 id len cmd payload… checksum``; reply ``90 EB id len cmd payload… checksum``.
``len`` counts cmd + payload; the checksum is the low 8 bits of the sum of every
byte after the 2-byte header. Read: cmd 0x11, payload ``addrL addrH nbytes``; its
reply payload is ``addrL addrH data…``. Write: cmd 0x12, payload ``addrL addrH data…``;
its acknowledgement payload is ``addrL addrH 0x01``. 16-bit values little-endian,
signed on read. Channel order: little, ring, middle, index, thumb bend, thumb rotation.
"""

from __future__ import annotations

import struct

import numpy as np

REQUEST_HEADER = b"\xeb\x90"
REPLY_HEADER = b"\x90\xeb"
CMD_READ = 0x11
CMD_WRITE = 0x12
ACK_OK = 0x01

# Registers (decimal addresses). Arrays are 6 × int16 unless noted.
HAND_ID = 1000
BAUD = 1002  # 0/1/2 = 115200/57600/19200
CLEAR_ERROR = 1004
SAVE = 1005
FORCE_CALIBRATE = 1009  # hand empty, ~6 s
ANGLE_SET = 1486  # 0-1000 (0 closed, 1000 open), -1 = hold
FORCE_SET = 1498  # 0-1000
SPEED_SET = 1522  # 0-1000
ANGLE_ACT = 1546
FORCE_ACT = 1582
CURRENT = 1594  # mA
ERROR = 1606  # 6 bytes
STATUS = 1612  # 6 bytes
TEMP = 1618  # 6 bytes, °C

CHANNELS = ("little", "ring", "middle", "index", "thumb_bend", "thumb_rotation")
BAUD_CODES = {0: 115200, 1: 57600, 2: 19200}

# STATUS byte values (Inspire manual); 255 until a channel is first commanded.
STATUS_NAMES = {0: "releasing", 1: "grasping", 2: "position reached", 3: "force reached",
                5: "current protection", 6: "stalled", 7: "fault", 255: "not commanded"}
STATUS_FORCE_REACHED = 3


class ProtocolError(Exception):
    """Base class of every protocol fault."""


class BadHeader(ProtocolError):
    pass


class BadChecksum(ProtocolError):
    pass


class BadLength(ProtocolError):
    pass


class WrongId(ProtocolError):
    pass


class WrongAddress(ProtocolError):
    pass


class WriteRejected(ProtocolError):
    pass


class ReplyTimeout(ProtocolError):
    pass


REGISTER_NAMES = {HAND_ID: "HAND_ID", BAUD: "BAUD", CLEAR_ERROR: "CLEAR_ERROR", SAVE: "SAVE",
                  FORCE_CALIBRATE: "FORCE_CALIBRATE", ANGLE_SET: "ANGLE_SET", FORCE_SET: "FORCE_SET",
                  SPEED_SET: "SPEED_SET", ANGLE_ACT: "ANGLE_ACT", FORCE_ACT: "FORCE_ACT", CURRENT: "CURRENT",
                  ERROR: "ERROR", STATUS: "STATUS", TEMP: "TEMP"}
_ARRAYS16 = (ANGLE_SET, FORCE_SET, SPEED_SET, ANGLE_ACT, FORCE_ACT, CURRENT)


def register_at(addr: int):
    """``(name, first channel index)`` of the register array holding ``addr`` (channel None for scalars)."""
    for base in _ARRAYS16:
        if base <= addr < base + 12 and (addr - base) % 2 == 0:
            return REGISTER_NAMES[base], (addr - base) // 2
    for base in (ERROR, STATUS, TEMP):
        if base <= addr < base + 6:
            return REGISTER_NAMES[base], addr - base
    return REGISTER_NAMES.get(addr, f"register {addr}"), None


def describe(request: bytes) -> str:
    """A request frame in words: ``write FORCE_SET: index 327, middle 150`` or ``read STATUS (6 bytes)``."""
    try:
        r = parse_frame(request, REQUEST_HEADER)
    except ProtocolError as e:
        return f"not a valid request ({e})"
    if len(r.payload) < 2:
        return f"command 0x{r.cmd:02x}"
    addr = struct.unpack("<H", r.payload[:2])[0]
    name, first = register_at(addr)
    if r.cmd == CMD_READ and len(r.payload) == 3:
        return f"read {name} ({r.payload[2]} bytes)"
    if r.cmd == CMD_WRITE:
        data = r.payload[2:]
        if first is not None and addr < ERROR and len(data) % 2 == 0:
            vals = [int(v) for v in np.frombuffer(data, dtype="<i2")]
            return f"write {name}: " + ", ".join(f"{CHANNELS[first + i]} {v}" for i, v in enumerate(vals)
                                                  if first + i < 6)
        return f"write {name}: {data.hex(' ')}"
    return f"command 0x{r.cmd:02x} at {name}"


def checksum(body: bytes) -> int:
    """Low 8 bits of the sum of ``body`` (every byte after the header)."""
    return sum(body) & 0xFF


def check_id(hand_id: int):
    if not (isinstance(hand_id, int) and 1 <= hand_id <= 254):
        raise ValueError(f"hand_id = {hand_id!r}: must be an integer in 1..254")


def _check_addr(addr: int):
    if not (isinstance(addr, int) and 0 <= addr <= 0xFFFF):
        raise ValueError(f"register address {addr!r}: must be in 0..65535")


def frame(hand_id: int, cmd: int, payload: bytes, header: bytes = REQUEST_HEADER) -> bytes:
    """Encode one frame."""
    check_id(hand_id)
    if len(payload) + 1 > 255:
        raise ValueError(f"payload of {len(payload)} bytes: a frame carries at most 254")
    body = bytes([hand_id, len(payload) + 1, cmd]) + payload
    return header + body + bytes([checksum(body)])


def read_request(hand_id: int, addr: int, nbytes: int) -> bytes:
    _check_addr(addr)
    if not 1 <= nbytes <= 250:
        raise ValueError(f"nbytes = {nbytes}: must be in 1..250")
    return frame(hand_id, CMD_READ, struct.pack("<HB", addr, nbytes))


def write_request(hand_id: int, addr: int, data: bytes) -> bytes:
    _check_addr(addr)
    return frame(hand_id, CMD_WRITE, struct.pack("<H", addr) + bytes(data))


def pack_int16(values) -> bytes:
    """Little-endian int16 array; refuses values that do not fit."""
    arr = np.asarray(values)
    if arr.dtype.kind not in "iu" and not np.all(np.isfinite(arr)):
        raise ValueError(f"values {values!r}: must be finite")
    if np.any(arr != np.round(arr)) or np.any(arr < -32768) or np.any(arr > 32767):
        raise ValueError(f"values {values!r}: must be integers in -32768..32767")
    return arr.astype("<i2").tobytes()


def unpack_int16(data: bytes) -> np.ndarray:
    if len(data) % 2:
        raise BadLength(f"{len(data)} data bytes: int16 arrays need an even count")
    return np.frombuffer(data, dtype="<i2").astype(int)


class Reply:
    """A parsed reply: ``hand_id``, ``cmd``, ``payload``."""

    def __init__(self, hand_id: int, cmd: int, payload: bytes):
        self.hand_id, self.cmd, self.payload = hand_id, cmd, payload

    def __repr__(self):
        return f"Reply(id={self.hand_id}, cmd=0x{self.cmd:02x}, payload={self.payload.hex(' ')})"


def parse_frame(raw: bytes, header: bytes = REPLY_HEADER) -> Reply:
    """Parse one complete frame strictly (header, length, checksum)."""
    if len(raw) < 6:
        raise BadLength(f"frame of {len(raw)} bytes: at least 6 needed")
    if raw[:2] != header:
        raise BadHeader(f"header {raw[:2].hex(' ')}: expected {header.hex(' ')}")
    n = raw[3]
    if n < 1 or len(raw) != 4 + n + 1:
        raise BadLength(f"length byte {n} does not match a frame of {len(raw)} bytes")
    body = raw[2:-1]
    if checksum(body) != raw[-1]:
        raise BadChecksum(f"checksum 0x{raw[-1]:02x}, computed 0x{checksum(body):02x}")
    return Reply(raw[2], raw[4], bytes(raw[5:-1]))


def check_read_reply(reply: Reply, hand_id: int, addr: int, nbytes: int) -> bytes:
    """Validate a read reply (id, command, echoed address, length); return the data."""
    if reply.hand_id != hand_id:
        raise WrongId(f"reply from hand {reply.hand_id}, expected {hand_id}")
    if reply.cmd != CMD_READ:
        raise ProtocolError(f"reply command 0x{reply.cmd:02x}, expected 0x{CMD_READ:02x}")
    if len(reply.payload) != 2 + nbytes:
        raise BadLength(f"read reply carries {len(reply.payload) - 2} data bytes, asked {nbytes}")
    echoed = struct.unpack("<H", reply.payload[:2])[0]
    if echoed != addr:
        raise WrongAddress(f"reply echoes register {echoed}, asked {addr}")
    return reply.payload[2:]


def check_write_ack(reply: Reply, hand_id: int, addr: int) -> None:
    if reply.hand_id != hand_id:
        raise WrongId(f"reply from hand {reply.hand_id}, expected {hand_id}")
    if reply.cmd != CMD_WRITE:
        raise ProtocolError(f"reply command 0x{reply.cmd:02x}, expected 0x{CMD_WRITE:02x}")
    if len(reply.payload) != 3:
        raise BadLength(f"write acknowledgement of {len(reply.payload)} bytes, expected 3")
    echoed = struct.unpack("<H", reply.payload[:2])[0]
    if echoed != addr:
        raise WrongAddress(f"acknowledgement echoes register {echoed}, wrote {addr}")
    if reply.payload[2] != ACK_OK:
        raise WriteRejected(f"hand rejected the write to register {addr} (result 0x{reply.payload[2]:02x})")


class FrameReader:
    """Resynchronising frame reader: skips garbage until a header, validates, retries.

    ``read(n)`` is any callable returning up to n bytes (b"" on timeout).
    """

    def __init__(self, read, header: bytes = REPLY_HEADER):
        self._read = read
        self.header = header
        self.buffer = bytearray()
        self.skipped = 0  # garbage bytes discarded so far

    def _fill(self, n: int) -> bool:
        while len(self.buffer) < n:
            chunk = self._read(n - len(self.buffer))
            if not chunk:
                return False
            self.buffer += chunk
        return True

    def next_frame(self) -> Reply:
        """The next well-formed frame; raises ReplyTimeout when the port falls silent.

        A corrupted frame (bad checksum/length) is skipped byte by byte from its header, so
        the reader finds the next real frame; the last fault is raised if none follows.
        """
        while True:
            if not self._fill(2):
                raise ReplyTimeout("no reply (timeout)")
            i = self.buffer.find(self.header)
            if i < 0:
                keep = 1 if self.buffer[-1:] == self.header[:1] else 0
                self.skipped += len(self.buffer) - keep
                del self.buffer[: len(self.buffer) - keep]
                continue
            if i:
                self.skipped += i
                del self.buffer[:i]
            if not self._fill(4):
                raise ReplyTimeout("reply cut short (timeout)")
            n = self.buffer[3]
            if not self._fill(4 + n + 1):
                # A false header with a bogus length: resynchronise on a later header if any.
                j = self.buffer.find(self.header, 1)
                if j > 0:
                    self.skipped += j
                    del self.buffer[:j]
                    continue
                raise ReplyTimeout("reply cut short (timeout)")
            raw = bytes(self.buffer[: 4 + n + 1])
            try:
                reply = parse_frame(raw, self.header)
            except (BadChecksum, BadLength):
                self.skipped += 1
                del self.buffer[:1]  # resynchronise past this header
                raise
            del self.buffer[: len(raw)]
            return reply
