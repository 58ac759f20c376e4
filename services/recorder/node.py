"""Recorder service: every sample on `cushion/<robot>/**` to MCAP, optionally to rerun.

The zenoh callback does the least it can: it takes the key, the raw payload
bytes and the receive time (`time.time_ns()`, the MCAP log_time) and puts
them on a queue; nothing is decoded or dropped there. A writer thread takes
them off in order, decodes each payload strictly only to find its
`stamp_ns` (the MCAP publish_time; the log_time when it does not decode)
and `seq`, and writes the raw bytes (`McapRecorder`); it takes what is queued in batches,
at most 5 ms of wall apart (one wake-up per batch, not per message). A payload that does
not decode is still written, and counted as rejected. With `--rrd`,
`--view` or `--connect-viewer` the decoded messages go on to a second
thread that logs them to rerun (`RerunLogger`), so a slow viewer never
holds up the file.

The writer flushes the open chunk after `--flush-every-n` messages (50) or
`--flush-every-s` seconds of log time (0.5 s), and whenever no message has
come for `--flush-every-s`: a SIGKILL loses at most that much. On SIGTERM the
subscriber is undeclared, the queue is drained, and both files are finished.

Diagnostics (`diag/recorder`, about once a second and at the end):
`received` = messages written per relative key; `extra` = rx (samples
received), written, lost (received but not written: 0 expected), backlog
(queued, not yet written), flushes, untyped (samples on keys with no type),
deletes (DELETE samples, not recorded), rerun_logged, rerun_backlog,
rerun_errors.
"""

from __future__ import annotations

import logging
import queue
import socket
import threading
import time
from pathlib import Path

import zenoh

from schemas import SchemaError, codec

from .mcap_writer import RUN_METADATA, McapRecorder, split_key, type_of_key

SERVICE = "recorder"
_STOP = object()
FLUSH_EVERY_N = 50
"""The service flushes a chunk every 50 messages (McapRecorder's own default is 200): a SIGKILL
then loses at most 50 messages plus those in flight (queued, not yet written), so once the
writer keeps up the file holds >= 99 % of what was published after 5k messages (2.5 s of a
sim run, 12 s of a 200 Hz wall run), against 20k with 200. The in-flight part depends on the
load: a loaded 2-core CI run had 282 queued at 6 kmsg/s (`backlog` in the diagnostics).
Cost: about 42 instead of 34 bytes a message, no measurable throughput change
(tests/bench/bench_recorder.py)."""


WRITE_BATCH_S = 0.005
RERUN_BATCH_S = 0.05


def _drain(q: queue.SimpleQueue, first):
    """`first`, then every item already queued behind it, in order (no waiting)."""
    yield first
    while True:
        try:
            yield q.get_nowait()
        except queue.Empty:
            return


