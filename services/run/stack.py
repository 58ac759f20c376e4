"""Stack files: the services of a run, their arguments and their start order, declared in `deploy/stacks/`.

A stack file is TOML with one `[[service]]` table per process, in start order:

    [[service]]
    name = "planner"              # its name in the registry (services/common/registry.py), on the bus, in logs
    when = "world"                # optional: start it only when this run value is set ("not NAME": unset)
    critical = true               # optional: the safety monitor stops the run when it is lost
    args = ["--scenario", "{scenario}", "--planner", "{planner}",
            {when = "lmi", args = ["--gains-wait", "60"]}]   # arguments only when the condition holds
    # module = "my.package.node"  # optional: run this module instead of the registry's
    # params = "../params/x.toml" # optional: passed as --params, relative to the stack file

`{NAME}` in an argument is a value of the run (`VARIABLES`), `{NAME:SPEC}`
formats it with a Python format spec (`{load_kg:g}`), `{{` is a brace. A
value is *set* unless it is None, false or empty. Two values come from the
stack itself: `{critical}` (its critical services, in registry order, so
the list does not depend on the start order) and `{started}` (the services
started before this one).

The recorder, if there is one, comes first (the run waits until it listens,
so it misses nothing); the last service is the plant (a registered producer
of `state/plant`), started once everything else is up. Plants may carry
conditions (the twin `when = "twin_up"`, the motor bridge `when = "robot_up"`)
as long as every run starts exactly one of them, last, or with `--standby` two, the last two (the run ends
when both have finished).
Unknown keys, unknown services, bad placeholders or conditions: one-line
ConfigError (exit 2). Which host runs each service of a stack is a deployment manifest's
(`services/deploy/manifest.py`, `cushion launch`).
"""

from __future__ import annotations

import argparse
import re
import string
import tomllib
from dataclasses import dataclass
from pathlib import Path

from services.common.registry import SERVICES
from services.runtime.config import DEPLOY_DIR
from services.runtime.errors import ConfigError

from .real_robot import collisions_mode

DEFAULT_STACK = DEPLOY_DIR / "stacks" / "twin.toml"
AUTH_KEY_FILE = "auth.key"  # in the run directory: `cushion run` writes a fresh one (services.common.auth)
CREDENTIALS_DIR = "zenoh"  # in the run directory: the run's zenoh credentials (services.runtime.security)
ENDPOINT_FILE = "endpoint"  # in the run directory: the embedded router's endpoint (for cushion estop --run-dir)

