"""MCAP recording of bus samples: the writer core and readers that survive a SIGKILL.

The file (jsonschema schemas, JSON messages) is readable by the `mcap` Python reader and by
Foxglove:

- one schema per message type: name `cushion.<Type>` (the encoding schema tag
  the bus puts on every sample), encoding `jsonschema`, data =
  `schemas.export.schema_for(type)` (the message object at the root);
- one channel per key expression: topic = the full key
  (`cushion/r1/state/plant`), message encoding `json`, metadata
  `{"robot": <robot id>, "key": <relative key>}`;
- a key with no known type still gets a channel (schema id 0, i.e. no schema,
  which MCAP allows for `json`) and every sample on it is kept;
- chunks of at most `chunk_size` bytes, zstd-compressed, with a summary
  section (statistics, per-channel counts, chunk and metadata indexes).

A SIGKILL leaves the file without a summary. `Writer.flush()` (mcap >= 1.6)
closes the open chunk and writes it out, so the loss is bounded by the
messages added since the last flush. This writer flushes after
`flush_every_n` messages, or when `flush_every_s` has passed on the
messages' log times, whichever comes first. Messages that arrive slowly can
wait in an open chunk, so a caller that goes idle calls `flush()` (the
recorder node does so whenever no message has come for `flush_every_s`).
`read_mcap` reads finished files through the index and cut-off files through
`NonSeekingReader(...).iter_messages(log_time_order=False)`, up to the last
complete chunk (docs/libraries.md).

Times are integer ns: log_time is the receive time (Unix ns), publish_time
the payload's `stamp_ns` (the run's clock), as the recorder node fills them.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO, NamedTuple

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from schemas import type_for
from schemas.export import schema_for
from schemas.keys import PREFIX
from schemas.messages import Message

LIBRARY = "cushion-recorder"
MAGIC = b"\x89MCAP0\r\n"
#: Name of the metadata record that describes the run (scenario, robot, clock ...).
RUN_METADATA = "cushion.run"

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_U32 = 0xFFFFFFFF


def schema_name(tp: type[Message]) -> str:
    """MCAP schema name of a message type: `cushion.<Type>` (as in the bus encoding tag)."""
    return f"cushion.{tp.__name__}"


def split_key(key: str) -> tuple[str, str] | None:
    """`cushion/<robot>/<rel...>` -> (robot, rel); None for a key of another shape."""
    parts = key.split("/", 2)
    if len(parts) == 3 and parts[0] == PREFIX and parts[1] and parts[2]:
        return parts[1], parts[2]
    return None


def type_of_key(key: str) -> type[Message] | None:
    """The message type a full key carries, or None when the key is not in the catalogue."""
    parts = split_key(key)
    if parts is None:
        return None
    try:
        return type_for(parts[1])
    except ValueError:
        return None


class McapRecorder:
    """Writes raw bus payloads to an MCAP file, one channel per key (a pure core over a file).

    Parameters
    ----------
    path_or_file : a path (the file is created, and closed by `finish`) or a binary
        file object (left open).
    chunk_size : bytes of uncompressed messages per chunk (default 64 KiB).
    compression : "zstd" (default), "lz4" or "none".
    flush_every_s : flush the open chunk once the messages' log times span this many
        seconds since the last flush (default 0.5 s); 0 disables the time rule.
    flush_every_n : flush after this many messages (default 200); 0 disables the count rule.
    metadata : optional `{name: {key: value}}` metadata records written at the start.
    """

    def __init__(self, path_or_file: str | os.PathLike | BinaryIO, *, chunk_size: int = 64 * 1024,
                 compression: str = "zstd", flush_every_s: float = 0.5, flush_every_n: int = 200,
                 metadata: dict[str, dict[str, str]] | None = None):
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}, got {compression!r}")
        if not (chunk_size > 0 and flush_every_s >= 0 and flush_every_n >= 0):
            raise ValueError("chunk_size must be > 0, flush_every_s and flush_every_n >= 0")
        if isinstance(path_or_file, str | os.PathLike):
            self.path: Path | None = Path(path_or_file)
            self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 - closed in finish()
            self._owns_file = True
        else:
            self.path, self._file, self._owns_file = None, path_or_file, False
        self._w = Writer(self._file, chunk_size=chunk_size, compression=_COMPRESSION[compression])
        self._w.start(profile="", library=LIBRARY)
        self.flush_every_ns = round(flush_every_s * 1e9)
        self.flush_every_n = int(flush_every_n)
        self._schemas: dict[type[Message], int] = {}
        self._channels: dict[str, int] = {}
        self._counts: dict[str, int] = {}
        self.total = 0
        self.flushes = 0
        self._pending = 0  # messages since the last flush
        self._last_flush_ns: int | None = None
        self.finished = False
        for name, data in (metadata or {}).items():
            self.add_metadata(name, data)

    # -- writing ----------------------------------------------------------------------
    def add(self, key: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None,
            sequence: int = 0) -> None:
        """Record one sample: `payload` as received on `key`, times in integer ns.

        publish_time_ns defaults to log_time_ns; sequence (the payload's `seq`) is
        stored modulo 2³² (MCAP's field is uint32).
        """
        if self.finished:
            raise RuntimeError("McapRecorder.add after finish()")
        cid = self._channels.get(key)
        if cid is None:
            cid = self._register(key)
        log_time_ns = int(log_time_ns)
        self._w.add_message(channel_id=cid, log_time=log_time_ns, data=bytes(payload),
                            publish_time=log_time_ns if publish_time_ns is None else int(publish_time_ns),
                            sequence=int(sequence) & _U32)
        self._counts[key] += 1
        self.total += 1
        self._pending += 1
        if self._last_flush_ns is None:
            self._last_flush_ns = log_time_ns
        if ((self.flush_every_n and self._pending >= self.flush_every_n)
                or (self.flush_every_ns and log_time_ns - self._last_flush_ns >= self.flush_every_ns)):
            self.flush(log_time_ns)

    def _register(self, key: str) -> int:
        parts = split_key(key)
        tp = type_of_key(key)
        schema_id = 0
        if tp is not None:
            schema_id = self._schemas.get(tp, 0)
            if not schema_id:
                data = json.dumps(schema_for(tp), sort_keys=True, separators=(",", ":")).encode()
                schema_id = self._w.register_schema(name=schema_name(tp), encoding="jsonschema", data=data)
                self._schemas[tp] = schema_id
        meta = {"robot": parts[0], "key": parts[1]} if parts else {"robot": ""}
        cid = self._w.register_channel(topic=key, message_encoding="json", schema_id=schema_id, metadata=meta)
        self._channels[key] = cid
        self._counts[key] = 0
        return cid

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record (string values), written and flushed at once."""
        self._w.add_metadata(name, {str(k): str(v) for k, v in data.items()})
        self._file.flush()

    def flush(self, now_ns: int | None = None) -> bool:
        """Write the open chunk out (if it holds messages); True if something was written."""
        if self._pending == 0 or self.finished:
            return False
        self._w.flush()
        self.flushes += 1
        self._pending = 0
        self._last_flush_ns = now_ns
        return True

    @property
    def pending(self) -> int:
        """Messages added since the last flush (what a SIGKILL now would lose)."""
        return self._pending

    @property
    def counts(self) -> dict[str, int]:
        """Messages recorded per topic (full key expression)."""
        return dict(self._counts)

    def finish(self) -> None:
        """Write the summary section and footer; close the file if this recorder opened it."""
        if self.finished:
            return
        self._w.finish()
        self.finished = True
        self._file.flush()
        if self._owns_file:
            self._file.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.finish()


# -- reading ------------------------------------------------------------------------------

class McapMessage(NamedTuple):
    """One recorded message: topic (full key), schema name ("" = none), raw data, times (ns)."""

    topic: str
    schema_name: str
    data: bytes
    log_time: int
    publish_time: int


def is_finished(path: str | os.PathLike) -> bool:
    """True if the file ends with the MCAP footer magic (written by `finish`)."""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        if f.tell() < 2 * len(MAGIC):
            return False
        f.seek(-len(MAGIC), os.SEEK_END)
        return f.read(len(MAGIC)) == MAGIC


# A cut-off file ends inside a record: the stream reader runs out of bytes (EndOfFile), or
# a fixed-size field is short (struct.error), or a truncated zstd frame fails to decompress.
_CUT = (McapError, struct.error, EOFError, ValueError, OSError, RuntimeError, KeyError, IndexError)


def read_mcap(path: str | os.PathLike) -> Iterator[McapMessage]:
    """Every message of an MCAP file in file (= receive) order.

    A finished file is read through its index (`make_reader`); a file without a
    footer (its writer was killed) through `NonSeekingReader(...).iter_messages(
    log_time_order=False)`, which yields every message of every complete chunk and
    stops at the cut.
    """
    finished = is_finished(path)
    with open(path, "rb") as f:
        if finished:
            for schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
                yield McapMessage(channel.topic, schema.name if schema else "", msg.data, msg.log_time,
                                  msg.publish_time)
            return
        it = NonSeekingReader(f).iter_messages(log_time_order=False)
        while True:
            try:
                schema, channel, msg = next(it)
            except StopIteration:
                return
            except _CUT:
                return
            yield McapMessage(channel.topic, schema.name if schema else "", msg.data, msg.log_time,
                              msg.publish_time)


def read_metadata(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    """The metadata records of a file (finished or cut off): {name: {key: value}}."""
    out: dict[str, dict[str, str]] = {}
    with open(path, "rb") as f:
        if is_finished(path):
            for m in make_reader(f).iter_metadata():
                out[m.name] = dict(m.metadata)
            return out
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Metadata):
                    out[rec.name] = dict(rec.metadata)
        except _CUT:
            pass
    return out


def mcap_counts(path: str | os.PathLike) -> dict[str, int]:
    """Messages per topic: from the summary statistics of a finished file, else by reading it."""
    if is_finished(path):
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        if summary is not None and summary.statistics is not None:
            by_id = summary.statistics.channel_message_counts
            return {ch.topic: by_id.get(cid, 0) for cid, ch in summary.channels.items()}
    counts: dict[str, int] = {}
    for m in read_mcap(path):
        counts[m.topic] = counts.get(m.topic, 0) + 1
    return counts


def recover_mcap(src: str | os.PathLike, dst: str | os.PathLike) -> dict[str, int]:
    """Rewrite `src` (finished, or cut off by a SIGKILL) into a finished file `dst` that any MCAP reader opens,
    `make_reader(f).iter_messages()` included: the same schemas, channels (topic, encoding, metadata),
    metadata records and messages (times, sequence, bytes), in file order, up to the last complete chunk of a
    cut-off file, with a summary section and footer. Written to a temporary file beside `dst`, then renamed.
    Returns {"messages": n, "channels": n, "schemas": n, "metadata": n}."""
    src, dst = Path(src), Path(dst)
    tmp = dst.with_name(dst.name + ".part")
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    n = 0
    with open(tmp, "wb") as out:
        w = Writer(out, compression=CompressionType.ZSTD)
        w.start(profile="", library=f"{LIBRARY} (recovered)")
        meta = read_metadata(src)
        for name, data in meta.items():
            w.add_metadata(name, data)
        with open(src, "rb") as f:
            it = (make_reader(f) if is_finished(src) else NonSeekingReader(f)).iter_messages(log_time_order=False)
            while True:
                try:
                    schema, channel, msg = next(it)
                except (StopIteration, *_CUT):  # the cut of a killed file: the messages before it are complete
                    break
                if schema is not None and schema.id not in schemas:
                    schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
                if channel.id not in channels:
                    channels[channel.id] = w.register_channel(
                        channel.topic, channel.message_encoding, schemas.get(channel.schema_id, 0),
                        dict(channel.metadata))
                w.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
                n += 1
        w.finish()
    os.replace(tmp, dst)
    return {"messages": n, "channels": len(channels), "schemas": len(schemas), "metadata": len(meta)}
