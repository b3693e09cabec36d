"""Recording the bus to MCAP, and reading a recording back.

Why the `mcap` package (pure Python writer and reader, MIT) and not foxglove-sdk: the recorder must
keep the wire payloads byte for byte under this project's own encoding (msgpack), which the mcap
writer takes as they are, and the replay and the tests need a reader, which mcap has and which reads
a file cut short record by record; foxglove-sdk is a compiled runtime with its own logging context
and live server, of which a recorder would use only the file sink.

A recording (`McapRecorder`) holds, for one vehicle:
- one raw channel per key (topic = the key, e.g. "uwbquad/uav0/uwb/fix"), message encoding
  "msgpack", no schema, metadata {"uwbquad.type": message type name}: the payloads as published,
  log_time = when the recorder got them (bus time, ns), publish_time = the message's stamp (ns);
  a payload that does not decode is kept too, and counted;
- the Foxglove view channels of flight.foxglove (JSON encoding, JSON schemas);
- metadata "uwbquad": the schema version, root, vehicle, and the StackConfig when the recorder knows it.

A fleet's recording (McapRecorder given each vehicle's Keys) holds the raw channels of every vehicle
(each under its own key prefix), the Foxglove view channels of each vehicle prefixed "/<vehicle>" with
frames "<vehicle>/body" and "<vehicle>/estimate" (flight.foxglove), and in metadata "uwbquad"
"vehicles" (a JSON list of the ids, in fleet order) instead of "vehicle"; its "config" is the fleet's
StackConfig, whose fleet() gives each vehicle's own (`recorded_vehicles`, `vehicle_keys`).

Writing happens in the recorder's own thread: `put` only appends to a queue, so the loop it listens to
is never held up. The queue is bounded to `max_queued_bytes` of payloads in flight (`QUEUE_BYTES`):
what overflows is, with overflow "drop" (a live stack: the loop must not wait), left out and counted
per key (RecorderStats.dropped), logged as it starts and at close, and written into the file as the
metadata record "uwbquad.recorder" (`dropped_messages`, `dropped_bytes`, `dropped_by_key`), which a
replay reports; with overflow "wait" (the deterministic transport, which has no deadline: a `sim` flies
faster than it is written), `put` waits for room, so nothing is lost and memory stays bounded. Chunks
are closed every `chunk_period` s of recorded time (and when the queue runs dry) and flushed to the
OS, so a recording cut by kill -9 is readable up to its last complete chunk (`read_recording` reads
it record by record and says it was cut).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import msgspec
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from uwbquad.common.bus.bundle import bundle_key, unpack
from uwbquad.common.config import StackConfig
from uwbquad.common.errors import ConfigError, MessageError
from uwbquad.common.keys import Keys, Topic
from uwbquad.common.messages import (
    SCHEMA_VERSION,
    TOPIC_MESSAGES,
    ServiceHealth,
    decode,
)
from uwbquad.common.messages import Message as WireMessage
from uwbquad.flight.foxglove import FOXGLOVE_SCHEMAS, PROJECT_SCHEMAS, FoxgloveViews, schema_bytes, stamp_ns

log = logging.getLogger(__name__)

WIRE_ENCODING = "msgpack"
METADATA_NAME = "uwbquad"
RECORDER_METADATA = "uwbquad.recorder"  # written at close: what the recorder had to leave out
QUEUE_BYTES = 64 * 1024 * 1024  # payload bytes in flight: minutes of a stack's traffic (about 100 kB/s)
_ITEM_BYTES = 100  # what a queued item costs beside its payload (tuple, key, float), counted against the bound
PROFILE = ""  # no MCAP profile: the raw channels are this project's own



def topic_of(keys: Keys, key: str) -> tuple[str, type[WireMessage] | None]:
    """(topic, message type) of a key of `keys`' vehicle: HEALTH keys ("health/plant") are
    ServiceHealth; an unknown topic has type None."""
    prefix = keys.prefix + "/"
    topic = key[len(prefix):] if key.startswith(prefix) else key
    if topic.startswith(Topic.HEALTH.value + "/"):
        return topic, ServiceHealth
    return topic, TOPIC_MESSAGES.get(Topic(topic)) if topic in set(Topic) else None


def recorded_vehicles(metadata: dict[str, str]) -> tuple[str, ...]:
    """The vehicle ids a recording's "uwbquad" metadata names: the fleet's ("vehicles") or its one
    ("vehicle"); () when it names none (not a uwbquad recording). ConfigError saying what is wrong
    when "vehicles" is not a JSON list of distinct vehicle ids, or an id is not one (Keys)."""
    if "vehicles" in metadata:
        try:
            ids = json.loads(metadata["vehicles"])
        except ValueError:
            ids = None
        if not isinstance(ids, list) or not ids or not all(isinstance(v, str) for v in ids):
            raise ConfigError(f"metadata 'vehicles' is not a non-empty JSON list of vehicle ids: "
                              f"{metadata['vehicles'][:80]!r}")
        if len(set(ids)) != len(ids):
            raise ConfigError(f"metadata 'vehicles' names a vehicle twice: {ids}")
        present = tuple(ids)
    else:
        present = (metadata["vehicle"],) if "vehicle" in metadata else ()
    for v in present:
        Keys(metadata.get("root", Keys.root), v)  # a ConfigError naming the id (or root) that is no key segment
    return present


def is_fleet_recording(metadata: dict[str, str]) -> bool:
    return "vehicles" in metadata


_STOP = object()


@dataclass
class RecorderStats:
    """What a recorder wrote: messages per raw channel (by key), per view channel, undecodable payloads."""

    raw: dict[str, int] = field(default_factory=dict)
    views: dict[str, int] = field(default_factory=dict)
    undecodable: int = 0
    chunks_flushed: int = 0
    dropped: dict[str, int] = field(default_factory=dict)  # by key: left out, the queue full (overflow "drop")
    dropped_bytes: int = 0

    @property
    def dropped_messages(self) -> int:
        return sum(self.dropped.values())


class McapRecorder:
    """Writes the payloads given to `put` (from any thread) into an MCAP file at `path` from its own thread.

    `keys` names the vehicle, or, a sequence of Keys under one root, the vehicles of a fleet (module
    docstring; a sequence of one is a one-vehicle recording, as a Keys is); `metadata` goes into the
    file's "uwbquad" metadata record beside the schema version. At most `max_queued_bytes` of payloads
    wait for the writer; beyond that `overflow` "drop" leaves a payload out and counts it, "wait" blocks
    `put` until there is room (module docstring).
    Close it (or leave its context) to finish the file with its summary and index."""

    def __init__(self, path: str | Path, keys: Keys | Sequence[Keys], *, metadata: dict[str, str] | None = None,
                 chunk_period: float = 1.0, chunk_size: int = 256 * 1024, max_queued_bytes: int = QUEUE_BYTES,
                 overflow: str = "drop") -> None:
        if not chunk_period > 0:
            raise ConfigError(f"chunk_period must be > 0 s, got {chunk_period!r}")
        if isinstance(max_queued_bytes, bool) or not isinstance(max_queued_bytes, int) or max_queued_bytes < 1:
            raise ConfigError(f"max_queued_bytes must be an integer >= 1, got {max_queued_bytes!r}")
        if overflow not in ("drop", "wait"):
            raise ConfigError(f"overflow must be 'drop' or 'wait', got {overflow!r}")
        fleet = (keys,) if isinstance(keys, Keys) else tuple(keys)
        if not fleet:
            raise ConfigError("a recorder needs at least one vehicle's keys")
        if len({k.root for k in fleet}) != 1 or len({k.vehicle for k in fleet}) != len(fleet):
            raise ConfigError(f"a fleet's recorder takes distinct vehicles under one root, got "
                              f"{[k.prefix for k in fleet]}")
        self.max_queued_bytes = max_queued_bytes
        self._wait = overflow == "wait"
        self._queued = 0  # bytes in flight, under _room's lock
        self._room = threading.Condition()
        self.path = Path(path)
        self.keys = fleet[0]
        self._is_fleet = len(fleet) > 1
        # key prefix "<root>/<vehicle>/" -> (Keys, views); one vehicle: unprefixed views, as ever
        self._vehicles = {k.prefix + "/": (k, FoxgloveViews(k.vehicle if self._is_fleet else None)) for k in fleet}
        self._root_depth = len(fleet[0].root.split("/"))
        self.stats = RecorderStats()
        self._chunk_ns = round(chunk_period * 1e9)
        self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="uwbquad")
        meta = {"schema_version": str(SCHEMA_VERSION), "root": self.keys.root}
        if self._is_fleet:
            meta["vehicles"] = json.dumps([k.vehicle for k in fleet])
        else:
            meta["vehicle"] = self.keys.vehicle
        self._writer.add_metadata(METADATA_NAME, {**meta, **(metadata or {})})
        self._schemas = {name: self._writer.register_schema(name, "jsonschema", schema_bytes(name))
                         for name in (*FOXGLOVE_SCHEMAS, *PROJECT_SCHEMAS)}
        self._file.flush()  # the header and metadata on disk at once: even an empty recording reads
        self._channels: dict[str, int] = {}
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._last_flush: int | None = None
        self._error: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="mcap-recorder", daemon=True)
        self._thread.start()

    def put(self, key: str, payload: bytes, t: float) -> None:
        """Record `payload` seen on `key` at bus time `t` (s). Cheap and thread-safe: the work is the
        thread's. With the queue full: left out and counted (overflow "drop"), or wait for room ("wait")."""
        n = len(payload) + _ITEM_BYTES
        with self._room:
            # One item is always let in, however big, so that an empty queue never refuses.
            while self._queued and self._queued + n > self.max_queued_bytes:
                if not self._wait or self._error is not None or not self._thread.is_alive():
                    self._drop(key, len(payload))
                    return
                self._room.wait()
            self._queued += n
        self._queue.put((key, payload, t, n))

    def _drop(self, key: str, size: int) -> None:
        stats = self.stats
        if not stats.dropped:
            log.warning("recording to %s: the writer is behind by %d bytes; leaving out what overflows, counted",
                        self.path, self._queued)
        stats.dropped[key] = stats.dropped.get(key, 0) + 1
        stats.dropped_bytes += size

    def close(self) -> None:
        """Write what is queued, then the summary; idempotent. Raises what the writer thread failed with."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(_STOP)
        self._thread.join()
        stats = self.stats
        if stats.dropped:
            log.warning("recording to %s: %d messages (%d bytes) left out, the writer being behind: %s", self.path,
                        stats.dropped_messages, stats.dropped_bytes, dict(sorted(stats.dropped.items())))
        try:
            if self._error is None:
                self._writer.add_metadata(RECORDER_METADATA, {
                    "dropped_messages": str(stats.dropped_messages), "dropped_bytes": str(stats.dropped_bytes),
                    "dropped_by_key": json.dumps(stats.dropped, sort_keys=True)})
                self._writer.finish()
        finally:
            self._file.close()
        if self._error is not None:
            raise self._error

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # The writer thread.

    def _run(self) -> None:
        try:
            while True:
                try:
                    item = self._queue.get(timeout=0.5)
                except queue.Empty:
                    self._flush()  # a quiet bus: what was recorded reaches the disk all the same
                    continue
                if item is _STOP:
                    return
                key, payload, t, n = item
                self._write(key, payload, t)
                with self._room:
                    self._queued -= n
                    self._room.notify_all()
        except BaseException as exc:  # reported by close(); the loop keeps running meanwhile
            log.exception("recording to %s failed", self.path)
            with self._room:
                self._error = exc
                self._room.notify_all()  # a waiting put drops from now on

    def _flush(self) -> None:
        self._writer.flush()
        self.stats.chunks_flushed += 1

    def _channel(self, topic: str, encoding: str, schema: str | None, meta: dict[str, str]) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._writer.register_channel(topic, encoding, self._schemas[schema] if schema else 0, meta)
            self._channels[topic] = cid
        return cid

    def _vehicle_of(self, key: str) -> tuple[Keys, FoxgloveViews]:
        """The Keys and views of the vehicle whose prefix `key` has (the first vehicle's for a key of
        none: recorded raw, its type unknown)."""
        if not self._is_fleet:
            return next(iter(self._vehicles.values()))
        prefix = "/".join(key.split("/")[:self._root_depth + 1]) + "/"
        return self._vehicles.get(prefix) or next(iter(self._vehicles.values()))

    def _write(self, key: str, payload: bytes, t: float) -> None:
        log_ns = stamp_ns(t)
        keys, views = self._vehicle_of(key)
        _, msg_type = topic_of(keys, key)
        msg: WireMessage | None = None
        if msg_type is not None:
            try:
                msg = decode(payload, msg_type)
            except MessageError:
                self.stats.undecodable += 1
        cid = self._channel(key, WIRE_ENCODING, None, {"uwbquad.type": msg_type.TYPE if msg_type else ""})
        publish_ns = stamp_ns(msg.stamp) if msg is not None else log_ns
        self._writer.add_message(cid, log_ns, payload, publish_ns, msg.seq if msg is not None else 0)
        self.stats.raw[key] = self.stats.raw.get(key, 0) + 1
        if msg is not None:
            for channel, schema, obj in views.views(msg):
                vid = self._channel(channel, "json", schema, {})
                self._writer.add_message(vid, log_ns, json.dumps(obj).encode(), publish_ns)
                self.stats.views[channel] = self.stats.views.get(channel, 0) + 1
        if self._last_flush is None:
            self._last_flush = log_ns
        elif log_ns - self._last_flush >= self._chunk_ns:
            self._flush()
            self._last_flush = log_ns


# Reading.


@dataclass
class RecordedMessage:
    channel: str        # the MCAP channel topic (a key for raw channels)
    encoding: str       # the channel's message encoding
    schema: str         # the channel's schema name ("" for raw channels)
    log_time: int       # ns
    publish_time: int   # ns
    data: bytes


@dataclass
class Recording:
    """What `read_recording` found: metadata "uwbquad", channels (topic -> (encoding, schema name,
    metadata)), schemas (name -> (encoding, data)), the messages in file order; `cut` tells why
    reading stopped early (None for a complete file with its footer); `recorder`: the metadata record
    "uwbquad.recorder" written at close (what the recorder left out; empty for a cut file)."""

    path: Path
    metadata: dict[str, str]
    channels: dict[str, tuple[str, str, dict[str, str]]]
    schemas: dict[str, tuple[str, bytes]]
    messages: list[RecordedMessage]
    cut: str | None
    recorder: dict[str, str] = field(default_factory=dict)

    @property
    def dropped_by_recorder(self) -> int | None:
        """Messages the recorder left out (its queue full), None when the file does not say (cut short)."""
        n = self.recorder.get("dropped_messages")
        return int(n) if n is not None and n.isdigit() else None

    def on(self, channel: str) -> Iterator[RecordedMessage]:
        return (m for m in self.messages if m.channel == channel)

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for m in self.messages:
            out[m.channel] = out.get(m.channel, 0) + 1
        return out


def read_recording(path: str | Path) -> Recording:
    """Read an MCAP recording record by record (so a file cut by a crash gives what its complete chunks
    hold). ConfigError naming the file when it is not MCAP at all."""
    p = Path(path)
    metadata: dict[str, str] = {}
    recorder: dict[str, str] = {}
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[RecordedMessage] = []
    cut: str | None = "no footer"
    try:
        with open(p, "rb") as f:
            if f.read(8) != b"\x89MCAP0\r\n":
                raise ConfigError(f"{p}: not an MCAP file (unknown format)")
            f.seek(0)
            try:
                for record in StreamReader(f).records:
                    if isinstance(record, Schema):
                        schemas[record.id] = record
                    elif isinstance(record, Channel):
                        channels[record.id] = record
                    elif isinstance(record, Metadata) and record.name == METADATA_NAME:
                        metadata = dict(record.metadata)
                    elif isinstance(record, Metadata) and record.name == RECORDER_METADATA:
                        recorder = dict(record.metadata)
                    elif isinstance(record, Message):
                        ch = channels.get(record.channel_id)
                        if ch is None:
                            continue
                        sc = schemas.get(ch.schema_id)
                        messages.append(RecordedMessage(ch.topic, ch.message_encoding, sc.name if sc else "",
                                                        record.log_time, record.publish_time, record.data))
                cut = None
            except Exception as exc:  # a record cut short (EndOfFile), a bad chunk, garbage: all mean "cut here"
                cut = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file") from None
    return Recording(p, metadata, {c.topic: (c.message_encoding, schemas[c.schema_id].name if c.schema_id in schemas
                                             else "", dict(c.metadata)) for c in channels.values()},
                     {s.name: (s.encoding, s.data) for s in schemas.values()}, messages, cut, recorder)


def sim_tap(recorder: McapRecorder) -> Callable[[str, bytes, float], None]:
    """The SimLoop tap that feeds `recorder` (SimLoop.tap): every payload at its publish time."""
    return recorder.put


def config_metadata(cfg: StackConfig, mission_start: float | None = None) -> dict[str, str]:
    """The "uwbquad" metadata of a recording of a stack flown with `cfg`: the whole configuration as
    JSON (what a replay re-runs the estimator with) and the mission start (bus time, s) where known."""
    meta = {"config": json.dumps(msgspec.to_builtins(cfg), sort_keys=True), "seed": str(cfg.seed),
            "estimator": str(cfg.estimator.kind)}
    if mission_start is not None:
        meta["mission_start"] = repr(float(mission_start))
    return meta


def record_session(session: Any, cfg: StackConfig, path: str | Path, stop: threading.Event, *,
                   time_scale: float = 1.0, epoch: float = 0.0,
                   on_ready: Callable[[], None] | None = None) -> RecorderStats:
    """Record every payload on cfg's vehicle keys (every vehicle's, cfg listing vehicles: a fleet's
    recording) heard by zenoh `session` into `path` until `stop` is set; the file is closed cleanly then
    (and on any error). Log times are bus time, (wall - epoch) * time_scale, the stack's clock
    (ZenohBus). A fleet process's bundles (common/bus/bundle.py) are recorded as their entries, each on
    its vehicle's key, as with bundling off; a malformed one is kept as it came, on its bundle key.
    on_ready: called once the subscribers are declared."""
    import time

    fleet = [Keys(v.root, v.vehicle) for v in cfg.fleet()]
    with McapRecorder(path, fleet, metadata=config_metadata(cfg)) as recorder:
        put = recorder.put
        prefixes = {keys.prefix for keys in fleet}

        def on_sample(sample: Any) -> None:  # zenoh's thread: enqueue only
            put(str(sample.key_expr), sample.payload.to_bytes(), (time.time() - epoch) * time_scale)

        def on_bundle(sample: Any) -> None:  # zenoh's thread: unpack and enqueue only
            key, payload, t = str(sample.key_expr), sample.payload.to_bytes(), (time.time() - epoch) * time_scale
            try:
                entries = unpack(key, payload)
            except MessageError:
                put(key, payload, t)
                return
            for prefix, inner, data in entries:
                if prefix in prefixes:  # another fleet's vehicles under this root are not this recording's
                    put(inner, data, t)

        subscribers = []
        try:
            for keys in fleet:
                subscribers.append(session.declare_subscriber(f"{keys.prefix}/**", on_sample))
            log.info("recording %s to %s; Ctrl-C stops", ", ".join(f"{k.prefix}/**" for k in fleet), path)
            for root in sorted({keys.root for keys in fleet}):
                subscribers.append(session.declare_subscriber(bundle_key(root, "**"), on_bundle))
            if on_ready is not None:
                on_ready()
            stop.wait()
        finally:
            for subscriber in subscribers:
                subscriber.undeclare()
    return recorder.stats
