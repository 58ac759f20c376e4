"""Line protocol of the ultrasonic sensor board, and a pyserial reader for it.

The sensor board (one microcontroller driving the robot's sonars) sends one
ASCII line per measurement cycle (20 Hz nominal), NMEA 0183 style::

    $CRNG,<seq>,<left_mm>,<front_mm>,<right_mm>,<max_mm>*<CC>\\r\\n

    example:  $CRNG,17,1100,2300,3000,4000*34      (dropout left: $CRNG,18,,250,4000,4000*0A)

- ``$`` starts a line; ``CRNG`` ("cushion ranges") names the sentence.
- ``seq``: frame counter, decimal 0–65535, +1 per line, wrapping to 0 after
  65535; a jump counts the missing frames.
- ``left_mm``, ``front_mm``, ``right_mm``: distance in millimetres from the
  robot's surface to the nearest echo in that sector (the minimum over the
  sector's transducers), decimal 0–``max_mm``. ``max_mm`` itself means "no
  echo within range". An EMPTY field means the sector produced no valid
  measurement this cycle (a dropout): it reads as ``max_mm`` and is counted
  in ``dropouts``.
- ``max_mm``: the board's maximum range in millimetres, decimal 1–10000.
- ``CC``: checksum, two hexadecimal digits (sent upper case, either case
  accepted): the XOR of every byte strictly between ``$`` and ``*``.
- The line ends with ``\\r\\n`` (a bare ``\\n`` is accepted) and is at most 82
  bytes long including the terminator, as in NMEA. Decimal fields hold 1–5
  digits only: no sign, no spaces, no decimal point.

Anything else — a missing ``$`` or ``*``, a wrong checksum, a wrong sentence
name or field count, a non-numeric or out-of-range value, non-ASCII bytes, an
over-long line — rejects the whole line. `parse_line` raises `ProtocolError`
(a `ValueError`) for it; `SerialRangerSource` counts it and reads on.

`parse_line` and `encode_line` are pure; `SerialRangerSource` is the only part
that touches a port (any pyserial URL: a device such as /dev/ttyUSB0, a
pseudo-terminal, or ``loop://``).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass

__all__ = [
    "MAX_LINE",
    "ProtocolError",
    "SENTENCE",
    "SerialRangerSource",
    "SerialReading",
    "checksum",
    "encode_line",
    "parse_line",
]

SENTENCE = b"CRNG"
MAX_LINE = 82  # bytes including "\r\n", the NMEA 0183 limit
MAX_RANGE_MM = 10000
SEQ_MOD = 65536


class ProtocolError(ValueError):
    """A sensor-board line that does not follow the CRNG protocol."""


@dataclass(frozen=True)
class SerialReading:
    """One decoded line: frame counter, sector distances and cap in metres, sectors that dropped out."""

    seq: int
    d_left: float
    d_front: float
    d_right: float
    max_range: float
    dropouts: int = 0


def checksum(body: bytes) -> int:
    """NMEA checksum: XOR of all bytes of `body` (the text strictly between '$' and '*')."""
    c = 0
    for b in body:
        c ^= b
    return c


def _decimal(field: bytes, what: str, lo: int, hi: int) -> int:
    if not (1 <= len(field) <= 5) or not field.isdigit():
        raise ProtocolError(f"{what} must be 1-5 decimal digits, got {field!r}")
    v = int(field)
    if not lo <= v <= hi:
        raise ProtocolError(f"{what} {v} is outside [{lo}, {hi}]")
    return v


def parse_line(line: bytes | str) -> SerialReading:
    """Decode one protocol line (with or without its terminator) or raise `ProtocolError`."""
    if isinstance(line, str):
        try:
            line = line.encode("ascii")
        except UnicodeEncodeError:
            raise ProtocolError("line holds non-ASCII characters") from None
    if len(line) > MAX_LINE:
        raise ProtocolError(f"line is {len(line)} bytes, longer than {MAX_LINE}")
    if line.endswith(b"\n"):
        line = line[:-1]
        if line.endswith(b"\r"):
            line = line[:-1]
    if not line.isascii():
        raise ProtocolError("line holds non-ASCII bytes")
    if not line.startswith(b"$"):
        raise ProtocolError(f"line does not start with '$': {line[:20]!r}")
    star = line.rfind(b"*")
    if star < 0 or len(line) - star != 3:
        raise ProtocolError("line does not end with '*' and two checksum digits")
    body, cc = line[1:star], line[star + 1 :]
    try:
        expected = int(cc, 16)
    except ValueError:
        raise ProtocolError(f"checksum {cc!r} is not hexadecimal") from None
    if checksum(body) != expected:
        raise ProtocolError(f"checksum mismatch: line says {expected:02X}, body gives {checksum(body):02X}")
    fields = body.split(b",")
    if fields[0] != SENTENCE:
        raise ProtocolError(f"unknown sentence {fields[0]!r} (expected {SENTENCE.decode()})")
    if len(fields) != 6:
        raise ProtocolError(f"{SENTENCE.decode()} needs 5 fields after the name, got {len(fields) - 1}")
    seq = _decimal(fields[1], "seq", 0, SEQ_MOD - 1)
    max_mm = _decimal(fields[5], "max_mm", 1, MAX_RANGE_MM)
    dist, dropouts = [], 0
    for name, f in zip(("left_mm", "front_mm", "right_mm"), fields[2:5], strict=True):
        if f == b"":
            dist.append(max_mm)
            dropouts += 1
        else:
            dist.append(_decimal(f, name, 0, max_mm))
    return SerialReading(seq, dist[0] / 1000, dist[1] / 1000, dist[2] / 1000, max_mm / 1000, dropouts)


def encode_line(
    seq: int, left_mm: int | None, front_mm: int | None, right_mm: int | None, max_mm: int = 4000
) -> bytes:
    """One protocol line (with "\\r\\n"); a distance of None encodes a dropout (empty field).

    Used by tests and board simulators; validates its arguments like the parser does.
    """
    parts = [SENTENCE, str(int(seq) % SEQ_MOD).encode()]
    if not 1 <= max_mm <= MAX_RANGE_MM:
        raise ProtocolError(f"max_mm {max_mm} is outside [1, {MAX_RANGE_MM}]")
    for name, d in (("left_mm", left_mm), ("front_mm", front_mm), ("right_mm", right_mm)):
        if d is None:
            parts.append(b"")
            continue
        if not 0 <= d <= max_mm:
            raise ProtocolError(f"{name} {d} is outside [0, {max_mm}]")
        parts.append(str(int(d)).encode())
    parts.append(str(int(max_mm)).encode())
    body = b",".join(parts)
    return b"$" + body + b"*" + f"{checksum(body):02X}".encode() + b"\r\n"


class SerialRangerSource:
    """Reads CRNG lines from a serial port and yields `SerialReading`s; bad lines are counted, never raised.

    Parameters
    ----------
    port : device path or pyserial URL (``serial.serial_for_url``).
    baudrate : bits per second (default 115200).
    timeout : seconds one read may block (default 0.1 s).

    Counters: ``accepted``, ``rejected`` (lines), ``missed`` (frames skipped
    according to ``seq``), ``resyncs`` (``seq`` repeated, stepped back or
    restarted), ``last_error`` (why the last line was rejected). A port that
    fails (unplugged, closed by the other end) raises ``serial.SerialException``:
    that is a lost sensor, not a bad line, and the node must report it.
    """

    def __init__(self, port: str, baudrate: int = 115200, timeout: float = 0.1):
        import serial  # pyserial; imported here so that parsing needs no serial stack

        self._serial = serial.serial_for_url(port, baudrate=baudrate, timeout=timeout)
        self._buf = b""
        self._discarding = False  # inside an over-long line: drop bytes until its end
        self._last_seq: int | None = None
        self.accepted = 0
        self.rejected = 0
        self.missed = 0
        self.resyncs = 0
        self.last_error = ""

    def close(self) -> None:
        """Close the port (idempotent)."""
        self._serial.close()

    def __enter__(self) -> SerialRangerSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _reject(self, why: str) -> None:
        self.rejected += 1
        self.last_error = why

    def read(self) -> SerialReading | None:
        """Consume at most one complete line; the reading, or None (timeout, partial or rejected line)."""
        chunk = self._serial.read_until(b"\n", MAX_LINE + 1 - len(self._buf))
        if not chunk:
            return None
        if not chunk.endswith(b"\n"):
            self._buf += chunk
            if len(self._buf) > MAX_LINE:
                # No terminator within the limit: the line is garbage; resynchronise on the next "\n".
                self._buf = b""
                if not self._discarding:
                    self._reject(f"line longer than {MAX_LINE} bytes")
                self._discarding = True
            return None
        line, self._buf = self._buf + chunk, b""
        if self._discarding:
            self._discarding = False
            return None
        try:
            reading = parse_line(line)
        except ProtocolError as e:
            self._reject(str(e))
            return None
        if self._last_seq is not None:
            gap = (reading.seq - self._last_seq - 1) % SEQ_MOD
            # A "gap" of more than half the counter is a repeat, a step back or a board
            # restart, not tens of thousands of lost frames.
            if gap < SEQ_MOD // 2:
                self.missed += gap
            else:
                self.resyncs += 1
        self._last_seq = reading.seq
        self.accepted += 1
        return reading

    def readings(
        self, duration: float | None = None, max_readings: int | None = None
    ) -> Iterator[SerialReading]:
        """Yield readings until `duration` seconds pass, `max_readings` arrived, or the port is closed."""
        deadline = None if duration is None else time.monotonic() + duration
        n = 0
        while self._serial.is_open and (max_readings is None or n < max_readings):
            if deadline is not None and time.monotonic() >= deadline:
                return
            r = self.read()
            if r is not None:
                n += 1
                yield r

    def __iter__(self) -> Iterator[SerialReading]:
        return self.readings()
