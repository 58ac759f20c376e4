"""The embedded router runs on the shipped `deploy/zenoh/router.json5`, lease included, also with `--listen`.

A zenoh link is dropped when the *other* side has been silent for the lease that side
advertised: a frozen (SIGSTOP) client is noticed after the client's own lease, a frozen router
after the router's. Both are measured here on a router started exactly as `Stack.start_router`
starts it (`--listen tcp/127.0.0.1:<free port>`). Bounds: 3 leases (1 s each in the shipped
files), against zenoh's default of 10 s when a file is not loaded.
"""

import json
import signal
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from services.runtime.bus import Node, build_config
from services.runtime.config import DEPLOY_DIR, REPO_ROOT
from services.runtime.launch import Stack
from services.runtime.router import DEFAULT_ROUTER_CONFIG

pytestmark = pytest.mark.integration

CLIENT_CONFIG = DEPLOY_DIR / "zenoh" / "client.json5"
TOKEN_TIMEOUT_S = 10.0  # bound on a token appearing after its process started (wall s)

# The frozen process: a Node on the shipped client config (its endpoint replaced by argv[1]),
# declaring its liveliness token `alive/frozen` and then idling until it is killed.
CLIENT = """
import sys, time
sys.path.insert(0, sys.argv[3])
from services.runtime.bus import Node, build_config
node = Node("frozen", config=build_config(sys.argv[2], connect=[sys.argv[1]]))
node.open()
node.ready()
while True:
    time.sleep(1.0)
"""


def _lease_s(path) -> float:
    return json.loads(zenoh.Config.from_file(str(path)).get_json("transport/link/tx/lease")) / 1000.0  # ms -> s


class _TokenWatch:
    """Records when the liveliness token of `service` appears and vanishes (monotonic s)."""

    def __init__(self, node: Node, service: str):
        self.up, self.down = threading.Event(), threading.Event()
        self.down_at: float | None = None

        def on_alive(name: str, alive: bool) -> None:
            if name != service:
                return
            if alive:
                self.up.set()
            elif not self.down.is_set():
                self.down_at = time.monotonic()
                self.down.set()

        node.watch_alive(on_alive)


def test_a_frozen_client_token_vanishes_within_its_lease(tmp_path):
    lease = _lease_s(CLIENT_CONFIG)
    assert lease <= 1.0, "the shipped client lease is meant for a safety monitor"
    with Stack(tmp_path / "logs") as stack:
        endpoint = stack.start_router()
        client = subprocess.Popen([sys.executable, "-c", CLIENT, endpoint, str(CLIENT_CONFIG), str(REPO_ROOT)],
                                  stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                  start_new_session=True)
        try:
            with Node("watcher", config=build_config(connect=[endpoint])) as watcher:
                watch = _TokenWatch(watcher, "frozen")
                assert watch.up.wait(TOKEN_TIMEOUT_S), "the client's token never appeared"
                t_stop = time.monotonic()
                client.send_signal(signal.SIGSTOP)
                assert watch.down.wait(3 * lease + 2.0), "the frozen client's token did not vanish"
                vanish_s = watch.down_at - t_stop
                print(f"frozen client: token vanished {vanish_s:.2f} s after SIGSTOP (lease {lease:g} s)")
                assert vanish_s <= 3 * lease
        finally:
            client.send_signal(signal.SIGCONT)
            client.kill()
            client.wait(5)


def test_a_frozen_embedded_router_is_noticed_within_the_shipped_lease(tmp_path):
    """Without router.json5 (the old `--listen` path) this took zenoh's default lease, 10 s."""
    lease = _lease_s(DEFAULT_ROUTER_CONFIG)
    assert lease <= 1.0
    with Stack(tmp_path / "logs") as stack:
        endpoint = stack.start_router()
        node = Node("alive", config=build_config(connect=[endpoint]))
        watcher = Node("watcher", config=build_config(connect=[endpoint]))
        try:
            node.open()
            watcher.open()
            watch = _TokenWatch(watcher, "alive")
            node.ready()
            assert watch.up.wait(TOKEN_TIMEOUT_S), "the token never appeared"
            t_stop = time.monotonic()
            stack.kill("router", signal.SIGSTOP)
            assert watch.down.wait(3 * lease + 2.0), "the watcher never noticed the frozen router"
            vanish_s = watch.down_at - t_stop
            print(f"frozen router: token vanished {vanish_s:.2f} s after SIGSTOP (lease {lease:g} s)")
            assert vanish_s <= 3 * lease
        finally:
            stack.kill("router", signal.SIGCONT)  # before closing: a session does not close on a frozen router
            watcher.close()
            node.close()
