"""`cushion launch MANIFEST`: check a deployment manifest, or run one host of it, or write its systemd units.

    cushion launch deploy/lab.toml --check                 every error one line, exit 2; else one summary line
    cushion launch deploy/lab.toml --host robot            this host's router and services, supervised
    cushion launch deploy/lab.toml --host robot --systemd DIR   the same as systemd units (see systemd.py)
    cushion launch deploy/lab.toml --new-key               create the deployment key (copy it to every host)
    cushion launch deploy/lab.toml --make-credentials      the [security] material of every host (copy the
                                                           directory to every host; keep ca.key off the robot)

On a host the launcher starts the router (its links connect it to the other hosts' routers), then the
host's services in the stack's order, each a client of this router with a generated zenoh config
(`<out>/zenoh/`), and waits for a recorder on another host before starting anything that would speak
before it listens. It then supervises them by their restart policy (manifest.DEFAULT_RESTART):

- the router restarts at once (its clients reconnect on their own);
- the recorder, the gain manager and the sensors restart after a failure (the recorder into new files);
- the safety loop (plant, controller, monitor) and the path sources never restart: the launcher engages
  the e-stop (`safety/estop`, source `launch`), says so on stderr and in `<out>/launch.json`, and exits 1
  at the end.

On the plant's host the run ends when the plant finishes its scenario (a world run: when the robot has
arrived); the other hosts run until SIGTERM or Ctrl-C. Then the launcher asks each of its services for its
diagnostics (into `launch.json`), stops them with SIGTERM (the recorder after the others, the router last)
and exits 0, or 1 if a safety-loop service was lost or a service gave up restarting.
"""

from __future__ import annotations

import dataclasses
import json
import signal
import sys
import threading
import time
from pathlib import Path

from services.runtime.config import _Parser, setup_logging
from services.runtime.errors import ConfigError

from .aside import set_aside
from .manifest import (
    ROUTER_RESTART,
    SAFETY_LOOP,
    ManifestError,
    Plan,
    load_manifest,
    parse_endpoint,
    plan,
    summary_line,
)

RESTART_DELAY_S = 1.0  # wall: before restarting a service (a crash loop does not spin)
ROUTER_RESTART_DELAY_S = 0.3
MAX_RESTARTS = 5  # per service and run; then it stays down (reported)
RECORDER_WAIT_S = 60.0  # wall: for a recorder on another host to listen before this host's services start
STATE_FILE = "launch.json"