class Recorder:
    """The recorder's threads around one McapRecorder (and optionally one RerunLogger): the writer and the
    rerun logger each take what is queued in batches (WRITE_BATCH_S, RERUN_BATCH_S of wall apart), so a
    200 Hz run wakes them a few hundred times a second, not once per message."""

    def __init__(self, node, mcap: McapRecorder, rerun=None, flush_idle_s: float = 0.5):
        self.node, self.mcap, self.rerun = node, mcap, rerun
        self.flush_idle_s = flush_idle_s if flush_idle_s > 0 else 0.5
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.rq: queue.SimpleQueue | None = queue.SimpleQueue() if rerun is not None else None
        self.dequeued = 0
        self.deletes = 0
        self._lock = threading.Lock()
        self.written = 0
        self.write_errors = 0
        self.untyped = 0
        self.rerun_logged = 0
        self.rerun_errors = 0
        self._types: dict[str, tuple] = {}
        self._sub = None
        self._writer = threading.Thread(target=self._write_loop, name="mcap-writer", daemon=True)
        self._rerun_thread = (threading.Thread(target=self._rerun_loop, name="rerun-logger", daemon=True)
                              if rerun is not None else None)

    # -- zenoh thread --------------------------------------------------------------------
    def on_sample(self, sample: zenoh.Sample) -> None:
        """Raw callback: hand the sample over, decode nothing."""
        if sample.kind != zenoh.SampleKind.PUT:
            with self._lock:
                self.deletes += 1
            return
        self.q.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    @property
    def rx(self) -> int:
        """Samples received so far (taken off the queue, plus still queued)."""
        return self.dequeued + self.q.qsize()

    def start(self) -> None:
        self._writer.start()
        if self._rerun_thread is not None:
            self._rerun_thread.start()
        self._sub = self.node.session.declare_subscriber(self.node.keys.all, self.on_sample)

    # -- writer thread ---------------------------------------------------------------------
    def _key_info(self, key: str) -> tuple:
        info = self._types.get(key)
        if info is None:
            parts = split_key(key)
            info = (type_of_key(key), parts[1] if parts else key)
            self._types[key] = info
        return info

    def _write_loop(self) -> None:
        while True:
            try:
                first = self.q.get(timeout=self.flush_idle_s)
            except queue.Empty:
                self.mcap.flush()  # idle: nothing may wait in an open chunk
                continue
            for item in _drain(self.q, first):
                if item is _STOP:
                    return
                self._write(item)
            # Let the next messages gather (at most WRITE_BATCH_S of wall): one wake-up per batch, not per message
            # (3 a tick on the sim clock); what a SIGKILL can lose grows by at most that much.
            time.sleep(WRITE_BATCH_S)

    def _write(self, item: tuple[str, bytes, int]) -> None:
        self.dequeued += 1
        key, data, log_time = item
        tp, rel = self._key_info(key)
        msg = None
        if tp is None:
            self.untyped += 1
        else:
            try:
                msg = codec.decode(tp, data)
            except SchemaError as exc:
                self.node.reject(rel, str(exc))
        try:
            if msg is not None:
                self.mcap.add(key, data, log_time, msg.stamp_ns, msg.seq)
            else:
                self.mcap.add(key, data, log_time, log_time, 0)
            self.written += 1
        except Exception as exc:  # noqa: BLE001 - a failed write is counted as lost, never fatal
            self.write_errors += 1
            if self.write_errors <= 5 or self.write_errors % 100 == 0:
                self.node.event(f"write error #{self.write_errors} on {key}: {exc!r}", logging.ERROR)
        if msg is not None and self.rq is not None:
            self.rq.put((key, msg))

    def _rerun_loop(self) -> None:
        while True:
            for item in _drain(self.rq, self.rq.get()):
                if item is _STOP:
                    return
                try:
                    self.rerun.log(*item)
                    self.rerun_logged += 1
                except Exception as exc:  # noqa: BLE001 - the viewer is best effort, the MCAP file is not
                    self.rerun_errors += 1
                    if self.rerun_errors <= 5 or self.rerun_errors % 100 == 0:
                        self.node.event(f"rerun error #{self.rerun_errors} on {item[0]}: {exc!r}")
            time.sleep(RERUN_BATCH_S)  # the viewer is not live to the millisecond: wake up once per batch

    # -- main thread ------------------------------------------------------------------------
    def update_diag(self) -> None:
        counts = {self._key_info(k)[1]: n for k, n in self.mcap.counts.items()}
        node = self.node
        node.received = counts
        backlog = self.q.qsize()
        node.extra = {
            "rx": self.rx, "written": self.written, "lost": self.write_errors, "backlog": backlog,
            "flushes": self.mcap.flushes, "untyped": self.untyped, "deletes": self.deletes,
            "rerun_logged": self.rerun_logged, "rerun_errors": self.rerun_errors,
            "rerun_backlog": self.rq.qsize() if self.rq is not None else 0,
        }

    def stop(self, timeout: float = 60.0) -> None:
        """Stop receiving, write out everything received, finish the files."""
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
        self.q.put(_STOP)
        self._writer.join(timeout)
        while True:  # a callback that was still running as the subscriber went away
            try:
                item = self.q.get_nowait()
            except queue.Empty:
                break
            if item is not _STOP:
                self._write(item)
        self.mcap.finish()
        if self._rerun_thread is not None:
            self.rq.put(_STOP)
            self._rerun_thread.join(timeout)
            self.rerun.close()
        self.update_diag()
        lost = self.rx - self.written
        if lost:
            self.node.event(f"{lost} of {self.rx} received messages not written", logging.ERROR)


