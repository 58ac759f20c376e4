"""Deployment manifests: which host runs which service, its router and the links between routers (pure).

A manifest is TOML (`deploy/lab.toml`, `deploy/netns-test.toml`). It reuses a stack file (the services,
their arguments and start order, `services/run/stack.py`) and the run values of `cushion run`, and adds
where each service runs:

    [deployment]
    name = "lab"                   # [a-z0-9_-]: run directories, systemd unit names
    robot = "r1"                   # the <robot> in cushion/<robot>/...
    stack = "stacks/twin.toml"     # relative to this file
    plant = "twin"                 # twin | robot (the motor bridge; the stack picks its services)
    safety_host = "robot"          # the host of the safety loop (plant, controller, monitor)
    # split_safety_loop = true     # say so to place any of them elsewhere (--check warns)
    auth_key = "keys/lab.key"      # the deployment key (e-stop resets), relative to this file; the same
                                   # file on every host

    [run]                          # run values of the stack (VARIABLES of services/run/stack.py)
    scenario = "paper-sim"         # also: planner, clock (sim|wall), gains, load_kg, duration,
    clock = "wall"                 #       monitor (enforce|observe), record, can, rangers
    # can = "socketcan:can0"       # plant = "robot": the ODrives' CAN bus (the real robot: no simulator starts,
                                   # collisions are not observed); can = "sim" the simulated ODrive instead
    # rangers = "/dev/ttyUSB0"     # the real robot in a world: the ultrasonic ranger board's serial port

    [security]
    mode = "none"                  # none | usrpwd | mtls
    # dir = "secrets/lab"          # usrpwd: credentials, mtls: certificates (relative to this file);
                                   # made by `cushion launch MANIFEST --make-credentials`; with mtls every
                                   # router endpoint is tls/ (local defaults to tls/127.0.0.1:7447)

    [[host]]
    name = "robot"
    addresses = ["192.168.10.2"]   # this host's addresses (router listeners must use one of them)
    services = ["monitor", "gains", "controller", "ultrasonics", "twin"]
    router = { listen = ["tcp/192.168.10.2:7447"], local = "tcp/127.0.0.1:7447" }

    [[link]]                       # one router connects to another (router to router, no scouting)
    from = "lab"
    to = "robot"
    # endpoint = "tcp/192.168.10.2:7447"   # needed when `to` listens on several endpoints

    [service.recorder]             # optional, per service
    restart = "on-failure"         # never | on-failure | always (the safety loop: never)
    # params = "params/x.toml"     # passed as --params (relative to this file)
    # args = ["--extra"]           # appended to the stack's arguments
    # critical = true              # the monitor stops the robot when it is lost (default: the stack's,
                                   # and true for a reference source off the safety host: REMOTE_CRITICAL)

`check_manifest` collects every error (one line each) instead of stopping at the first, and
`plan` turns a good manifest into what each host starts. Nothing here opens a socket or a process.
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from services.common.registry import SERVICES
from services.run.real_robot import check_can_launches, split_spec
from services.run.stack import VARIABLES, Launch, StackFile, build, load_stack, robot_values
from services.runtime.errors import ConfigError

SECURITY_MODES = ("none", "usrpwd", "mtls")
RESTART_POLICIES = ("never", "on-failure", "always")

#: The safety-critical loop: the plant (twin, motor bridge, and the simulated ODrive on the bridge's
#: loopback CAN link), the controller and the monitor. They stay on one host, the robot's, unless the
#: manifest says otherwise (`split_safety_loop = true`): a router hop inside the loop adds a link
#: that can fail between the plant and what stops it.
SAFETY_LOOP = frozenset({"twin", "bridge", "odrive", "controller", "monitor"})

#: Restart policy per service when the manifest gives none. The safety loop never restarts silently (the
#: launcher engages the e-stop and reports instead); a restarted path source or planner would restart its
#: path, so they do not either. The recorder restarts into a new file; the gain manager re-serves the same
#: certified gains; the sensors resume.
DEFAULT_RESTART: dict[str, str] = {
    "recorder": "on-failure", "gains": "on-failure", "ultrasonics": "on-failure", "camera": "on-failure",
    "localiser": "on-failure",
}
ROUTER_RESTART = "always"
#: Keys whose producer, placed off the safety host, the monitor treats as critical unless the manifest says
#: `critical = false`: the reference the controller tracks. A link to it can fail; on a fixed path its loss
#: alone only makes the controller stop and resume by itself when the link is back, and motion that resumes
#: after a lost link must wait for a deliberate reset (the monitor's e-stop).
REMOTE_CRITICAL = ("plan/reference",)  # a host's router comes back on its own; its clients reconnect (retry settings)

LOCAL_DEFAULT = "tcp/127.0.0.1:7447"
#: Client and router reconnect settings (resume within ~0.5 s of a router coming back, docs/libraries.md).
RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}

#: Run values a manifest may set in [run], with their type or choices; the rest are derived.
RUN_KEYS: dict[str, object] = {
    "scenario": str, "planner": ("fuzzy", "apf"), "clock": ("sim", "wall"), "gains": str, "load_kg": float,
    "duration": float, "monitor": ("enforce", "observe"), "record": bool, "can": str, "rangers": str,
}
#: `[run] can = "sim"`: the simulated ODrive on this loopback CAN link (it hosts it, on the safety host). Any other
#: `can` is the bus of ODrives the deployment does not start: `socketcan:can0` on the real robot.
SIM_CAN = "sim"
SIM_CAN_LINK = "cushion_loopback:127.0.0.1:7460"
TOP_KEYS = frozenset({"deployment", "run", "security", "host", "link", "service"})
DEPLOYMENT_KEYS = frozenset({"name", "robot", "stack", "plant", "safety_host", "split_safety_loop", "auth_key"})
HOST_KEYS = frozenset({"name", "addresses", "services", "router"})
ROUTER_KEYS = frozenset({"listen", "local"})
LINK_KEYS = frozenset({"from", "to", "endpoint"})
SERVICE_KEYS = frozenset({"restart", "params", "args", "critical"})
SECURITY_KEYS = frozenset({"mode", "dir"})

_NAME_RE = re.compile(r"[a-z0-9][a-z0-9_-]{0,31}")
_ENDPOINT_RE = re.compile(r"(tcp|tls)/(\[[0-9a-fA-F:.]+\]|[A-Za-z0-9.-]+):(\d{1,5})")
_WILDCARDS = ("0.0.0.0", "[::]")


class ManifestError(ConfigError):
    """A bad manifest: every error found, one line each (str() joins them)."""

    def __init__(self, errors: list[str]):
        self.errors = list(errors)
        super().__init__("\n".join(self.errors))


@dataclass(frozen=True)
class Security:
    """The [security] section, validated; the mechanisms themselves are applied by `apply_security`."""

    mode: str = "none"
    dir: Path | None = None


@dataclass(frozen=True)
class Host:
    name: str
    addresses: tuple[str, ...]
    services: tuple[str, ...]
    listen: tuple[str, ...]  # the router's listeners on the host's addresses (other hosts connect here)
    local: str  # the router's loopback listener: this host's services are its clients


@dataclass(frozen=True)
class Link:
    src: str  # the host whose router connects
    dst: str  # the host whose router it connects to
    endpoint: str


@dataclass(frozen=True)
class Override:
    restart: str | None = None
    critical: bool | None = None  # None: the stack's flag (and REMOTE_CRITICAL)
    params: Path | None = None
    args: tuple[str, ...] = ()


@dataclass(frozen=True)
class Manifest:
    path: Path
    name: str
    robot: str
    stack: StackFile
    plant: str
    safety_host: str
    split_safety_loop: bool
    auth_key: Path
    run: dict[str, object]
    security: Security
    hosts: dict[str, Host]
    links: tuple[Link, ...]
    overrides: dict[str, Override]


@dataclass(frozen=True)
class Planned:
    """One service to start on a host: its launch (module, arguments) and its restart policy."""

    name: str
    module: str
    args: tuple[str, ...]
    restart: str
    host: str


@dataclass
class Plan:
    """What every host starts: the services in the stack's order, each placed on its host."""

    manifest: Manifest
    values: dict[str, object]
    services: list[Planned] = field(default_factory=list)  # every host's, in start order
    warnings: list[str] = field(default_factory=list)

    def on(self, host: str) -> list[Planned]:
        return [s for s in self.services if s.host == host]

    def host_of(self, service: str) -> str | None:
        return next((s.host for s in self.services if s.name == service), None)

    def peers(self, host: str) -> list[str]:
        """The endpoints `host`'s router connects to (its links)."""
        return [lk.endpoint for lk in self.manifest.links if lk.src == host]