def parser() -> _Parser:
    p = _Parser(prog="cushion launch", description="Check or run one host of a deployment manifest.")
    p.add_argument("manifest", help="the deployment manifest (TOML), e.g. deploy/lab.toml")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--check", action="store_true", help="validate the whole manifest and exit (2 on errors)")
    what.add_argument("--host", help="run this host's router and services")
    what.add_argument("--new-key", action="store_true", help="create the manifest's deployment key file")
    what.add_argument("--make-credentials", action="store_true",
                      help="make the [security] credentials (usrpwd) or certificates (mtls) of every host")
    p.add_argument("--systemd", metavar="DIR", help="with --host: write systemd units for the host into DIR")
    p.add_argument("--out", help="this host's run directory (default runs/<deployment>-<host>)")
    p.add_argument("--auth-key", metavar="FILE", help="the deployment key (default: the manifest's auth_key)")
    p.add_argument("--security-dir", metavar="DIR", help="the credentials directory (default: [security] dir)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a run value of the manifest ([run]: scenario, clock, duration, ...)")
    p.add_argument("--timeout", type=float, default=3600.0, help="wall bound on this host's run (s)")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def _sets(items: list[str]) -> dict[str, str]:
    out = {}
    for item in items:
        k, sep, v = item.partition("=")
        if not sep or not k:
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
        out[k] = v
    return out


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    if args.systemd and not args.host:
        raise ConfigError("--systemd needs --host NAME")
    try:
        m = load_manifest(args.manifest, _sets(args.set))
        if args.auth_key:
            m = dataclasses.replace(m, auth_key=Path(args.auth_key).resolve())
        if args.security_dir:
            if m.security.mode == "none":
                raise ConfigError(f"--security-dir: {m.path} has [security] mode none")
            m = dataclasses.replace(m, security=dataclasses.replace(m.security, dir=Path(args.security_dir).resolve()))
        if args.new_key:
            from services.common.auth import create_key

            m.auth_key.parent.mkdir(parents=True, exist_ok=True)
            create_key(m.auth_key)
            print(f"deployment key written to {m.auth_key} (mode 0600): copy the same file to every host")
            return 0
        if args.make_credentials:
            from .credentials import make, principals

            if m.security.mode == "none":
                raise ConfigError(f"--make-credentials: {m.path} has [security] mode none")
            p = plan(m)
            d = make(p)
            what = "passwords (users.txt)" if m.security.mode == "usrpwd" else \
                f"a CA, {len(m.hosts)} router certificates and client certificates"
            print(f"{what} for {len(principals(p))} principals written to {d} (mode 0700): copy the directory "
                  "to every host" + ("; keep ca.key off the robot" if m.security.mode == "mtls" else ""))
            return 0
        p = plan(m) if args.check else None
        if p is not None or m.security.mode != "none":
            from .credentials import problems

            bad = problems(p or plan(m))
            if bad:
                for line in bad:
                    print(f"error: {line}", file=sys.stderr)
                return 2
        if args.check:
            for w in p.warnings:
                print(w, file=sys.stderr)
            print(summary_line(p))
            return 0
        if args.host not in m.hosts:
            raise ConfigError(f"--host {args.host}: not in {m.path} (hosts: {', '.join(m.hosts)})")
        out = Path(args.out or f"runs/{m.name}-{args.host}").resolve()
        p = plan(m, {args.host: out})
    except ManifestError as exc:
        for line in exc.errors:
            print(f"error: {line}", file=sys.stderr)
        return 2
    for w in p.warnings:
        print(w, file=sys.stderr)
    if args.systemd:
        from .systemd import write_units
        from .zconf import write_configs

        confs = write_configs(p, args.host, out / "zenoh")
        units = write_units(p, args.host, Path(args.systemd), confs, out)
        print(f"{len(units)} units written to {args.systemd}: {', '.join(u.name for u in units)}")
        return 0
    missing = foreign_addresses(m.hosts[args.host].addresses)
    if missing:
        raise ConfigError(f"--host {args.host}: this machine does not have {args.host}'s address"
                          f"{'es' if len(missing) > 1 else ''} {', '.join(missing)}: started on the wrong host?")
    if not m.auth_key.is_file():
        raise ConfigError(f"deployment key {m.auth_key} not found: create it once with `cushion launch "
                          f"{args.manifest} --new-key` and copy it to every host")
    return HostLauncher(p, args.host, out, args.timeout, setup_logging(f"launch-{args.host}", args.log_level)).run()


def foreign_addresses(addresses) -> list[str]:
    """The addresses this machine cannot bind (not assigned to any of its interfaces): a launcher started on
    the wrong host would otherwise run that host's services against a router that listens nowhere useful."""
    import errno
    import ipaddress
    import socket

    out = []
    for addr in addresses:
        try:
            family = socket.AF_INET6 if ipaddress.ip_address(addr).version == 6 else socket.AF_INET
        except ValueError:  # a name, not an address: let the router resolve it
            continue
        try:
            with socket.socket(family, socket.SOCK_STREAM) as s:
                s.bind((addr, 0))
        except OSError as exc:
            if exc.errno in (errno.EADDRNOTAVAIL, errno.EAFNOSUPPORT):  # not here (or no IPv6 here at all)
                out.append(addr)
    return out


