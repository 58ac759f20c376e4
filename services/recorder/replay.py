"""`cushion replay FILE.mcap [--rate X] [--rerun [--rrd F]]`: republish a recording on the bus.

Every message goes out on its recorded key with its raw recorded payload,
in file (= receive) order, paced by the recorded log times: message i
leaves (log_time_i − log_time_0) / rate after the first one; `--rate 0`
sends as fast as the bus takes them. Publishers use congestion control
BLOCK, not express, and one priority for every key, so nothing is dropped
and the order across keys is kept. A file cut off by SIGKILL replays up to
its last complete chunk. With `--rerun` each message that decodes is
re-logged to rerun as well (to `--rrd F`, else a spawned viewer).

`--wait-for svc1,svc2` waits (bounded by `--start-timeout`) for those
services' liveliness tokens before the first message, so a monitor started
alongside sees the whole recording.

Exit codes: 0 replayed, 1 stopped early or a bus fault, 2 bad arguments.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

import zenoh

from schemas import SchemaError, codec

from .mcap_writer import MAGIC, McapMessage, read_mcap, type_of_key

SERVICE = "replay"


def paced(messages: Iterable[McapMessage], rate: float) -> Iterator[tuple[float, McapMessage]]:
    """(due, message): due = wall seconds after the first message at which it is to be sent.

    rate = 0 gives due 0 for every message (as fast as possible); log times that go
    backwards (a clock step at recording time) never make a message due earlier
    than the one before it.
    """
    t0 = None
    due = 0.0
    for m in messages:
        if t0 is None:
            t0 = m.log_time
        if rate > 0:
            due = max(due, (m.log_time - t0) / 1e9 / rate)
        yield due, m


def encoding_for(schema_name: str) -> zenoh.Encoding:
    """The bus encoding of a recorded schema name (`cushion.<Type>` -> application/json;cushion.<Type>)."""
    if schema_name:
        return zenoh.Encoding.APPLICATION_JSON.with_schema(schema_name)
    return zenoh.Encoding.APPLICATION_JSON


def replay(node, path: Path, rate: float, stop: threading.Event, rerun=None) -> dict:
    """Publish every message of `path` through `node`'s session; return counts and timing."""
    pubs: dict[str, zenoh.Publisher] = {}
    counts: dict[str, int] = {}
    rerun_errors = 0
    t_start = time.monotonic()
    for due, m in paced(read_mcap(path), rate):
        if stop.is_set():
            break
        delay = t_start + due - time.monotonic()
        if delay > 0.0005 and stop.wait(delay):
            break
        pub = pubs.get(m.topic)
        if pub is None:
            pub = node.session.declare_publisher(m.topic, encoding=encoding_for(m.schema_name),
                                                 congestion_control=zenoh.CongestionControl.BLOCK, express=False)
            pubs[m.topic] = pub
        pub.put(m.data)
        counts[m.topic] = counts.get(m.topic, 0) + 1
        if rerun is not None:
            tp = type_of_key(m.topic)
            if tp is not None:
                try:
                    rerun.log(m.topic, codec.decode(tp, m.data))
                except SchemaError:
                    pass  # recorded as received; the bus consumers reject it again
                except Exception:  # noqa: BLE001 - the viewer is best effort
                    rerun_errors += 1
    for pub in pubs.values():
        pub.undeclare()
    return {"file": str(path), "rate": rate, "published": dict(sorted(counts.items())),
            "total": sum(counts.values()), "wall_s": round(time.monotonic() - t_start, 3),
            "stopped_early": stop.is_set(), "rerun_errors": rerun_errors}


def main(argv: list[str]) -> int:
    from services.runtime.bus import Node, wait_alive
    from services.runtime.config import service_parser, setup_logging, stop_event, zenoh_config
    from services.runtime.errors import ConfigError

    p = service_parser("cushion replay", "Republish a recorded MCAP file on the bus, paced by its log times.")
    p.add_argument("file", help="MCAP file (finished, or cut off by a killed recorder)")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor: 1 = as recorded, 0 = as fast as possible")
    p.add_argument("--rerun", action="store_true", help="also log the messages to rerun")
    p.add_argument("--rrd", help="with --rerun: write to this .rrd file instead of spawning a viewer")
    p.add_argument("--scenario", help="with --rerun: draw this scenario's world (default: the recording's)")
    p.add_argument("--wait-for", default="", help="comma-separated services whose liveliness to wait for first")
    p.add_argument("--start-timeout", type=float, default=30.0, help="bound on --wait-for (s)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    args = p.parse_args(argv)
    path = Path(args.file)
    if not path.is_file():
        raise ConfigError(f"no such MCAP file: {path}")
    try:
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror or exc}") from None
    if head != MAGIC:
        raise ConfigError(f"{path} is not an MCAP file")
    if not (math.isfinite(args.rate) and args.rate >= 0):
        raise ConfigError(f"--rate must be >= 0 (0 = as fast as possible), got {args.rate:g}")
    if args.rrd and not args.rerun:
        raise ConfigError("--rrd needs --rerun")
    log = setup_logging(SERVICE, args.log_level)
    stop = stop_event()
    rerun = None
    if args.rerun:
        from .mcap_writer import RUN_METADATA, read_metadata
        from .rerun_log import RerunLogger

        scenario = args.scenario or read_metadata(path).get(RUN_METADATA, {}).get("scenario") or None
        try:
            rerun = RerunLogger(args.rrd, spawn=args.rrd is None, recording_id=f"replay-{path.stem}",
                                scenario=scenario, robot=args.robot)
        except ValueError as exc:
            raise ConfigError(f"--rerun: {exc} (no viewer could be spawned here: pass --rrd FILE)") from None
    try:
        with Node(SERVICE, args.robot, zenoh_config(args), log) as node:
            node.ready()
            want = [s for s in args.wait_for.split(",") if s]
            if want:
                missing = wait_alive(node, want, args.start_timeout, stop)
                if missing and not stop.is_set():
                    node.state = "fault"
                    node.event(f"services not alive after {args.start_timeout} s: {', '.join(sorted(missing))}")
                    return 1
            result = replay(node, path, args.rate, stop, rerun)
            node.extra = {"published": result["total"]}
            node.state = "done"
            node.publish_status()
    finally:
        if rerun is not None:
            rerun.close()
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"replayed {result['total']} messages on {len(result['published'])} keys from {path} "
              f"in {result['wall_s']:.2f} s (rate {args.rate:g})")
    return 1 if result["stopped_early"] else 0


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