def parse_endpoint(text: str) -> tuple[str, str, int] | None:
    """`tcp/ADDR:PORT` -> (protocol, address, port); None when it is not one."""
    m = _ENDPOINT_RE.fullmatch(text) if isinstance(text, str) else None
    if m is None or not 0 < int(m.group(3)) < 65536:
        return None
    return m.group(1), m.group(2), int(m.group(3))


def _is_loopback(addr: str) -> bool:
    return addr.startswith("127.") or addr in ("localhost", "[::1]")


def load_manifest(path: str | Path, sets: dict[str, str] | None = None) -> Manifest:
    """Read and check a manifest (ManifestError listing every error). `sets`: run values given on the
    command line (`--set KEY=VALUE`), applied over [run]."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ManifestError([f"manifest not found: {path}"]) from None
    except tomllib.TOMLDecodeError as exc:
        raise ManifestError([f"{path}: invalid TOML: {exc}"]) from None
    errors: list[str] = []

    def err(msg: str) -> None:
        errors.append(f"{path}: {msg}")

    def table(d, key: str, known: frozenset, where: str) -> dict:
        t = d.get(key, {})
        if not isinstance(t, dict):
            err(f"{where} must be a table")
            return {}
        for k in sorted(set(t) - known):
            err(f"{where}: unknown key {k} (known: {', '.join(sorted(known))})")
        return t

    for k in sorted(set(data) - TOP_KEYS):
        err(f"unknown key {k} (known: {', '.join(sorted(TOP_KEYS))})")
    dep = table(data, "deployment", DEPLOYMENT_KEYS, "[deployment]")
    name = dep.get("name")
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
        err(f"[deployment] name must be 1-32 characters of [a-z0-9_-], got {name!r}")
        name = "deployment"
    robot = dep.get("robot", "r1")
    if not isinstance(robot, str) or not re.fullmatch(r"[A-Za-z0-9_]{1,32}", robot):
        err(f"[deployment] robot must be an id of [A-Za-z0-9_], got {robot!r}")
        robot = "r1"
    plant = dep.get("plant", "twin")
    if plant not in ("twin", "robot"):
        err(f"[deployment] plant must be twin or robot, got {plant!r}")
        plant = "twin"
    split = dep.get("split_safety_loop", False)
    if not isinstance(split, bool):
        err("[deployment] split_safety_loop must be true or false")
        split = False
    stack = None
    stack_rel = dep.get("stack")
    if not isinstance(stack_rel, str):
        err("[deployment] stack must name a stack file relative to the manifest (e.g. stacks/twin.toml)")
    else:
        try:
            stack = load_stack(path.parent / stack_rel)
        except ConfigError as exc:
            err(f"[deployment] stack: {exc}")
    key_rel = dep.get("auth_key")
    if not isinstance(key_rel, str) or not key_rel:
        err("[deployment] auth_key must name the deployment key file (relative to the manifest)")
        key_rel = "auth.key"
    auth_key = (path.parent / key_rel).resolve()

    run = _run_values(table(data, "run", frozenset(RUN_KEYS), "[run]"), sets or {}, err)
    security = _security(path, table(data, "security", SECURITY_KEYS, "[security]"), err)
    hosts = _hosts(data.get("host"), err, "tls" if security.mode == "mtls" else "tcp")
    links = _links(data.get("link", []), hosts, err)
    overrides = _overrides(path, data.get("service", {}), err)

    safety_host = dep.get("safety_host")
    if not isinstance(safety_host, str) or safety_host not in hosts:
        err(f"[deployment] safety_host must name a host (known: {', '.join(hosts) or 'none'}), got {safety_host!r}")
    if errors or stack is None:
        raise ManifestError(errors)
    return Manifest(path, name, robot, stack, plant, safety_host, split, auth_key, run, security, hosts, links,
                    overrides)


def _run_values(t: dict, sets: dict[str, str], err) -> dict[str, object]:
    out: dict[str, object] = {}
    for k, text in sets.items():
        if k not in RUN_KEYS:
            err(f"--set {k}: unknown run value (known: {', '.join(RUN_KEYS)})")
            continue
        tp = RUN_KEYS[k]
        if tp is float:
            try:
                t = {**t, k: float(text)}
            except ValueError:
                err(f"--set {k}={text}: not a number")
        elif tp is bool:
            if text not in ("true", "false"):
                err(f"--set {k}={text}: true or false")
            else:
                t = {**t, k: text == "true"}
        else:
            t = {**t, k: text}
    for k, v in t.items():
        if k not in RUN_KEYS:
            continue  # reported by table()
        tp = RUN_KEYS[k]
        if isinstance(tp, tuple):
            ok = v in tp
        elif tp is float:
            ok = isinstance(v, int | float) and not isinstance(v, bool) and v == v and abs(v) != float("inf")
        else:
            ok = isinstance(v, tp)
        if not ok:
            want = " | ".join(tp) if isinstance(tp, tuple) else tp.__name__
            err(f"[run] {k} must be {want}, got {v!r}")
        else:
            out[k] = float(v) if tp is float else v
    if "load_kg" in out and not 0 <= out["load_kg"] <= 200:
        err(f"[run] load_kg must be within 0-200 kg, got {out['load_kg']:g}")
    if "duration" in out and not 0 < out["duration"] <= 3600:
        err(f"[run] duration must be in (0, 3600] s, got {out['duration']:g}")
    return out


def _security(path: Path, t: dict, err) -> Security:
    mode = t.get("mode", "none")
    if mode not in SECURITY_MODES:
        err(f"[security] mode must be one of {', '.join(SECURITY_MODES)}, got {mode!r}")
        return Security()
    d = t.get("dir")
    if d is not None and (not isinstance(d, str) or not d):
        err(f"[security] dir must be a path (relative to the manifest), got {d!r}")
        d = None
    if mode != "none" and d is None:
        err(f"[security] mode {mode} needs dir (its {'credentials' if mode == 'usrpwd' else 'certificates'})")
    if mode == "none" and d is not None:
        err("[security] dir is given but mode is none: say which mode uses it")
    return Security(mode, (path.parent / d).resolve() if d else None)


def _hosts(items, err, proto: str = "tcp") -> dict[str, Host]:
    """The [[host]] tables; `proto`: the protocol every router endpoint must use (tls under mtls: a tcp
    listener would take sessions without a certificate)."""
    if not isinstance(items, list) or not items or not all(isinstance(h, dict) for h in items):
        err("needs one or more [[host]] tables")
        return {}
    hosts: dict[str, Host] = {}
    seen_addr: dict[str, str] = {}
    seen_listen: dict[tuple[str, int], str] = {}
    for i, h in enumerate(items):
        name = h.get("name")
        if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
            err(f"host #{i + 1} needs a name of [a-z0-9_-], got {name!r}")
            continue
        where = f"host {name}"
        for k in sorted(set(h) - HOST_KEYS):
            err(f"{where}: unknown key {k} (known: {', '.join(sorted(HOST_KEYS))})")
        if name in hosts:
            err(f"{where} is declared twice")
            continue
        addrs = h.get("addresses", [])
        if not isinstance(addrs, list) or not all(isinstance(a, str) and a for a in addrs):
            err(f"{where}: addresses must be a list of addresses")
            addrs = []
        for a in addrs:
            if a in seen_addr:
                err(f"{where}: address {a} is also host {seen_addr[a]}'s")
            seen_addr[a] = name
        services = h.get("services", [])
        if not isinstance(services, list) or not all(isinstance(s, str) for s in services):
            err(f"{where}: services must be a list of service names")
            services = []
        router = h.get("router", {})
        if not isinstance(router, dict):
            err(f"{where}: router must be a table")
            router = {}
        for k in sorted(set(router) - ROUTER_KEYS):
            err(f"{where}: router: unknown key {k} (known: {', '.join(sorted(ROUTER_KEYS))})")
        listen = router.get("listen", [])
        if not isinstance(listen, list):
            err(f"{where}: router listen must be a list of endpoints")
            listen = []
        local = router.get("local", LOCAL_DEFAULT.replace("tcp/", proto + "/"))
        lp = parse_endpoint(local)
        for ep in (local, *listen):
            pe = parse_endpoint(ep)
            if pe is not None and pe[0] != proto:
                err(f"{where}: router endpoint {ep} must be {proto}/ under [security] mode "
                    f"{'mtls' if proto == 'tls' else 'none or usrpwd'}")
        if lp is None or not _is_loopback(lp[1]):
            err(f"{where}: router local must be a loopback endpoint (tcp/127.0.0.1:PORT), got {local!r}")
        mine: set[tuple[str, int]] = set()
        for ep in listen:
            p = parse_endpoint(ep)
            if p is None:
                err(f"{where}: router listen {ep!r} is not an endpoint (tcp/ADDR:PORT or tls/ADDR:PORT)")
                continue
            _, addr, port = p
            if addr not in addrs and addr not in _WILDCARDS:
                err(f"{where}: router listen {ep} is on {addr}, not one of the host's addresses "
                    f"({', '.join(addrs) or 'none'})")
            if (addr, port) in mine or (lp is not None and (addr, port) == (lp[1], lp[2])):
                err(f"{where}: router listens twice on {addr}:{port}")
            mine.add((addr, port))
            if addr not in _WILDCARDS:
                if (addr, port) in seen_listen:
                    err(f"{where}: router listen {ep} is also host {seen_listen[(addr, port)]}'s")
                seen_listen[(addr, port)] = name
        hosts[name] = Host(name, tuple(addrs), tuple(services), tuple(listen), local)
    return hosts


def _links(items, hosts: dict[str, Host], err) -> tuple[Link, ...]:
    if not isinstance(items, list) or not all(isinstance(t, dict) for t in items):
        err("links are [[link]] tables")
        return ()
    links: list[Link] = []
    pairs: set[frozenset] = set()
    for i, t in enumerate(items):
        where = f"link #{i + 1}"
        for k in sorted(set(t) - LINK_KEYS):
            err(f"{where}: unknown key {k} (known: {', '.join(sorted(LINK_KEYS))})")
        src, dst = t.get("from"), t.get("to")
        bad = [h for h in (src, dst) if h not in hosts]
        if bad:
            err(f"{where}: unknown host {bad[0]!r} (known: {', '.join(hosts) or 'none'})")
            continue
        if src == dst:
            err(f"{where}: links host {src} to itself")
            continue
        if frozenset((src, dst)) in pairs:
            err(f"{where}: {src} and {dst} are linked twice")
            continue
        pairs.add(frozenset((src, dst)))
        eps = hosts[dst].listen
        endpoint = t.get("endpoint")
        if endpoint is None:
            if len(eps) != 1:
                err(f"{where}: host {dst} listens on {len(eps)} endpoints: give the link's endpoint "
                    f"(one of: {', '.join(eps) or 'none'})")
                continue
            endpoint = eps[0]
        elif endpoint not in eps:
            err(f"{where}: endpoint {endpoint!r} is not one of host {dst}'s router listeners "
                f"({', '.join(eps) or 'none'})")
            continue
        if parse_endpoint(endpoint)[1] in _WILDCARDS:
            err(f"{where}: host {dst} listens on {endpoint}: a link needs one of its addresses")
            continue
        links.append(Link(src, dst, endpoint))
    if hosts and len(hosts) > 1:  # every router must reach every other one over links
        reach, todo = set(), [next(iter(hosts))]
        while todo:
            h = todo.pop()
            if h in reach:
                continue
            reach.add(h)
            todo += [lk.dst for lk in links if lk.src == h] + [lk.src for lk in links if lk.dst == h]
        for h in hosts:
            if h not in reach:
                err(f"host {h} is linked to no other host: its router cannot reach the others")
    return tuple(links)


def _overrides(path: Path, t, err) -> dict[str, Override]:
    if not isinstance(t, dict):
        err("[service] must be tables [service.NAME]")
        return {}
    out = {}
    for name, o in t.items():
        where = f"[service.{name}]"
        if not isinstance(o, dict):
            err(f"{where} must be a table")
            continue
        for k in sorted(set(o) - SERVICE_KEYS):
            err(f"{where}: unknown key {k} (known: {', '.join(sorted(SERVICE_KEYS))})")
        restart = o.get("restart")
        if restart is not None and restart not in RESTART_POLICIES:
            err(f"{where}: restart must be one of {', '.join(RESTART_POLICIES)}, got {restart!r}")
            restart = None
        if restart not in (None, "never") and name in SAFETY_LOOP:
            err(f"{where}: restart {restart}: the safety loop never restarts silently (the launcher stops the "
                "robot and reports instead)")
            restart = None
        params = o.get("params")
        if params is not None:
            if not isinstance(params, str) or not (path.parent / params).is_file():
                err(f"{where}: params must name a parameter file relative to the manifest, got {params!r}")
                params = None
            else:
                params = (path.parent / params).resolve()
        args = o.get("args", [])
        if not isinstance(args, list) or not all(isinstance(a, str) for a in args):
            err(f"{where}: args must be a list of strings")
            args = []
        critical = o.get("critical")
        if critical is not None and not isinstance(critical, bool):
            err(f"{where}: critical must be true or false")
            critical = None
        out[name] = Override(restart, critical, params, tuple(args))
    return out


def run_values(m: Manifest, run_dir: Path | str) -> dict[str, object]:
    """The stack's run values (`services.run.stack.VARIABLES`) for this manifest on one host's run directory."""
    from twin.catalog import UnknownScenario, resolve

    r = m.run
    scenario = r.get("scenario", "eq28")
    try:
        spec = resolve(scenario)
    except UnknownScenario as exc:
        raise ManifestError([f"{m.path}: [run] scenario: {exc}"]) from None
    robot_plant = m.plant == "robot"
    can = (SIM_CAN_LINK if r.get("can") == SIM_CAN else r.get("can")) if robot_plant else None
    clock = r.get("clock", "wall" if robot_plant else "sim")
    gains = r.get("gains", "lmi")
    load = r.get("load_kg", spec.source.load_kg if spec.kind == "world" else 60.0)
    monitor = r.get("monitor", "enforce")
    values = {
        "scenario": scenario, "path": spec.kind == "path", "world": spec.kind == "world", "clock": clock,
        "gains": gains, "lmi": gains == "lmi", "planner": r.get("planner", "fuzzy"), "load_kg": load,
        "load_change": None, "duration": r.get("duration"), "monitor_mode": monitor,
        "enforce": monitor == "enforce", "auth_key": str(m.auth_key), "feedback": "state", "camera": False,
        "record": r.get("record", True), "view": False, "run_dir": str(run_dir), "run_name": m.name,
        "calibration": None, "marker_size": None, "occlude": None, "occlude_from": None, "occlude_for": None,
        "odometry": True, "estimate_load": False, "plant": m.plant, "robot": robot_plant,
        "can": can,
        **robot_values(spec.kind == "world", can if robot_plant and r.get("can") != SIM_CAN else None,
                       r.get("rangers"), robot_plant),
        # run values of stacks with a standby plant and a shadow twin (`cushion run --standby`, `--no-shadow`):
        # one plant, no standby, no shadow twin unless the robot is the plant
        "standby": None, "twin_up": not robot_plant, "robot_up": robot_plant, "twin_role": None,
        "robot_role": None, "shadow": robot_plant,
    }
    missing = sorted(set(VARIABLES) - set(values))
    if missing:  # a run value added to the stacks that a manifest cannot set yet: say so, do not guess
        raise ManifestError([f"{m.path}: the stack's run value {missing[0]} is not known to cushion launch "
                             "(services/deploy/manifest.py run_values)"])
    return values


def plan(m: Manifest, run_dirs: dict[str, Path | str] | None = None) -> Plan:
    """Place the stack's services for this manifest's run on their hosts (ManifestError listing every error).

    run_dirs: each host's run directory (default runs/<deployment>-<host>).
    """
    from services.common.gains import GAIN_PRESETS

    errors: list[str] = []
    warnings: list[str] = []

    def err(msg: str) -> None:
        errors.append(f"{m.path}: {msg}")

    run_dirs = {h: Path(run_dirs[h]) if run_dirs and h in run_dirs else Path("runs") / f"{m.name}-{h}"
                for h in m.hosts}
    first = next(iter(m.hosts))
    values = run_values(m, run_dirs[first])
    if values["gains"] != "lmi" and values["gains"] not in GAIN_PRESETS:
        err(f"[run] gains: unknown {values['gains']!r} (known: lmi, {', '.join(sorted(GAIN_PRESETS))})")
    if m.plant == "robot":
        if values["clock"] == "sim":
            err("[run] clock sim: the robot plant runs on the wall clock only")
        if not values["can"]:
            err(f'[run] can: plant = "robot" needs the ODrives\' CAN bus: can = "socketcan:can0" drives the real '
                f'robot (no simulator starts), can = "{SIM_CAN}" the simulated ODrive')
        else:
            try:
                split_spec(values["can"])
            except ConfigError as exc:
                err(f"[run] can: {exc}".replace("--can expects", "expects"))
        if values["external_can"] and values["world"] and not values["rangers"]:
            err(f"[run] rangers: scenario {values['scenario']} is a world: on the real robot (can = "
                f"{values['can']!r}) the rangers are its board, give its serial port (rangers = \"/dev/ttyUSB0\")")
    elif m.run.get("can") is not None or m.run.get("rangers") is not None:
        err('[run] can and rangers are for plant = "robot" (the motor bridge)')
    if values["rangers"] and not values["external_can"]:
        if m.plant == "robot":
            err('[run] rangers: the ranger board is the real robot\'s: it needs can = "socketcan:..." (not "sim")')
    stack_names = {s.name for s in m.stack.services}
    placed: dict[str, list[str]] = {}
    for h in m.hosts.values():
        for s in h.services:
            if s not in stack_names:
                known = ", ".join(s.name for s in m.stack.services)
                err(f"host {h.name}: unknown service {s!r} (the stack {m.stack.path.name} has: {known})")
                continue
            placed.setdefault(s, []).append(h.name)
    for name in m.overrides:
        if name not in stack_names:
            err(f"[service.{name}]: unknown service (the stack {m.stack.path.name} has: "
                f"{', '.join(s.name for s in m.stack.services)})")
    for s, hs in placed.items():
        if len(hs) > 1:
            err(f"service {s} is placed on {len(hs)} hosts ({', '.join(hs)}): one process per service")
    if errors:
        raise ManifestError(errors)
    stack = _with_critical(m, placed)
    try:
        launches = {h: build(stack, {**values, "run_dir": str(run_dirs[h])}) for h in m.hosts}
    except ConfigError as exc:
        raise ManifestError([f"{m.path}: {exc}"]) from None
    if values["external_can"]:
        try:
            check_can_launches([s.name for s in launches[first]], values["can"])
        except ConfigError as exc:
            raise ManifestError([f"{m.path}: [run] can: {exc}"]) from None
    out = Plan(m, values)
    for i, launch in enumerate(launches[first]):
        hs = placed.get(launch.name)
        if not hs:
            err(f"service {launch.name} runs in this stack but is on no host")
            continue
        host = hs[0]
        lh: Launch = launches[host][i]
        o = m.overrides.get(launch.name, Override())
        args = [*lh.args, *o.args] + (["--params", str(o.params)] if o.params is not None else [])
        restart = o.restart or DEFAULT_RESTART.get(launch.name, "never")
        out.services.append(Planned(launch.name, lh.module, tuple(args), restart, host))
        if launch.name in SAFETY_LOOP and host != m.safety_host:
            msg = (f"service {launch.name} (safety loop) is on host {host}, not on the safety host "
                   f"{m.safety_host}: a router link inside the loop")
            if m.split_safety_loop:
                warnings.append(f"{m.path}: warning: {msg} (split_safety_loop = true)")
            else:
                err(msg + "; keep it on the safety host or say split_safety_loop = true")
    if values["clock"] == "sim" and len({s.host for s in out.services}) > 1:
        warnings.append(f"{m.path}: note: sim clock across hosts: the plant owns the clock and waits for remote "
                        "services each tick, so the run goes at the pace of the slowest link")
    if errors:
        raise ManifestError(errors)
    out.warnings = warnings
    return out


def _with_critical(m: Manifest, placed: dict[str, list[str]]) -> StackFile:
    """The stack with the critical flags of this deployment: the manifest's `critical`, and REMOTE_CRITICAL."""
    out = []
    for s in m.stack.services:
        remote = placed.get(s.name, [m.safety_host])[0] != m.safety_host
        critical = m.overrides.get(s.name, Override()).critical
        if critical is None:
            entry = SERVICES.get(s.name)
            critical = s.critical or (remote and entry is not None and any(k in entry.publishes
                                                                           for k in REMOTE_CRITICAL))
        out.append(dataclasses.replace(s, critical=critical))
    return dataclasses.replace(m.stack, services=tuple(out))


def check_manifest(path: str | Path, sets: dict[str, str] | None = None) -> Plan:
    """Load and plan a manifest: the whole check of `cushion launch --check` (ManifestError on errors)."""
    return plan(load_manifest(path, sets))


def summary_line(p: Plan) -> str:
    m = p.manifest
    per_host = "; ".join(f"{h}: {', '.join(s.name for s in p.on(h)) or 'router only'}" for h in m.hosts)
    return (f"{m.path}: ok: deployment {m.name}, {len(m.hosts)} host(s), {len(m.links)} link(s), "
            f"{len(p.services)} services, clock {p.values['clock']}, security {m.security.mode} ({per_host})")
