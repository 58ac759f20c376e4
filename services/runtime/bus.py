"""The bus layer: typed publish/subscribe on Eclipse Zenoh.

One place builds a zenoh config (file from `deploy/`, then flags, then
`--cfg KEY:VALUE` overrides, in that order, like zenoh-python's examples),
and one `Node` class gives every service the same habits:

- strict decoding at the boundary: a bad payload is rejected, counted per
  key and logged (rate-limited), and the callback never sees it;
- outgoing messages are validated before they leave (NaN never goes out as
  `null`);
- commands and lockstep traffic use reliable, non-express, BLOCK publishers
  (docs/libraries.md: express + DROP lost a few percent at 200 Hz);
- latched values (gains, e-stop, goal) are published and also served by a
  queryable on the same key, so a late joiner gets them with `get`;
- a liveliness token `alive/<service>` once the node is ready, and its
  diagnostics (`diag/<service>`, a ServiceStatus) served the same way;
- with the deployment key (`auth_key`, `--auth-key`) the diagnostics carry
  the service's HMAC tag, stamped on the service's clock (`Node.clock`), and
  e-stops can be signed (`sign_estop`) and verified (`services.common.auth`);
- `CUSHION_PROFILE=DIR` in the environment: the node profiles every Python thread of its process
  (zenoh's callback threads too) and writes the profile to `DIR/<service>.prof.txt` when it closes
  (`ThreadProfiler`; a benchmark aid, off by default).

A node holds no algorithm: it decodes, calls a core, publishes.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import msgspec
import zenoh

from schemas import Keys, Message, SchemaError, ServiceStatus, codec, type_for
from services.common import auth

from .errors import ConfigError

T = TypeVar("T", bound=Message)

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"

# Loopback only and no multicast scouting unless a deploy file says otherwise; and the lease of
# deploy/zenoh/client.json5 (ms): a frozen (SIGSTOP) service's liveliness token vanishes when the
# lease it advertised runs out, ~1 s, not zenoh's default 10 s.
_SAFE_DEFAULTS = {
    "scouting/multicast/enabled": "false",
    "scouting/gossip/enabled": "false",
    "transport/link/tx/lease": "1000",
}


def build_config(
    config_file: str | Path | None = None,
    *,
    mode: str | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    overrides: Sequence[str] = (),
    auth: str | Path | None = None,
) -> zenoh.Config:
    """Build a zenoh Config: file, then mode/connect/listen flags, then the credentials file `auth`
    (`--zenoh-auth`: zenoh key paths -> values, services.runtime.security), then KEY:VALUE overrides.

    With no file and no endpoints a client connecting to the local router on
    127.0.0.1:7447 is configured. Raises ConfigError with one line on any
    unknown key or bad value.
    """
    try:
        if config_file is not None:
            path = Path(config_file)
            if not path.is_file():
                raise ConfigError(f"zenoh config file not found: {path}")
            conf = zenoh.Config.from_file(str(path))
        else:
            conf = zenoh.Config()
            for key, value in _SAFE_DEFAULTS.items():
                conf.insert_json5(key, value)
            if mode is None:
                mode = "client"
            if not connect and not listen and mode == "client":
                connect = [DEFAULT_CONNECT]
        if mode is not None:
            conf.insert_json5("mode", json.dumps(mode))
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if auth is not None:
            from .security import read_overrides

            for key, value in read_overrides(auth).items():
                conf.insert_json5(key, value)
        for item in overrides:
            key, sep, value = item.partition(":")
            if not sep or not key:
                raise ConfigError(f"--cfg expects KEY:VALUE (JSON5 value), got {item!r}")
            conf.insert_json5(key, value)
    except zenoh.ZError as exc:
        raise ConfigError(f"bad zenoh config: {exc}") from None
    return conf


def authenticated(conf: zenoh.Config) -> bool:
    """Whether a config authenticates its sessions: a client by user/password or a client certificate
    (mutual TLS); a router by a password dictionary or mutual TLS (a session without them is open to
    anyone who reaches it, or opens one to anything)."""
    usrpwd = json.loads(conf.get_json("transport/auth/usrpwd"))
    tls = json.loads(conf.get_json("transport/link/tls"))
    if json.loads(conf.get_json("mode")) == "router":
        return bool(usrpwd.get("dictionary_file")) or bool(tls.get("enable_mtls") and tls.get("listen_certificate"))
    return bool(usrpwd.get("user")) or bool(tls.get("enable_mtls") and tls.get("connect_certificate"))


class TypedPublisher:
    """A publisher of one message type on one key; stamps `seq` itself."""

    def __init__(self, node: Node, rel: str, tp: type[Message], pub: zenoh.Publisher):
        self._node, self.rel, self.tp, self._pub = node, rel, tp, pub
        self._seq = 0
        self._lock = threading.Lock()

    def put(self, msg: Message, sign: Callable[[Message], Message] | None = None) -> Message:
        """Validate, number and send `msg` (`sign`: adds its tag once numbered); return the message as sent."""
        if type(msg) is not self.tp:
            raise TypeError(f"{self.rel} carries {self.tp.__name__}, not {type(msg).__name__}")
        with self._lock:
            self._seq += 1
            msg = msgspec.structs.replace(msg, seq=self._seq)
            msg = codec.validate(sign(msg) if sign is not None else msg)
            self._pub.put(codec.encode(msg, check=False))
        self._node._count("published", self.rel)
        return msg


class Node:
    """A service's presence on the bus (use as a context manager).

    Parameters
    ----------
    name : service name, used for `alive/<name>` and `diag/<name>`.
    robot : robot id, the `<robot>` of every key.
    config : a zenoh.Config (see build_config); default: client to 127.0.0.1:7447.
    """

    MAX_EVENTS = 50
    LOG_FIRST_REJECTS = 5

    def __init__(self, name: str, robot: str = "r1", config: zenoh.Config | None = None,
                 logger: logging.Logger | None = None, auth_key: bytes | None = None):
        self.name = name
        self.robot = robot
        self.auth_key = auth_key
        #: The service's clock for its diagnostics' stamp (ns, run clock); None: stamp 0.
        self.clock: Callable[[], int] | None = None
        self._status_seq = 0
        self.keys = Keys(robot)
        self._config = config if config is not None else build_config()
        self.log = logger or logging.getLogger(f"cushion.{name}")
        self.session: zenoh.Session | None = None
        self._entities: list[Any] = []
        self._latched: dict[str, bytes] = {}
        self._lock = threading.Lock()
        self.received: dict[str, int] = {}
        self.published: dict[str, int] = {}
        self.rejected: dict[str, int] = {}
        self.stale_events = 0
        self.events: deque[str] = deque(maxlen=self.MAX_EVENTS)
        self.extra: dict[str, float] = {}
        self.state = "starting"
        self._token = None
        self._diag_pub: zenoh.Publisher | None = None
        self._profiler: ThreadProfiler | None = None

    # -- lifecycle -----------------------------------------------------------------
    def __enter__(self) -> Node:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> None:
        if os.environ.get(PROFILE_ENV):
            self._profiler = ThreadProfiler(Path(os.environ[PROFILE_ENV]) / f"{self.name}.prof.txt")
        try:
            self.session = zenoh.open(self._config)
        except zenoh.ZError as exc:
            hint = "" if authenticated(self._config) else (
                " (this session has no zenoh credentials, which a router with access control refuses: give "
                "--zenoh-auth FILE, e.g. <run dir>/zenoh/<principal>.json)")
            raise ConnectionError(f"{self.name}: cannot open zenoh session: {str(exc).split('  at ')[0]}{hint}") \
                from None
        diag_key = self.keys.diag(self.name)
        self._diag_pub = self.session.declare_publisher(
            diag_key, encoding=_encoding(ServiceStatus), congestion_control=zenoh.CongestionControl.BLOCK)
        self._entities.append(self.session.declare_queryable(diag_key, self._answer_diag))

    def ready(self) -> None:
        """Declare the liveliness token: call after every subscriber is declared."""
        self.state = "running"
        self._token = self.session.liveliness().declare_token(self.keys.alive(self.name))
        self.publish_status()

    def close(self) -> None:
        if self.session is None:
            return
        try:
            if self.state not in ("fault", "done"):
                self.state = "stopping"
            self.publish_status()
        except Exception:  # noqa: BLE001 - closing must not fail on a dead router
            pass
        try:
            self.session.close()
        finally:
            self.session = None
            if self._profiler is not None:
                self._profiler.stop()

    # -- counters and events ----------------------------------------------------------
    def _count(self, table: str, rel: str) -> None:
        d = getattr(self, table)
        with self._lock:
            d[rel] = d.get(rel, 0) + 1

    def event(self, text: str, level: int = logging.WARNING) -> None:
        """Record a fault or state change in the diagnostics and the log."""
        self.events.append(text)
        self.log.log(level, text)

    def reject(self, rel: str, reason: str) -> None:
        """Count a rejected message and log its reason (first few, then every 100th)."""
        self._count("rejected", rel)
        n = self.rejected[rel]
        if n <= self.LOG_FIRST_REJECTS or n % 100 == 0:
            self.event(f"rejected #{n} on {rel}: {reason}")

    def status(self) -> ServiceStatus:
        """The diagnostics now, signed when the node holds the deployment key."""
        stamp = max(0, int(self.clock())) if self.clock is not None else 0
        with self._lock:
            self._status_seq += 1
            st = ServiceStatus(
                stamp_ns=stamp, seq=self._status_seq, service=self.name, state=self.state,
                received=dict(self.received), published=dict(self.published), rejected=dict(self.rejected),
                stale_events=self.stale_events, events=tuple(self.events),
                extra={k: float(v) for k, v in self.extra.items()})
        if self.auth_key is None:
            return st
        return msgspec.structs.replace(st, auth=auth.sign(self.auth_key, auth.status_fields(self.robot, st)))

    # -- the deployment key ------------------------------------------------------------
    def sign_estop(self, msg: Message) -> Message:
        """`msg` (an EStop, numbered) with its tag; unchanged without a key (then no reset it carries is obeyed)."""
        if self.auth_key is None:
            return msg
        return msgspec.structs.replace(msg, auth=auth.sign(self.auth_key, auth.estop_fields(self.robot, msg)))

    def verified(self, msg: Message) -> bool:
        """Whether an EStop or ServiceStatus carries a valid tag under this node's key (no freshness)."""
        fields = auth.status_fields if isinstance(msg, ServiceStatus) else auth.estop_fields
        return auth.verify(self.auth_key, fields(self.robot, msg), getattr(msg, "auth", ""))

    def publish_status(self) -> None:
        if self._diag_pub is not None:
            self._diag_pub.put(codec.encode(self.status()))

    def _answer_diag(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, codec.encode(self.status()), encoding=_encoding(ServiceStatus))

    # -- typed pub/sub -----------------------------------------------------------------
    def publisher(self, rel: str, tp: type[T] | None = None, *, reliable: bool = True,
                  priority: zenoh.Priority | None = None) -> TypedPublisher:
        """A publisher for `rel` (`cmd/wheels` ...). reliable=False gives DROP (telemetry only)."""
        tp = tp or type_for(rel)
        pub = self.session.declare_publisher(
            self.keys[rel], encoding=_encoding(tp),
            congestion_control=zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP,
            priority=priority or (zenoh.Priority.REAL_TIME if reliable else zenoh.Priority.DATA),
            express=False)
        self._entities.append(pub)
        return TypedPublisher(self, rel, tp, pub)

    def subscribe(self, rel: str, callback: Callable[[Any], None], tp: type[T] | None = None, *,
                  direct: bool = False) -> None:
        """Subscribe to `rel`; `callback(msg)` gets only messages that decode strictly.

        Runs on a zenoh thread: keep it short (hand over to the main loop). By default that is a Python
        thread of this subscriber's own (zenoh-python's indirect callback), so it may wait (bounded) without
        holding up other subscribers. direct=True runs it on zenoh's network thread instead, one thread
        wake-up less per message, for a callback that only hands over and never waits: while it runs, this
        session receives nothing else.
        """
        tp = tp or type_for(rel)
        put = zenoh.SampleKind.PUT

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != put:
                return
            try:
                msg = codec.decode(tp, sample.payload.to_bytes())
            except SchemaError as exc:
                self.reject(rel, str(exc))
                return
            self._count("received", rel)
            try:
                callback(msg)
            except Exception as exc:  # noqa: BLE001 - a bad message must not kill the service
                self.reject(rel, f"handler error: {exc!r}")
                self.log.exception("handler for %s failed", rel)

        handler = zenoh.handlers.Callback(on_sample, indirect=False) if direct else on_sample
        self._entities.append(self.session.declare_subscriber(self.keys[rel], handler))

    def latch(self, rel: str, msg: Message, publisher: TypedPublisher | None = None,
              sign: Callable[[Message], Message] | None = None) -> Message:
        """Publish `msg` (`sign`: see TypedPublisher.put), and serve it to late joiners from a queryable on its key."""
        pub = publisher or self._latch_pub(rel, type(msg))
        sent = pub.put(msg, sign)
        self.serve(rel, sent)
        return sent

    def serve(self, rel: str, msg: Message) -> None:
        """Serve `msg` as it is (a message this node received and holds, e.g. the e-stop it obeys) from a
        queryable on `rel`, without publishing it: a late joiner's `get` finds it while this node runs."""
        if rel not in self._latched:
            def on_query(query: zenoh.Query, rel=rel, tp=type(msg)) -> None:
                data = self._latched.get(rel)
                if data is not None:
                    query.reply(query.key_expr, data, encoding=_encoding(tp))
            self._latched[rel] = codec.encode(msg, check=False)
            self._entities.append(self.session.declare_queryable(self.keys[rel], on_query, complete=True))
        self._latched[rel] = codec.encode(msg, check=False)

    def _latch_pub(self, rel: str, tp: type[Message]) -> TypedPublisher:
        name = f"_latch_pub_{rel}"
        pub = getattr(self, name, None)
        if pub is None:
            pub = self.publisher(rel, tp)
            setattr(self, name, pub)
        return pub

    def get(self, rel: str, tp: type[T] | None = None, timeout: float = 1.0, wait: bool = False) -> list[T]:
        """Fetch a latched value (or any queryable's answers: every server's), strictly decoded.

        wait=True retries until some answer arrives or `timeout` passes: a queryable
        declared just before may not have reached the router yet.
        """
        tp = tp or type_for(rel)
        deadline = time.monotonic() + timeout
        while True:
            out = []
            # Every server's answer, unconsolidated: the e-stop is served by the monitor, the plant and the
            # controller, and a late joiner must see an engaged one whoever else answers.
            for reply in self.session.get(self.keys[rel], target=zenoh.QueryTarget.ALL,
                                          consolidation=zenoh.ConsolidationMode.NONE,
                                          timeout=max(0.01, deadline - time.monotonic())):
                if reply.ok is None:
                    continue
                try:
                    out.append(codec.decode(tp, reply.ok.payload.to_bytes()))
                except SchemaError as exc:
                    self.reject(rel, str(exc))
            if out or not wait or time.monotonic() >= deadline:
                return out
            time.sleep(0.02)

    def watch_alive(self, callback: Callable[[str, bool], None]) -> None:
        """callback(service, alive) for every `alive/<service>` token appearing or vanishing."""
        prefix = self.keys.alive_all[:-1]

        def on_token(sample: zenoh.Sample) -> None:
            service = str(sample.key_expr)[len(prefix):]
            callback(service, sample.kind == zenoh.SampleKind.PUT)

        self._entities.append(
            self.session.liveliness().declare_subscriber(self.keys.alive_all, on_token, history=True))

    def alive_services(self, timeout: float = 1.0) -> set[str]:
        prefix = self.keys.alive_all[:-1]
        return {str(r.ok.key_expr)[len(prefix):]
                for r in self.session.liveliness().get(self.keys.alive_all, timeout=timeout) if r.ok}


