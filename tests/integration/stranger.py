"""Sessions that should not get through a deployment's access control (test_multihost.py runs them in a namespace).

    python -m tests.integration.stranger --config CLIENT.json5 [--bare] [--key REL --count N] [--trigger FILE]

Prints one JSON line. `--bare`: first try to open a session with the config's connect endpoint and CA but
without its client certificate (mutual TLS) or its user/password, and report whether it opened.
`--key cmd/wheels|control/gains|safety/estop --count N`: then, with the config's own credentials (another
principal's), put N forged messages on that key at 50 Hz (after `--trigger FILE` exists, when given; the
session is opened first, so the puts come at a known time) and report when. A put the router denies
still returns normally: whether it arrived is for the receivers (their diagnostics, the recording) to say.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import zenoh

from schemas import EStop, Gains, WheelForces, encode

#: The forged messages: recognisable in a recording (stamp_ns 1, source "stranger").
FORGED = {
    "cmd/wheels": WheelForces(stamp_ns=1, f1=750.0, f2=750.0, f3=750.0),
    "control/gains": Gains(stamp_ns=1, kp=(-1e6,) * 3, kd=(-1e-3,) * 3, a=0.5, certified_bound=0.1, source="stranger"),
    "safety/estop": EStop(stamp_ns=1, engaged=True, reason="the stranger check", source="stranger"),
}


def _load(path: str) -> dict:
    return json.loads("\n".join(x for x in open(path).read().splitlines() if not x.lstrip().startswith("//")))


def _bare(conf: dict) -> zenoh.Config:
    conf = json.loads(json.dumps(conf))
    tls = conf.get("transport", {}).get("link", {}).get("tls", {})
    for k in ("connect_certificate", "connect_private_key"):
        tls.pop(k, None)
    conf.get("transport", {}).get("auth", {}).pop("usrpwd", None)
    return zenoh.Config.from_json5(json.dumps(conf))


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--config", required=True)
    p.add_argument("--robot", default="r1")
    p.add_argument("--bare", action="store_true")
    p.add_argument("--key", choices=sorted(FORGED))
    p.add_argument("--count", type=int, default=10)
    p.add_argument("--trigger")
    a = p.parse_args()
    out: dict = {}
    conf = _load(a.config)
    if a.bare:
        try:
            zenoh.open(_bare(conf)).close()
            out["bare_opened"] = True
        except zenoh.ZError as exc:
            out["bare_opened"], out["bare_error"] = False, str(exc).split("  at ")[0]
    if a.key:
        deadline = time.monotonic() + 20
        while True:  # the router may still be starting
            try:
                session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
                break
            except zenoh.ZError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        with session as s:
            if a.trigger:
                while not os.path.exists(a.trigger):
                    time.sleep(0.02)
            key = f"cushion/{a.robot}/{a.key}"
            out["first_put_ns"] = time.time_ns()
            for _ in range(a.count):
                s.put(key, encode(FORGED[a.key]), congestion_control=zenoh.CongestionControl.BLOCK)
                time.sleep(0.02)
            out["puts"] = a.count
            time.sleep(0.3)
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
