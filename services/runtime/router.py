"""`cushion router`: a zenoh session in router mode (the zenohd binary is not installable here).

The config is zenoh's own JSON5 (`deploy/zenoh/router.json5` by default), so
the same file works with a stock `zenohd -c FILE`. The file is loaded whether or not
endpoints are given: `--listen`/`--connect` only replace its endpoint lists (and `--cfg`
any other key), so the shipped lease (1000 ms: a frozen service's liveliness token
vanishes within about a lease) and scouting settings (no multicast, no gossip) hold for the
embedded router of `cushion run` too. `--zenoh-auth FILE` adds its credentials and the access control
(services.runtime.security); without them every line it logs says INSECURE. Runs until SIGTERM/SIGINT.
"""

from __future__ import annotations

import sys

import zenoh

from . import config
from .config import DEPLOY_DIR, service_parser, setup_logging, stop_event, zenoh_config

DEFAULT_ROUTER_CONFIG = DEPLOY_DIR / "zenoh" / "router.json5"


def main(argv: list[str]) -> int:
    p = service_parser("cushion router", "Run a zenoh router (a Python session in router mode).")
    p.set_defaults(mode="router")
    args = p.parse_args(argv)
    log = setup_logging("router", args.log_level)
    if args.config is None:  # the shipped file, also with --listen (which overrides its endpoints)
        args.config = str(DEFAULT_ROUTER_CONFIG)
    conf = zenoh_config(args)
    stop = stop_event()
    try:
        with zenoh.open(conf) as session:
            log.info("router %s listening on %s", session.zid(), conf.get_json("listen/endpoints"))
            print(f"{config.INSECURE_PREFIX if config.insecure() else ''}router ready {session.zid()}", flush=True)
            stop.wait()
    except zenoh.ZError as exc:
        print(f"error: cannot start router: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    from .config import service_main

    service_main(main)