#: The run values a stack may name in a placeholder or a condition (units where they have one).
VARIABLES: dict[str, str] = {
    "scenario": "the scenario name or file",
    "path": "true for a fixed-path scenario",
    "world": "true for a world scenario (room, obstacles, goal)",
    "clock": "sim | wall",
    "gains": "the --gains source: lmi or a preset name",
    "lmi": "true when the gain manager serves the gains (--gains lmi)",
    "planner": "fuzzy | apf",
    "load_kg": "the true user load (kg)",
    "load_change": "--load-change T:KG as given (s:kg), unset without it",
    "duration": "--duration (s on the run's clock), unset without it",
    "monitor_mode": "enforce | observe",
    "enforce": "true with --monitor enforce (the monitor latches the e-stop and judges every plant state; the "
               "plant and the controller then require a live monitor)",
    "auth_key": "the run's deployment key file (made fresh in the run directory, mode 0600)",
    "feedback": "state | camera",
    "camera": "true with --feedback camera",
    "record": "true unless --no-record",
    "view": "true with --view",
    "run_dir": "the run directory",
    "run_name": "the run directory's name",
    "calibration": "the roof-camera calibration file, unset when none",
    "marker_size": "the marker size (m) --camera-fit chose, unset otherwise",
    "occlude": "--occlude T:D as given, unset without it",
    "occlude_from": "when the marker is hidden (s on the run's clock)",
    "occlude_for": "for how long the marker is hidden (s)",
    "odometry": "false with --no-odometry",
    "estimate_load": "whether the estimator learns the load",
    "plant": "twin | robot (--plant)",
    "robot": "true with --plant robot: the motor bridge drives the simulated ODrive over the loopback CAN link, or "
             "with --can the ODrives on that bus",
    "can": "--plant robot: the bridge's CAN bus: --can as given (socketcan:can0), else the simulated ODrive's "
           "loopback link, cushion_loopback:127.0.0.1:PORT; unset otherwise",
    "external_can": "true with --can: the bus is not the run's (the real robot, or a simulated ODrive started "
                    "elsewhere): no simulator starts, nothing publishes sim/truth",
    "odrive_sim": "true when the run starts the simulated ODrive (the robot plant, or its standby, without --can)",
    "collisions": "the monitor's --collisions: none with --can, truth in a world, auto on a fixed path",
    "rangers": "--rangers PORT: the robot's ranger board's serial port (a world with --can); unset otherwise",
    "standby": "--standby twin | robot: the other plant, started on standby (cushion switch); unset otherwise",
    "twin_up": "true when the run starts the twin (its plant, or its standby)",
    "robot_up": "true when the run starts the motor bridge and the simulated ODrive (its plant, or its standby)",
    "twin_role": "with --standby: active | standby, the twin's role",
    "robot_role": "with --standby: active | standby, the bridge's role",
    "shadow": "true with --plant robot unless --no-shadow: the shadow twin runs beside the robot",
}
#: Values that come from the stack itself (placeholders only, not conditions).
STACK_VALUES: dict[str, str] = {
    "critical": "the stack's critical services, comma-separated, in registry order",
    "started": "the services started before this one, comma-separated",
}
SERVICE_KEYS = frozenset({"name", "module", "when", "critical", "args", "params"})
GROUP_KEYS = frozenset({"when", "args"})
_NAME_RE = re.compile(r"[a-z0-9_]+")  # a service name on the bus (the monitor's rule)


@dataclass(frozen=True)
class ArgGroup:
    """Arguments added only when `when` holds."""

    when: str
    args: tuple[str, ...]


@dataclass(frozen=True)
class ServiceDecl:
    """One `[[service]]` of a stack file."""

    name: str
    module: str
    when: str | None
    critical: bool
    args: tuple[str | ArgGroup, ...]
    params: Path | None


@dataclass(frozen=True)
class StackFile:
    """A checked stack file: its services in start order."""

    path: Path
    services: tuple[ServiceDecl, ...]


@dataclass(frozen=True)
class Launch:
    """One service to start: its name, the module to run and its arguments."""

    name: str
    module: str
    args: list[str]


def load_stack(path: str | Path) -> StackFile:
    """Read and check a stack file (ConfigError naming the file and the service on anything wrong)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"stack file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None
    if set(data) - {"service"}:
        raise ConfigError(f"{path}: unknown key {sorted(set(data) - {'service'})[0]} (known: service)")
    tables = data.get("service")
    if not isinstance(tables, list) or not tables or not all(isinstance(t, dict) for t in tables):
        raise ConfigError(f"{path}: needs one or more [[service]] tables")
    services = tuple(_service(path, i, t) for i, t in enumerate(tables))
    names = [s.name for s in services]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise ConfigError(f"{path}: service {dup} is declared twice")
    if "recorder" in names[1:]:
        raise ConfigError(f"{path}: the recorder must be the first service (it records everything)")
    plant = services[-1]
    if not _is_plant(plant.name):
        raise ConfigError(f"{path}: the last service, {plant.name}, must be a plant (a producer of state/plant: "
                          f"{', '.join(_plants())})")
    return StackFile(path, services)


def _plants() -> list[str]:
    return [n for n, e in SERVICES.items() if "state/plant" in e.publishes]


def _is_plant(name: str) -> bool:
    return name in _plants()


def _check_plant(stack: StackFile, chosen: list[ServiceDecl], want: int = 1) -> None:
    """A run starts exactly one plant, last (`want` 2 with --standby: two, the last two). The plants may be
    conditional (the twin `when = "twin_up"`, the bridge `when = "robot_up"`); then the run's values must
    choose them."""
    plants = [s.name for s in chosen if _is_plant(s.name)]
    if not chosen or len(plants) != want or plants != [s.name for s in chosen[-want:]]:
        raise ConfigError(f"{stack.path}: this run would start {len(plants)} plants ({', '.join(plants) or 'none'}); "
                          f"the conditions must choose exactly {'one' if want == 1 else want}, started last")


def plant_names(launches: list[Launch]) -> list[str]:
    """The plants of a run's launches (the last one, or with a standby plant the last two)."""
    return [s.name for s in launches if _is_plant(s.name)]


