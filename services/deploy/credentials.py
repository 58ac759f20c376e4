"""The security material of a deployment: made for every host at once, checked against the manifest.

`cushion launch MANIFEST --make-credentials` writes into the manifest's `[security] dir` (or
`--security-dir DIR`), for every principal of the deployment (`principals`: the router, the operator and
every service the manifest places on any host):

- usrpwd: `users.txt`, a random password per principal (mode 0600, the directory 0700). Every host's
  router reads the whole dictionary (a router that connects to another authenticates with the router's
  own user/password, which the other's dictionary must hold: docs/libraries.md).
- mtls: a development CA (`ca.pem`, `ca.key`; kept when there), a router certificate per host
  (`router-<host>.pem/.key`, CN = router, subjectAltName = the host's name, its addresses, localhost and
  127.0.0.1: its services connect over loopback TLS) and a client certificate per principal (CN = the
  principal; the router's `router.pem` is what a router presents when it connects to another).

The same directory goes to every host (keep `ca.key` off the robot). `problems(plan)` is what
`cushion launch --check` reports about it: one line per missing or mismatched file.
"""

from __future__ import annotations

import os
import stat
import subprocess
from pathlib import Path

from services.runtime import security as sec

from .manifest import Plan, parse_endpoint


def principals(p: Plan) -> list[str]:
    """The deployment's principals: the router (every host's, and the relay of router links), the operator
    (`cushion estop` and the launchers' own sessions) and each service the manifest places on any host
    (whether or not this run's values start it: `--set scenario=...` needs no new credentials)."""
    out = [sec.ROUTER, sec.OPERATOR]
    for h in p.manifest.hosts.values():
        for s in h.services:
            name = sec.principal_of(s)
            if name not in out:
                out.append(name)
    return out


def host_names(p: Plan, host: str) -> list[str]:
    """A host's router certificate names: its name, the addresses of its listeners and the manifest's
    addresses, and loopback (its own services)."""
    h = p.manifest.hosts[host]
    names = [host, *h.addresses, *(parse_endpoint(e)[1] for e in h.listen), "localhost", "127.0.0.1"]
    return [n.strip("[]") for n in dict.fromkeys(names) if n not in ("0.0.0.0", "[::]")]


def make(p: Plan, directory: Path | None = None) -> Path:
    """Make the deployment's credentials (mode usrpwd) or certificates (mtls) in `directory` (default: the
    manifest's [security] dir); returns the directory."""
    m = p.manifest
    d = Path(directory or m.security.dir)
    if m.security.mode == "usrpwd":
        sec.make_credentials(d, principals(p))
    elif m.security.mode == "mtls":
        sec.make_certs(d, {h: host_names(p, h) for h in m.hosts}, principals(p))
    return d


def _openssl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["openssl", *args], capture_output=True, text=True, timeout=30)


def problems(p: Plan) -> list[str]:
    """What is missing or does not match the manifest in its security directory, one line each ([] = ok)."""
    m = p.manifest
    if m.security.mode == "none":
        return []
    d = m.security.dir
    fix = f"make it with `cushion launch {m.path} --make-credentials`"
    if d is None or not d.is_dir():
        return [f"[security] dir {d} does not exist: {fix}"]
    out = []
    mode = stat.S_IMODE(os.stat(d).st_mode)
    if mode & 0o077:
        out.append(f"{d}: mode {mode:o} lets others read the credentials (chmod 700)")
    names = principals(p)
    if m.security.mode == "usrpwd":
        users = d / sec.USERS_FILE
        if not users.is_file():
            return out + [f"{users} not found: {fix}"]
        if stat.S_IMODE(os.stat(users).st_mode) & 0o077:
            out.append(f"{users}: readable by others (chmod 600)")
        try:
            have = sec.read_users(d)
        except Exception as exc:  # noqa: BLE001 - a malformed file is one problem line
            return out + [str(exc)]
        out += [f"{users}: no password for {n}" for n in names if n not in have]
        return out
    ca = d / sec.CA_CERT
    if not ca.is_file():
        return out + [f"{ca} not found: {fix}"]
    files = [(f"router-{h}", sec.ROUTER, host_names(p, h)) for h in m.hosts] + [(n, n, None) for n in names]
    for stem, cn, want_names in files:
        cert, key = d / f"{stem}.pem", d / f"{stem}.key"
        missing = [f.name for f in (cert, key) if not f.is_file()]
        if missing:
            out.append(f"{d}: no {' or '.join(missing)} ({'host ' + stem[7:] if want_names else 'principal ' + cn}): "
                       f"{fix}")
            continue
        if stat.S_IMODE(os.stat(key).st_mode) & 0o077:
            out.append(f"{key}: readable by others (chmod 600)")
        r = _openssl("verify", "-CAfile", str(ca), str(cert))
        if r.returncode != 0:
            out.append(f"{cert}: not signed by {ca}")
            continue
        r = _openssl("x509", "-in", str(cert), "-noout", "-subject", "-ext", "subjectAltName")
        text = r.stdout.replace(" ", "")
        if f"CN={cn}" not in text.splitlines()[0] if text else True:
            out.append(f"{cert}: common name is not {cn}")
        for n in want_names or ():
            if f"IP:{n}" not in text and f"IPAddress:{n}" not in text and f"DNS:{n}" not in text:
                out.append(f"{cert}: {n} is not in its subjectAltName (make the certificates again)")
    return out