class HostLauncher:
    """One host of a deployment: its router and services, supervised by their restart policies."""

    def __init__(self, p: Plan, host: str, out: Path, timeout: float, log):
        self.plan, self.host, self.out, self.timeout, self.log = p, host, out, timeout, log
        self.services = p.on(host)
        self.plant = p.services[-1].name  # the stack's plant (last)
        self.restarts: dict[str, int] = {}
        self.given_up: set[str] = set()
        self.lost: set[str] = set()
        self.events: list[dict] = []
        self.failures: list[str] = []
        self.diags: dict[str, dict] = {}
        self.stop = threading.Event()
        self.t0 = time.monotonic()

    def event(self, text: str, level: str = "info") -> None:
        self.events.append({"t_s": round(time.monotonic() - self.t0, 3), "wall_ns": time.time_ns(), "text": text})
        getattr(self.log, level)(text)
        if level in ("warning", "error"):
            print(f"launch {self.host}: {text}", file=sys.stderr, flush=True)
        self.save()

    def save(self) -> None:
        stack = getattr(self, "stack", None)
        procs = {} if stack is None else {n: {"pid": pr.pid, "alive": pr.alive(), "exit": pr.popen.poll()}
                                          for n, pr in stack.procs.items()}
        state = {"deployment": self.plan.manifest.name, "host": self.host, "procs": procs,
                 "restarts": self.restarts, "events": self.events, "failures": self.failures, "diags": self.diags,
                 "policies": {s.name: s.restart for s in self.services} | {"router": ROUTER_RESTART}}
        tmp = self.out / (STATE_FILE + ".tmp")
        tmp.write_text(json.dumps(state, indent=2, sort_keys=True) + "\n")
        tmp.replace(self.out / STATE_FILE)

    def run(self) -> int:
        from services.runtime.bus import Node, build_config
        from services.runtime.launch import Stack

        from .zconf import write_configs

        self.out.mkdir(parents=True, exist_ok=True)
        self.confs = write_configs(self.plan, self.host, self.out / "zenoh")
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: self.stop.set())
        m = self.plan.manifest
        with Stack(self.out / "logs", robot=m.robot) as self.stack:
            self.start_router()
            with Node("launch_" + self.host.replace("-", "_"), m.robot, build_config(self.confs["client"])) as self.sup:
                self.watch = None
                if self.plant in {s.name for s in self.services}:
                    from services.run.supervise import BusWatch

                    self.watch = BusWatch(m.robot)
                    spec_goal = _world_goal(self.plan.values["scenario"])
                    self.watch.goal = spec_goal
                    self.sup.session.declare_subscriber(self.sup.keys.all, self.watch.on_sample)
                if self.start_services():
                    self.supervise()
                self.collect_diags()
            self.stack.stop_all()
        self.save()
        code = 1 if self.failures else 0
        print(f"launch {self.host}: stopped ({'; '.join(self.failures) or 'clean'})", flush=True)
        return code

    # -- starting ------------------------------------------------------------------------
    def start_router(self) -> None:
        from services.runtime.launch import wait_port

        proc = self.stack.start("router", ["--config", str(self.confs["router"])], connect=False)
        port = parse_endpoint(self.plan.manifest.hosts[self.host].local)[2]
        if not wait_port(port, 15.0, proc.popen):
            raise RuntimeError(f"router of host {self.host} did not start: {proc.tail(3)}")
        self.event(f"router {self.plan.manifest.hosts[self.host].local} up (pid {proc.pid}), links to "
                   f"{', '.join(self.plan.peers(self.host)) or 'none (the others connect here)'}")

    def start_one(self, s) -> None:
        self.stack.start(s.name, ["--config", str(self.confs[s.name]), *s.args], module=s.module, connect=False)
        self.save()

    def start_services(self) -> bool:
        from services.runtime.bus import wait_alive

        rec_host = self.plan.host_of("recorder")
        if rec_host is not None and rec_host != self.host and self.services:
            self.event(f"waiting for the recorder on host {rec_host}")
            if wait_alive(self.sup, ["recorder"], RECORDER_WAIT_S, self.stop):
                if self.stop.is_set():
                    return False
                self.failures.append(f"the recorder on host {rec_host} did not appear within {RECORDER_WAIT_S:g} s")
                self.event(self.failures[-1], "error")
                return False
        for s in self.services:
            if self.stop.is_set():
                return False
            self.start_one(s)
            if s.name == "recorder" and wait_alive(self.sup, ["recorder"], RECORDER_WAIT_S, self.stop):
                self.failures.append(f"recorder did not start: {self.stack.procs['recorder'].tail(3)}")
                self.event(self.failures[-1], "error")
                return False
        self.event(f"started {', '.join(s.name for s in self.services) or 'no services'}")
        return True

    # -- supervising ---------------------------------------------------------------------
    def supervise(self) -> None:
        deadline = self.t0 + self.timeout
        handled: dict[str, int] = {}  # name -> pid whose exit was handled
        while not self.stop.is_set():
            if time.monotonic() > deadline:
                self.failures.append(f"host {self.host} ran past --timeout {self.timeout:g} s")
                self.event(self.failures[-1], "error")
                return
            if self.watch is not None and self.watch.arrived.is_set():
                self.event("the robot arrived at the goal: the run is over")
                self.stack.stop(self.plant)
                return
            for name, proc in list(self.stack.procs.items()):
                if proc.alive() or handled.get(name) == proc.pid:
                    continue
                handled[name] = proc.pid
                code = proc.popen.returncode
                if name == self.plant and code == 0:
                    self.event(f"{name} finished the scenario")
                    return
                self.on_exit(name, code)
                if name == self.plant:  # a lost plant ends this host's run (after the e-stop and the report)
                    return
            self.stop.wait(0.05)

    def on_exit(self, name: str, code: int) -> None:
        policy = ROUTER_RESTART if name == "router" else next(s.restart for s in self.services if s.name == name)
        if policy == "always" or (policy == "on-failure" and code != 0):
            n = self.restarts.get(name, 0)
            if n >= MAX_RESTARTS:
                self.given_up.add(name)
                self.failures.append(f"{name} exited (code {code}) {n + 1} times: not restarted again")
                self.event(self.failures[-1], "error")
                return
            self.restarts[name] = n + 1
            self.event(f"{name} exited (code {code}): restarting ({policy}, restart {n + 1})", "warning")
            if name == "router":
                time.sleep(ROUTER_RESTART_DELAY_S)
                try:
                    self.start_router()
                except RuntimeError as exc:  # its exit is seen on the next pass and restarted again (bounded)
                    self.event(str(exc), "error")
            else:
                self.stop.wait(RESTART_DELAY_S)
                if self.stop.is_set():
                    return
                s = next(s for s in self.services if s.name == name)
                if name == "recorder":
                    set_aside([a for a in s.args if a.endswith(('.mcap', '.rrd'))])
                self.start_one(s)
            return
        self.lost.add(name)
        if name in SAFETY_LOOP:
            reason = f"{name} on host {self.host} exited (code {code}); the safety loop is not restarted"
            self.engage_estop(reason)
            self.failures.append(reason)
            self.event(reason + ": e-stop engaged", "error")
        else:
            self.failures.append(f"{name} exited (code {code}); restart policy {policy}")
            self.event(self.failures[-1], "error")

    def engage_estop(self, reason: str) -> None:
        from schemas import EStop

        stamp = self.watch.last_state_ns if self.watch is not None and self.watch.last_state_ns >= 0 else time.time_ns()
        try:
            self.sup.latch("safety/estop", EStop(stamp_ns=max(stamp, 0), engaged=True, reason=reason[:500],
                                                 source="launch"))
        except Exception as exc:  # noqa: BLE001 - the report must go out even with the bus gone
            self.event(f"could not publish the e-stop: {exc}", "error")

    def collect_diags(self) -> None:
        from schemas import ServiceStatus

        for s in self.services:
            proc = self.stack.procs.get(s.name)
            if proc is None or not proc.alive():
                continue
            for st in self.sup.get(f"diag/{s.name}", ServiceStatus, timeout=2.0):
                if st.service == s.name:
                    self.diags[s.name] = {"state": st.state, "published": dict(st.published),
                                          "received": dict(st.received), "rejected": dict(st.rejected)}
        self.save()


def _world_goal(scenario: str) -> tuple[float, float, float] | None:
    from twin.catalog import resolve

    spec = resolve(scenario)
    return (*spec.source.goal, spec.source.goal_tolerance) if spec.kind == "world" else None


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