def _service(path: Path, i: int, t: dict) -> ServiceDecl:
    """Check one [[service]] table."""
    name = t.get("name")
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name):
        raise ConfigError(f"{path}: service #{i + 1} needs a name of [a-z0-9_] characters, got {name!r}")
    where = f"{path}: service {name}"
    if set(t) - SERVICE_KEYS:
        raise ConfigError(f"{where}: unknown key {sorted(set(t) - SERVICE_KEYS)[0]} "
                          f"(known: {', '.join(sorted(SERVICE_KEYS))})")
    entry = SERVICES.get(name)
    module = t.get("module", entry.module if entry is not None else None)
    if not isinstance(module, str) or not module:
        raise ConfigError(f"{where}: " + ("not implemented yet; give its module" if entry is not None else
                                          f"unknown service (known: {', '.join(SERVICES)}); or give its module"))
    critical = t.get("critical", False)
    if not isinstance(critical, bool):
        raise ConfigError(f"{where}: critical must be true or false")
    params = t.get("params")
    if params is not None:
        if not isinstance(params, str) or not (path.parent / params).is_file():
            raise ConfigError(f"{where}: params must name a parameter file relative to the stack file, got {params!r}")
        params = (path.parent / params).resolve()
    return ServiceDecl(name, module, _condition(where, t.get("when")), critical, _args(where, t.get("args", [])),
                       params)


def _args(where: str, items) -> tuple[str | ArgGroup, ...]:
    """Check an args list: strings with valid placeholders, and {when, args} groups of them."""
    if not isinstance(items, list):
        raise ConfigError(f"{where}: args must be a list")
    out: list[str | ArgGroup] = []
    for item in items:
        if isinstance(item, dict):
            if set(item) != GROUP_KEYS:
                raise ConfigError(f"{where}: an argument group is {{when = \"...\", args = [...]}}, got {item}")
            group = _args(where, item["args"])
            if any(isinstance(a, ArgGroup) for a in group):
                raise ConfigError(f"{where}: argument groups do not nest")
            out.append(ArgGroup(_condition(where, item["when"]), group))
        elif isinstance(item, str):
            _fields(where, item)
            out.append(item)
        else:
            raise ConfigError(f"{where}: arguments are strings, got {item!r}")
    return tuple(out)


def _condition(where: str, when) -> str | None:
    """Check `when`: a run value's name, or "not NAME"."""
    if when is None:
        return None
    name = when.removeprefix("not ") if isinstance(when, str) else None
    if name not in VARIABLES:
        raise ConfigError(f"{where}: when must name a run value (or 'not NAME'), got {when!r} "
                          f"(known: {', '.join(VARIABLES)})")
    return when


def _fields(where: str, text: str) -> list[tuple[str, str]]:
    """The (name, format spec) of every placeholder in `text`, checked."""
    try:
        parsed = list(string.Formatter().parse(text))
    except ValueError as exc:
        raise ConfigError(f"{where}: bad placeholder in {text!r}: {exc}") from None
    fields = []
    for _, name, spec, conversion in parsed:
        if name is None:
            continue
        if (name not in VARIABLES and name not in STACK_VALUES) or conversion is not None or "{" in spec:
            raise ConfigError(f"{where}: unknown placeholder {{{name}}} in {text!r} "
                              f"(known: {', '.join([*VARIABLES, *STACK_VALUES])})")
        fields.append((name, spec))
    return fields


