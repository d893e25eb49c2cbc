"""MCAP run files: records (schemas, topics, JSON encoding), a writer and a reader, kept apart.

Layout of a run file (one per simulation or networked run):

* metadata ``tvf.manifest`` = ``{"json": <manifest as JSON>}``, and the same JSON as the attachment
  ``manifest.json`` (so ``mcap`` CLI users and Foxglove both find it);
* JSON messages (message encoding ``json``) with ``jsonschema`` schemas, so Foxglove can plot every
  field: ``tvf.Telemetry`` on ``tvf/<swarm>/telemetry/<id>``, ``tvf.Observer`` on
  ``tvf/<swarm>/obs/<id>``, ``tvf.Link`` on ``tvf/<swarm>/link/<dst>/<src>``.

Non-finite floats are not JSON: the writer encodes NaN/±Inf as ``null`` and counts them
(:attr:`RunWriter.nonfinite_count`); the reader turns ``null`` in numeric fields back into NaN.

The writer finishes the chunk in progress and flushes the file at least once per ``flush_interval_s``
(checked on every write, by wall clock, and on :meth:`RunWriter.flush`), so a killed writer loses at
most the last interval. The reader scans the file linearly and recovers every complete chunk of a
truncated file (:attr:`RunData.truncated` tells, :attr:`RunData.problems` says what was wrong).
"""

from __future__ import annotations

import json
import math
import os
import re
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Literal, cast

import numpy as np
from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer
from numpy.typing import NDArray

from tvf_mesh.errors import RecordingError
from tvf_mesh.progress import Progress

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

FORMAT = "tvf_mesh.run/1"
MANIFEST_METADATA = "tvf.manifest"
MANIFEST_ATTACHMENT = "manifest.json"
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"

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
}

_SEGMENT = re.compile(r"^[A-Za-z0-9_\-.]+$")
_TOPIC = re.compile(
    r"^tvf/(?P<swarm>[^/]+)/(?:(?P<kind>telemetry|obs|stats)/(?P<id>-?\d+)|link/(?P<dst>-?\d+)/(?P<src>-?\d+))$"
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


def link_topic(swarm: str, dst: int, src: int) -> str:
    """``tvf/<swarm>/link/<dst>/<src>`` (statistics of what dst receives from src)."""
    return f"tvf/{_check_swarm(swarm)}/link/{_check_id('dst', dst)}/{_check_id('src', src)}"


@dataclass(frozen=True)
class TopicInfo:
    """A parsed tvf topic: kind is "telemetry", "obs", "stats" or "link"; ids are ints."""

    swarm: str
    kind: Literal["telemetry", "obs", "stats", "link"]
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


def encode_message(msg: Mapping[str, Any], where: str = "message") -> tuple[bytes, int]:
    """JSON bytes of msg and the number of non-finite floats encoded as null."""
    counter = [0]
    plain = _jsonable(msg, where, counter)
    return json.dumps(plain, allow_nan=False, separators=(",", ":")).encode(), counter[0]


# ----------------------------------------------------------------------------------------------
# Writer
# ----------------------------------------------------------------------------------------------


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
        self._flush_interval_s = float(flush_interval_s)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._closed = False
        self.nonfinite_count = 0
        """Number of NaN/±Inf values encoded as null so far."""
        self.message_count = 0
        self.counts: dict[str, int] = {}
        """Messages written per topic."""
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
        if self._closed:
            raise RecordingError(f"run file {self.path}: expected an open writer, got write() after close()")
        if not isinstance(msg, Mapping):
            raise RecordingError(f"{topic}: expected a dict message, got {type(msg).__name__}")
        log_ns, pub_ns = int(log_time_ns), int(publish_time_ns)
        if log_ns < 0 or pub_ns < 0:
            raise RecordingError(
                f"{topic}: expected non-negative log/publish times (ns), got {log_ns}, {pub_ns}"
            )
        data, nbad = encode_message(msg, topic)
        cid = self._channel(topic, schema_name)
        seq = msg.get("seq")
        if isinstance(seq, int | np.integer) and not isinstance(seq, bool):
            sequence = int(seq) & 0xFFFFFFFF
        else:
            sequence = self._seq.get(topic, 0) & 0xFFFFFFFF
        self._seq[topic] = self._seq.get(topic, 0) + 1
        try:
            self._writer.add_message(
                channel_id=cid, log_time=log_ns, data=data, publish_time=pub_ns, sequence=sequence
            )
        except OSError as e:
            raise RecordingError(f"cannot write run file {self.path}: {e}") from e
        self.nonfinite_count += nbad
        self.message_count += 1
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if time.monotonic() - self._last_flush >= self._flush_interval_s:
            self.flush()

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
            if ch.message_encoding != MESSAGE_ENCODING:
                return
            try:
                msg = json.loads(rec.data)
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

    return _FileRead(raw, metadata, attachments, problems, complete)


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
    (None: see :mod:`tvf_mesh.progress`).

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
    )


_SCHEMA_OF_KIND = {"telemetry": "tvf.Telemetry", "obs": "tvf.Observer", "stats": "tvf.Stats", "link": "tvf.Link"}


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
    rows: list[tuple[int, int, str, dict[str, Any]]] = []
    for fr in reads:
        for topic, r in fr.raw.items():
            rows.extend(zip(r.log, r.pub, [topic] * len(r.msgs), r.msgs, strict=True))
    rows.sort(key=lambda x: x[0])
    written = 0
    with RunWriter(o, {**man, "recovered_from": [q.name for q in files]}) as w:
        for log_ns, pub_ns, topic, msg in rows:
            info = parse_topic(topic)
            if info is None:
                continue
            w.write(topic, _SCHEMA_OF_KIND[info.kind], msg, log_ns, pub_ns)
            written += 1
        for q, fr in zip(files, reads, strict=True):
            for name, md in fr.metadata.items():
                if name != MANIFEST_METADATA and "json" in md:
                    w.write_metadata(name if q == p else f"{name}@{q.name}", json.loads(md["json"]))
    return {"out": str(o), "messages": written, "files": [
        {"file": str(q), "messages": sum(len(r.msgs) for r in fr.raw.values()), "complete": fr.complete,
         "problems": fr.problems} for q, fr in zip(files, reads, strict=True)]}


__all__ = [
    "FORMAT",
    "MANIFEST_ATTACHMENT",
    "MANIFEST_METADATA",
    "SCHEMAS",
    "AgentSeries",
    "RunData",
    "RunWriter",
    "TopicInfo",
    "TopicSeries",
    "encode_message",
    "link_topic",
    "next_part_path",
    "observer_topic",
    "parse_topic",
    "part_paths",
    "read_run",
    "recover",
    "stats_topic",
    "telemetry_topic",
]
