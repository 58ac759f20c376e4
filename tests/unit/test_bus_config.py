"""The services' default zenoh config carries the shipped client lease (services/runtime/bus.py)."""

import json

import zenoh

from services.runtime.bus import build_config
from services.runtime.config import DEPLOY_DIR


def _lease_ms(conf: zenoh.Config) -> int:
    return json.loads(conf.get_json("transport/link/tx/lease"))


def test_a_service_without_a_config_file_advertises_the_client_files_lease():
    shipped = _lease_ms(zenoh.Config.from_file(str(DEPLOY_DIR / "zenoh" / "client.json5")))
    assert shipped <= 1000, "a frozen service must be noticed within ~1 s"
    assert _lease_ms(build_config(connect=["tcp/127.0.0.1:7447"])) == shipped
    assert _lease_ms(build_config()) == shipped
    # An explicit override still wins (zenoh's own --cfg KEY:VALUE).
    assert _lease_ms(build_config(overrides=["transport/link/tx/lease:3000"])) == 3000