def main(argv: list[str]) -> int:
    from services.runtime.bus import Node
    from services.runtime.config import service_parser, setup_logging, stop_event, zenoh_config
    from services.runtime.errors import ConfigError

    p = service_parser("cushion recorder", "Record every message of a robot to MCAP (and optionally rerun).")
    p.add_argument("--mcap", default="run.mcap", help="MCAP file to write (default run.mcap)")
    p.add_argument("--rrd", help="also write a rerun recording to this .rrd file")
    p.add_argument("--view", action="store_true", help="spawn a rerun viewer and stream to it")
    p.add_argument("--connect-viewer", metavar="URL", help="stream to a rerun viewer, e.g. "
                   "rerun+http://127.0.0.1:9876/proxy")
    p.add_argument("--recording-id", help="rerun recording id (default: the MCAP file's stem)")
    p.add_argument("--scenario", help="scenario name or file: recorded in the MCAP metadata, world drawn in rerun")
    p.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE",
                   help=f"extra run metadata for the MCAP record {RUN_METADATA!r} (repeatable)")
    p.add_argument("--flush-every-n", type=int, default=FLUSH_EVERY_N,
                   help=f"flush a chunk after N messages (default {FLUSH_EVERY_N})")
    p.add_argument("--flush-every-s", type=float, default=0.5,
                   help="flush a chunk after S s of log time, and after S s idle (default 0.5)")
    p.add_argument("--chunk-size", type=int, default=64 * 1024, help="chunk size in bytes (default 64 KiB)")
    p.add_argument("--diag-period", type=float, default=1.0, help="diagnostics period (s), default 1")
    args = p.parse_args(argv)
    if args.flush_every_n < 1 or not (0 < args.flush_every_s <= 60):
        raise ConfigError("--flush-every-n must be >= 1 and --flush-every-s in (0, 60] s")
    if not (1024 <= args.chunk_size <= 64 * 2**20):
        raise ConfigError(f"--chunk-size must be in [1 KiB, 64 MiB], got {args.chunk_size}")
    if not (0 < args.diag_period <= 60):
        raise ConfigError(f"--diag-period must be in (0, 60] s, got {args.diag_period:g}")
    meta = {"robot": args.robot, "scenario": args.scenario or "", "host": socket.gethostname(),
            "started_unix_ns": str(time.time_ns())}
    for item in args.meta:
        k, sep, v = item.partition("=")
        if not sep or not k:
            raise ConfigError(f"--meta expects KEY=VALUE, got {item!r}")
        meta[k] = v
    if args.scenario:
        from twin.catalog import UnknownScenario, resolve

        try:
            resolve(args.scenario)
        except UnknownScenario as exc:
            raise ConfigError(str(exc)) from None
    for flag, path in (("--mcap", args.mcap), ("--rrd", args.rrd)):
        if path is not None and not Path(path).resolve().parent.is_dir():
            raise ConfigError(f"{flag}: directory {Path(path).resolve().parent} does not exist")
    try:
        mcap = McapRecorder(args.mcap, chunk_size=args.chunk_size, flush_every_s=args.flush_every_s,
                            flush_every_n=args.flush_every_n, metadata={RUN_METADATA: meta})
    except OSError as exc:
        raise ConfigError(f"--mcap: cannot write {args.mcap}: {exc.strerror or exc}") from None
    log = setup_logging(SERVICE, args.log_level)
    stop = stop_event()
    rerun = None
    try:
        if args.rrd or args.view or args.connect_viewer:
            from .rerun_log import RerunLogger

            try:
                rerun = RerunLogger(args.rrd, spawn=args.view, connect_url=args.connect_viewer,
                                    recording_id=args.recording_id or Path(args.mcap).stem, scenario=args.scenario,
                                    robot=args.robot)
            except ValueError as exc:  # only --view, and no viewer could be started: record the MCAP file anyway
                log.error("rerun disabled: %s", exc)
        with Node(SERVICE, args.robot, zenoh_config(args), log) as node:
            rec = Recorder(node, mcap, rerun, flush_idle_s=args.flush_every_s)
            rec.start()
            node.ready()
            node.event(f"recording cushion/{args.robot}/** to {args.mcap}"
                       + (f" and {args.rrd}" if args.rrd else ""), logging.INFO)
            while not stop.wait(args.diag_period):
                rec.update_diag()
                node.publish_status()
            rec.stop()
            node.state = "done"
            node.publish_status()
            log.info("wrote %d messages on %d keys to %s (lost %d)", rec.written, len(rec.mcap.counts), args.mcap,
                     rec.rx - rec.written)
            return 0 if rec.rx == rec.written else 1
    finally:
        mcap.finish()
        if rerun is not None:
            rerun.close()


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
