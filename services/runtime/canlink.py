"""A CAN bus between processes on one machine: a python-can interface over UDP unicast on 127.0.0.1.

python-can's `virtual` bus lives inside one process, and there is no vcan here; this interface lets the
motor bridge and the simulated ODrive, each its own process, share one bus on loopback. Channel
`127.0.0.1:PORT`: the first bus to open the channel binds PORT and *hosts* it (a hub that forwards every
frame to every other member); the others bind an ephemeral port and register with the hub by sending it
frames or a keep-alive every `KEEPALIVE_S`. As on a real bus a member does not receive its own frames, and a
member the hub has not heard from for `MEMBER_TIMEOUT_S` is forgotten. Only 127.0.0.1 is accepted (never a
multicast group or another host). Datagram: struct `<IBB8s` = arbitration id, flags (bit 0 RTR, bit 1 error
frame, bit 2 extended id), DLC, data padded to 8 bytes.

Use `open_bus("cushion_loopback:127.0.0.1:PORT")` or `open_bus("socketcan:can0")` (the robot). The entry point
`can.interface: cushion_loopback` in pyproject.toml makes `can.Bus(interface="cushion_loopback", ...)` work
once the package is (re)installed; `open_bus` instantiates the class directly, so it works either way.
"""

from __future__ import annotations

import queue
import socket
import struct
import threading
import time

import can

from .errors import ConfigError

INTERFACE = "cushion_loopback"
_FMT = struct.Struct("<IBB8s")
_HELLO = b"cushion-can-hello"
KEEPALIVE_S = 0.5
MEMBER_TIMEOUT_S = 2.0
RCVBUF_BYTES = 4 << 20
_RTR, _ERR, _EXT = 1, 2, 4


def pack(msg: can.Message) -> bytes:
    flags = (_RTR if msg.is_remote_frame else 0) | (_ERR if msg.is_error_frame else 0) | \
        (_EXT if msg.is_extended_id else 0)
    data = bytes(msg.data)
    return _FMT.pack(msg.arbitration_id, flags, msg.dlc if msg.is_remote_frame else len(data), data.ljust(8, b"\0"))


def unpack(datagram: bytes) -> can.Message | None:
    """The frame in a datagram, or None for anything that is not one (a keep-alive, garbage)."""
    if len(datagram) != _FMT.size:
        return None
    arb, flags, dlc, data = _FMT.unpack(datagram)
    if dlc > 8:
        return None
    rtr = bool(flags & _RTR)
    return can.Message(arbitration_id=arb, is_remote_frame=rtr, is_error_frame=bool(flags & _ERR),
                       is_extended_id=bool(flags & _EXT), dlc=dlc, data=b"" if rtr else data[:dlc],
                       timestamp=time.time(), check=False)


def parse_channel(channel: str) -> tuple[str, int]:
    host, _, port = str(channel).rpartition(":")
    try:
        p = int(port)
    except ValueError:
        p = -1
    if host != "127.0.0.1" or not (1 <= p <= 65535):
        raise ConfigError(f"{INTERFACE} channel must be 127.0.0.1:PORT (loopback only), got {channel!r}")
    return host, p


class LoopbackBus(can.BusABC):
    """python-can bus over UDP unicast on 127.0.0.1 (see the module docstring)."""

    def __init__(self, channel: str, can_filters=None, **kwargs) -> None:
        host, port = parse_channel(channel)
        self._hub_addr = (host, port)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # A CAN bus does not lose an acknowledged frame; a datagram is lost when the receiver's socket buffer
        # overflows while its process stalls (the default, about 280 frames, is 0.2 s of arming plus 1 kHz
        # garbage). The kernel caps the request at net.core.rmem_max.
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
        try:
            self._sock.bind(self._hub_addr)
            self.is_hub = True
        except OSError:
            self._sock.bind((host, 0))
            self.is_hub = False
        self._sock.settimeout(0.1)
        self._members: dict[tuple[str, int], float] = {}
        self._lock = threading.Lock()
        self._rx: queue.Queue[can.Message] = queue.Queue(maxsize=10000)
        self._closed = threading.Event()
        self._last_sent = 0.0
        self.channel_info = f"{INTERFACE} {host}:{port} ({'hub' if self.is_hub else 'member'})"
        self.dropped = 0  # frames lost because the receive queue was full
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        self._thread = threading.Thread(target=self._reader, name="canlink", daemon=True)
        self._thread.start()
        if not self.is_hub:
            self._hello()

    # -- transport ------------------------------------------------------------------------
    def _hello(self) -> None:
        self._sendto(_HELLO, self._hub_addr)

    def _sendto(self, data: bytes, addr) -> None:
        try:
            self._sock.sendto(data, addr)
            self._last_sent = time.monotonic()
        except OSError:
            pass  # a hub that is not (yet) there: as on an unterminated bus, the frame is lost

    def _reader(self) -> None:
        while not self._closed.is_set():
            if not self.is_hub and time.monotonic() - self._last_sent > KEEPALIVE_S:
                self._hello()
            try:
                data, addr = self._sock.recvfrom(64)
            except TimeoutError:
                continue
            except OSError:
                if self._closed.is_set():
                    return
                continue
            now = time.monotonic()
            if self.is_hub:
                with self._lock:
                    self._members[addr] = now
                    stale = [a for a, t in self._members.items() if now - t > MEMBER_TIMEOUT_S]
                    for a in stale:
                        del self._members[a]
                    others = [a for a in self._members if a != addr]
                if data != _HELLO:
                    for a in others:
                        self._sendto(data, a)
            msg = unpack(data)
            if msg is None:
                continue
            try:
                self._rx.put_nowait(msg)
            except queue.Full:
                self.dropped += 1

    # -- python-can -----------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self._closed.is_set():
            raise can.CanOperationError("bus is shut down")
        data = pack(msg)
        if self.is_hub:
            with self._lock:
                members = list(self._members)
            for a in members:
                self._sendto(data, a)
        else:
            self._sendto(data, self._hub_addr)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            return self._rx.get(timeout=timeout) if timeout != 0 else self._rx.get_nowait(), False
        except queue.Empty:
            return None, False

    def shutdown(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        super().shutdown()
        self._sock.close()
        self._thread.join(timeout=1.0)


def free_udp_port() -> int:
    """A free UDP port on 127.0.0.1 (a loopback channel for a run)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def open_bus(spec: str) -> can.BusABC:
    """A bus from `INTERFACE:CHANNEL` (`socketcan:can0`, `cushion_loopback:127.0.0.1:PORT`); ConfigError if bad."""
    interface, sep, channel = spec.partition(":")
    if not sep or not interface or not channel:
        raise ConfigError(f"--can expects INTERFACE:CHANNEL (e.g. socketcan:can0), got {spec!r}")
    if interface == INTERFACE:
        return LoopbackBus(channel)
    try:
        return can.Bus(interface=interface, channel=channel)
    except (can.CanError, NotImplementedError, OSError, ValueError) as exc:
        raise ConfigError(f"cannot open CAN bus {spec!r}: {exc}") from None
