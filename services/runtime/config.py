"""Service configuration: typed parameters from TOML, common CLI flags, service main.

Every service has one frozen dataclass of parameters whose defaults
reproduce the paper. A TOML file (see `deploy/params/`) may override them;
unknown keys, wrong types and values the dataclass's `validate()` refuses
are a ConfigError: the service prints one line and exits 2 before it opens a
session.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import signal
import sys
import threading
import tomllib
import types
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from .errors import ConfigError

P = TypeVar("P")

REPO_ROOT = Path(__file__).resolve().parents[2]
DEPLOY_DIR = REPO_ROOT / "deploy"


def _coerce(name: str, tp: Any, value: Any) -> Any:
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(name, arg, value)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{name}: bad value {value!r}")
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"{name} must be one of {list(typing.get_args(tp))}, got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{name} must be a list, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(f"{name}[{i}]", args[0], v) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{name} must have {len(args)} elements, got {len(value)}")
        return tuple(_coerce(f"{name}[{i}]", a, v) for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{name} must be a table")
        return from_mapping(tp, value, prefix=f"{name}.")
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{name} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{name} must be finite, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name} must be an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name} must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name} must be a string, got {value!r}")
        return value
    raise ConfigError(f"{name}: unsupported parameter type {tp!r}")


def from_mapping(cls: type[P], data: Mapping[str, Any], prefix: str = "") -> P:
    """Build dataclass `cls` from a mapping: unknown keys and bad types raise ConfigError."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"unknown parameter {prefix}{unknown[0]} (known: {', '.join(sorted(fields))})")
    kwargs = {k: _coerce(f"{prefix}{k}", hints[k], v) for k, v in data.items()}
    obj = cls(**kwargs)
    check(obj)
    return obj


def check(obj: Any) -> None:
    """Run obj.validate() if it has one, turning its ValueError into ConfigError."""
    validate = getattr(obj, "validate", None)
    if validate is not None:
        try:
            validate()
        except ConfigError:
            raise
        except ValueError as exc:
            raise ConfigError(str(exc)) from None