PROFILE_ENV = "CUSHION_PROFILE"


class ThreadProfiler:
    """cProfile for every Python thread of a process: the thread that makes it and every thread started
    after (zenoh's callback threads are Python threads, "pyo3-closure"), one profiler each, merged; `stop()`
    writes the top functions by own and by cumulative time, and the CPU time per OS thread (/proc: zenoh's
    Rust threads too), to `path`. A benchmark aid (`CUSHION_PROFILE`): cProfile slows Python code down."""

    def __init__(self, path: Path):
        import cProfile

        self.path = Path(path)
        self._profiles: list[cProfile.Profile] = []
        self._t0_wall, self._t0_cpu = time.monotonic(), time.process_time()

        def start_thread(frame, event, arg):  # the first event of a new thread: give it its own profiler
            prof = cProfile.Profile()
            self._profiles.append(prof)
            prof.enable()

        threading.setprofile(start_thread)
        start_thread(None, "call", None)

    @staticmethod
    def _thread_cpu() -> dict[str, float]:
        out: dict[str, float] = {}
        tick = os.sysconf("SC_CLK_TCK")
        for tid in os.listdir("/proc/self/task"):
            try:
                stat = Path(f"/proc/self/task/{tid}/stat").read_text()
            except OSError:
                continue
            name = stat[stat.index("(") + 1:stat.rindex(")")]
            fields = stat[stat.rindex(")") + 2:].split()
            out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
        return out

    def stop(self) -> None:
        import io
        import pstats

        threading.setprofile(None)
        wall, cpu = time.monotonic() - self._t0_wall, time.process_time() - self._t0_cpu
        lines = [f"wall {wall:.2f} s, process CPU {cpu:.2f} s ({100 * cpu / max(wall, 1e-9):.0f} % of a core), "
                 f"{len(self._profiles)} Python threads profiled", "", "CPU s per OS thread alive at the end:"]
        lines += [f"  {s:7.2f}  {n}" for n, s in sorted(self._thread_cpu().items(), key=lambda x: -x[1]) if s > 0]
        buf = io.StringIO()
        try:
            self._profiles[0].disable()
            stats = pstats.Stats(*self._profiles, stream=buf)
            stats.sort_stats("tottime").print_stats(35)
            stats.sort_stats("cumulative").print_stats(35)
        except (TypeError, ValueError) as exc:  # a thread that never ran a function has no stats
            buf.write(f"no stats: {exc}\n")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.write_text("\n".join(lines) + "\n\n" + buf.getvalue())
        except OSError:
            pass


