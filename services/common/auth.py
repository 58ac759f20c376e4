"""Who may reset an e-stop, proven: a per-deployment key, HMAC-SHA256 tags and their freshness.

Engaging an e-stop needs nothing (anyone may stop the robot). Undoing one — an `EStop` reset — and
the one diagnostics state that exempts a service from the monitor's loss rules (`ServiceStatus`
"done") are obeyed only when they carry a valid tag: HMAC-SHA256 with the deployment key over the
message's canonical fields (`estop_fields`, `status_fields`: the robot, the key, the stamp, the
seq, and every field a receiver acts on), checked with `hmac.compare_digest`. A tag proves the
message came from a holder of the key and was not altered; freshness (`Freshness`) stops a
recorded, genuine reset from being played back later: its stamp must be newer than the last reset
accepted from that source and within `HORIZON_S` of the receiver's clock.

The key is 32 random bytes, hex in a file of mode 0600 (`create_key`, `load_key`): `cushion run`
makes a fresh one in each run directory and passes its path (`--auth-key`) to the processes that
sign or verify (the monitor, the plant twin, the controller; `cushion estop` for the operator).
A zenoh session without the file can still engage an e-stop and can publish anything, but cannot
produce a reset or a "done" that any of them obeys.

Why an HMAC and not zenoh's publisher identity: today every service, and a hostile tester, talk
through one loopback router with no access control, and a zenoh sample carries no sender identity
a receiver could check (a `source` field is just a claim). Per-session identity (TLS client
certificates, access-control lists on key expressions) arrives with the multi-host deployment;
even then it says which *session* published, not that the operator meant this reset now. The HMAC
works on one loopback router today, survives recording and replay tooling unchanged (the tag is
part of the message), and is cheap (microseconds per message; only resets and diagnostics carry
one). It is shared-secret: every holder of the key can forge for every other, so the key goes only
to the processes that need it.

Pure apart from the key file's I/O: the stdlib only.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import stat
from collections.abc import Sequence
from pathlib import Path

#: Length of a deployment key (bytes) and of its hex tag (characters).
KEY_BYTES = 32
TAG_CHARS = 64

#: How far a tagged message's stamp may be from the receiver's clock (s, run clock): a reset made
#: for another moment (a recording played back) is refused even by a receiver that never saw it.
HORIZON_S = 5.0

_DOMAIN = b"cushion-auth-v1\x00"


class KeyError_(ValueError):
    """A key file that cannot be used (missing, readable by others, malformed): one sentence."""


def create_key(path: str | Path) -> bytes:
    """Write a fresh random key to `path` (hex, mode 0600; refuses to overwrite); return it."""
    key = secrets.token_bytes(KEY_BYTES)
    p = Path(path)
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise KeyError_(f"key file {p} already exists (not overwritten)") from None
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    os.chmod(p, 0o600)  # whatever the umask did
    return key


def load_key(path: str | Path) -> bytes:
    """The key in `path`; KeyError_ when it is missing, group/other accessible or not 32 hex bytes."""
    p = Path(path)
    try:
        mode = p.stat().st_mode
        text = p.read_text().strip()
    except FileNotFoundError:
        raise KeyError_(f"key file not found: {p}") from None
    except OSError as exc:
        raise KeyError_(f"cannot read key file {p}: {exc.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise KeyError_(f"key file {p} is accessible by others (mode {stat.S_IMODE(mode):04o}); chmod 600 it")
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise KeyError_(f"key file {p} does not hold a hex key") from None
    if len(key) != KEY_BYTES:
        raise KeyError_(f"key file {p} holds {len(key)} bytes, not {KEY_BYTES}")
    return key


def _canonical(fields: Sequence[object]) -> bytes:
    # JSON of a flat list of str/int/bool: unambiguous (no field can run into the next).
    return _DOMAIN + json.dumps(list(fields), ensure_ascii=True, separators=(",", ":")).encode()


def sign(key: bytes, fields: Sequence[object]) -> str:
    """The tag (64 hex characters) of `fields` under `key`."""
    return hmac.new(key, _canonical(fields), hashlib.sha256).hexdigest()


def verify(key: bytes | None, fields: Sequence[object], tag: str) -> bool:
    """Whether `tag` is the tag of `fields` under `key` (False without a key or a tag)."""
    if key is None or not isinstance(tag, str) or len(tag) != TAG_CHARS:
        return False
    return hmac.compare_digest(sign(key, fields), tag)


def estop_fields(robot: str, msg) -> tuple[object, ...]:
    """The signed fields of an EStop (duck-typed: stamp_ns, seq, engaged, source, reason)."""
    return ("safety/estop", robot, int(msg.stamp_ns), int(msg.seq), bool(msg.engaged), str(msg.source),
            str(msg.reason))


def status_fields(robot: str, msg) -> tuple[object, ...]:
    """The signed fields of a ServiceStatus: who, which state, when (the rest is informative only)."""
    return ("diag", robot, int(msg.stamp_ns), int(msg.seq), str(msg.service), str(msg.state))


class Freshness:
    """Replay guard for tagged resets: per source, each accepted stamp must be newer than the last.

    `check(source, stamp_ns, now_ns)` says why a reset is stale (None: fresh); `accept` records it.
    now_ns: the receiver's clock (run clock, ns), None before it has one (then only the order holds).
    """

    def __init__(self, horizon_s: float = HORIZON_S) -> None:
        self.horizon_ns = round(horizon_s * 1e9)
        self.last: dict[str, int] = {}

    def check(self, source: str, stamp_ns: int, now_ns: int | None) -> str | None:
        last = self.last.get(source)
        if last is not None and stamp_ns <= last:
            return f"replayed: stamp {stamp_ns} not newer than the last accepted reset from {source!r} ({last})"
        if now_ns is not None and abs(stamp_ns - now_ns) > self.horizon_ns:
            return f"stamp {stamp_ns / 1e9:.3f} s is over {self.horizon_ns / 1e9:g} s from this clock " \
                   f"({now_ns / 1e9:.3f} s)"
        return None

    def accept(self, source: str, stamp_ns: int) -> None:
        self.last[source] = stamp_ns


def check_reset(key: bytes | None, robot: str, msg, fresh: Freshness, now_ns: int | None) -> str | None:
    """Why the reset `msg` (an EStop with engaged False) is refused, or None (and then it is recorded).

    The whole rule a receiver applies before handing a reset on: a key is held, the tag verifies,
    the stamp is fresh.
    """
    if key is None:
        return "no deployment key here (--auth-key): resets cannot be verified"
    if not verify(key, estop_fields(robot, msg), msg.auth):
        return "not authenticated" if not msg.auth else "bad authenticator"
    why = fresh.check(msg.source, msg.stamp_ns, now_ns)
    if why is None:
        fresh.accept(msg.source, msg.stamp_ns)
    return why
