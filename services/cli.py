"""`cushion <verb>`: one entry point for every service and tool.

Each verb is a module with `main(argv) -> int`; bad arguments or config give
one line on stderr and exit code 2, a failed run exit code 1.
"""

from __future__ import annotations

import importlib
import sys

from services.runtime.config import service_main

#: verb -> (module, one-line help)
VERBS: dict[str, tuple[str, str]] = {
    "run": ("services.run", "run a scenario on the distributed stack (router + services as processes)"),
    "router": ("services.runtime.router", "run a zenoh router (Python session in router mode)"),
    "twin": ("twin.node", "the plant twin service"),
    "controller": ("services.controller.node", "the computed-torque controller service"),
    "reference": ("services.reference.node", "the fixed reference path source"),
    "planner": ("services.planner.node", "the obstacle-avoiding planner service (fuzzy or APF)"),
    "ultrasonics": ("services.ultrasonics.node", "the ultrasonic rangers service (twin ray casts or serial board)"),
    "sweep": ("services.sim.sweep", "run many scenarios in-process (no zenoh) and tabulate the outcomes"),
    "gains": ("services.gains.cli", "synthesise LMI gains with a checked certificate, or analyse a preset"),
    "gains-node": ("services.gains.node", "the gain manager service (latched gains, re-solved on control/load)"),
    "recorder": ("services.recorder.node", "the recorder service: every message to MCAP (and rerun)"),
    "report": ("services.recorder.report", "paper-style PNG figures and index.md from a run's MCAP file"),
    "replay": ("services.recorder.replay", "republish a recorded MCAP file on the bus (and to rerun)"),
    "monitor": ("services.monitor.node", "the safety monitor service: watches |θ̇| ≤ a, latches the e-stop"),
    "estop": ("services.monitor.estop_cli", "engage (or --reset) the latched e-stop"),
    "camera": ("twin.camera_node", "the twin's synthetic roof camera (sense/camera, 30 Hz)"),
    "localiser": ("services.localiser.node", "the ArUco localiser (sense/camera or a cv2 capture -> sense/pose)"),
    "calibrate": ("services.calibrate.cli",
                  "camera intrinsics from board images and the floor pose from floor markers -> calibration file"),
    "estimator": ("services.estimator.node", "the Kalman estimator (camera poses + wheel odometry -> state/estimate)"),
    "schemas": ("schemas.cli", "export or check the JSON Schemas of the messages"),
    "fuzzy": ("services.planner.fuzzy_cli", "evaluate the fuzzy planner on one input"),
}


def usage() -> str:
    width = max(map(len, VERBS))
    rows = "\n".join(f"  {v:<{width}}  {h}" for v, (_, h) in VERBS.items())
    return f"usage: cushion <verb> [--help] [args]\n\nverbs:\n{rows}\n"


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help", "help"):
        sys.stdout.write(usage())
        sys.exit(0)
    verb, rest = argv[0], argv[1:]
    if verb not in VERBS:
        print(f"error: unknown verb {verb!r} (known: {', '.join(VERBS)})", file=sys.stderr)
        sys.exit(2)
    module = importlib.import_module(VERBS[verb][0])
    entry = getattr(module, "main", None) or module.run
    service_main(entry, rest)


if __name__ == "__main__":
    main()
