"""Who may say what on the bus: zenoh's own access control, user/password and mutual TLS, from the registry.

The deployment key (`services.common.auth`) protects e-stop resets and the services' "done" statuses;
everything else a session puts is believed by whoever subscribes. This module makes the router refuse
what a session's *principal* has no business publishing (docs/libraries.md, "Zenoh security"):

- `grants(principal)`: what one principal may put (the keys it publishes, from
  `services.common.registry`, plus its own `diag/<name>`), serve (queryables and their replies: its
  latched keys and diagnostics) and declare as its liveliness token (`alive/<name>`). Every
  principal may subscribe, query and receive everything of the robot.
- `acl(principals, robot, by)`: the router's `access_control` section, `default_permission: "deny"`,
  subjects by `usernames` (user/password) or `cert_common_names` (mutual TLS).
- `make_credentials(dir, principals)`: a random password per principal in `users.txt` (mode 0600).
- `make_certs(dir, hosts, principals)`: a development CA (the `openssl` command), a router
  certificate per host (its addresses as subjectAltName) and a client certificate per principal
  with CN = principal.
- `router_overrides(dir, mode, ...)`, `client_overrides(dir, principal, mode)`: zenoh config entries
  (key path -> JSON5 value, as `--cfg` takes them); `write_overrides(path, entries)` writes them as a
  file (mode 0600) that every service and tool reads with `--zenoh-auth FILE`, so no secret is ever
  on a command line (`ps` shows those to everyone).
- `prepare(dir, principals, mode, robot)`: all of it for one router, as `cushion run` uses it.

Several hosts (a deployment manifest): `services.runtime.certs.write_tls(dir, {"robot": ["robot",
"10.0.0.2"], ...}, principals, robot)` makes the certificates and the files; each host's router runs with
`--zenoh-auth dir/router-<host>.json --listen tls/<address>:<port>`, each process with
`--zenoh-auth dir/<principal>.json --connect tls/<host>:<port>`. A router that connects to another presents
its client certificate CN = router, which the ACL lets relay everything. A deployment manifest does all of
this per host (`cushion launch MANIFEST --make-credentials`, services/deploy/zconf.py `apply_security`),
router-to-router links under the ACL included (tests/integration/test_multihost.py, test_router_links.py).

Nothing here starts a process except `openssl`; nothing here knows of `cushion run`.
"""

from __future__ import annotations

import ipaddress
import json
import os
import secrets
import subprocess
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from schemas import Keys
from services.common.registry import SERVICES

from .errors import ConfigError

MODES = ("usrpwd", "mtls")
ROUTER = "router"  # the router's own principal: relays what other routers' clients publish
OPERATOR = "operator"  # a person at the console: `cushion estop` (the e-stop) and `cushion switch` (the plant)
SUPERVISOR = "run"  # `cushion run`'s own session: watches everything, reports control/load
USERS_FILE = "users.txt"
CA_CERT, CA_KEY = "ca.pem", "ca.key"

#: Every zenoh message kind the ACL knows (zenoh 1.10).
MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
            "liveliness_query", "declare_liveliness_subscriber")
#: What every principal may send towards the router: reading (subscribing, querying, watching tokens).
READ = ("declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query")

#: Principals that are not services in the registry: (puts, serves) relative keys.
TOOLS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # The person at the console: cushion estop (the e-stop it latches) and cushion switch (its handover requests,
    # which it only publishes: the plants obey them only signed with the deployment key, at standstill under the
    # latched e-stop), and the diagnostics of their sessions (estop, estop_probe, switch).
    OPERATOR: (("safety/estop", "plant/switch", "diag/estop", "diag/estop_probe", "diag/switch"),
               ("safety/estop", "diag/estop", "diag/estop_probe", "diag/switch")),
    # the run's supervisor: the user's load report (--load-change) and its own diagnostics.
    SUPERVISOR: (("control/load", "diag/run"), ("control/load", "diag/run")),
}
#: Keys a service serves (queryable + replies) without publishing them: the e-stop the controller obeys.
EXTRA_SERVES: dict[str, tuple[str, ...]] = {"controller": ("safety/estop",)}


