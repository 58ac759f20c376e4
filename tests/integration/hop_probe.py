"""A hop-latency probe over a running router (test_multihost.py runs it inside network namespaces).

    python -m tests.integration.hop_probe echo --config CLIENT.json5 --name NAME
    python -m tests.integration.hop_probe ping --config CLIENT.json5 --name NAME [--name NAME2] [--count N] [--rate HZ]

`echo` answers every ping on `<prefix>/<name>/ping` on `<prefix>/<name>/pong` (`--prefix`, default
`r12probe`: outside `cushion/**`, so no recorder keeps it; under an access control, which denies what is
outside `cushion/<robot>/**`, a key under it and the credentials of a principal that may relay it);
`ping` sends `count` pings at `rate` Hz to each named echo and prints one JSON line per
echo: the one-way latency (half the round trip, µs) median and p99, and how many came back. Half the round
trip needs no clock shared between the two ends.
"""

from __future__ import annotations

import argparse
import json
import struct
import threading
import time

import zenoh


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("mode", choices=["echo", "ping"])
    p.add_argument("--config", required=True)
    p.add_argument("--name", required=True, action="append", help="echo: one name; ping: one or more")
    p.add_argument("--count", type=int, default=300)
    p.add_argument("--rate", type=float, default=100.0)
    p.add_argument("--prefix", default="r12probe", help="key prefix of the pings and pongs")
    p.add_argument("--seconds", type=float, default=30.0, help="echo: how long to answer")
    a = p.parse_args()
    deadline = time.monotonic() + 10
    while True:  # the router may still be starting
        try:
            session = zenoh.open(zenoh.Config.from_file(a.config))
            break
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)
    with session as s:
        if a.mode == "echo":
            name = a.name[0]
            ping_key, pong_key = f"{a.prefix}/{name}/ping", f"{a.prefix}/{name}/pong"
            pub = s.declare_publisher(pong_key, congestion_control=zenoh.CongestionControl.BLOCK)
            s.declare_subscriber(ping_key, lambda sample: pub.put(sample.payload.to_bytes()))
            token = s.liveliness().declare_token(f"{a.prefix}/{name}/echo")  # noqa: F841 - held while we answer
            print("echo ready", flush=True)
            time.sleep(a.seconds)
            return 0
        names = a.name
        rtts: dict[str, dict[int, int]] = {n: {} for n in names}
        lock = threading.Lock()

        def on_pong(sample) -> None:
            name = str(sample.key_expr)[len(a.prefix) + 1:].split("/")[0]
            i, t = struct.unpack("<qq", sample.payload.to_bytes()[:16])
            with lock:
                rtts[name][i] = time.monotonic_ns() - t

        pubs = {}
        deadline = time.monotonic() + 10
        for n in names:
            s.declare_subscriber(f"{a.prefix}/{n}/pong", on_pong)
            while not list(s.liveliness().get(f"{a.prefix}/{n}/echo", timeout=0.5)):
                if time.monotonic() > deadline:
                    print(json.dumps({"name": n, "received": 0, "sent": 0, "error": "no echo"}))
                    return 1
                time.sleep(0.1)
            pubs[n] = s.declare_publisher(f"{a.prefix}/{n}/ping", congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.3)  # the subscriptions travel to the other end
        for i in range(a.count):
            for n in names:
                pubs[n].put(struct.pack("<qq", i, time.monotonic_ns()) + bytes(184))  # 200 B
            time.sleep(1.0 / a.rate)
        time.sleep(0.5)
        code = 0
        for n in names:
            with lock:
                one_way = sorted(v / 2000 for v in rtts[n].values())
            if not one_way:
                print(json.dumps({"name": n, "received": 0, "sent": a.count}))
                code = 1
                continue
            print(json.dumps({"name": n, "sent": a.count, "received": len(one_way),
                              "median_us": one_way[len(one_way) // 2],
                              "p99_us": one_way[min(len(one_way) - 1, int(0.99 * len(one_way)))]}), flush=True)
        return code


if __name__ == "__main__":
    raise SystemExit(main())
