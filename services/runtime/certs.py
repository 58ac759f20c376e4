"""`cushion certs DIR [--hosts NAME[=ADDR+ADDR],...] [--principals a,b] [--robot r1]`: mutual-TLS material.

A development CA (`ca.pem`, `ca.key`: kept when DIR already has one, so more hosts or principals can be
added later), a router certificate per host (`router-<host>.pem/.key`, subjectAltName = the host's name
and addresses), a client certificate per principal (`<principal>.pem/.key`, CN = principal; default:
every principal the registry knows), and the `--zenoh-auth` files that use them: `router-<host>.json`
(listen certificate, CA, the access control over the principals) and `<principal>.json`. Keys and
`--zenoh-auth` files are mode 0600, DIR 0700. A router started with `--zenoh-auth DIR/router-<host>.json`
listens with `--listen tls/<address>:<port>`; clients connect to `tls/<host name or address>:<port>`.

`write_tls(dir, hosts, principals, robot)` is the same for code (a deployment manifest).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

from .errors import ConfigError
from .security import (
    ROUTER,
    client_overrides,
    known_principals,
    make_certs,
    parse_hosts,
    router_overrides,
    write_overrides,
)


def write_tls(directory: str | Path, hosts: Mapping[str, Sequence[str]], principals: Sequence[str] | None = None,
              robot: str = "r1", days: int = 365) -> dict[str, Path]:
    """Certificates and `--zenoh-auth` files in `directory`; returns {name: file}: `router-<host>` per host
    and each principal (the router's client identity, `router`, is always among them)."""
    names = list(dict.fromkeys([ROUTER, *(principals if principals is not None else known_principals())]))
    d = make_certs(directory, hosts, names, days=days)
    files = {}
    for host in hosts:
        files[f"router-{host}"] = write_overrides(d / f"router-{host}.json",
                                                  router_overrides(d, "mtls", robot, names, host))
    for p in names:
        files[p] = write_overrides(d / f"{p}.json", client_overrides(d, p, "mtls"))
    return files


def main(argv: list[str]) -> int:
    from .config import _Parser

    p = _Parser(prog="cushion certs", description="A development CA, router and client certificates for zenoh's "
                "mutual TLS, and the --zenoh-auth files (with the access control) that use them.")
    p.add_argument("dir", help="output directory (created mode 0700; an existing CA in it is reused)")
    p.add_argument("--hosts", default="localhost",
                   help="router hosts, NAME[=ADDR[+ADDR...]],... (default localhost, which is also 127.0.0.1)")
    p.add_argument("--principals", help="comma-separated principals (default: every service, operator, run)")
    p.add_argument("--robot", default="r1", help="robot id of the access control's keys (default r1)")
    p.add_argument("--days", type=int, default=365, help="validity in days (default 365)")
    args = p.parse_args(argv)
    if not 1 <= args.days <= 3650:
        raise ConfigError(f"--days must be in 1..3650, got {args.days}")
    principals = None if args.principals is None else [s.strip() for s in args.principals.split(",") if s.strip()]
    files = write_tls(args.dir, parse_hosts(args.hosts), principals, args.robot, args.days)
    routers = [n for n in files if n.startswith("router-")]
    print(f"CA {Path(args.dir) / 'ca.pem'}; routers {', '.join(routers)}; "
          f"{len(files) - len(routers)} principals; --zenoh-auth files {Path(args.dir)}/<name>.json")
    return 0


if __name__ == "__main__":
    from .config import service_main

    service_main(main)
