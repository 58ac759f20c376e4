"""The robot path's fault matrix, end to end: `cushion run --plant robot` (motor bridge, simulated ODrive,
controller, reference, enforcing monitor; wall clock; real processes over a real router and the loopback CAN
link), a fault injected mid-motion, and what follows it measured.

A `Sniffer` joins the CAN link as a listening member before the bridge starts (the simulated ODrive hosts the
link and forwards every frame to every member): the lifecycle and each fault's reaction are read off the bus
itself. A `Probe` session on the run's router times the fault (the
simulated ODrive publishes each injected fault, stamped on the wall clock, the moment it fires) and the e-stops
(arrival, wall clock), and keeps the simulator's true state (`sim/truth`) for the peak |θ̇| during the stop.
Each case prints one line of figures (`pytest -s`)."""

from __future__ import annotations

import contextlib
import math
import re
import signal
import socket
import struct
import threading
import time

import can
import pytest
import zenoh

from schemas import EStop, Keys, ServiceStatus, SimTruth, WheelForces, codec
from services.common import cansimple as cs
from services.common.limits import A_SAFE
from services.run.cli import EXIT_ESTOP, EXIT_FAILED, EXIT_OK, run
from services.runtime import canlink
from services.runtime.config import DEPLOY_DIR
from services.runtime.launch import Stack

pytestmark = pytest.mark.integration

DURATION_S = 2.5  # the bridge's run (wall s)
FAULT_AT_S = 1.0  # after the robot was let go (all axes in closed loop): on eq. (28)'s first stretch, at 0.5 m/s
NODES = (0, 1, 2)
#: The bridge's parameters here: deploy/params/bridge.toml but for two timeouts that a process stall trips. On
#: this shared 2-core machine the simulated ODrive's process stalls (measured: estimates 55 ms apart at load 9, a
#: false "encoder estimates missing" under the deployed 50 ms; a real ODrive sends every 10 ms), and so does the
#: bridge's (states 215 ms apart at load 12: the deployed 0.1 s axis watchdog tripped, WATCHDOG_TIMER_EXPIRED).
ENCODER_TIMEOUT_S = 0.15
WATCHDOG_S = 0.3  # the simulated axes' watchdog_timeout (--watchdog-timeout) and the bridge's watchdog_timeout_s


class Probe:
    """A second session on the run's router: sim/truth, safety/estop and diag/odrive with their arrival (wall ns)."""

    def __init__(self, stack, robot: str = "r1"):
        self.session = zenoh.open(stack.client_config("operator"))  # every principal may read
        self.lock = threading.Lock()
        self.truth: list[SimTruth] = []
        self.estops: list[tuple[int, EStop]] = []
        self.odrive: list[ServiceStatus] = []
        keys = Keys(robot)
        for rel, tp, keep in (("sim/truth", SimTruth, self.truth), ("diag/odrive", ServiceStatus, self.odrive)):
            self.session.declare_subscriber(keys[rel], self._keeper(tp, keep))
        self.session.declare_subscriber(keys["safety/estop"], self._on_estop)

    def _keeper(self, tp, keep):
        def on(sample):
            msg = codec.decode(tp, sample.payload.to_bytes())
            with self.lock:
                keep.append(msg)
        return on

    def _on_estop(self, sample):
        msg = codec.decode(EStop, sample.payload.to_bytes())
        with self.lock:
            self.estops.append((time.time_ns(), msg))

    def fault_ns(self) -> int | None:
        """When the simulated ODrive's first injected fault fired (wall ns: the stamp of the status it published)."""
        with self.lock:
            return next((st.stamp_ns for st in self.odrive if any(e.startswith("fault injected") for e in st.events)),
                        None)

    def first_estop(self) -> tuple[int, EStop] | None:
        with self.lock:
            return next(((t, e) for t, e in self.estops if e.engaged), None)

    def close(self) -> None:
        self.session.close()


def udp_bound(port: int) -> bool:
    """Whether a UDP socket is bound to 127.0.0.1:port (Linux /proc/net/udp; looking does not bind it, so it does
    not race the process that is about to)."""
    with open("/proc/net/udp") as f:
        return any(line.split()[1] == f"0100007F:{port:04X}" for line in list(f)[1:])


