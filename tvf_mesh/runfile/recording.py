"""MCAP run files: records (schemas, topics, JSON encoding), a writer and a reader, kept apart.

Layout of a run file (one per simulation or networked run):

* metadata ``tvf.manifest`` = ``{"json": <manifest as JSON>}``, and the same JSON as the attachment
  ``manifest.json`` (so ``mcap`` CLI users and Foxglove both find it);
* JSON messages (message encoding ``json``) with ``jsonschema`` schemas, so Foxglove can plot every
  field: ``tvf.Telemetry`` on ``tvf/<swarm>/telemetry/<id>``, ``tvf.Observer`` on
  ``tvf/<swarm>/obs/<id>``, ``tvf.Stats`` on ``tvf/<swarm>/stats/<id>``, ``tvf.Link`` on
  ``tvf/<swarm>/link/<dst>/<src>``, and the recorder's own ``tvf.RecorderStats`` (1 Hz: lag, queue,
  rates, per-message cost, drops) on ``tvf/<swarm>/recorder`` (:attr:`RunData.recorder`).

Encoding: orjson (numpy arrays natively), ~1-3 us a message; whatever it refuses goes through a
recursive converter that names the offending field. Non-finite floats are not JSON: they are written
as ``null`` and counted (:attr:`RunWriter.nonfinite_count`; counted only when the output holds a
``null`` at all, with numpy on arrays); the reader turns ``null`` in numeric fields back into NaN.
Messages go straight into the open chunk of mcap's Writer (``_ChunkAppender``, a fallback to
``Writer.add_message`` for other mcap versions); chunks, indexes, summary and footer are mcap's, so
any MCAP reader reads the files, and files written before (json.dumps) read the same.

The writer finishes the chunk in progress and flushes the file at least once per ``flush_interval_s``
(checked on every write, by wall clock, on :meth:`RunWriter.maybe_flush` from a caller's clock, and on
:meth:`RunWriter.flush`), so a killed writer loses at most the last interval;
:attr:`RunWriter.unflushed_oldest_log_ns` says what is not on disk yet. The reader scans the file
linearly and recovers every complete chunk of a truncated file (:attr:`RunData.truncated` tells,
:attr:`RunData.problems` says what was wrong).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import struct
import tempfile
import time
from array import array
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Literal, cast

import mcap.writer
import numpy as np
import orjson
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, MessageIndex, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer
from numpy.typing import NDArray

from tvf_mesh.errors import RecordingError
from tvf_mesh.runfile.progress import Progress

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

FORMAT = "tvf_mesh.run/1"
MANIFEST_METADATA = "tvf.manifest"
MANIFEST_ATTACHMENT = "manifest.json"
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
# The recorder's promise: what is on disk is at most this much older than the wall clock, so a
# kill -9 of the recorder loses at most this last second (its lag, tvf.RecorderStats; the report
# warns when a run exceeded it).
RECORDER_LAG_BOUND_S = 1.0

# ----------------------------------------------------------------------------------------------
# Records: schemas, topics, JSON encoding
# ----------------------------------------------------------------------------------------------

_NUM = {"type": ["number", "null"]}
_VEC = {"type": "array", "items": _NUM}

SCHEMAS: dict[str, dict[str, Any]] = {
    "tvf.Telemetry": {
        "$schema": "http://json-schema.org/draft-07/schema#",
        "title": "tvf.Telemetry",
        "description": "One agent's sample: state, output, shape, input, observer states, coupling gain.",
        "type": "object",
        "properties": {
            "id": {"type": "integer"},
            "role": {"type": "string", "enum": ["leader", "follower"]},
            "inc": {"type": "integer", "description": "sender incarnation (its start time, us)"},
            "seq": {"type": "integer"},
            "t": {**_NUM, "description": "swarm time (s)"},
            "x": _VEC,
            "y": _VEC,
            "h": _VEC,
            "u": _VEC,
            "w": _VEC,
            "v": _VEC,
            "c": _NUM,
            "tracking_error": _NUM,
            "src": {"type": "array", "items": {"type": "integer"}, "description": "in-neighbours, link order"},
            "age_tick_ms": {**_VEC, "description": "per in-link: t - the time of the sample in use (ms)"},
            "age_rx_ms": {**_VEC, "description": "per in-link: receive - send of the sample in use (ms)"},
            "tick_ages": {**_VEC, "description": "the sample age (whole ticks, null: none yet) of every "
                                                 "in-link at every tick since the previous row, tick-major"},
        },
        "required": ["id", "role", "seq", "t", "x", "y"],
    },
    "tvf.Observer": {
        "$schema": "http://json-schema.org/draft-07/schema#",
        "title": "tvf.Observer",
        "description": "Observer states (w, v) an agent sends to its out-neighbours.",
        "type": "object",
        "properties": {
            "id": {"type": "integer"},
            "inc": {"type": "integer", "description": "sender incarnation (its start time, us)"},
            "seq": {"type": "integer"},
            "t": {**_NUM, "description": "swarm time of the sample (s)"},
            "sent_ns": {"type": "integer", "description": "sender wall clock at send (ns)"},
            "w": _VEC,
            "v": _VEC,
        },
        "required": ["id", "seq", "t", "w", "v"],
    },
    "tvf.Stats": {
        "$schema": "http://json-schema.org/draft-07/schema#",
        "title": "tvf.Stats",
        "description": "An agent's periodic and final statistics: tick timing, messages sent, links.",
        "type": "object",
        "properties": {
            "id": {"type": "integer"},
            "inc": {"type": "integer", "description": "sender incarnation (its start time, us)"},
            "seq": {"type": "integer"},
            "t": _NUM,
            "role": {"type": "string"},
            "final": {"type": "boolean"},
            "pid": {"type": "integer"},
            "host": {"type": "string"},
            "tick": {"type": "object", "additionalProperties": _NUM},
            "sent": {"type": "object", "additionalProperties": {"type": "integer"}},
            "links": {"type": "object", "additionalProperties": {"type": "object"}},
        },
        "required": ["id", "seq"],
    },
    "tvf.Link": {
        "$schema": "http://json-schema.org/draft-07/schema#",
        "title": "tvf.Link",
        "description": "Statistics of the link src -> dst as seen by dst (free-form numbers).",
        "type": "object",
        "properties": {
            "dst": {"type": "integer"},
            "src": {"type": "integer"},
            "received": {"type": "integer"},
            "lost": {"type": "integer"},
            "reordered": {"type": "integer"},
            "age_ms": _NUM,
        },
        "additionalProperties": _NUM,
        "required": ["dst", "src"],
    },
    "tvf.RecorderStats": {
        "$schema": "http://json-schema.org/draft-07/schema#",
        "title": "tvf.RecorderStats",
        "description": "The recorder's own figures over the last second: lag (what a kill -9 now would lose), "
                       "queue, rates, per-message cost, drops, CPU, memory.",
        "type": "object",
        "properties": {
            "seq": {"type": "integer"},
            "final": {"type": "boolean"},
            "lag_s": {**_NUM, "description": "now - receive time of the oldest sample not yet on disk (s)"},
            "lag_max_s": {**_NUM, "description": "largest lag over the last second (s)"},
            "queue": {"type": "integer", "description": "samples received, waiting to be written"},
            "queue_max": {"type": "integer", "description": "largest queue over the last second"},
            "received_per_s": _NUM,
            "written_per_s": _NUM,
            "cost_us": {**_NUM, "description": "decode + validate + encode + write per message (us of the "
                                               "drain thread's CPU), mean"},
            "cost_wall_us": {**_NUM, "description": "the same in wall time (preemption included)"},
            "drain_cpu_share": {**_NUM, "description": "the drain thread's CPU over the last second / wall"},
            "dropped": {"type": "object", "additionalProperties": {"type": "integer"},
                        "description": "samples dropped over the queue cap since the start, by kind"},
            "dropped_total": {"type": "integer"},
            "cpu_s": {**_NUM, "description": "process CPU time since the start (s)"},
            "cpu_share": {**_NUM, "description": "CPU over the last second / wall (1 = one core)"},
            "rss_mb": _NUM,
            "flushes": {"type": "integer"},
            "realtime": {"type": "boolean"},
            "boosts": {"type": "integer", "description": "times the drain thread was raised above Zenoh's "
                                                         "threads while behind, since the start"},
            "boosts_from_rx": {"type": "integer", "description": "of which raised by the receive thread "
                                                                 "(the drain thread had no CPU to notice)"},
            "cpus": {"type": "array", "items": {"type": "integer"},
                     "description": "the CPUs the recorder's process may run on (tvf swarm --cpus spread: one)"},
        },
        "required": ["seq", "lag_s", "queue"],
    },
}

_SEGMENT = re.compile(r"^[A-Za-z0-9_\-.]+$")
_TOPIC = re.compile(
    r"^tvf/(?P<swarm>[^/]+)/(?:(?P<kind>telemetry|obs|stats)/(?P<id>-?\d+)|link/(?P<dst>-?\d+)/(?P<src>-?\d+)"
    r"|(?P<recorder>recorder))$"
)


def _check_swarm(swarm: str) -> str:
    if not isinstance(swarm, str) or not _SEGMENT.match(swarm):
        raise RecordingError(
            f"swarm name: expected a non-empty string of letters, digits, '_', '-', '.'; got {swarm!r}"
        )
    return swarm


def _check_id(name: str, agent_id: int) -> int:
    if isinstance(agent_id, bool) or not isinstance(agent_id, int | np.integer):
        raise RecordingError(f"{name}: expected an integer agent id, got {agent_id!r}")
    return int(agent_id)


def telemetry_topic(swarm: str, agent_id: int) -> str:
    """``tvf/<swarm>/telemetry/<id>``."""
    return f"tvf/{_check_swarm(swarm)}/telemetry/{_check_id('agent id', agent_id)}"


def observer_topic(swarm: str, agent_id: int) -> str:
    """``tvf/<swarm>/obs/<id>``."""
    return f"tvf/{_check_swarm(swarm)}/obs/{_check_id('agent id', agent_id)}"


def stats_topic(swarm: str, agent_id: int) -> str:
    """``tvf/<swarm>/stats/<id>``."""
    return f"tvf/{_check_swarm(swarm)}/stats/{_check_id('agent id', agent_id)}"


def recorder_topic(swarm: str) -> str:
    """``tvf/<swarm>/recorder`` (the recorder's own statistics, ``tvf.RecorderStats``)."""
    return f"tvf/{_check_swarm(swarm)}/recorder"


def link_topic(swarm: str, dst: int, src: int) -> str:
    """``tvf/<swarm>/link/<dst>/<src>`` (statistics of what dst receives from src)."""
    return f"tvf/{_check_swarm(swarm)}/link/{_check_id('dst', dst)}/{_check_id('src', src)}"


@dataclass(frozen=True)
class TopicInfo:
    """A parsed tvf topic: kind is "telemetry", "obs", "stats", "link" or "recorder"; ids are ints
    (-1 for the recorder, which is no agent)."""

    swarm: str
    kind: Literal["telemetry", "obs", "stats", "link", "recorder"]
    agent_id: int  # the agent (telemetry/obs) or dst (link)
    src: int | None = None


def parse_topic(topic: str) -> TopicInfo | None:
    """Parse a tvf topic; None for topics of other shapes."""
    m = _TOPIC.match(topic)
    if m is None:
        return None
    if m.group("kind") is not None:
        kind = cast(Literal["telemetry", "obs", "stats"], m.group("kind"))
        return TopicInfo(m.group("swarm"), kind, int(m.group("id")))
    if m.group("recorder") is not None:
        return TopicInfo(m.group("swarm"), "recorder", -1)
    return TopicInfo(m.group("swarm"), "link", int(m.group("dst")), int(m.group("src")))


def _jsonable(value: Any, where: str, counter: list[int]) -> Any:
    """Plain JSON value of value; non-finite floats become None (counted in counter[0])."""
    if value is None or isinstance(value, str | bool):
        return value
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        if math.isfinite(value):
            return value
        counter[0] += 1
        return None
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "iub":
            return value.tolist()
        if value.dtype.kind == "f":
            arr = value.astype(np.float64, copy=False)
            bad = ~np.isfinite(arr)
            nbad = int(bad.sum())
            if nbad == 0:
                return arr.tolist()
            counter[0] += nbad
            obj = arr.astype(object)
            obj[bad] = None
            return obj.tolist()
        return [_jsonable(v, where, counter) for v in value.tolist()]
    if isinstance(value, np.generic):
        return _jsonable(value.item(), where, counter)
    if isinstance(value, Mapping):
        out: dict[str, Any] = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise RecordingError(f"{where}: expected string keys, got key {k!r}")
            out[k] = _jsonable(v, f"{where}.{k}", counter)
        return out
    if isinstance(value, list | tuple):
        return [_jsonable(v, where, counter) for v in value]
    raise RecordingError(
        f"{where}: expected a JSON-able value (number, string, list, array, dict), got {type(value).__name__}"
    )


def _count_nonfinite(value: Any) -> int:
    """Non-finite floats in value (numpy arrays counted with numpy)."""
    if isinstance(value, float):
        return 0 if math.isfinite(value) else 1
    if isinstance(value, np.ndarray):
        return int(value.size - np.count_nonzero(np.isfinite(value))) if value.dtype.kind in "fc" else 0
    if isinstance(value, np.floating):
        return 0 if np.isfinite(value) else 1
    if isinstance(value, Mapping):
        return sum(_count_nonfinite(v) for v in value.values())
    if isinstance(value, list | tuple):
        return sum(_count_nonfinite(v) for v in value)
    return 0


# orjson writes numpy arrays and scalars natively and NaN/±Inf as null, at ~1-2 us for the recorder's
# messages against ~60-80 us for _jsonable + json.dumps. Datetimes, dataclasses and subclasses are
# passed through to the default (none), so they fail and take the exact path below like before.
_ORJSON_OPTS = (orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_PASSTHROUGH_DATETIME | orjson.OPT_PASSTHROUGH_DATACLASS
                | orjson.OPT_PASSTHROUGH_SUBCLASS)


def encode_message(msg: Mapping[str, Any], where: str = "message") -> tuple[bytes, int]:
    """JSON bytes of msg and the number of non-finite floats encoded as null.

    orjson first; without a ``null`` in its output nothing was non-finite (one byte search), with one
    the values are counted. Whatever orjson refuses (non-str keys, ints beyond 64 bits, non-contiguous
    arrays, other types) goes through the recursive converter, which names what is wrong."""
    try:
        data = orjson.dumps(msg, option=_ORJSON_OPTS)
    except TypeError:  # orjson.JSONEncodeError is a TypeError
        counter = [0]
        plain = _jsonable(msg, where, counter)
        return json.dumps(plain, allow_nan=False, separators=(",", ":")).encode(), counter[0]
    return data, (_count_nonfinite(msg) if b"null" in data else 0)


# ----------------------------------------------------------------------------------------------
# Writer
# ----------------------------------------------------------------------------------------------


class _Level1Zstd:
    """What mcap.writer (1.6) calls to compress a chunk, at zstd level 1 instead of the module's
    default 3: on the recorder's JSON chunks 2.1 against 5.6 us a message (a fifth of the recorder's
    cost of an observer sample), and as small (2.6x against 2.5x). Any zstd reader decodes both.
    Installed into mcap.writer's namespace below, only where it holds the zstandard module."""

    def __getattr__(self, name: str) -> Any:
        return getattr(zstandard, name)

    @staticmethod
    def compress(data: bytes) -> bytes:
        out: bytes = zstandard.ZstdCompressor(level=1).compress(data)  # per chunk: no state shared by threads
        return out


if getattr(mcap.writer, "zstandard", None) is zstandard:
    mcap.writer.zstandard = _Level1Zstd()  # type: ignore[assignment,attr-defined]

_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log, publish
_MESSAGE_OPCODE = 0x05


class _MessageIndex(MessageIndex):
    """A MessageIndex written with one struct call (mcap's writes two fields per message, ~2 us)."""

    def write(self, stream: Any) -> None:
        n = len(self.records)
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write(struct.pack(f"<HI{2 * n}Q", self.channel_id, 16 * n, *itertools.chain.from_iterable(self.records)))
        stream.finish_record()


class _ChunkAppender:
    """Message records straight into the open chunk of an ``mcap.writer.Writer``.

    ``Writer.add_message`` costs ~12-16 us a message in Python (a Message object, six buffer writes
    and a seek per record); this packs the record with one struct call and keeps the writer's own
    statistics and message indexes exactly as add_message does, so chunks, indexes, summary and
    footer are still the writer's. It reaches into the writer's private state: :meth:`of` returns
    None when this mcap version does not look like the one it was written against (1.6), and the
    caller then uses add_message."""

    def __init__(self, writer: Any) -> None:
        self._stats = writer._Writer__statistics
        self._chunks = writer._Writer__chunk_builder
        self._chunk_size = int(writer._Writer__chunk_size)
        self._finalize = writer._Writer__maybe_finalize_chunk

    @classmethod
    def of(cls, writer: Any) -> _ChunkAppender | None:
        try:
            app = cls(writer)
            cb = app._chunks
            ok = (cb is not None and hasattr(cb, "message_indices") and hasattr(cb, "num_messages")
                  and hasattr(cb.record_writer, "_buffer") and hasattr(app._stats, "channel_message_counts"))
        except AttributeError:
            return None
        return app if ok else None

    def add(self, cid: int, log: int, data: bytes, pub: int, seq: int) -> None:
        st = self._stats
        if st.message_count == 0 or log < st.message_start_time:
            st.message_start_time = log
        if log > st.message_end_time:
            st.message_end_time = log
        st.channel_message_counts[cid] += 1
        st.message_count += 1
        cb = self._chunks
        if cb.num_messages == 0 or log < cb.message_start_time:
            cb.message_start_time = log
        if log > cb.message_end_time:
            cb.message_end_time = log
        buf = cb.record_writer._buffer
        idx = cb.message_indices.get(cid)
        if idx is None:
            idx = cb.message_indices[cid] = _MessageIndex(channel_id=cid, records=[])
        idx.records.append((log, buf.tell()))
        cb.num_messages += 1
        buf.write(_MESSAGE_HEAD.pack(_MESSAGE_OPCODE, 22 + len(data), cid, seq, log, pub))
        buf.write(data)
        if buf.tell() > self._chunk_size:
            self._finalize()


class _RawRecord:
    """One record already serialised: what the writer's summary loop needs (``write(builder)``)."""

    __slots__ = ("data",)

    def __init__(self, data: bytes) -> None:
        self.data = data

    def write(self, builder: RecordBuilder) -> None:
        builder.write(self.data)


class _ChunkIndexSpill(list):  # type: ignore[type-arg]
    """The writer's list of chunk indexes, kept in an anonymous file instead of memory.

    ``mcap.writer.Writer`` keeps one ChunkIndex object per chunk for the summary it writes at
    finish(): ~2.7 KB each with 35 channels (a dict of per-channel offsets). The recorder finishes a
    chunk every flush (0.25 s), so that list grew 0.4-0.6 MB a minute, the recorder's only unbounded
    memory (the hour soak: 165 -> 189 MB). Serialised on append (~400 bytes each, on disk) and read
    back once by finish(); the file is the writer's own, so the summary's bytes are unchanged."""

    def __init__(self, directory: Path) -> None:
        super().__init__()
        self._file = tempfile.TemporaryFile(dir=directory)  # noqa: SIM115 - closed in close()
        self._sizes = array("I")  # record lengths, 4 bytes each (a list of ints: 36)

    def append(self, index: Any) -> None:
        b = RecordBuilder()
        index.write(b)
        data: bytes = b.end()  # type: ignore[no-untyped-call]
        self._file.write(data)
        self._sizes.append(len(data))

    def __len__(self) -> int:
        return len(self._sizes)

    def __bool__(self) -> bool:
        return bool(self._sizes)

    def __iter__(self) -> Any:
        self._file.flush()
        self._file.seek(0)
        for n in self._sizes:
            yield _RawRecord(self._file.read(n))

    def close(self) -> None:
        self._file.close()


Tee = Callable[[str, str, str, bytes, str, bytes, int], None]


class RunWriter:
    """Writes one run file. Use as a context manager; :meth:`close` finishes the file.

    ``RunWriter(path, manifest, flush_interval_s=1.0)`` opens ``path`` (RecordingError naming the path
    and the OS error if it cannot), writes the header, the manifest (metadata + attachment) and puts them
    on disk. Schemas and channels are registered on first use, one channel per topic.
    """

    def __init__(
        self,
        path: str | Path,
        manifest: Mapping[str, Any],
        flush_interval_s: float = 1.0,
        *,
        chunk_size: int = 1024 * 1024,
        compression: Literal["zstd", "lz4", "none"] = "zstd",
    ) -> None:
        self.path = Path(path)
        if not (flush_interval_s > 0 and math.isfinite(flush_interval_s)):
            raise RecordingError(f"flush_interval_s: expected a finite number > 0, got {flush_interval_s!r}")
        if not hasattr(Writer, "flush"):
            raise RecordingError(
                "mcap: expected a version whose Writer has flush() (finish the open chunk), "
                "found one without it; upgrade the mcap package"
            )
        manifest_json, _ = encode_message(manifest, "manifest")
        try:
            self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as e:
            raise RecordingError(
                f"cannot write run file {self.path}: {e.strerror or e} (errno {e.errno})"
            ) from e
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        self._writer: Any = cast(
            Any, Writer(self._file, chunk_size=chunk_size, compression=comp[compression])
        )
        self._spill: _ChunkIndexSpill | None = None
        if isinstance(getattr(self._writer, "_Writer__chunk_indices", None), list):
            try:
                self._spill = _ChunkIndexSpill(self.path.parent)
            except OSError as e:
                self._file.close()
                raise RecordingError(f"cannot write run file {self.path}: its index file: {e}") from e
            self._writer._Writer__chunk_indices = self._spill
        self._flush_interval_s = float(flush_interval_s)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._closed = False
        self.nonfinite_count = 0
        """Number of NaN/±Inf values encoded as null so far."""
        self.message_count = 0
        self.counts: dict[str, int] = {}
        """Messages written per topic."""
        self.flush_count = 0
        self.flushed_log_ns: int | None = None
        """The newest log time on disk (flushed); None before the first message is."""
        self.unflushed_oldest_log_ns: int | None = None
        """The oldest log time written since the last flush (not on disk yet); None when none is."""
        self._newest_log_ns: int | None = None
        self.tee: Tee | None = None
        """Called with every message written (topic, schema name, schema encoding, schema data, message
        encoding, data, log time): the recorder's live server (``--live``)."""
        self._schema_data: dict[str, bytes] = {}
        appender = _ChunkAppender.of(self._writer)
        self.fast_path = appender is not None
        """Messages go straight into the open chunk (see _ChunkAppender), not via Writer.add_message."""
        self._add: Any = appender.add if appender is not None else self._add_message
        try:
            self._writer.start(profile="", library=f"tvf_mesh/{FORMAT}")
            self._writer.add_metadata(MANIFEST_METADATA, {"json": manifest_json.decode()})
            now = time.time_ns()
            self._writer.add_attachment(
                create_time=now,
                log_time=now,
                name=MANIFEST_ATTACHMENT,
                media_type="application/json",
                data=manifest_json,
            )
            self._writer.flush()
        except OSError as e:
            self._file.close()
            if self._spill is not None:
                self._spill.close()
            raise RecordingError(f"cannot write run file {self.path}: {e}") from e
        self._last_flush = time.monotonic()

    # -- context manager -----------------------------------------------------------------------
    def __enter__(self) -> RunWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    # -- writing -------------------------------------------------------------------------------
    def _channel(self, topic: str, schema_name: str) -> int:
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        schema = SCHEMAS.get(schema_name)
        if schema is None:
            raise RecordingError(f"schema: expected one of {sorted(SCHEMAS)}, got {schema_name!r}")
        sid = self._schemas.get(schema_name)
        if sid is None:
            sid = int(
                self._writer.register_schema(
                    name=schema_name, encoding=SCHEMA_ENCODING, data=json.dumps(schema).encode()
                )
            )
            self._schemas[schema_name] = sid
        cid = int(
            self._writer.register_channel(topic=topic, message_encoding=MESSAGE_ENCODING, schema_id=sid)
        )
        self._channels[topic] = cid
        return cid

    def write(
        self,
        topic: str,
        schema_name: str,
        msg: Mapping[str, Any],
        log_time_ns: int,
        publish_time_ns: int,
    ) -> None:
        """Write one JSON message on topic (channel and schema registered on first use)."""
        # the recorder's hot path (~2750 calls/s): exact-type checks first, the general ones after
        if self._closed:
            raise RecordingError(f"run file {self.path}: expected an open writer, got write() after close()")
        if type(msg) is not dict and not isinstance(msg, Mapping):
            raise RecordingError(f"{topic}: expected a dict message, got {type(msg).__name__}")
        log_ns = log_time_ns if type(log_time_ns) is int else int(log_time_ns)
        pub_ns = publish_time_ns if type(publish_time_ns) is int else int(publish_time_ns)
        if log_ns < 0 or pub_ns < 0:
            raise RecordingError(
                f"{topic}: expected non-negative log/publish times (ns), got {log_ns}, {pub_ns}"
            )
        data, nbad = encode_message(msg, topic)
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._channel(topic, schema_name)
        n = self.counts.get(topic, 0)  # messages on topic so far: the sequence when msg has no seq
        seq = msg.get("seq")
        if type(seq) is int:
            sequence = seq & 0xFFFFFFFF
        elif isinstance(seq, np.integer):
            sequence = int(seq) & 0xFFFFFFFF
        else:
            sequence = n & 0xFFFFFFFF
        self._append(topic, cid, n, log_ns, pub_ns, data, sequence)
        self.nonfinite_count += nbad
        if self.tee is not None:
            sd = self._schema_data.get(schema_name)
            if sd is None:
                sd = self._schema_data[schema_name] = json.dumps(SCHEMAS[schema_name]).encode()
            self.tee(topic, schema_name, SCHEMA_ENCODING, sd, MESSAGE_ENCODING, data, log_ns)
        if time.monotonic() - self._last_flush >= self._flush_interval_s:
            self.flush()

    def write_many(self, topic: str, schema_name: str, msgs: Sequence[Mapping[str, Any]], log_time_ns: int,
                   publish_field: str) -> None:
        """:meth:`write` of several messages on one topic received together (an observer log): one log
        time, each one's publish time its ``publish_field`` (an int >= 0) and its sequence its "seq";
        the checks and the flush once for the batch."""
        if not msgs:
            return
        if self._closed:
            raise RecordingError(f"run file {self.path}: expected an open writer, got write_many() after close()")
        if self.tee is not None or any(type(m) is not dict for m in msgs):
            for m in msgs:  # the general path: the live server's tee, or messages to check one by one
                self.write(topic, schema_name, m, log_time_ns, m.get(publish_field, log_time_ns))
            return
        log_ns = log_time_ns if type(log_time_ns) is int else int(log_time_ns)
        if log_ns < 0:
            raise RecordingError(f"{topic}: expected a non-negative log time (ns), got {log_ns}")
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._channel(topic, schema_name)
        n = self.counts.get(topic, 0)
        add = self._add
        try:
            for m in msgs:
                pub_ns, seq = m.get(publish_field), m.get("seq")
                if type(pub_ns) is not int or pub_ns < 0 or type(seq) is not int:
                    raise RecordingError(f"{topic}: expected an int {publish_field!r} >= 0 and an int 'seq' in "
                                         f"every message, got {pub_ns!r}, {seq!r}")
                data, nbad = encode_message(m, topic)
                add(cid, log_ns, data, pub_ns, seq & 0xFFFFFFFF)
                n += 1
                self.nonfinite_count += nbad
        except OSError as e:
            raise RecordingError(f"cannot write run file {self.path}: {e}") from e
        finally:  # what was added is counted, also when a later one failed
            self.message_count += n - self.counts.get(topic, 0)
            self.counts[topic] = n
        self._note_log_time(log_ns)
        if time.monotonic() - self._last_flush >= self._flush_interval_s:
            self.flush()

    def write_encoded(
        self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes, message_encoding: str,
        data: bytes, log_time_ns: int, publish_time_ns: int,
    ) -> None:
        """Write one message already encoded (the Foxglove scene: protobuf against Foxglove's own
        schemas); channel and schema registered on first use, like :meth:`write`. Readers of the run
        (:func:`read_run`) skip encodings other than JSON."""
        if self._closed:
            raise RecordingError(f"run file {self.path}: expected an open writer, got write_encoded() after close()")
        log_ns, pub_ns = int(log_time_ns), int(publish_time_ns)
        if log_ns < 0 or pub_ns < 0:
            raise RecordingError(f"{topic}: expected non-negative log/publish times (ns), got {log_ns}, {pub_ns}")
        cid = self._channels.get(topic)
        if cid is None:
            key = f"{schema_encoding}:{schema_name}"
            sid = self._schemas.get(key)
            if sid is None:
                sid = self._schemas[key] = int(
                    self._writer.register_schema(name=schema_name, encoding=schema_encoding, data=schema_data))
            cid = self._channels[topic] = int(
                self._writer.register_channel(topic=topic, message_encoding=message_encoding, schema_id=sid))
        n = self.counts.get(topic, 0)
        self._append(topic, cid, n, log_ns, pub_ns, data, n & 0xFFFFFFFF)
        if self.tee is not None:
            self.tee(topic, schema_name, schema_encoding, schema_data, message_encoding, data, log_ns)

    def _append(self, topic: str, cid: int, n: int, log_ns: int, pub_ns: int, data: bytes, sequence: int) -> None:
        """One record into the open chunk, and the writer's counts and unflushed/newest log times."""
        try:
            self._add(cid, log_ns, data, pub_ns, sequence)
        except OSError as e:
            raise RecordingError(f"cannot write run file {self.path}: {e}") from e
        self.counts[topic] = n + 1
        self.message_count += 1
        self._note_log_time(log_ns)

    def _note_log_time(self, log_ns: int) -> None:
        """The oldest log time not yet flushed (the flush's due time) and the newest (the lag)."""
        u = self.unflushed_oldest_log_ns
        if u is None or log_ns < u:
            self.unflushed_oldest_log_ns = log_ns
        u = self._newest_log_ns
        if u is None or log_ns > u:
            self._newest_log_ns = log_ns

    def _add_message(self, cid: int, log: int, data: bytes, pub: int, seq: int) -> None:
        self._writer.add_message(channel_id=cid, log_time=log, data=data, publish_time=pub, sequence=seq)

    def maybe_flush(self) -> bool:
        """Flush when something is not on disk yet and the flush interval has passed since the last
        flush; for a caller's clock (the recorder's drain loop), so data waits at most the interval
        even when no further write comes. True when it flushed."""
        if self.unflushed_oldest_log_ns is None or time.monotonic() - self._last_flush < self._flush_interval_s:
            return False
        self.flush()
        return True

    def write_telemetry(
        self, swarm: str, agent_id: int, msg: Mapping[str, Any], log_time_ns: int, publish_time_ns: int
    ) -> None:
        """Write a ``tvf.Telemetry`` message (msg["id"] must equal agent_id when present)."""
        aid = _check_id("agent id", agent_id)
        if "id" in msg and msg["id"] != aid:
            raise RecordingError(f"telemetry of agent {aid}: expected id {aid}, got id {msg['id']!r}")
        role = msg.get("role")
        if role not in ("leader", "follower"):
            raise RecordingError(
                f"telemetry of agent {aid}: expected role 'leader' or 'follower', got {role!r}"
            )
        self.write(telemetry_topic(swarm, aid), "tvf.Telemetry", msg, log_time_ns, publish_time_ns)

    def write_observer(
        self, swarm: str, agent_id: int, msg: Mapping[str, Any], log_time_ns: int, publish_time_ns: int
    ) -> None:
        """Write a ``tvf.Observer`` message."""
        self.write(observer_topic(swarm, agent_id), "tvf.Observer", msg, log_time_ns, publish_time_ns)

    def write_stats(
        self, swarm: str, agent_id: int, msg: Mapping[str, Any], log_time_ns: int, publish_time_ns: int
    ) -> None:
        """Write a ``tvf.Stats`` message."""
        self.write(stats_topic(swarm, agent_id), "tvf.Stats", msg, log_time_ns, publish_time_ns)

    def write_link(
        self,
        swarm: str,
        dst: int,
        src: int,
        msg: Mapping[str, Any],
        log_time_ns: int,
        publish_time_ns: int,
    ) -> None:
        """Write a ``tvf.Link`` message (statistics of src -> dst)."""
        self.write(link_topic(swarm, dst, src), "tvf.Link", msg, log_time_ns, publish_time_ns)

    def write_metadata(self, name: str, value: Mapping[str, Any]) -> None:
        """Add a metadata record ``name`` = ``{"json": json.dumps(value)}`` (e.g. final metrics)."""
        if self._closed:
            raise RecordingError(f"run file {self.path}: expected an open writer, got metadata after close()")
        data, _ = encode_message(value, name)
        try:
            self._writer.add_metadata(name, {"json": data.decode()})
        except OSError as e:
            raise RecordingError(f"cannot write run file {self.path}: {e}") from e

    def flush(self) -> None:
        """Finish the chunk in progress and flush the file: everything written so far is readable."""
        if self._closed:
            return
        try:
            self._writer.flush()
        except OSError as e:
            raise RecordingError(f"cannot write run file {self.path}: {e}") from e
        self._last_flush = time.monotonic()
        self.flush_count += 1
        if self._newest_log_ns is not None:
            self.flushed_log_ns = self._newest_log_ns
        self.unflushed_oldest_log_ns = None

    def close(self) -> None:
        """Finish the file (last chunk, summary, footer) and close it. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        except OSError as e:
            raise RecordingError(f"cannot finish run file {self.path}: {e}") from e
        finally:
            if self._spill is not None:
                self._spill.close()
            try:
                self._file.close()
            except OSError as e:  # the buffered tail could not be written either (disk full)
                raise RecordingError(f"cannot finish run file {self.path}: {e}") from e


# ----------------------------------------------------------------------------------------------
# Reader
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TopicSeries:
    """Samples of one topic in file order: times (K,) int64 and one array per numeric field.

    List fields are (K, dim) float64 (null -> NaN), scalar fields (K,) float64.
    """

    topic: str
    log_time_ns: IntArray
    publish_time_ns: IntArray
    fields: dict[str, FloatArray]

    def __len__(self) -> int:
        return int(self.log_time_ns.shape[0])


@dataclass(frozen=True)
class AgentSeries:
    """Telemetry of one agent, sorted by swarm time t.

    ``fields`` holds x, y, h, u, w, v as (K, dim) (dim may be 0, e.g. an empty w) and c,
    tracking_error as (K,); null values are NaN.
    """

    id: int
    role: Literal["leader", "follower"]
    t: FloatArray
    seq: IntArray
    log_time_ns: IntArray
    publish_time_ns: IntArray
    fields: dict[str, FloatArray]

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def get(self, name: str) -> FloatArray | None:
        return self.fields.get(name)

    def __getitem__(self, name: str) -> FloatArray:
        try:
            return self.fields[name]
        except KeyError:
            raise RecordingError(
                f"agent {self.id}: expected telemetry field {name!r}, found {sorted(self.fields)}"
            ) from None


@dataclass(frozen=True)
class RunData:
    """A run file read back. ``truncated`` is True when the file did not end with a valid footer
    (a killed writer); then ``problems`` says what stopped the scan and every complete chunk before
    it has been recovered."""

    path: Path
    manifest: dict[str, Any]
    agents: dict[int, AgentSeries]
    counts: dict[str, int]
    observers: dict[int, TopicSeries] = field(default_factory=dict)
    links: dict[tuple[int, int], TopicSeries] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    stats: dict[int, list[dict[str, Any]]] = field(default_factory=dict)  # raw tvf.Stats messages per agent
    truncated: bool = False
    problems: tuple[str, ...] = ()
    parts: tuple[Path, ...] = ()  # further files of the run merged in (restarted recorders)
    # the recorder's own tvf.RecorderStats (1 Hz), in log-time order over every part, each with its
    # "log_time_ns" added; empty for simulator runs and files of recorders that did not write them
    recorder: list[dict[str, Any]] = field(default_factory=list)

    @property
    def followers(self) -> list[int]:
        """Follower ids: manifest order when given, else sorted."""
        ids = [a for a, s in self.agents.items() if s.role == "follower"]
        order = self.manifest.get("followers")
        if isinstance(order, list):
            ranked = [int(i) for i in order if int(i) in ids]
            return ranked + sorted(set(ids) - set(ranked))
        return sorted(ids)

    @property
    def leader(self) -> int | None:
        leaders = [a for a, s in self.agents.items() if s.role == "leader"]
        return leaders[0] if leaders else None


@dataclass
class _Raw:
    msgs: list[dict[str, Any]] = field(default_factory=list)
    log: list[int] = field(default_factory=list)
    pub: list[int] = field(default_factory=list)


def _numeric_fields(where: str, msgs: list[dict[str, Any]], skip: set[str]) -> dict[str, FloatArray]:
    keys: list[str] = []
    for m in msgs:
        for k in m:
            if k not in skip and k not in keys:
                keys.append(k)
    out: dict[str, FloatArray] = {}
    k_count = len(msgs)
    for key in keys:
        vals = [m.get(key) for m in msgs]
        sample = next((v for v in vals if v is not None), None)
        if sample is None or isinstance(sample, int | float):
            arr = np.full(k_count, np.nan)
            for i, v in enumerate(vals):
                if isinstance(v, int | float) and not isinstance(v, bool):
                    arr[i] = float(v)
                elif v is not None:
                    raise RecordingError(f"{where}: field {key!r}: expected a number or null, got {v!r}")
            out[key] = arr
        elif isinstance(sample, list):
            dim = len(sample)
            try:  # fast path: every sample a list of dim numbers, no nulls
                fast: FloatArray = np.array(vals, dtype=np.float64)
                if fast.ndim == 2 and fast.shape[0] == k_count and fast.shape[1] == dim:
                    out[key] = fast
                    continue
            except (TypeError, ValueError):
                pass
            arr = np.full((k_count, dim), np.nan)
            for i, v in enumerate(vals):
                if v is None:
                    continue
                if not isinstance(v, list) or len(v) != dim:
                    raise RecordingError(
                        f"{where}: field {key!r} sample {i}: expected a list of {dim} numbers, got {v!r}"
                    )
                try:
                    arr[i] = [np.nan if e is None else float(e) for e in v]
                except (TypeError, ValueError):
                    raise RecordingError(
                        f"{where}: field {key!r} sample {i}: expected numbers or null, got {v!r}"
                    ) from None
            out[key] = arr
        # strings and nested objects are not series; they are skipped.
    return out


def _series(topic: str, raw: _Raw) -> TopicSeries:
    return TopicSeries(
        topic=topic,
        log_time_ns=np.asarray(raw.log, dtype=np.int64),
        publish_time_ns=np.asarray(raw.pub, dtype=np.int64),
        fields=_numeric_fields(topic, raw.msgs, set()),
    )


def _agent(topic: str, agent_id: int, raw: _Raw) -> AgentSeries:
    roles = {m.get("role") for m in raw.msgs}
    if len(roles) != 1 or not roles <= {"leader", "follower"}:
        raise RecordingError(
            f"{topic}: expected one role 'leader' or 'follower', found {sorted(map(str, roles))}"
        )
    role: Literal["leader", "follower"] = "leader" if roles == {"leader"} else "follower"
    t = np.asarray(
        [float(m["t"]) if isinstance(m.get("t"), int | float) else np.nan for m in raw.msgs], dtype=np.float64
    )
    order = np.argsort(t, kind="stable")
    seq = np.asarray([int(m.get("seq", -1)) for m in raw.msgs], dtype=np.int64)
    fields = _numeric_fields(topic, raw.msgs, {"id", "role", "seq", "t"})
    return AgentSeries(
        id=agent_id,
        role=role,
        t=t[order],
        seq=seq[order],
        log_time_ns=np.asarray(raw.log, dtype=np.int64)[order],
        publish_time_ns=np.asarray(raw.pub, dtype=np.int64)[order],
        fields={k: v[order] for k, v in fields.items()},
    )


def _file_size(f: IO[bytes]) -> int:
    try:
        return os.fstat(f.fileno()).st_size
    except (OSError, ValueError):
        return 0


@dataclass
class _FileRead:
    raw: dict[str, _Raw]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    problems: list[str]
    complete: bool
    # messages of other encodings (the Foxglove scene): (log, publish, topic, data), and every
    # channel's (schema name, schema encoding, schema data, message encoding) by topic: what recover
    # needs to write them again
    other: list[tuple[int, int, str, bytes]] = field(default_factory=list)
    channel_info: dict[str, tuple[str, str, bytes, str]] = field(default_factory=dict)


def _parts(p: Path) -> list[tuple[int, Path]]:
    """(k, file) of every ``<stem>.part<k><suffix>`` beside p, in order of k."""
    found: list[tuple[int, Path]] = []
    for q in p.parent.glob(f"{p.stem}.part*{p.suffix}"):
        k = q.name[len(p.stem) + 5 : len(q.name) - len(p.suffix)]
        if k.isdigit():
            found.append((int(k), q))
    return sorted(found)


def part_paths(path: str | Path) -> list[Path]:
    """The further files of a run recorded by restarted recorders: ``<stem>.part<k><suffix>`` beside
    it, in order of k."""
    return [q for _, q in _parts(Path(path))]


def next_part_path(path: str | Path) -> tuple[Path, int]:
    """Where a recorder started on ``path`` writes: path itself when it holds nothing yet, else the
    next free part (a restarted recorder never overwrites what an earlier one kept)."""
    p = Path(path)
    if not p.exists() or (p.is_file() and p.stat().st_size == 0):
        return p, 0
    k = 1 + max((k for k, _ in _parts(p)), default=0)
    return p.with_name(f"{p.stem}.part{k}{p.suffix}"), k


def clear_run(path: str | Path) -> list[Path]:
    """Remove the recording of an earlier run at ``path`` (the file and its parts) before a new run
    is launched there: a recorder keeps what it finds and writes the next part, and read_run
    merges the parts, so a second run on the same --out was reported together with the first.
    Returns what was removed; RecordingError naming the file that could not be."""
    p = Path(path)
    gone: list[Path] = []
    for q in [p, *part_paths(p)]:
        try:
            if q.is_file():
                q.unlink()
                gone.append(q)
        except OSError as e:
            raise RecordingError(f"run file {q}: an earlier run's recording that a new run on this path replaces; "
                                 f"expected to remove it, got: {e.strerror or e}") from e
    return gone


def _read_file(p: Path, progress: bool | None) -> _FileRead:
    """Every record of one MCAP file; every complete chunk of a truncated one."""
    try:
        f = open(p, "rb")  # noqa: SIM115 - closed below
    except OSError as e:
        raise RecordingError(f"run file {p}: expected a readable MCAP file, got: {e.strerror or e} (errno {e.errno})") from e
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, bytes] = {}
    raw: dict[str, _Raw] = {}
    other: list[tuple[int, int, str, bytes]] = []
    channel_info: dict[str, tuple[str, str, bytes, str]] = {}
    problems: list[str] = []
    header_seen = False
    complete = False
    n_messages = 0

    def handle(rec: object) -> None:
        nonlocal n_messages
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Message):
            ch = channels.get(rec.channel_id)
            if ch is None:
                raise RecordingError(
                    f"run file {p}: message on channel {rec.channel_id}, which has no channel record"
                )
            if ch.topic not in channel_info:
                sc = schemas.get(ch.schema_id)
                channel_info[ch.topic] = (sc.name, sc.encoding, sc.data, ch.message_encoding) if sc else (
                    "", "", b"", ch.message_encoding)
            if ch.message_encoding != MESSAGE_ENCODING:
                other.append((rec.log_time, rec.publish_time, ch.topic, rec.data))
                return
            try:
                msg = orjson.loads(rec.data)  # orjson.JSONDecodeError is a ValueError
            except (ValueError, UnicodeDecodeError) as e:
                raise RecordingError(
                    f"run file {p}: topic {ch.topic}: expected a JSON message, got: {e}"
                ) from e
            if not isinstance(msg, dict):
                raise RecordingError(
                    f"run file {p}: topic {ch.topic}: expected a JSON object, got {type(msg).__name__}"
                )
            r = raw.setdefault(ch.topic, _Raw())
            r.msgs.append(msg)
            r.log.append(rec.log_time)
            r.pub.append(rec.publish_time)
            n_messages += 1
        elif isinstance(rec, Metadata):
            metadata[rec.name] = dict(rec.metadata)
        elif isinstance(rec, Attachment):
            attachments[rec.name] = rec.data

    with f, Progress(_file_size(f), f"reading {p.name}", enabled=progress) as bar:
        reader = StreamReader(f, emit_chunks=True, record_size_limit=2**31)
        try:
            for rec in reader.records:
                if isinstance(rec, Header):
                    header_seen = True
                elif isinstance(rec, Chunk):
                    for inner in breakup_chunk(rec, validate_crc=True):
                        handle(inner)
                    bar.set(f.tell())
                elif isinstance(rec, Footer):
                    complete = True
                else:
                    handle(rec)
        except RecordingError:
            raise
        except Exception as e:  # truncation shows as EndOfFile, struct.error, zstd or CRC errors
            if not header_seen:
                raise RecordingError(
                    f"run file {p}: expected an MCAP file, got {type(e).__name__}: {e or 'unreadable start'}"
                ) from e
            problems.append(
                f"file ends early or is corrupt after {n_messages} messages "
                f"({'after the footer' if complete else 'no footer'}): {type(e).__name__}: {e}"
            )
            complete = False

    return _FileRead(raw, metadata, attachments, problems, complete, other, channel_info)


def _manifest_of(p: Path, fr: _FileRead) -> dict[str, Any]:
    manifest_json: str | None = None
    if MANIFEST_METADATA in fr.metadata and "json" in fr.metadata[MANIFEST_METADATA]:
        manifest_json = fr.metadata[MANIFEST_METADATA]["json"]
    elif MANIFEST_ATTACHMENT in fr.attachments:
        manifest_json = fr.attachments[MANIFEST_ATTACHMENT].decode("utf-8", errors="replace")
    if manifest_json is None:
        raise RecordingError(
            f"run file {p}: expected metadata {MANIFEST_METADATA!r} or attachment {MANIFEST_ATTACHMENT!r}, "
            f"found neither" + (f" ({fr.problems[0]})" if fr.problems else "")
        )
    try:
        manifest = json.loads(manifest_json)
    except ValueError as e:
        raise RecordingError(f"run file {p}: manifest: expected JSON, got: {e}") from e
    if not isinstance(manifest, dict):
        raise RecordingError(f"run file {p}: manifest: expected a JSON object, got {type(manifest).__name__}")

    return manifest


def read_run(path: str | Path, *, progress: bool | None = None, parts: bool = True) -> RunData:
    """Read a run file. Recovers every complete chunk of a truncated file (``truncated=True``).

    ``parts``: also read the files restarted recorders wrote for the same run (:func:`part_paths`)
    and merge their messages in. ``progress``: show a stderr progress bar over the file's bytes
    (None: see :mod:`tvf_mesh.runfile.progress`).

    Raises RecordingError naming the file when it cannot be opened, is not MCAP, has no manifest,
    or holds messages that are not valid tvf JSON.
    """
    p = Path(path)
    fr = _read_file(p, progress)
    raw, metadata, problems, complete = fr.raw, fr.metadata, fr.problems, fr.complete
    extra = part_paths(p) if parts else []
    for q in extra:
        more = _read_file(q, progress)
        for topic, r in more.raw.items():
            into = raw.setdefault(topic, _Raw())
            into.msgs.extend(r.msgs)
            into.log.extend(r.log)
            into.pub.extend(r.pub)
        problems.extend(f"{q.name}: {x}" for x in more.problems)
        complete = complete and more.complete
        for name, md in more.metadata.items():
            if name != MANIFEST_METADATA:
                metadata.setdefault(f"{name}@{q.name}", md)

    manifest = _manifest_of(p, fr)

    swarm = manifest.get("swarm")
    agents: dict[int, AgentSeries] = {}
    observers: dict[int, TopicSeries] = {}
    links: dict[tuple[int, int], TopicSeries] = {}
    stats: dict[int, list[dict[str, Any]]] = {}
    recorder: list[dict[str, Any]] = []
    for topic, r in raw.items():
        info = parse_topic(topic)
        if info is None or (isinstance(swarm, str) and info.swarm != swarm):
            continue
        if info.kind == "telemetry":
            agents[info.agent_id] = _agent(topic, info.agent_id, r)
        elif info.kind == "obs":
            observers[info.agent_id] = _series(topic, r)
        elif info.kind == "stats":
            # (incarnation, seq): a restarted agent counts seq from 0 again
            stats[info.agent_id] = sorted(r.msgs, key=lambda m: (int(m.get("inc", 0)), int(m.get("seq", -1))))
        elif info.kind == "recorder":
            recorder = sorted(({**m, "log_time_ns": lt} for m, lt in zip(r.msgs, r.log, strict=True)),
                              key=lambda m: int(m["log_time_ns"]))
        elif info.src is not None:
            links[(info.agent_id, info.src)] = _series(topic, r)
    return RunData(
        path=p,
        manifest=manifest,
        agents=dict(sorted(agents.items())),
        counts={k: len(v.msgs) for k, v in raw.items()},
        observers=observers,
        links=links,
        metadata=metadata,
        stats=dict(sorted(stats.items())),
        truncated=not complete,
        problems=tuple(problems),
        parts=tuple(extra),
        recorder=recorder,
    )


_SCHEMA_OF_KIND = {"telemetry": "tvf.Telemetry", "obs": "tvf.Observer", "stats": "tvf.Stats", "link": "tvf.Link",
                   "recorder": "tvf.RecorderStats"}


def recover(path: str | Path, out: str | Path) -> dict[str, Any]:
    """Rewrite a run (its file, truncated or not, and every part restarted recorders wrote) as one
    finished file at ``out``: every recovered message in log-time order, the first file's manifest,
    every metadata record. Returns what was recovered, per file."""
    p, o = Path(path), Path(out)
    if o.resolve() == p.resolve() or any(o.resolve() == q.resolve() for q in part_paths(p)):
        raise RecordingError(f"tvf recover --out {o}: expected a new file, got one of the run's own files")
    files = [p, *part_paths(p)]
    reads = [_read_file(q, None) for q in files]
    man = _manifest_of(p, reads[0])
    rows: list[tuple[int, int, str, dict[str, Any] | bytes]] = []
    info_of: dict[str, tuple[str, str, bytes, str]] = {}
    for fr in reads:
        for topic, r in fr.raw.items():
            rows.extend(zip(r.log, r.pub, [topic] * len(r.msgs), r.msgs, strict=True))
        rows.extend(fr.other)
        info_of.update(fr.channel_info)
    rows.sort(key=lambda x: x[0])
    written = 0
    with RunWriter(o, {**man, "recovered_from": [q.name for q in files]}) as w:
        for log_ns, pub_ns, topic, msg in rows:
            info = parse_topic(topic)
            if info is not None and isinstance(msg, dict):
                w.write(topic, _SCHEMA_OF_KIND[info.kind], msg, log_ns, pub_ns)
            else:  # the scene's channels (protobuf, and the formation's JSON) as they were
                name, enc, sdata, menc = info_of[topic]
                data = msg if isinstance(msg, bytes) else encode_message(msg, topic)[0]
                w.write_encoded(topic, name, enc, sdata, menc, data, log_ns, pub_ns)
            written += 1
        for q, fr in zip(files, reads, strict=True):
            for name, md in fr.metadata.items():
                if name != MANIFEST_METADATA and "json" in md:
                    w.write_metadata(name if q == p else f"{name}@{q.name}", json.loads(md["json"]))
    return {"out": str(o), "messages": written, "files": [
        {"file": str(q), "messages": sum(len(r.msgs) for r in fr.raw.values()) + len(fr.other), "complete": fr.complete,
         "problems": fr.problems} for q, fr in zip(files, reads, strict=True)]}


__all__ = [
    "FORMAT",
    "MANIFEST_ATTACHMENT",
    "MANIFEST_METADATA",
    "RECORDER_LAG_BOUND_S",
    "SCHEMAS",
    "AgentSeries",
    "RunData",
    "RunWriter",
    "TopicInfo",
    "TopicSeries",
    "clear_run",
    "encode_message",
    "link_topic",
    "next_part_path",
    "observer_topic",
    "parse_topic",
    "part_paths",
    "read_run",
    "recorder_topic",
    "recover",
    "stats_topic",
    "telemetry_topic",
]
