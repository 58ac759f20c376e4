"""Every service and tool of cushion, declared once (data only).

`cushion <verb>` (services/cli.py), the launcher's service -> module table
(services/runtime/launch.py), the stack files' service names (deploy/stacks/)
and the safety monitor's producer of each key (services/monitor/core.py) are
all read from `ENTRIES`.

An entry is a *service* when it has a `service` name: the name it has on the
bus (its liveliness token, `diag/<service>`) and in stack files. Otherwise it
is a tool, run by hand. `publishes` lists the keys (relative to
`cushion/<robot>/`) a service publishes besides its own `diag/<service>`.
An entry without a module is declared but not implemented yet: it has no verb,
the launcher cannot start it, and the monitor still knows what it would publish.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Entry:
    """One service or tool."""

    verb: str | None  # `cushion <verb>`; None: not a command (not implemented yet)
    module: str | None  # run as `python -m <module>`, its `main(argv)` the verb; None: not implemented yet
    help: str  # one line for `cushion --help`
    service: str | None = None  # name on the bus and in stack files; None: a tool
    publishes: tuple[str, ...] = ()  # keys besides diag/<service>


ENTRIES: tuple[Entry, ...] = (
    Entry("run", "services.run.cli", "run a scenario on the distributed stack (router + services as processes)"),
    Entry("launch", "services.deploy.cli",
          "check a deployment manifest, or run one host of it (router, services, restart policy, systemd units)"),
    Entry("router", "services.runtime.router", "run a zenoh router (Python session in router mode)",
          service="router"),
    Entry("twin", "twin.node", "the plant twin service", service="twin",
          publishes=("state/plant", "sim/truth", "safety/estop", "plant/active", "plant/handover")),
    Entry("controller", "services.controller.node", "the computed-torque controller service",
          service="controller", publishes=("cmd/wheels",)),
    Entry("reference", "services.reference.node", "the fixed reference path source",
          service="reference", publishes=("plan/reference",)),
    Entry("planner", "services.planner.node", "the obstacle-avoiding planner service (fuzzy or APF)",
          service="planner", publishes=("plan/reference",)),
    Entry("ultrasonics", "services.ultrasonics.node",
          "the ultrasonic rangers service (twin ray casts or serial board)",
          service="ultrasonics", publishes=("sense/ranges",)),
    Entry("sweep", "services.sim.sweep", "run many scenarios in-process (no zenoh) and tabulate the outcomes"),
    Entry("campaign", "services.sim.campaign",
          "a seeded randomized campaign of in-process runs (rooms, loads, noise, planners, gains) with totals"),
    Entry("gains", "services.gains.cli", "synthesise LMI gains with a checked certificate, or analyse a preset"),
    Entry("gains-node", "services.gains.node", "the gain manager service (latched gains, re-solved on control/load)",
          service="gains", publishes=("control/gains",)),
    Entry("recorder", "services.recorder.node", "the recorder service: every message to MCAP (and rerun)",
          service="recorder"),
    Entry("report", "services.recorder.report", "paper-style PNG figures and index.md from a run's MCAP file"),
    Entry("replay", "services.recorder.replay", "republish a recorded MCAP file on the bus (and to rerun)"),
    Entry("certs", "services.runtime.certs",
          "a development CA, router and client certificates (mutual TLS) and the --zenoh-auth files with the ACL"),
    Entry("recover", "services.recorder.recover", "rewrite a SIGKILLed MCAP recording into a finished file"),
    Entry("monitor", "services.monitor.node", "the safety monitor service: watches |θ̇| ≤ a, latches the e-stop",
          service="monitor", publishes=("safety/status", "safety/estop", "safety/verdict")),
    Entry("estop", "services.monitor.estop_cli", "engage (or --reset) the latched e-stop"),
    Entry("switch", "services.switch.cli",
          "hand the plant over between the twin and the robot (standstill, e-stop latched, deployment key)"),
    Entry("camera", "twin.camera_node", "the twin's synthetic roof camera (sense/camera, 30 Hz)",
          service="camera", publishes=("sense/camera",)),
    Entry("localiser", "services.localiser.node",
          "the ArUco localiser (sense/camera or a cv2 capture -> sense/pose)",
          service="localiser", publishes=("sense/pose", "sense/pose_lost")),
    Entry("calibrate", "services.calibrate.cli",
          "camera intrinsics from board images and the floor pose from floor markers -> calibration file"),
    Entry("estimator", "services.estimator.node",
          "the Kalman estimator (camera poses + wheel odometry -> state/estimate)",
          service="estimator", publishes=("state/estimate",)),
    Entry("schemas", "schemas.cli", "export or check the JSON Schemas of the messages"),
    Entry("fuzzy", "services.planner.fuzzy_cli", "evaluate the fuzzy planner on one input"),
    Entry("bridge", "services.bridge.node",
          "the motor bridge: three ODrive axes over CAN (CANSimple) behind the plant contract of the twin",
          service="bridge", publishes=("state/plant", "safety/estop", "plant/active", "plant/handover")),
    Entry("odrive-sim", "twin.odrive_node",
          "a simulated ODrive (three axes on a CAN link, the twin's dynamics): the motor bridge's test peer",
          service="odrive", publishes=("sim/truth",)),
    Entry("shadow", "services.shadow.node",
          "the shadow twin: the robot predicted with eq. (1) beside it, its residual and the load it learns",
          service="shadow", publishes=("state/shadow", "shadow/residual", "control/load")),
)

#: service name -> its entry, in declaration order (implemented or not).
SERVICES: dict[str, Entry] = {e.service: e for e in ENTRIES if e.service is not None}


def producers(key: str) -> tuple[str, ...]:
    """The services that publish `key`, in declaration order."""
    return tuple(name for name, e in SERVICES.items() if key in e.publishes)
