"""Zenoh configs generated from a deployment plan: zenoh's own JSON5, one router per host, one client per service.

The router of a host listens on its loopback endpoint (its own services are its clients) and on the
manifest's listeners only (no `tcp/[::]` unless the manifest says so), connects to the routers its links
name, and has multicast and gossip scouting off: it meets exactly the routers the manifest lists. Clients
and routers retry a lost connection quickly (`RETRY`). Security (usrpwd, mTLS, ACL) enters through one
function, `apply_security`, whose overrides are merged into every generated file; with security on the
files are mode 0600 (a usrpwd file holds its principal's password) in a 0700 directory, and systemd units
and the launcher pass them by path only.
"""

from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path

from .manifest import RETRY, Plan

#: Lease (ms) of every session: a frozen service's liveliness token vanishes within about a lease.
LEASE_MS = 1000


def _nested(entries: dict[str, str]) -> dict:
    """Config entries (key path -> JSON5 value, as security.py writes them) as one nested dict."""
    out: dict = {}
    for path, value in entries.items():
        *parents, last = path.split("/")
        node = out
        for k in parents:
            node = node.setdefault(k, {})
        node[last] = json.loads(value)
    return out


def router_zid(deployment: str, host: str) -> str:
    """The zenoh id (32 hex digits, no leading 0: zenoh refuses one) of `host`'s router in `deployment`:
    the same on every host and run."""
    return "1" + hashlib.sha256(f"cushion/{deployment}/{host}".encode()).hexdigest()[:31]


def apply_security(plan: Plan, host: str) -> dict[str, dict]:
    """The zenoh config overrides the manifest's [security] section adds on `host`: {"router": {...},
    "client": {...}, "<service>": {...}} deep-merged into the generated configs. Mode "none" adds nothing.

    usrpwd and mtls (services.runtime.security, material from `cushion launch --make-credentials`): the
    router gets the access control over the deployment's principals (credentials.principals: every service
    placed on any host, the operator and the router, whose rule relays what the linked routers' clients
    publish) and its credentials: usrpwd, its own user/password (a router that connects to another
    authenticates with them) and the dictionary; mtls, its listen certificate for this host, the CA and the
    client certificate CN = router it presents to the routers it connects to (and the other's listen
    certificate, CN = router too, identifies that one to it). Each service is a client
    with its own principal's credentials; `client` (the launcher's session, `cushion estop`) is the
    operator. ConfigError (one line) when the material is missing."""
    from services.runtime import security as sec

    from .credentials import principals

    m = plan.manifest
    if m.security.mode == "none":
        return {}
    d = m.security.dir
    names = principals(plan)
    router = _nested(sec.router_overrides(d, m.security.mode, m.robot, names, host))
    peers = [lk.dst for lk in m.links if lk.src == host]
    if m.security.mode == "usrpwd":
        # A router that connects to another logs in with the router's user/password, so the other's access
        # control knows it; it learns no user name of the router it connects to (user/password authenticates
        # the connecting side only), and its own access control would deny everything across the link. It
        # knows the other by the ZID the manifest gives every router (docs/libraries.md: not authenticated).
        router["id"] = router_zid(m.name, host)
        if peers:
            acl = router["access_control"]
            acl["subjects"].append({"id": "peer_routers", "zids": [router_zid(m.name, h) for h in peers]})
            acl["policies"].append({"rules": ["read", "deliver", f"{sec.ROUTER}_relay"], "subjects": ["peer_routers"]})
    out = {"router": router, "client": _nested(sec.client_overrides(d, sec.OPERATOR, m.security.mode))}
    for s in plan.on(host):
        out[s.name] = _nested(sec.client_overrides(d, sec.principal_of(s.name), m.security.mode))
    return out


def router_config(plan: Plan, host: str) -> dict:
    h = plan.manifest.hosts[host]
    return {
        "mode": "router",
        "listen": {"endpoints": [h.local, *h.listen]},
        "connect": {"endpoints": plan.peers(host), "retry": dict(RETRY)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": LEASE_MS}}},
        "adminspace": {"enabled": True},
    }


def client_config(plan: Plan, host: str) -> dict:
    return {
        "mode": "client",
        "connect": {"endpoints": [plan.manifest.hosts[host].local], "retry": dict(RETRY)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": LEASE_MS}}},
    }


def _merge(base: dict, extra: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def write_configs(plan: Plan, host: str, out: Path) -> dict[str, Path]:
    """Write `router.json5` and `<service>.json5` (every service of `host`) into `out`; name -> path."""
    out.mkdir(parents=True, exist_ok=True)
    sec = apply_security(plan, host)
    if sec:
        out.chmod(0o700)
    m = plan.manifest
    files = {"router": (router_config(plan, host), "the router of host " + host)}
    files["client"] = (client_config(plan, host), f"tools on host {host} (cushion estop, the launcher)")
    for s in plan.on(host):
        files[s.name] = (client_config(plan, host), f"service {s.name} on host {host}, a client of its router")
    paths = {}
    for name, (conf, what) in files.items():
        conf = _merge(conf, sec.get(name, {}))
        path = out / f"{name}.json5"
        text = (f"// Generated by `cushion launch {m.path.name} --host {host}` for {what}.\n"
                f"// Zenoh's own format (also read by a stock zenohd -c); edit the manifest, not this file.\n"
                + json.dumps(conf, indent=2) + "\n")
        if sec:  # credentials (a password, the paths of private keys): readable by this user only
            from services.runtime.security import _write_private

            _write_private(path, text)
        else:
            path.write_text(text)
        paths[name] = path
    return paths