@dataclass(frozen=True)
class Grant:
    """What one principal may do beyond reading (keys relative to cushion/<robot>/)."""

    principal: str
    puts: tuple[str, ...]  # put and delete
    serves: tuple[str, ...]  # declare_queryable and reply
    token: str | None  # the liveliness token it may declare (alive/<principal>), None: none
    relay: bool = False  # the router: anything (it forwards other routers' clients)


def principals_for(services: Iterable[str]) -> list[str]:
    """The principals of a run of `services` (instance suffixes `name#2` dropped): the router, the
    supervisor, the operator, and each service once, in that order."""
    out = [ROUTER, SUPERVISOR, OPERATOR]
    for s in services:
        name = principal_of(s)
        if name not in out:
            out.append(name)
    return out


def principal_of(service: str) -> str:
    """The principal a service process runs as: its registry name (`controller#late` -> controller)."""
    return service.split("#")[0]


def grants(principal: str) -> Grant:
    """What `principal` may put, serve and declare as its token (ConfigError for an unknown one)."""
    if principal == ROUTER:
        return Grant(ROUTER, (), (), None, relay=True)
    if principal in TOOLS:
        puts, serves = TOOLS[principal]
        return Grant(principal, puts, serves, None)
    entry = SERVICES.get(principal)
    if entry is None:
        raise ConfigError(f"unknown principal {principal!r} (known: {', '.join(known_principals())})")
    own = (f"diag/{principal}",)
    puts = (*entry.publishes, *own)
    serves = (*entry.publishes, *EXTRA_SERVES.get(principal, ()), *own)
    return Grant(principal, tuple(dict.fromkeys(puts)), tuple(dict.fromkeys(serves)), f"alive/{principal}")


def known_principals() -> list[str]:
    return [ROUTER, *TOOLS, *(s for s in SERVICES if s != ROUTER)]


def _rule(rid: str, messages: Sequence[str], flows: Sequence[str], keys: Sequence[str]) -> dict:
    return {"id": rid, "permission": "allow", "messages": list(messages), "flows": list(flows),
            "key_exprs": list(keys)}