def _encoding(tp: type[Message]) -> zenoh.Encoding:
    return zenoh.Encoding.APPLICATION_JSON.with_schema(f"cushion.{tp.__name__}")


def wait_alive(node: Node, services: Iterable[str], timeout: float, stop: threading.Event | None = None) -> set[str]:
    """Block until every service has its liveliness token; return the missing ones (empty = all up)."""
    want = set(services)
    seen: set[str] = set()
    cond = threading.Condition()

    def on_alive(service: str, alive: bool) -> None:
        with cond:
            (seen.add if alive else seen.discard)(service)
            cond.notify_all()

    node.watch_alive(on_alive)
    with cond:
        cond.wait_for(lambda: want <= seen or (stop is not None and stop.is_set()), timeout=timeout)
        return want - seen


class LatestMailbox:
    """Hand items from a zenoh callback to one worker thread.

    Slow work (rendering, image decoding) must never run in a zenoh callback; the callback
    `put`s and returns. By default the mailbox holds one item: an item replaced before the worker
    took it is dropped, and `put` says so (True) so the node can count it (wall clock: only the
    newest frame matters). With `keep_all` it is a FIFO that drops nothing (sim lockstep: every
    frame is part of the run, and the lockstep waits downstream pace the producer).
    """

    def __init__(self, handler: Callable[[Any], None], name: str, keep_all: bool = False):
        self._handler = handler
        self._cond = threading.Condition()
        self._items: deque[Any] = deque()
        self._keep_all = keep_all
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, item: Any) -> bool:
        """Leave `item` for the worker; True when it replaced one the worker had not taken."""
        with self._cond:
            dropped = bool(self._items) and not self._keep_all
            if dropped:
                self._items.clear()
            self._items.append(item)
            self._cond.notify()
            return dropped

    def stop(self, timeout: float = 2.0) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify()
        self._thread.join(timeout=timeout)

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._items or self._stopping)
                if self._stopping:
                    return
                item = self._items.popleft()
            self._handler(item)
