"""systemd units for one host of a deployment: the router, one unit per service, an e-stop unit and a target.

`cushion launch MANIFEST --host NAME --systemd DIR` writes, for deployment D and host H:

- `cushion-D-H.target`: wants every unit below (`systemctl start cushion-D-H.target`);
- `cushion-D-H-router.service`: the host's router with its generated zenoh config, `Restart=always`;
- `cushion-D-H-<service>.service`: each service as a client of that router (its config by path), ordered
  after the router and after the service before it in the stack; `Restart=` by the same policy as the
  launcher (`no` for the safety loop and the path sources, `on-failure` for the recorder, the gain manager
  and the sensors); a safety-loop unit that fails triggers the e-stop unit (`OnFailure=`);
- `cushion-D-H-estop.service`: a oneshot `cushion estop` (engage) on this host's router.

With [security] on, each unit names its generated config (mode 0600: its principal's credentials or
certificate paths, the router's ACL) by path: no secret is ever on a command line. Every service unit stops
with `KillSignal=SIGINT`, as zenoh's own `zenohd.service` (the services turn SIGINT
and SIGTERM into a clean close of their zenoh session). The recorder's unit moves its previous files aside
before a restart (`ExecStartPre`), so a restart does not overwrite the recording. Unlike the launcher,
systemd does not watch the run: the twin stops at its scenario's end (its time limit), not on arrival.
"""

from __future__ import annotations

import sys
from pathlib import Path

from services.runtime.config import REPO_ROOT

from .manifest import ROUTER_RESTART, SAFETY_LOOP, Plan

_RESTART = {"never": "no", "on-failure": "on-failure", "always": "always"}


def quote(arg: str) -> str:
    """One ExecStart argument, quoted for systemd (specifiers `%` and `$` escaped)."""
    arg = arg.replace("%", "%%").replace("$", "$$")
    if arg and not any(c in arg for c in ' \t"\'\\;'):
        return arg
    return '"' + arg.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _exec(module: str, args: list[str]) -> str:
    return " ".join(quote(a) for a in [sys.executable, "-m", module, *args])


def unit_names(p: Plan, host: str) -> dict[str, str]:
    base = f"cushion-{p.manifest.name}-{host}"
    names = {"target": f"{base}.target", "router": f"{base}-router.service", "estop": f"{base}-estop.service"}
    names |= {s.name: f"{base}-{s.name}.service" for s in p.on(host)}
    return names


def units(p: Plan, host: str, confs: dict[str, Path], out: Path) -> dict[str, str]:
    """unit file name -> its text."""
    m = p.manifest
    names = unit_names(p, host)
    env = f"Environment=PYTHONUNBUFFERED=1 PYTHONPATH={quote(str(REPO_ROOT))}\nWorkingDirectory={REPO_ROOT}\n"
    service_units = [names["router"]] + [names[s.name] for s in p.on(host)]
    texts = {names["target"]: (
        f"[Unit]\nDescription=cushion deployment {m.name}, host {host}\n"
        f"Wants={' '.join(service_units)}\n\n[Install]\nWantedBy=multi-user.target\n")}
    texts[names["router"]] = (
        f"[Unit]\nDescription=cushion {m.name}: the zenoh router of host {host}\nPartOf={names['target']}\n\n"
        f"[Service]\nType=simple\n{env}"
        f"ExecStart={_exec('services.runtime.router', ['--config', str(confs['router'])])}\n"
        f"Restart={_RESTART[ROUTER_RESTART]}\nRestartSec=300ms\nKillSignal=SIGINT\nTimeoutStopSec=10\n\n"
        f"[Install]\nWantedBy={names['target']}\n")
    estop = ["--robot", m.robot, "--config", str(confs["client"]), "--source", "systemd",
             "--reason", f"a safety-loop unit failed on host {host}"]
    texts[names["estop"]] = (
        f"[Unit]\nDescription=cushion {m.name}: engage the e-stop on host {host} (a safety-loop unit failed)\n\n"
        f"[Service]\nType=oneshot\n{env}ExecStart={_exec('services.monitor.estop_cli', estop)}\n")
    before = names["router"]
    for s in p.on(host):
        args = ["--robot", m.robot, "--config", str(confs[s.name]), *s.args]
        pre = ""
        if s.name == "recorder":
            files = [a for a in s.args if a.endswith((".mcap", ".rrd"))]
            pre = f"ExecStartPre={_exec('services.deploy.aside', files)}\n" if files else ""
        on_failure = f"OnFailure={names['estop']}\n" if s.name in SAFETY_LOOP else ""
        texts[names[s.name]] = (
            f"[Unit]\nDescription=cushion {m.name}: {s.name} on host {host}\nPartOf={names['target']}\n"
            f"Wants={names['router']}\nAfter={before}\n{on_failure}\n"
            f"[Service]\nType=simple\n{env}{pre}ExecStart={_exec(s.module, args)}\n"
            f"Restart={_RESTART[s.restart]}\nRestartSec=1\nKillSignal=SIGINT\nTimeoutStopSec=10\n\n"
            f"[Install]\nWantedBy={names['target']}\n")
        before = names[s.name]
    out.mkdir(parents=True, exist_ok=True)
    return texts


def write_units(p: Plan, host: str, directory: Path, confs: dict[str, Path], out: Path) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, text in units(p, host, confs, out).items():
        path = directory / name
        path.write_text(f"# Generated by `cushion launch {p.manifest.path.name} --host {host} --systemd`.\n" + text)
        paths.append(path)
    return paths