def acl(principals: Sequence[str], robot: str = "r1", by: str = "usernames") -> dict:
    """The router's `access_control` section for `principals` (a JSON-able dict).

    by: "usernames" (user/password) or "cert_common_names" (mutual TLS: the client certificate's CN).
    Default deny; every principal may read everything of the robot (subscribe, query, watch tokens, and
    receive puts, replies and declarations); each may put, serve and declare only its own grant.
    """
    if by not in ("usernames", "cert_common_names"):
        raise ConfigError(f"acl: by must be usernames or cert_common_names, got {by!r}")
    keys = Keys(robot)
    gs = [grants(p) for p in dict.fromkeys(principals)]
    rules = [_rule("read", READ, ["ingress"], [keys.all]), _rule("deliver", MESSAGES, ["egress"], [keys.all])]
    subjects = [{"id": "everyone", by: [g.principal for g in gs]}]
    policies = [{"rules": ["read", "deliver"], "subjects": ["everyone"]}]
    for g in gs:
        sid, mine = f"p_{g.principal}", []
        subjects.append({"id": sid, by: [g.principal]})
        if g.relay:
            rules.append(_rule(f"{g.principal}_relay", MESSAGES, ["ingress"], [keys.all]))
            mine.append(f"{g.principal}_relay")
        if g.puts:
            rules.append(_rule(f"{g.principal}_put", ["put", "delete"], ["ingress"], [keys[k] for k in g.puts]))
            mine.append(f"{g.principal}_put")
        if g.serves:
            rules.append(_rule(f"{g.principal}_serve", ["declare_queryable", "reply"], ["ingress"],
                               [keys[k] for k in g.serves]))
            mine.append(f"{g.principal}_serve")
        if g.token:
            rules.append(_rule(f"{g.principal}_token", ["liveliness_token"], ["ingress"], [keys[g.token]]))
            mine.append(f"{g.principal}_token")
        if mine:
            policies.append({"rules": mine, "subjects": [sid]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def may_put(acl_section: Mapping, principal: str, key: str) -> bool:
    """Whether `acl_section` lets `principal` put the absolute `key` (exact keys and `/**` suffixes only:
    what `acl` writes). The ACL read back, for tests and for `cushion certs --show`-style checks."""
    return may(acl_section, principal, "put", key)


def may(acl_section: Mapping, principal: str, message: str, key: str) -> bool:
    """Whether `acl_section` lets `principal` send `message` (one of MESSAGES, e.g. "declare_queryable") on the
    absolute `key` towards the router (ingress), as `may_put` reads it."""
    subjects = {s["id"] for s in acl_section["subjects"]
                if principal in s.get("usernames", s.get("cert_common_names", ()))}
    rules = {r["id"]: r for r in acl_section["rules"]}
    for pol in acl_section["policies"]:
        if not subjects & set(pol["subjects"]):
            continue
        for rid in pol["rules"]:
            r = rules[rid]
            if message in r["messages"] and "ingress" in r["flows"] and any(_matches(k, key) for k in r["key_exprs"]):
                return r["permission"] == "allow"
    return acl_section["default_permission"] == "allow"


def _matches(expr: str, key: str) -> bool:
    return key == expr or (expr.endswith("/**") and key.startswith(expr[:-2]))


# -- files -------------------------------------------------------------------------------------------

def _private_dir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    os.chmod(path, 0o700)
    return path


def _write_private(path: Path, text: str) -> None:
    """Write `text` to `path` readable by its owner only (created 0600, never world-readable meanwhile)."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def make_credentials(directory: str | Path, principals: Sequence[str]) -> Path:
    """A fresh random password per principal, written to `directory/users.txt` (`user:password` a line,
    mode 0600; the directory 0700). Returns the file. Old passwords in it are replaced."""
    d = _private_dir(Path(directory))
    for p in principals:
        grants(p)  # unknown principal: ConfigError
    users = d / USERS_FILE
    _write_private(users, "".join(f"{p}:{secrets.token_urlsafe(24)}\n" for p in dict.fromkeys(principals)))
    return users


def read_users(directory: str | Path) -> dict[str, str]:
    """principal -> password from `directory/users.txt` (ConfigError when missing or malformed)."""
    path = Path(directory) / USERS_FILE
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise ConfigError(f"no credentials: {path} not found (make them with cushion certs or cushion run)") from None
    out = {}
    for line in lines:
        user, sep, pw = line.partition(":")
        if not sep or not user or not pw:
            raise ConfigError(f"{path}: malformed line (expected user:password)")
        out[user] = pw
    return out


def router_overrides(directory: str | Path, mode: str = "usrpwd", robot: str = "r1",
                     principals: Sequence[str] | None = None, host: str = "localhost") -> dict[str, str]:
    """The router's zenoh config entries (key path -> JSON5 value) for credentials in `directory`.

    usrpwd: its own user/password and the dictionary (users.txt); mtls: its listen certificate for
    `host` (made by make_certs), its client certificate CN=router (to connect to other routers) and the
    CA. Both: the ACL over `principals` (default: every principal of the credentials)."""
    d = Path(directory).resolve()
    if mode == "usrpwd":
        users = read_users(d)
        if ROUTER not in users:
            raise ConfigError(f"{d / USERS_FILE}: no password for the router")
        names = list(principals) if principals is not None else list(users)
        out = {"transport/auth/usrpwd": {"user": ROUTER, "password": users[ROUTER],
                                         "dictionary_file": str(d / USERS_FILE)}}
        by = "usernames"
    elif mode == "mtls":
        cert, key = d / f"router-{host}.pem", d / f"router-{host}.key"
        for f in (d / CA_CERT, cert, key, d / f"{ROUTER}.pem"):
            if not f.is_file():
                raise ConfigError(f"no certificate {f} (make it with cushion certs {d} --hosts {host})")
        names = list(principals) if principals is not None else cert_principals(d)
        out = {"transport/link/tls": {"root_ca_certificate": str(d / CA_CERT), "listen_certificate": str(cert),
                                      "listen_private_key": str(key), "enable_mtls": True,
                                      "connect_certificate": str(d / f"{ROUTER}.pem"),
                                      "connect_private_key": str(d / f"{ROUTER}.key")}}
        by = "cert_common_names"
    else:
        raise ConfigError(f"security mode must be one of {', '.join(MODES)}, got {mode!r}")
    out["access_control"] = acl(names, robot, by)
    return {k: json.dumps(v) for k, v in out.items()}


def client_overrides(directory: str | Path, principal: str, mode: str = "usrpwd") -> dict[str, str]:
    """One principal's zenoh config entries (key path -> JSON5 value) for credentials in `directory`."""
    d = Path(directory).resolve()
    if mode == "usrpwd":
        users = read_users(d)
        if principal not in users:
            raise ConfigError(f"{d / USERS_FILE}: no credentials for {principal!r}")
        return {"transport/auth/usrpwd": json.dumps({"user": principal, "password": users[principal]})}
    if mode == "mtls":
        cert, key = d / f"{principal}.pem", d / f"{principal}.key"
        if not cert.is_file() or not key.is_file():
            raise ConfigError(f"no client certificate for {principal!r} in {d} (cushion certs {d} --principals ...)")
        return {"transport/link/tls": json.dumps({
            "root_ca_certificate": str(d / CA_CERT), "connect_certificate": str(cert),
            "connect_private_key": str(key), "enable_mtls": True})}
    raise ConfigError(f"security mode must be one of {', '.join(MODES)}, got {mode!r}")


def write_overrides(path: str | Path, entries: Mapping[str, str]) -> Path:
    """Write config entries (key path -> JSON5 value) as a JSON object, mode 0600: the `--zenoh-auth` file."""
    path = Path(path)
    _write_private(path, json.dumps({k: json.loads(v) for k, v in entries.items()}, indent=1) + "\n")
    return path


def read_overrides(path: str | Path) -> dict[str, str]:
    """The entries of a `--zenoh-auth` file (key path -> JSON5 value); ConfigError when unreadable."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"--zenoh-auth: {path} not found") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"--zenoh-auth: {path}: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"--zenoh-auth: {path}: expected a JSON object of zenoh config key paths")
    return {str(k): json.dumps(v) for k, v in data.items()}


def has_credentials(entries: Mapping[str, str]) -> bool:
    """Whether config entries authenticate a session (user/password or a client or listen certificate)."""
    return any(k.startswith("transport/auth/usrpwd") or k.startswith("transport/link/tls") for k in entries)


@dataclass(frozen=True)
class Prepared:
    """Credentials for one router and its principals: the files each process reads with --zenoh-auth."""

    directory: Path
    mode: str
    files: dict[str, Path]  # principal -> its --zenoh-auth file (the router's under ROUTER)

    def file(self, principal: str) -> Path:
        p = principal_of(principal)
        if p not in self.files:
            raise ConfigError(f"no credentials for {p!r} in {self.directory} (known: {', '.join(self.files)})")
        return self.files[p]


def prepare(directory: str | Path, principals: Sequence[str], mode: str = "usrpwd", robot: str = "r1",
            host: str = "localhost") -> Prepared:
    """Fresh credentials for `principals` in `directory` (0700) and one `--zenoh-auth` file per principal
    (`<principal>.json`, 0600; the router's `router.json` holds the ACL). mtls makes a fresh CA too."""
    d = _private_dir(Path(directory))
    names = list(dict.fromkeys([ROUTER, *principals]))
    if mode == "usrpwd":
        make_credentials(d, names)
    elif mode == "mtls":
        make_certs(d, {host: default_addresses(host)}, names)
    else:
        raise ConfigError(f"security mode must be one of {', '.join(MODES)}, got {mode!r}")
    files = {ROUTER: write_overrides(d / f"{ROUTER}.json", router_overrides(d, mode, robot, names, host))}
    for p in names[1:]:
        files[p] = write_overrides(d / f"{p}.json", client_overrides(d, p, mode))
    return Prepared(d, mode, files)


# -- certificates (openssl) ----------------------------------------------------------------------------

def default_addresses(host: str) -> list[str]:
    """A host's subjectAltName entries when none are given: localhost is also 127.0.0.1."""
    return [host, "127.0.0.1"] if host == "localhost" else [host]


def parse_hosts(text: str) -> dict[str, list[str]]:
    """`NAME[=ADDR[+ADDR...]],...` -> {name: [name, addr, ...]} (the name is always a DNS entry)."""
    out: dict[str, list[str]] = {}
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        name, _, addrs = item.partition("=")
        if not name or not all(c.isalnum() or c in "-." for c in name):
            raise ConfigError(f"--hosts: bad host name {name!r} (expected NAME[=ADDR[+ADDR...]],...)")
        out[name] = [*default_addresses(name), *(a for a in addrs.split("+") if a)] if addrs else \
            default_addresses(name)
    if not out:
        raise ConfigError("--hosts: no host given")
    return out


def _san(addresses: Sequence[str]) -> str:
    items = []
    for a in dict.fromkeys(addresses):
        try:
            ipaddress.ip_address(a)
            items.append(f"IP:{a}")
        except ValueError:
            items.append(f"DNS:{a}")
    return ",".join(items)


def _openssl(*args: str, cwd: Path) -> None:
    try:
        r = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True, timeout=60)
    except FileNotFoundError:
        raise ConfigError("cushion certs needs the openssl command") from None
    if r.returncode != 0:
        raise ConfigError(f"openssl {args[0]} failed: {r.stderr.strip().splitlines()[-1:]}")


def _key(path: Path, cwd: Path) -> None:
    path.unlink(missing_ok=True)
    _write_private(path, "")  # 0600 before openssl writes the key into it
    _openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", path.name, cwd=cwd)
    os.chmod(path, 0o600)


def _signed(d: Path, name: str, cn: str, ext: str, days: int) -> None:
    _key(d / f"{name}.key", d)
    (d / f"{name}.ext").write_text(ext + "\n")
    _openssl("req", "-new", "-key", f"{name}.key", "-subj", f"/CN={cn}", "-out", f"{name}.csr", cwd=d)
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", CA_CERT, "-CAkey", CA_KEY, "-CAcreateserial",
             "-days", str(days), "-extfile", f"{name}.ext", "-out", f"{name}.pem", cwd=d)
    (d / f"{name}.csr").unlink()
    (d / f"{name}.ext").unlink()


def make_certs(directory: str | Path, hosts: Mapping[str, Sequence[str]], principals: Sequence[str],
               days: int = 365, ca_name: str = "cushion development CA") -> Path:
    """A development CA (`ca.pem`, `ca.key`; kept if already there), a router certificate per host
    (`router-<host>.pem/.key`, CN = router, serverAuth, subjectAltName = its names and addresses) and a
    client certificate per principal (`<principal>.pem/.key`, clientAuth, CN = principal). Keys are
    P-256, mode 0600. Returns the directory. For a development CA: keep `ca.key` off the robot."""
    d = _private_dir(Path(directory))
    for p in principals:
        grants(p)
    if not (d / CA_CERT).is_file() or not (d / CA_KEY).is_file():
        _key(d / CA_KEY, d)
        _openssl("req", "-x509", "-new", "-key", CA_KEY, "-subj", f"/CN={ca_name}", "-days", str(days),
                 "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign",
                 "-out", CA_CERT, cwd=d)
    for host, addrs in hosts.items():  # CN = router on every router's certificate: the ACL's relay subject, in
        # whichever direction two routers' link was opened (the host is in the subjectAltName)
        _signed(d, f"router-{host}", ROUTER, f"subjectAltName={_san(addrs)}\nextendedKeyUsage=serverAuth", days)
    for p in dict.fromkeys(principals):
        _signed(d, p, p, "extendedKeyUsage=clientAuth", days)
    return d


def cert_principals(directory: str | Path) -> list[str]:
    """The principals with a client certificate in `directory` (router-<host> listen certificates aside)."""
    d = Path(directory)
    return sorted(p.stem for p in d.glob("*.pem")
                  if p.name != CA_CERT and not p.stem.startswith("router-") and (d / f"{p.stem}.key").is_file())