def run_values(args: argparse.Namespace, spec, out: Path) -> dict[str, object]:
    """The run's values for placeholders and conditions, from checked `cushion run` arguments."""
    occlude = args.occlude_at or (None, None)
    return {
        "scenario": args.scenario, "path": spec.kind == "path", "world": spec.kind == "world",
        "clock": args.clock, "gains": args.gains, "lmi": args.gains == "lmi", "planner": args.planner,
        "load_kg": args.load_kg, "load_change": args.load_change, "duration": args.duration,
        "monitor_mode": args.monitor, "enforce": args.monitor == "enforce", "feedback": args.feedback,
        "camera": args.feedback == "camera",
        "record": args.record, "view": args.view, "run_dir": str(out), "run_name": out.name,
        "calibration": args.calibration, "marker_size": args.marker_size, "occlude": args.occlude,
        "occlude_from": occlude[0], "occlude_for": occlude[1], "odometry": args.odometry,
        "estimate_load": args.estimate_load,
        "auth_key": str(out / AUTH_KEY_FILE),
        "plant": args.plant, "robot": args.plant == "robot", "can": getattr(args, "can_link", None),
        **_plant_values(args.plant, getattr(args, "standby", None)),
        **robot_values(spec.kind == "world", getattr(args, "can", None), getattr(args, "rangers", None),
                       "robot" in (args.plant, getattr(args, "standby", None))),
        "shadow": args.plant == "robot" and getattr(args, "shadow", True),
    }


def robot_values(world: bool, external_can: str | None, rangers: str | None, robot_up: bool) -> dict[str, object]:
    """The run values of the robot's CAN bus (`cushion run --can`, a manifest's `can`): see VARIABLES."""
    ext = bool(external_can)
    return {"external_can": ext, "odrive_sim": robot_up and not ext, "collisions": collisions_mode(world, ext),
            "rangers": rangers or None}


def _plant_values(plant: str, standby: str | None) -> dict[str, object]:
    up = {plant, standby}
    role = {plant: "active", standby: "standby"}
    return {"standby": standby, "twin_up": "twin" in up, "robot_up": "robot" in up,
            "twin_role": role.get("twin") if standby else None, "robot_role": role.get("robot") if standby else None}


def build(stack: StackFile, values: dict[str, object]) -> list[Launch]:
    """The services to start for a run with `values` (see VARIABLES), in order, the plant last."""
    chosen = [s for s in stack.services if _holds(s.when, values)]
    _check_plant(stack, chosen, 2 if _is_set(values.get("standby")) else 1)
    order = list(SERVICES)
    crit = sorted((s for s in chosen if s.critical),
                  key=lambda s: order.index(s.name) if s.name in order else len(order) + chosen.index(s))
    launches = []
    for i, svc in enumerate(chosen):
        vals = {**values, "critical": ",".join(s.name for s in crit),
                "started": ",".join(s.name for s in chosen[:i])}
        argv = []
        for item in svc.args:
            group = item.args if isinstance(item, ArgGroup) else (item,)
            if not isinstance(item, ArgGroup) or _holds(item.when, vals):
                argv += [_substitute(f"{stack.path}: service {svc.name}", a, vals) for a in group]
        if svc.params is not None:
            argv += ["--params", str(svc.params)]
        launches.append(Launch(svc.name, svc.module, argv))
    return launches


def _holds(when: str | None, values: dict[str, object]) -> bool:
    if when is None:
        return True
    name = when.removeprefix("not ")
    return _is_set(values[name]) != (name != when)


def _is_set(value) -> bool:
    return value is not None and value is not False and value != ""


def _substitute(where: str, text: str, values: dict[str, object]) -> str:
    """`text` with its placeholders replaced by the run's values."""
    for name, _ in _fields(where, text):
        if values[name] is None:
            raise ConfigError(f"{where}: {{{name}}} has no value in this run (guard it with when = \"{name}\")")
    try:
        return text.format_map(values)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: cannot format {text!r}: {exc}") from None
