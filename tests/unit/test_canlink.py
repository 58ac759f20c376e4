"""The loopback CAN interface: frames between buses over UDP unicast on 127.0.0.1 (no echo, flags kept)."""

import can
import pytest

from services.runtime.canlink import LoopbackBus, free_udp_port, open_bus, pack, unpack
from services.runtime.errors import ConfigError


def recv(bus, timeout=2.0):
    return bus.recv(timeout)


def test_frames_reach_every_other_member_and_never_their_sender():
    channel = f"127.0.0.1:{free_udp_port()}"
    hub, a, b = LoopbackBus(channel), open_bus(f"cushion_loopback:{channel}"), LoopbackBus(channel)
    try:
        assert hub.is_hub and not a.is_hub and not b.is_hub
        # The members register with their keep-alive; wait (bounded) until the hub forwards to both.
        for _ in range(50):
            hub.send(can.Message(arbitration_id=0x001, data=b"\x01", is_extended_id=False))
            if recv(a, 0.1) is not None and recv(b, 0.1) is not None:
                break
        else:
            pytest.fail("the members never got the hub's frames")
        while recv(a, 0.05) or recv(b, 0.05):
            pass
        a.send(can.Message(arbitration_id=0x02E, data=bytes([0, 0, 0xC0, 0x3F]), is_extended_id=False))
        m_hub, m_b = recv(hub), recv(b)
        for m in (m_hub, m_b):
            assert m.arbitration_id == 0x02E and bytes(m.data) == bytes([0, 0, 0xC0, 0x3F]) and not m.is_remote_frame
        assert recv(a, 0.2) is None, "own frames are not echoed"
        b.send(can.Message(arbitration_id=0x009, is_remote_frame=True, dlc=8, is_extended_id=False))
        for m in (recv(hub), recv(a)):  # the hub forwards a member's frame to the other members
            assert m.is_remote_frame and m.dlc == 8 and bytes(m.data) == b""
        hub.send(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8), is_extended_id=False))
        assert recv(a).is_error_frame
    finally:
        for bus in (a, b, hub):
            bus.shutdown()


def test_pack_round_trips_and_garbage_is_not_a_frame():
    m = can.Message(arbitration_id=0x7FF, data=b"\x01\x02", is_extended_id=False)
    u = unpack(pack(m))
    assert u.arbitration_id == 0x7FF and bytes(u.data) == b"\x01\x02" and u.dlc == 2
    assert unpack(b"hello") is None


@pytest.mark.parametrize("spec", ["cushion_loopback:10.0.0.1:5000", "cushion_loopback:224.0.0.1:5000",
                                  "cushion_loopback:127.0.0.1:x", "can0", "nosuch:x"])
def test_bad_specs_are_config_errors(spec):
    with pytest.raises(ConfigError):
        open_bus(spec)
