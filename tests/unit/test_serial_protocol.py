"""CRNG serial line protocol: parsing, rejection, and a pyserial reader on a real pseudo-terminal."""

import os
import time

import pytest
from hypothesis import given
from hypothesis import strategies as st

from services.ultrasonics.serial_protocol import (
    MAX_LINE,
    ProtocolError,
    SerialRangerSource,
    SerialReading,
    checksum,
    encode_line,
    parse_line,
)


def framed(body: bytes, cc: int | None = None) -> bytes:
    """A line around `body` with its correct (or a given) checksum."""
    return b"$" + body + b"*" + f"{checksum(body) if cc is None else cc:02X}".encode() + b"\r\n"


def test_known_line():
    line = b"$CRNG,17,1100,2300,3000,4000*34\r\n"
    assert encode_line(17, 1100, 2300, 3000) == line
    assert parse_line(line) == SerialReading(17, 1.1, 2.3, 3.0, 4.0, 0)
    assert parse_line(line.rstrip(b"\r\n")) == parse_line(line)  # terminator optional
    assert parse_line(b"$CRNG,17,1100,2300,3000,4000*34\n") == parse_line(line)  # bare \n
    assert parse_line("$CRNG,17,1100,2300,3000,4000*34") == parse_line(line)  # str accepted
    assert parse_line(framed(b"CRNG,17,1100,2300,3000,4000").replace(b"*34", b"*34")) == parse_line(line)


def test_dropout_field():
    line = encode_line(18, None, 250, 4000)
    assert line == b"$CRNG,18,,250,4000,4000*0A\r\n"
    assert parse_line(line) == SerialReading(18, 4.0, 0.25, 4.0, 4.0, 1)


@given(
    seq=st.integers(0, 65535),
    max_mm=st.integers(1, 10000),
    data=st.data(),
)
def test_round_trip(seq, max_mm, data):
    vals = [data.draw(st.none() | st.integers(0, max_mm)) for _ in range(3)]
    r = parse_line(encode_line(seq, *vals, max_mm=max_mm))
    assert r.seq == seq and r.max_range == max_mm / 1000
    assert [r.d_left, r.d_front, r.d_right] == [(max_mm if v is None else v) / 1000 for v in vals]
    assert r.dropouts == sum(v is None for v in vals)


BAD = [
    (b"", "does not start with"),
    (b"hello world\r\n", "does not start with"),
    (b" $CRNG,1,1,1,1,4000*00\r\n", "does not start with"),
    (b"$CRNG,17,1100,2300,3000,4000\r\n", "two checksum digits"),
    (b"$CRNG,17,1100,2300,3000,4000*35\r\n", "checksum mismatch"),
    (b"$CRNG,17,1100,2300,3000,4000*G1\r\n", "not hexadecimal"),
    (framed(b"GPGGA,17,1100,2300,3000,4000"), "unknown sentence"),
    (framed(b"CRNG,17,1100,2300,3000"), "needs 5 fields"),
    (framed(b"CRNG,17,1100,2300,3000,4000,1"), "needs 5 fields"),
    (framed(b"CRNG,17,11a0,2300,3000,4000"), "left_mm must be 1-5 decimal digits"),
    (framed(b"CRNG,17,1100,-23,3000,4000"), "front_mm must be 1-5 decimal digits"),
    (framed(b"CRNG,17,1100,+23,3000,4000"), "front_mm must be 1-5 decimal digits"),
    (framed(b"CRNG,17,1100,2300,3000.5,4000"), "right_mm must be 1-5 decimal digits"),
    (framed(b"CRNG,17,1100,2300,4001,4000"), "right_mm 4001 is outside"),
    (framed(b"CRNG,17,1100,2300,3000,0"), "max_mm 0 is outside"),
    (framed(b"CRNG,17,1100,2300,3000,20000"), "max_mm 20000 is outside"),
    (framed(b"CRNG,70000,1100,2300,3000,4000"), "seq 70000 is outside"),
    (framed(b"CRNG,,1100,2300,3000,4000"), "seq must be"),
    (framed(b"CRNG,1,1100,2300,3000,"), "max_mm must be"),
    ("$CRNG,1,1,1,1,4000*00 é", "non-ASCII"),
    (b"$CRNG,1,1,1,1,4000*00\xff\r\n", "non-ASCII"),
    (b"$" + b"9" * MAX_LINE + b"*00\r\n", "longer than"),
]


@pytest.mark.parametrize("line,pattern", BAD)
def test_rejections(line, pattern):
    with pytest.raises(ProtocolError, match=pattern):
        parse_line(line)
    assert issubclass(ProtocolError, ValueError)


def test_lowercase_checksum_accepted():
    assert parse_line(b"$CRNG,18,,250,4000,4000*0a\r\n").dropouts == 1


def test_encode_validates():
    with pytest.raises(ProtocolError, match="front_mm 5000 is outside"):
        encode_line(1, 10, 5000, 10, max_mm=4000)


def collect(src: SerialRangerSource, n: int, timeout_s: float = 3.0) -> list[SerialReading]:
    out = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        r = src.read()
        if r is not None:
            out.append(r)
    return out


@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    try:
        yield master, os.ttyname(slave)
    finally:
        os.close(master)
        os.close(slave)


def test_pty_round_trip_counts_bad_lines(pty_pair):
    master, name = pty_pair
    with SerialRangerSource(name, baudrate=115200, timeout=0.05) as src:
        # pyserial has put the tty in raw mode by now, so bytes pass unchanged
        stream = b"".join(
            [
                b"\x00\x13garbage at power-up\r\n",
                encode_line(1, 1100, 2300, 3000),
                encode_line(2, 900, None, 3000),
                b"$CRNG,3,1100,2300,3000,4000*00\r\n",  # bad checksum
                b"Z" * 200 + b"\r\n",  # over-long noise, resynchronised at its end
                encode_line(5, 500, 600, 700),  # frame 4 lost
                framed(b"CRNG,6,abc,600,700,4000"),  # non-numeric
            ]
        )
        os.write(master, stream)
        # a line split across two writes is reassembled
        half = encode_line(7, 10, 20, 30)
        os.write(master, half[:9])
        time.sleep(0.1)
        os.write(master, half[9:])
        got = collect(src, 4)
        assert [r.seq for r in got] == [1, 2, 5, 7]
        assert got[1].dropouts == 1 and got[1].d_front == 4.0
        assert got[2].d_left == pytest.approx(0.5, abs=1e-12)
        # rejected: power-up garbage, bad checksum, over-long noise, non-numeric;
        # missed: frames 3 and 6 (rejected) and 4 (never sent), by their seq
        assert (src.accepted, src.rejected, src.missed) == (4, 4, 3)
        assert "left_mm must be 1-5 decimal digits" in src.last_error
        assert src.read() is None  # nothing pending: a timeout, not an exception


def test_readings_iterator_on_loop_url():
    src = SerialRangerSource("loop://", timeout=0.01)
    try:
        src._serial.write(
            encode_line(65535, 1, 2, 3) + b"junk\n" + encode_line(0, 4, 5, 6) + encode_line(0, 4, 5, 6)
        )
        got = list(src.readings(duration=1.0, max_readings=3))
        assert [r.seq for r in got] == [65535, 0, 0]  # wrap without a gap, then a repeat
        assert (src.rejected, src.missed, src.resyncs) == (1, 0, 1)
        assert list(src.readings(duration=0.05)) == []
    finally:
        src.close()