class Sniffer:
    """A member of the loopback CAN link that only listens: every frame on the link, with its arrival (wall ns).

    It joins just before the bridge starts (`robot_run` wraps `Stack.start`), once the simulated ODrive hosts the
    link, and waits until the hub forwards to it, so it sees the bridge's first frame."""

    def __init__(self):
        self.bus: canlink.LoopbackBus | None = None
        self.frames: list[tuple[int, can.Message]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)

    def join(self, port: int, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while not udp_bound(port):  # the simulated ODrive, just started, has not opened the link yet
            assert time.monotonic() < deadline, "the simulated ODrive never opened the CAN link"
            time.sleep(0.05)  # polling a port, bounded by the deadline
        self.bus = canlink.LoopbackBus(f"127.0.0.1:{port}")
        assert not self.bus.is_hub, "the simulated ODrive hosts the link"
        with contextlib.suppress(OSError):  # room for bursts while this (busy) process is not scheduled
            self.bus._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        while (m := self.bus.recv(0.1)) is None:
            assert time.monotonic() < deadline, "the hub never forwarded a frame to the sniffer"
        self.frames.append((time.time_ns(), m))
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            m = self.bus.recv(0.05)
            if m is not None:
                self.frames.append((time.time_ns(), m))

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        if self.bus is not None:
            self.bus.shutdown()

    def standard(self, t0: int = 0, t1: int | None = None) -> list[tuple[int, cs.Frame]]:
        """The 11-bit frames (not error frames) that arrived in [t0, t1), as (wall ns, Frame)."""
        return [(t, cs.Frame(m.arbitration_id, bytes(m.data), m.is_remote_frame)) for t, m in list(self.frames)
                if not m.is_extended_id and not m.is_error_frame and t >= t0 and (t1 is None or t < t1)]


#: Garbage a third member sends, in turn, at 1 kHz: (id, data, rtr, extended). None of it is an axis's own frame
#: (`services.bridge.core.AXIS_SENDS` on an axis's id), none is a valid command to an axis.
GARBAGE = [
    (0x7E9, b"\x01\x02\x03\x04\x05", False, False),  # node 63 (not ours), Get_Encoder_Estimates with DLC 5
    (0x123, bytes(8), False, False),  # node 9, a well-formed Get_Error: another device
    (0x017, b"\xff" * 8, False, False),  # node 0, cmd 0x17: outside the subset (an ODrive's other messages)
    (0x03D, b"\x00\x00\x80\x7f" * 2, False, False),  # node 1, cmd 0x1D: outside the subset
    (0x04E, b"\x00\x00\x80", False, False),  # node 2, Set_Input_Torque with DLC 3
    (0x027, b"\x08\x00", False, False),  # node 1, Set_Axis_State with DLC 2
    (0x047, b"", True, False),  # node 2, an RTR for Set_Axis_State (not a Get_*)
    (0x009, struct.pack("<ff", 1e4, 1e3), False, True),  # a 29-bit id whose low 11 bits are axis 1's estimates
    (0x00F, struct.pack("<ff", math.nan, math.inf), False, False),  # node 0, Set_Limits with NaN / inf
    (0x7FF, b"", False, False),  # node 63, cmd 0x1F: outside the subset, DLC 0
]
GARBAGE_REJECTED = 8  # of each 10: the bridge's rejected_frames (the other two are foreign_frames)


class Garbage:
    """A third member of the link sending GARBAGE at 1 kHz (paced on a 1 ms grid) from a thread."""

    def __init__(self, channel: str):
        self.bus = canlink.LoopbackBus(channel)
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._send, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _send(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            arb, data, rtr, ext = GARBAGE[self.sent % len(GARBAGE)]
            self.bus.send(can.Message(arbitration_id=arb, data=data, is_remote_frame=rtr, is_extended_id=ext,
                                      dlc=4 if rtr else len(data), check=False))
            self.sent += 1
            next_t += 0.001
            time.sleep(max(0.0, next_t - time.monotonic()))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.bus.shutdown()


#: What a process stall trips (a timeout), as opposed to what a fault or garbage would cause.
STALL_REASONS = ("missing", "WATCHDOG_TIMER_EXPIRED", "no safety/status", "stale")
_START = Stack.start
ATTEMPTS = 3


def robot_run(run_args, tmp_path, monkeypatch, name: str, faults=(), action=None,
              encoder_timeout_s: float = ENCODER_TIMEOUT_S, expect: str | None = None):
    """One robot run with `faults` for the simulated ODrive; `action(stack, watch, probe, sniffer)` runs in the
    run's hook (after every service started). Returns (code, summary, probe, sniffer, watch).

    A run whose first e-stop by the bridge is a timeout (STALL_REASONS) other than the one expected (`expect`, the
    reason's beginning; None: no e-stop is expected) measured the machine, not the fault: a process stall (the
    simulator's or the bridge's) stopped the robot. It is run again, up to ATTEMPTS times, and said so."""
    for attempt in range(1, ATTEMPTS + 1):
        out = _robot_run(run_args, tmp_path / f"try{attempt}", monkeypatch, name, faults, action, encoder_timeout_s)
        with out[2].lock:
            first = next((e for _, e in out[2].estops if e.engaged and e.source == "bridge"), None)
        if (attempt < ATTEMPTS and first is not None and any(r in first.reason for r in STALL_REASONS)
                and (expect is None or not first.reason.startswith(expect))):
            print(f"\n(run again: a stall on this machine stopped the robot: {first.reason!r})")
            continue
        return out
    return out


def _robot_run(run_args, tmp_path, monkeypatch, name, faults, action, encoder_timeout_s):
    tmp_path.mkdir(parents=True, exist_ok=True)
    sniffer = Sniffer()
    start = _START

    def start_listening(self, name, args, *more, **kw):
        if name == "bridge":  # the link is up (the simulated ODrive hosts it): listen before the bridge speaks
            sniffer.join(int(args[args.index("--can") + 1].rpartition(":")[2]))
        return start(self, name, args, *more, **kw)

    monkeypatch.setattr(Stack, "start", start_listening)
    text = (DEPLOY_DIR / "stacks" / "twin.toml").read_text()
    odrive = 'args = ["--can", "{can}", "--scenario", "{scenario}", "--load-kg", "{load_kg}"]'
    assert odrive in text
    text = text.replace(odrive, odrive[:-1] + f', "--watchdog-timeout", "{WATCHDOG_S}"'
                        + "".join(f', "--fault", "{f}"' for f in faults) + "]")
    params = (DEPLOY_DIR / "params" / "bridge.toml").read_text()
    for key, value in (("encoder_timeout_s", encoder_timeout_s), ("watchdog_timeout_s", WATCHDOG_S)):
        assert f"\n{key} = " in params
        params = re.sub(rf"\n{key} = [0-9.]+ ", f"\n{key} = {value} ", params)
    (tmp_path / "bridge.toml").write_text(params)
    text = text.replace('params = "../params/bridge.toml"', 'params = "bridge.toml"')
    (tmp_path / f"{name}.toml").write_text(text)
    args = run_args("--scenario", "eq28", "--gains", "paper-safe", "--plant", "robot", "--no-record", "--stack",
                    str(tmp_path / f"{name}.toml"), name=f"{name}-{tmp_path.name}")
    args.duration = DURATION_S
    seen = {}

    def hook(stack, watch):
        seen["probe"], seen["watch"] = Probe(stack), watch
        if action is not None:
            action(stack, watch, seen["probe"], sniffer)

    try:
        code, s = run(args, on_started=hook)
    finally:
        sniffer.close()
        if "probe" in seen:
            seen["probe"].close()
    return code, s, seen["probe"], sniffer, seen["watch"]


def wait_run_time(watch, t_s: float, timeout: float = 30.0) -> int:
    """Wait for the bridge's state t_s (s) after its first one; its stamp (wall ns)."""
    assert watch.wait_state(1, timeout), "no state from the bridge"
    t_ns = min(watch.states) + round(t_s * 1e9)
    assert watch.wait_state(t_ns, timeout)
    return t_ns


#: Failures of a run that are the machine's, not a crash: a process stall of over 0.1 s leaves a gap in the
#: bridge's states (`services/run/summary.py`, WALL_GAP_S; measured 215 ms at load 12).
STALLS = ("the state stream has", "the run covered")


def stalls_only(s: dict) -> bool:
    """Whether the run's failures are gaps alone, the states still reaching the run's end."""
    return (all(f.startswith(STALLS) for f in s["failures"])
            and (s["observed"]["last_s"] or 0) >= DURATION_S - 0.05)


def assert_code(code: int, s: dict, want: int) -> None:
    """The run's exit code is `want`, or 1 for stalls alone (then said in the output)."""
    if code == EXIT_FAILED and s["failures"] and stalls_only(s):
        print(f"\n(a stall on this machine: {s['failures']})")
        return
    assert code == want, (s["failures"], s["safety"]["estops"])


def assert_nothing_crashed(s: dict) -> None:
    """Every service exited 0 when stopped, and every one but the plant answered the final diagnostics query."""
    assert stalls_only(s), s["failures"]
    assert all(c == 0 for n, c in s["exit_codes"].items()), s["exit_codes"]
    services = s["observed"]["services"]
    assert all(v["answered_at_end"] for n, v in services.items() if n not in ("bridge", "run")), services
    assert services["bridge"]["state"] == "done", services["bridge"]


def peak_theta_dot(probe: Probe, after_ns: int) -> float:
    """The true peak |θ̇| (rad/s) from after_ns to the end of the run (sim/truth, 100 Hz)."""
    with probe.lock:
        return max(abs(m.Xdot[2]) for m in probe.truth if m.stamp_ns >= after_ns)


def speed_at(probe: Probe, t_ns: int) -> float:
    with probe.lock:
        m = min(probe.truth, key=lambda m: abs(m.stamp_ns - t_ns))
    return math.hypot(m.Xdot[0], m.Xdot[1])


def counters(watch, service: str = "bridge") -> dict[str, int]:
    extra = watch.diags[service].extra
    keys = ("refused_forces", "rejected_frames", "foreign_frames", "error_frames", "faults", "heartbeats",
            "encoder_frames", "monitor_losses", "skipped_periods")
    return {k: int(extra.get(k, 0)) for k in keys}


def torque_frames(frames) -> list[tuple[int, float]]:
    return [(f.node_id, struct.unpack("<f", f.data)[0]) for _, f in frames if f.cmd_id == cs.SET_INPUT_TORQUE]


# -- the fault matrix --------------------------------------------------------------------------------------------

#: (case, --fault of the simulated ODrive, the e-stop's reason begins with, the faulted axis's node or None)
SIM_FAULTS = [
    ("axis-error", f"axis-error:2:{FAULT_AT_S}", "axis 2 (node 1): error 0x00000020 DRV_FAULT", 1),
    ("heartbeat-loss", f"heartbeat-loss:3:{FAULT_AT_S}", "axis 3 (node 2): heartbeat missing (for 0.", 2),
    ("bus-off", f"bus-off:{FAULT_AT_S}", "CAN bus-off (error frame)", None),
    ("frozen", f"frozen:1:{FAULT_AT_S}", "axis 1 (node 0): encoder estimates missing (for 0.", 0),
    ("encoder-loss", f"encoder-loss:3:{FAULT_AT_S}", "axis 3 (node 2): encoder estimates missing (for 0.", 2),
    # Axis 2, not 1: on eq. (28)'s first stretch (along x at θ = 0) wheel 1's rim hardly turns, and a stuck
    # estimate of a wheel at rest cannot be told from a wheel at rest (services/bridge/core.py).
    ("encoder-stuck", f"encoder-stuck:2:{FAULT_AT_S}", "axis 2 (node 1): encoder estimates frozen (unchanged for 0.",
     1),
]


@pytest.mark.parametrize(("case", "fault", "reason", "node"), SIM_FAULTS, ids=[c[0] for c in SIM_FAULTS])
def test_each_axis_fault_is_an_estop_naming_it_and_the_robot_stops_within_a(case, fault, reason, node, run_args,
                                                                            tmp_path, monkeypatch):
    code, s, probe, sniffer, watch = robot_run(run_args, tmp_path, monkeypatch, case, [fault], expect=reason)
    assert_code(code, s, EXIT_ESTOP)
    assert_nothing_crashed(s)
    t_fault = probe.fault_ns()
    first = probe.first_estop()
    assert t_fault is not None and first is not None, (probe.odrive[-1:], probe.estops)
    t_estop, e = first
    assert e.source == "bridge" and e.reason.startswith(reason), e
    latency = (t_estop - t_fault) / 1e9
    peak = peak_theta_dot(probe, t_fault)
    c = counters(watch)
    v0 = speed_at(probe, t_fault)
    print(f"\n[bridge fault] {case:15s} fault -> e-stop {latency * 1e3:6.1f} ms  peak |theta_dot| after "
          f"{peak:.4f} rad/s (a {A_SAFE:.4f})  speed at fault {v0:.2f} m/s  reason {e.reason!r}  counters {c}")
    assert v0 > 0.1, "the fault must hit a moving robot"
    assert 0 <= latency < 1.5  # the figure is printed; the bound is loose for a loaded machine
    assert peak <= A_SAFE
    assert c["faults"] >= 1
    # The reaction on the bus: after the e-stop no torque but zero goes out, the faulted axis gets Estop and the
    # others IDLE (bus-off: the link is dead both ways for the simulated ODrive, the bridge still tries).
    after = sniffer.standard(t_fault)
    assert all(tau == 0.0 for n, tau in torque_frames(sniffer.standard(t_estop + 20_000_000)))
    others = set(NODES) - {node}
    idle = {f.node_id for _, f in after if f == cs.set_axis_state(f.node_id, cs.AXIS_STATE_IDLE)}
    assert others <= idle, idle
    if node is not None:
        assert any(f == cs.estop(node) for _, f in after)
    # And every axis ends disarmed, by those frames or, where they cannot arrive (a deaf axis, a dead bus), by its
    # own watchdog.
    with probe.lock:
        assert probe.truth[-1].axis_states == (cs.AXIS_STATE_IDLE,) * 3, probe.truth[-1]


def test_a_silent_monitor_is_the_bridges_estop_and_a_controlled_stop(run_args, tmp_path, monkeypatch):
    mark = {}

    def freeze_monitor(stack, watch, probe, sniffer):
        mark.pop("t", None)
        wait_run_time(watch, FAULT_AT_S)
        mark["t"] = time.time_ns()
        stack.kill("monitor", signal.SIGSTOP)
        time.sleep(0.6)  # under the monitor's 1 s lease: its token stays, its statuses stop
        stack.kill("monitor", signal.SIGCONT)

    code, s, probe, sniffer, watch = robot_run(run_args, tmp_path, monkeypatch, "monitor-lost",
                                               action=freeze_monitor, expect="monitor lost")
    assert_code(code, s, EXIT_ESTOP)
    assert_nothing_crashed(s)
    with probe.lock:
        mine = [(t, e) for t, e in probe.estops if e.engaged and e.source == "bridge"]
    assert mine, probe.estops
    t_estop, e = mine[0]
    assert e.reason.startswith("monitor lost: no safety/status for 0.3"), e.reason
    latency = (t_estop - mark["t"]) / 1e9
    peak = peak_theta_dot(probe, mark["t"])
    c = counters(watch)
    print(f"\n[bridge fault] {'monitor-lost':15s} fault -> e-stop {latency * 1e3:6.1f} ms  peak |theta_dot| after "
          f"{peak:.4f} rad/s (a {A_SAFE:.4f})  speed at fault {speed_at(probe, mark['t']):.2f} m/s  "
          f"reason {e.reason!r}  counters {c}")
    # The newest status before the freeze is up to one status period (0.1 s) old: 0.2-0.3 s, plus scheduling.
    assert 0.2 <= latency < 1.5 and peak <= A_SAFE
    assert c["monitor_losses"] == 1
    # A controlled stop, not a fault: no Estop to any axis, torques (braking) to the end of the run, IDLE only
    # then (the 3 s window of braking torques outlasts this run).
    after = sniffer.standard(mark["t"])
    assert not any(f.cmd_id == cs.ESTOP for _, f in after)
    last_torque = max(t for t, f in after if f.cmd_id == cs.SET_INPUT_TORQUE)
    assert last_torque > t_estop + 500_000_000
    assert all(t > last_torque for t, f in after if f.cmd_id == cs.SET_AXIS_STATE)


# -- garbage on the link, and the lifecycle read off the bus ----------------------------------------------------

def test_garbage_at_1khz_is_counted_the_robot_tracks_and_the_lifecycle_is_on_the_bus(run_args, tmp_path,
                                                                                     monkeypatch):
    held = {}

    def spray(stack, watch, probe, sniffer):
        held["garbage"] = g = Garbage(sniffer.bus.channel_info.split()[1])
        held["forced"] = 0
        # Until the bridge's first state (its loop starts, the axes start arming), 10 N per wheel at 200 Hz: the
        # bridge, subscribed but unarmed, must refuse and count them, and no torque but 0 may reach an axis.
        pub = probe.session.declare_publisher(Keys("r1")["cmd/wheels"])
        while not watch.wait_state(1, timeout=0.005):
            pub.put(codec.encode(WheelForces(stamp_ns=time.time_ns(), f1=10.0, f2=10.0, f3=10.0)))
            held["forced"] = held.get("forced", 0) + 1
            assert held["forced"] < 6000, "no state from the bridge within 30 s"
        g.start()  # the bridge is on the link: count from now
        wait_run_time(watch, DURATION_S - 0.3)
        g.stop()

    # The garbage goes through the simulated ODrive's process (it hosts the link and forwards every frame), which
    # then stalls more: measured once at load 12, estimates 155 ms apart. Here the encoder timeout is the
    # heartbeat's (0.3 s); the robot must not stop at all.
    code, s, probe, sniffer, watch = robot_run(run_args, tmp_path, monkeypatch, "garbage", action=spray,
                                               encoder_timeout_s=0.3)
    sent = held["garbage"].sent
    c = counters(watch)
    print(f"\n[bridge fault] {'garbage-1kHz':15s} {sent} garbage frames sent: no e-stop, max |theta_dot| "
          f"{s['max_abs_theta_dot']:.4f} rad/s, rmse x {s['rmse']['x'] * 1e3:.2f} mm y {s['rmse']['y'] * 1e3:.2f} mm, "
          f"counters {c}; the sniffer saw {len(sniffer.frames)} frames")
    assert_code(code, s, EXIT_OK)
    assert_nothing_crashed(s)
    assert sent > 1000 and c["faults"] == 0 and not probe.estops
    # The garbage that reached the bridge was counted, each kind where it belongs (8 of each 10 rejected, 2
    # foreign), and none judged. The link is UDP: at load 15 a fifth of it was lost in stalled processes' socket
    # buffers (measured 80 %; 99.9-100 % at load 7-12), so at least half must arrive.
    got = c["rejected_frames"] + c["foreign_frames"]
    assert 0.5 * sent <= got <= sent
    assert abs(c["rejected_frames"] / got - GARBAGE_REJECTED / len(GARBAGE)) < 0.05
    # Tracking as without garbage: the odometry is read 5-10 ms late on the wall clock (test_bridge.py: within
    # 1 cm); on the loaded machine measured up to 9 mm here, so 2 cm.
    assert s["rmse"]["x"] < 0.02 and s["rmse"]["y"] < 0.02 and s["max_abs_theta_dot"] < A_SAFE
    assert watch.diags["odrive"].extra["rejected_frames"] > 0  # the simulated ODrive refused its share too

    frames = [f for _, f in sniffer.standard()]
    bridge = [f for f in frames if f.cmd_id in (cs.CLEAR_ERRORS, cs.SET_INPUT_TORQUE, cs.SET_AXIS_STATE,
                                                cs.SET_CONTROLLER_MODE, cs.SET_LIMITS, cs.ESTOP)
              and f.node_id in NODES and f in _valid(f)]
    # Lifecycle per axis: Clear_Errors -> Set_Input_Torque 0 -> Set_Axis_State(CLOSED_LOOP) -> Set_Controller_Mode
    # (torque, passthrough) -> Set_Limits, in this order, once; no torque but zero before the axis is armed.
    order = {}
    for n in NODES:
        mine = [f for f in bridge if f.node_id == n]
        arm = [cs.clear_errors(n), cs.set_axis_state(n, cs.AXIS_STATE_CLOSED_LOOP_CONTROL),
               cs.set_controller_mode(n, cs.CONTROL_MODE_TORQUE, cs.INPUT_MODE_PASSTHROUGH),
               cs.set_limits(n, 80.0, 40.0)]
        idx = [mine.index(f) for f in arm]
        assert idx == sorted(idx) and all(mine.count(f) == 1 for f in arm), [cs.decode(*f) for f in mine[:12]]
        assert cs.set_input_torque(n, 0.0) in mine[idx[0]:idx[1]]
        assert all(f == cs.set_input_torque(n, 0.0) for f in mine[:idx[-1]] if f.cmd_id == cs.SET_INPUT_TORQUE)
        assert any(f.cmd_id == cs.SET_INPUT_TORQUE and f != cs.set_input_torque(n, 0.0) for f in mine[idx[-1]:])
        # Deactivation at the run's end: IDLE, after which nothing but nothing goes to the axis.
        assert mine[-1] == cs.set_axis_state(n, cs.AXIS_STATE_IDLE), cs.decode(*mine[-1])
        order[n] = [cs.NAMES[f.cmd_id] for f in mine[:idx[-1] + 1] if f.cmd_id != cs.SET_INPUT_TORQUE]
    assert c["refused_forces"] > 0, "the controller's forces while the axes armed were refused and counted"
    print(f"[bridge lifecycle] arming per axis on the bus: {order}; refused forces {c['refused_forces']} "
          f"({held['forced']} sent before the first state); "
          f"end: Set_Axis_State IDLE x3")


def _valid(f: cs.Frame) -> list[cs.Frame]:
    """[f] if f decodes as a frame of the subset (the bridge's), else [] (garbage that shares a bridge cmd id)."""
    try:
        cs.decode(*f)
    except cs.FrameError:
        return []
    return [f]