def load_params(cls: type[P], path: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> P:
    """Parameters of `cls` from an optional TOML file, then `overrides` (CLI flags)."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"parameter file not found: {p}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: invalid TOML: {exc}") from None
    data.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return from_mapping(cls, data)


# -- the common shape of a service's main ----------------------------------------------

class _Parser(argparse.ArgumentParser):
    """argparse that raises ConfigError (one line, exit 2) instead of printing usage."""

    def error(self, message: str) -> typing.NoReturn:
        raise ConfigError(f"{self.prog}: {message}")


def service_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """An argument parser with the flags every service shares (zenoh and robot id)."""
    p = _Parser(prog=prog, description=description)
    g = p.add_argument_group("bus")
    g.add_argument("--robot", default="r1", help="robot id, the <robot> in cushion/<robot>/... (default r1)")
    g.add_argument("--config", help="zenoh JSON5 config file (e.g. deploy/zenoh/client.json5)")
    g.add_argument("--mode", choices=["client", "peer", "router"], help="zenoh mode (default client)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to connect to (default tcp/127.0.0.1:7447)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="zenoh endpoint to listen on")
    g.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE", help="zenoh config override (JSON5)")
    g.add_argument("--zenoh-auth", metavar="FILE", help="this process's zenoh credentials (JSON of zenoh config "
                   "key paths, mode 0600; `cushion run` writes one per service in <run dir>/zenoh/): user/password "
                   "or client certificate; the router's file adds the access control")
    p.add_argument("--params", help="service parameter file (TOML)")
    p.add_argument("--auth-key", metavar="FILE", help="the deployment key (hex, mode 0600; `cushion run` makes one "
                   "per run): signs this service's diagnostics, and e-stop resets are obeyed only with its tag")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def zenoh_config(args: argparse.Namespace, mode: str | None = "--mode"):
    """The zenoh config the common flags describe (`mode`: the zenoh mode instead of --mode's, for the
    monitor's --zenoh-mode). A config without credentials marks every log line of this process INSECURE."""
    from .bus import authenticated, build_config

    conf = build_config(args.config, mode=args.mode if mode == "--mode" else mode, connect=args.connect,
                        listen=args.listen, overrides=args.cfg, auth=getattr(args, "zenoh_auth", None))
    mark_insecure(not authenticated(conf))
    return conf


INSECURE_PREFIX = "INSECURE "
_insecure = False


def _format(name: str) -> str:
    return f"%(asctime)s {INSECURE_PREFIX if _insecure else ''}{name} %(levelname)s %(message)s"


def insecure() -> bool:
    """Whether this process's zenoh session has no credentials (see mark_insecure)."""
    return _insecure


def mark_insecure(insecure: bool = True) -> None:
    """Prefix every log line of this process with INSECURE (its zenoh session has no credentials: anyone
    who reaches the router may speak as it), from now on, also for loggers set up before."""
    global _insecure
    _insecure = insecure
    for h in logging.getLogger().handlers:
        fmt = h.formatter._fmt if type(h.formatter) is logging.Formatter else None
        if not fmt or not fmt.startswith("%(asctime)s ") or not fmt.endswith(" %(levelname)s %(message)s"):
            continue  # not a handler of setup_logging (e.g. a test runner's)
        fmt = fmt.replace(f" {INSECURE_PREFIX}", " ", 1)
        if insecure:
            fmt = fmt.replace("%(asctime)s ", f"%(asctime)s {INSECURE_PREFIX}", 1)
        h.setFormatter(logging.Formatter(fmt, datefmt="%H:%M:%S"))


def auth_key(args: argparse.Namespace) -> bytes | None:
    """The deployment key named by --auth-key (None without one); a bad key file is a ConfigError."""
    from services.common.auth import KeyError_, load_key

    path = getattr(args, "auth_key", None)
    if path is None:
        return None
    try:
        return load_key(path)
    except KeyError_ as exc:
        raise ConfigError(f"--auth-key: {exc}") from None


def setup_logging(name: str, level: str = "INFO") -> logging.Logger:
    logging.basicConfig(stream=sys.stderr, level=getattr(logging, level), format=_format(name), datefmt="%H:%M:%S")
    return logging.getLogger(f"cushion.{name}")


def stop_event() -> threading.Event:
    """An event set by SIGTERM or SIGINT, so the service leaves its `with` block and closes zenoh."""
    ev = threading.Event()

    def handler(signum, frame):  # noqa: ARG001
        ev.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return ev


def service_main(body: Callable[[list[str]], int], argv: list[str] | None = None) -> typing.NoReturn:
    """Run a service body, mapping ConfigError to one line and exit code 2."""
    try:
        code = body(sys.argv[1:] if argv is None else argv)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = 2
    except (ConnectionError, RuntimeError) as exc:  # RunError, a router that is not there
        print(f"error: {exc}", file=sys.stderr)
        code = 1
    sys.exit(code)


def from_run_dir(args: argparse.Namespace, principal: str) -> None:
    """Fill --zenoh-auth, --connect and --auth-key from `args.run_dir`, a `cushion run` directory: the
    principal's credentials (DIR/zenoh/<principal>.json), the router's endpoint (DIR/endpoint) and the
    deployment key (DIR/auth.key); what was given explicitly is kept. ConfigError, naming what is missing.
    An `--insecure` run (an endpoint, no zenoh/ directory) needs no credentials."""
    from pathlib import Path

    d = Path(args.run_dir)
    if not d.is_dir():
        raise ConfigError(f"--run-dir: {d} is not a directory")
    if args.zenoh_auth is None:
        creds = d / "zenoh" / f"{principal}.json"
        if creds.is_file():
            args.zenoh_auth = str(creds)
        elif (d / "zenoh").exists() or not (d / "endpoint").exists():  # neither a secured nor an --insecure run
            raise ConfigError(f"--run-dir: no {principal} credentials in {d} ({creds} not found; cushion run makes "
                              "them unless --insecure)")
    if not args.connect:
        endpoint = d / "endpoint"
        if not endpoint.is_file():
            raise ConfigError(f"--run-dir: no router endpoint in {d} ({endpoint}); give --connect")
        args.connect = [endpoint.read_text().strip()]
    if args.auth_key is None and (d / "auth.key").is_file():
        args.auth_key = str(d / "auth.key")
