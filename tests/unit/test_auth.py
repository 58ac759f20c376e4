"""The deployment key and the HMAC rules (services/common/auth.py): sign, verify, freshness, the key file."""

from __future__ import annotations

import os
import stat

import msgspec
import pytest

from schemas import EStop, ServiceStatus
from services.common import auth

KEY = bytes(range(32))


def signed(msg, key=KEY, robot="r1"):
    fields = auth.estop_fields if isinstance(msg, EStop) else auth.status_fields
    return msgspec.structs.replace(msg, auth=auth.sign(key, fields(robot, msg)))


def reset(stamp_ns=1_000_000_000, source="user", **kw):
    return EStop(stamp_ns=stamp_ns, seq=1, engaged=False, source=source, reason="checked", **kw)


def test_a_tag_verifies_only_the_fields_it_was_made_for():
    msg = signed(reset())
    assert len(msg.auth) == auth.TAG_CHARS
    assert auth.verify(KEY, auth.estop_fields("r1", msg), msg.auth)
    for change in ({"source": "monitor"}, {"stamp_ns": 2}, {"seq": 2}, {"reason": "x"}, {"engaged": True}):
        forged = msgspec.structs.replace(msg, **change)
        assert not auth.verify(KEY, auth.estop_fields("r1", forged), forged.auth), change
    assert not auth.verify(KEY, auth.estop_fields("r2", msg), msg.auth), "another robot's reset"
    assert not auth.verify(bytes(32), auth.estop_fields("r1", msg), msg.auth), "another deployment's key"
    assert not auth.verify(None, auth.estop_fields("r1", msg), msg.auth), "no key: nothing verifies"
    assert not auth.verify(KEY, auth.estop_fields("r1", msg), ""), "no tag"


def test_a_status_tag_covers_the_service_and_its_state():
    st = signed(ServiceStatus(stamp_ns=5, service="controller", state="done"))
    assert auth.verify(KEY, auth.status_fields("r1", st), st.auth)
    for change in ({"service": "twin"}, {"state": "running"}, {"stamp_ns": 6}):
        forged = msgspec.structs.replace(st, **change)
        assert not auth.verify(KEY, auth.status_fields("r1", forged), forged.auth), change


def test_check_reset_refuses_the_unsigned_the_forged_and_the_replayed():
    fresh = auth.Freshness()
    now = 1_000_000_000
    assert "not authenticated" in auth.check_reset(KEY, "r1", reset(), fresh, now)
    bad = msgspec.structs.replace(reset(), auth="0" * 64)
    assert "bad authenticator" in auth.check_reset(KEY, "r1", bad, fresh, now)
    assert "no deployment key" in auth.check_reset(None, "r1", signed(reset()), fresh, now)
    good = signed(reset())
    assert auth.check_reset(KEY, "r1", good, fresh, now) is None
    assert "replayed" in auth.check_reset(KEY, "r1", good, fresh, now), "the same reset twice"
    older = signed(reset(stamp_ns=now - 1))
    assert "replayed" in auth.check_reset(KEY, "r1", older, fresh, now)
    assert auth.check_reset(KEY, "r1", signed(reset(stamp_ns=now + 1)), fresh, now) is None
    # Per source: the monitor's own reset at the same stamp is a different sender.
    assert auth.check_reset(KEY, "r1", signed(reset(source="monitor")), fresh, now) is None


def test_a_reset_made_for_another_moment_is_refused_by_a_receiver_that_never_saw_it():
    far = round((auth.HORIZON_S + 1) * 1e9)
    for stamp, now in ((1_000, far + 1_000), (far + 1_000, 1_000)):
        assert "from this clock" in auth.check_reset(KEY, "r1", signed(reset(stamp_ns=stamp)), auth.Freshness(), now)
    assert auth.check_reset(KEY, "r1", signed(reset(stamp_ns=1_000)), auth.Freshness(), None) is None


def test_the_key_file_is_created_0600_never_overwritten_and_refused_when_others_can_read_it(tmp_path):
    path = tmp_path / "auth.key"
    key = auth.create_key(path)
    assert len(key) == auth.KEY_BYTES and stat.S_IMODE(path.stat().st_mode) == 0o600
    assert auth.load_key(path) == key
    with pytest.raises(auth.KeyError_, match="already exists"):
        auth.create_key(path)
    os.chmod(path, 0o644)
    with pytest.raises(auth.KeyError_, match="accessible by others"):
        auth.load_key(path)
    os.chmod(path, 0o600)
    path.write_text("abc\n")
    with pytest.raises(auth.KeyError_, match="hex key"):
        auth.load_key(path)
    path.write_text("00" * 16)
    with pytest.raises(auth.KeyError_, match="16 bytes"):
        auth.load_key(path)
    with pytest.raises(auth.KeyError_, match="not found"):
        auth.load_key(tmp_path / "missing")


def test_a_tag_is_carried_by_the_schema_and_a_malformed_one_does_not_decode():
    from schemas import SchemaError, codec

    msg = signed(reset())
    assert codec.decode(EStop, codec.encode(msg)) == msg
    raw = codec.encode(msg).replace(msg.auth.encode(), b"X" * 64)
    with pytest.raises(SchemaError):
        codec.decode(EStop, raw)
