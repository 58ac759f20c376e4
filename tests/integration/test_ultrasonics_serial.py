"""The ultrasonics service on a serial line: a pseudo-terminal plays the sensor board."""

import os
import threading

import pytest

from schemas import Ranges, ServiceStatus
from services.runtime.bus import Node, build_config, wait_alive
from services.runtime.launch import Stack
from services.ultrasonics.serial_protocol import encode_line

pytestmark = pytest.mark.integration


def test_serial_board_lines_become_ranges_and_garbage_is_counted(tmp_path):
    master, slave = os.openpty()
    port = os.ttyname(slave)
    with Stack(tmp_path / "logs") as stack:
        stack.start_router()
        with Node("probe", "r1", build_config(connect=[stack.endpoint])) as probe:
            got: list[Ranges] = []
            five = threading.Event()

            def on_ranges(msg):
                got.append(msg)
                if len(got) >= 5:
                    five.set()

            probe.subscribe("sense/ranges", on_ranges)
            stack.start("ultrasonics", ["--source", "serial", "--port", port, "--clock", "wall"])
            assert not wait_alive(probe, ["ultrasonics"], timeout=20), stack.procs["ultrasonics"].tail()
            lines = [encode_line(1, 1100, 2300, 3000), b"$CRNG,garbage*00\r\n", encode_line(2, None, 250, 4000),
                     b"\xff\xfe not a line\n", encode_line(3, 500, 600, 700), encode_line(4, 800, 900, 1000),
                     b"$CRNG,5,1,2,3,4000*FF\r\n", encode_line(5, 10, 20, 30)]
            for line in lines:
                os.write(master, line)
            assert five.wait(10), f"only {len(got)} readings arrived"
            assert (got[0].d_left, got[0].d_front, got[0].d_right) == (1.1, 2.3, 3.0)
            assert got[1].dropouts == 1 and got[1].d_left == got[1].max_range == 4.0
            status = probe.get("diag/ultrasonics", ServiceStatus, timeout=5.0, wait=True)[0]
            assert status.rejected.get("serial") == 3, status
            assert stack.procs["ultrasonics"].alive(), "bad lines never stop the service"
    os.close(master)
    os.close(slave)
