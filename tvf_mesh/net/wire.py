"""Versioned msgpack wire format, validated strictly on both ends.

Every message is a msgpack map with str keys and exactly these fields (no more, no fewer)::

    ver      int    WIRE_VERSION
    kind     str    "obs" | "tel" | "stats" | "epoch"
    id       int    sender id >= 0
    inc      int    the sender's incarnation, 0 <= inc < 2**63: its wall clock [ns] when the process
                    started, so a restarted sender comes back with a larger one
    seq      int    0 <= seq < 2**53, strictly increasing per (kind, sender, inc); (inc, seq) strictly
                    increasing per (kind, sender)
    t        float  swarm time of the sample [s], finite, |t| <= 1e9
    sent_ns  int    sender's wall clock at send [ns], 0 <= sent_ns < 2**63
    w, v     list   ("obs" only) n finite floats each, |x| <= 1e12
    body     map    ("tel", "stats", "epoch") JSON-like: str keys (<= 64 chars); values int, float
                    (finite, |x| <= 1e15), bool, None, str (<= 256 chars), lists of those scalars
                    (<= 4096 items) or maps of the same (the body is depth 1, at most depth 4);
                    "epoch" bodies carry "epoch_ns": int in [0, 2**63)

An observer log (``tvf/<swarm>/obslog/<id>``, for the recorder) is a msgpack array of at most
MAX_OBS_LOG byte strings, each one "obs" message exactly as it was put on ``obs/<id>``
(:func:`encode_obs_log`, :meth:`Decoder.decode_log`).

Payloads above MAX_MESSAGE_BYTES are refused before unpacking. bool is never accepted as a number;
ints are accepted (and converted) where floats are expected.

Decoding never raises anything but :class:`Rejection` for a bytes payload; its ``reason`` is one of
:data:`REASONS`. :func:`decode` checks structure only; :class:`Decoder` (one per receiving agent) also
checks the key the message arrived on, the sender and the sequence order: a larger incarnation starts a
new sequence (the sender restarted), a smaller one is a replay. Encoders run the same checks,
so nothing the decoder would reject is ever put on the wire.
"""

from __future__ import annotations

import contextlib
import logging
import math
import operator
import struct
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Final, NoReturn, cast

import msgpack
import numpy as np
from numpy.typing import ArrayLike, NDArray

from tvf_mesh.errors import TopologyError, WireError
from tvf_mesh.net.keys import SwarmKeys

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

WIRE_VERSION: Final = 2  # 2: the "inc" (incarnation) header field
MAX_MESSAGE_BYTES: Final = 1 << 20
KINDS: Final = ("obs", "tel", "stats", "epoch")
# observer samples per observer-log message at most (one is sent every few ticks: ~4 at 200 Hz)
MAX_OBS_LOG: Final = 1024
REASONS: Final = (
    "oversize",
    "msgpack",
    "not_a_map",
    "version",
    "kind",
    "missing_field",
    "unknown_field",
    "type",
    "length",
    "non_finite",
    "out_of_range",
    "unknown_sender",
    "wrong_key",
    "replayed",
)

SEQ_LIMIT: Final = 1 << 53  # exact in a float64, so JSON/JS consumers of recorded seqs stay exact
SENT_NS_LIMIT: Final = 1 << 63
MAX_ABS_T: Final = 1e9
MAX_ABS_OBS: Final = 1e12
MAX_ABS_BODY_FLOAT: Final = 1e15
MAX_BODY_KEY_CHARS: Final = 64
MAX_BODY_STR_CHARS: Final = 256
MAX_BODY_LIST_ITEMS: Final = 4096
MAX_BODY_DEPTH: Final = 4  # the body itself is depth 1
LOG_INTERVAL_S: Final = 5.0

# msgpack's integer range: anything outside cannot be packed.
_INT_MIN: Final = -(1 << 63)
_INT_MAX: Final = (1 << 64) - 1

_HEADER: Final = ("ver", "kind", "id", "inc", "seq", "t", "sent_ns")
_FIELDS: Final[dict[str, frozenset[str]]] = {
    "obs": frozenset((*_HEADER, "w", "v")),
    "tel": frozenset((*_HEADER, "body")),
    "stats": frozenset((*_HEADER, "body")),
    "epoch": frozenset((*_HEADER, "body")),
}
_EXPECTED: Final = {  # what each field holds, for missing_field messages
    "id": "a non-negative int",
    "inc": "an int in [0, 2**63)",
    "seq": "an int in [0, 2**53)",
    "t": "a finite float",
    "sent_ns": "an int in [0, 2**63)",
    "w": "a list of finite floats",
    "v": "a list of finite floats",
    "body": "a map",
}
_NUMBER_TYPES: Final = frozenset((float, int))  # exact types: bool is excluded on purpose
_MISSING: Final = object()


class Rejection(WireError):
    """A message the decoder refuses. ``reason`` is a short code from :data:`REASONS`."""

    def __init__(self, reason: str, detail: str, *, kind: str | None = None, key: str | None = None) -> None:
        if reason not in REASONS:
            raise ValueError(f"Rejection reason: expected one of {REASONS}, got {reason!r}")
        where = f"{kind} message" if kind is not None else "message"
        if key is not None:
            where = f"{kind or 'message'} from key {key}"
        super().__init__(f"{where}: {detail}")
        self.reason = reason
        self.detail = detail
        self.kind = kind
        self.key = key

    def __reduce__(self) -> tuple[Any, ...]:
        # The keyword-only arguments would be lost by the default Exception pickling.
        return (_rebuild_rejection, (self.reason, self.detail, self.kind, self.key))


def _rebuild_rejection(reason: str, detail: str, kind: str | None, key: str | None) -> Rejection:
    return Rejection(reason, detail, kind=kind, key=key)


@dataclass(frozen=True, slots=True, eq=False)
class ObserverMsg:
    sender: int
    seq: int
    t: float
    sent_ns: int
    # float64 (2n,), read-only: w, then v, as the receiver's compiled step takes them (one copy
    # into its row); w and v are views made when asked for, not on the receivers' hot path
    wv: FloatArray
    inc: int = 0

    @classmethod
    def of(cls, sender: int, seq: int, t: float, sent_ns: int, w: FloatArray, v: FloatArray,
           inc: int = 0) -> ObserverMsg:
        """The message of w and v (n each)."""
        wv = np.concatenate([np.asarray(w, dtype=np.float64), np.asarray(v, dtype=np.float64)])
        wv.setflags(write=False)
        return cls(sender, seq, t, sent_ns, wv, inc)

    @property
    def w(self) -> FloatArray:
        return self.wv[: self.wv.shape[0] // 2]

    @property
    def v(self) -> FloatArray:
        return self.wv[self.wv.shape[0] // 2:]

    # The generated __eq__ would compare arrays with == and raise on their truth value. (Defining
    # __eq__ makes the class unhashable, like its arrays.)
    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ObserverMsg):
            return NotImplemented
        head = (self.sender, self.inc, self.seq, self.t, self.sent_ns)
        return head == (other.sender, other.inc, other.seq, other.t, other.sent_ns) and np.array_equal(self.wv, other.wv)


@dataclass(frozen=True, slots=True)
class RecordMsg:
    kind: str  # "tel" | "stats" | "epoch"
    sender: int
    seq: int
    t: float
    sent_ns: int
    body: dict[str, Any]
    inc: int = 0


# ----------------------------------------------------------------------------------------------
# Checks shared by encoders and decoders (they raise bare Rejections; callers add kind and key)
# ----------------------------------------------------------------------------------------------


def _got(x: object) -> str:
    """What was found, short enough for a log line (repr escapes control characters)."""
    tx = type(x)
    if x is None or tx in (bool, int, float):
        return f"{tx.__name__} {x!r}"
    if tx is str or tx is bytes:
        r = repr(x)
        return f"{tx.__name__} {r if len(r) <= 40 else r[:37] + '...'}"
    if isinstance(x, list | dict):
        return f"{tx.__name__} of {len(x)} items"
    return tx.__name__


def _int_field(m: dict[str, Any], name: str, limit: int) -> int:
    """An int in [0, limit); limit is a power of two (printed as such)."""
    x = m[name]
    if type(x) is not int:
        raise Rejection("type", f"field {name!r}: expected an int in [0, 2**{limit.bit_length() - 1}), got {_got(x)}")
    if not 0 <= x < limit:
        raise Rejection("out_of_range", f"field {name!r}: expected an int in [0, 2**{limit.bit_length() - 1}), got {x}")
    return x


def _check_header(m: dict[str, Any]) -> tuple[int, int, int, float, int]:
    sender = m["id"]
    if type(sender) is not int:
        raise Rejection("type", f"field 'id': expected a non-negative int, got {_got(sender)}")
    if not 0 <= sender <= _INT_MAX:  # the upper bound only matters on encode: msgpack cannot carry more
        raise Rejection("out_of_range", f"field 'id': expected a non-negative int, got {sender}")
    inc = _int_field(m, "inc", SENT_NS_LIMIT)
    seq = _int_field(m, "seq", SEQ_LIMIT)
    t = m["t"]
    tt = type(t)
    if tt is int:
        t = float(t)  # msgpack senders may pack whole floats as ints
    elif tt is not float:
        raise Rejection("type", f"field 't': expected a finite float, got {_got(t)}")
    elif not math.isfinite(t):
        raise Rejection("non_finite", f"field 't': expected a finite float, got {t!r}")
    if not abs(t) <= MAX_ABS_T:
        raise Rejection("out_of_range", f"field 't': expected |t| <= {MAX_ABS_T:g}, got {t!r}")
    sent_ns = _int_field(m, "sent_ns", SENT_NS_LIMIT)
    return sender, inc, seq, t, sent_ns


def _check_vectors(m: dict[str, Any], n: int) -> tuple[FloatArray, FloatArray]:
    w = m["w"]
    v = m["v"]
    if type(w) is not list or type(v) is not list or len(w) != n or len(v) != n:
        for name, x in (("w", w), ("v", v)):
            if type(x) is not list:
                raise Rejection("type", f"field {name!r}: expected {n} finite floats, got {_got(x)}")
            if len(x) != n:
                raise Rejection("length", f"field {name!r}: expected {n} finite floats, got {len(x)} items")
    both = w + v
    # Exact types first: np.array would silently turn bools into 1.0, None into nan and numeric
    # strings into numbers.
    if not _NUMBER_TYPES.issuperset(map(type, both)):
        for i, xi in enumerate(both):
            if type(xi) not in _NUMBER_TYPES:
                name, j = ("w", i) if i < n else ("v", i - n)
                raise Rejection("type", f"field {name!r}[{j}]: expected a finite float, got {_got(xi)}")
    # Value checks in plain python: for small n three builtins beat numpy's per-call overhead
    # (~0.7 us against ~2.5 us for isfinite/abs/max). A nan or inf anywhere makes the sum non-finite,
    # and in-range values cannot overflow it, so the exact search runs only for bad vectors.
    if both and not (math.isfinite(sum(both)) and max(both) <= MAX_ABS_OBS and min(both) >= -MAX_ABS_OBS):
        _value_error(both, n)
    arr = np.array(both, dtype=np.float64)
    arr.setflags(write=False)  # w and v are read-only views of one array: one allocation
    return arr[:n], arr[n:]


def _value_error(both: list[float], n: int) -> None:
    for i, xi in enumerate(both):
        name, j = ("w", i) if i < n else ("v", i - n)
        if not math.isfinite(xi):
            raise Rejection("non_finite", f"field {name!r}[{j}]: expected a finite float, got {xi!r}")
        if not abs(xi) <= MAX_ABS_OBS:
            raise Rejection("out_of_range", f"field {name!r}[{j}]: expected |x| <= {MAX_ABS_OBS:g}, got {xi!r}")


def _check_scalar(x: object, path: str) -> None:
    if type(x) is float:
        if not math.isfinite(x):
            raise Rejection("non_finite", f"field {path!r}: expected a finite float, got {x!r}")
        if not abs(x) <= MAX_ABS_BODY_FLOAT:
            raise Rejection("out_of_range", f"field {path!r}: expected |x| <= {MAX_ABS_BODY_FLOAT:g}, got {x!r}")
    elif type(x) is str:
        if len(x) > MAX_BODY_STR_CHARS:
            raise Rejection("length", f"field {path!r}: expected at most {MAX_BODY_STR_CHARS} chars, got {len(x)}")
    elif type(x) is int:
        # Always true for decoded ints; catches unpackable ints on encode.
        if not _INT_MIN <= x <= _INT_MAX:
            raise Rejection("out_of_range", f"field {path!r}: expected an int in [-2**63, 2**64), got {x}")
    elif x is not None and type(x) is not bool:
        raise Rejection("type", f"field {path!r}: expected int, float, bool, None or str, got {_got(x)}")


def _check_map(d: dict[Any, Any], path: str, depth: int) -> None:
    """JSON-like map: str keys; scalars, lists of scalars, or maps nested up to MAX_BODY_DEPTH."""
    for k, x in d.items():
        if type(k) is not str:
            raise Rejection("type", f"field {path!r}: expected str keys, got {_got(k)}")
        if len(k) > MAX_BODY_KEY_CHARS:
            raise Rejection("length", f"field {path!r}: expected keys of at most {MAX_BODY_KEY_CHARS} chars, got {_got(k)}")
        tx = type(x)
        if tx is float:  # the common cases first, without building the field's path
            if math.isfinite(x) and -MAX_ABS_BODY_FLOAT <= x <= MAX_ABS_BODY_FLOAT:
                continue
        elif tx is list:
            # a list of numbers, every one finite and within both ranges: no per-item call (a nan
            # or inf anywhere makes the sum non-finite; anything else takes the exact path below)
            if (len(x) <= MAX_BODY_LIST_ITEMS and _NUMBER_TYPES.issuperset(map(type, x))
                    and (not x or (math.isfinite(sum(x)) and max(x) <= MAX_ABS_BODY_FLOAT
                                   and min(x) >= -MAX_ABS_BODY_FLOAT))):
                continue
        elif (tx is int or tx is bool or x is None) and (tx is not int or _INT_MIN <= x <= _INT_MAX):
            continue
        p = f"{path}.{k}"
        if tx is dict:
            if depth >= MAX_BODY_DEPTH:
                raise Rejection("type", f"field {p!r}: expected a scalar or list (maps nest at most {MAX_BODY_DEPTH} deep), got dict")
            _check_map(x, p, depth + 1)
        elif tx is list:
            if len(x) > MAX_BODY_LIST_ITEMS:
                raise Rejection("length", f"field {p!r}: expected at most {MAX_BODY_LIST_ITEMS} items, got {len(x)}")
            for i, xi in enumerate(x):
                if type(xi) is list or type(xi) is dict:
                    raise Rejection("type", f"field {f'{p}[{i}]'!r}: expected int, float, bool, None or str, got {_got(xi)}")
                _check_scalar(xi, f"{p}[{i}]")
        else:
            _check_scalar(x, p)


def _check_body(m: dict[str, Any], kind: str) -> dict[str, Any]:
    body = m["body"]
    if type(body) is not dict:
        raise Rejection("type", f"field 'body': expected a map, got {_got(body)}")
    _check_map(body, "body", 1)
    if kind == "epoch":
        if "epoch_ns" not in body:
            raise Rejection("missing_field", "field 'body.epoch_ns': expected an int in [0, 2**63), got nothing")
        epoch_ns = body["epoch_ns"]
        if type(epoch_ns) is not int:
            raise Rejection("type", f"field 'body.epoch_ns': expected an int in [0, 2**63), got {_got(epoch_ns)}")
        if not 0 <= epoch_ns < SENT_NS_LIMIT:
            raise Rejection("out_of_range", f"field 'body.epoch_ns': expected an int in [0, 2**63), got {epoch_ns}")
    return body


def _field_set_error(m: dict[Any, Any]) -> NoReturn:
    """Explain why m's keys are not exactly the fields of its kind (slow path, never returns)."""
    ver = m.get("ver", _MISSING)
    # A different version may have any layout: say so before complaining about fields.
    if ver is not _MISSING and (type(ver) is not int or ver != WIRE_VERSION):
        raise Rejection("version", f"field 'ver': expected {WIRE_VERSION}, got {_got(ver)}")
    for k in m:
        if type(k) is not str:
            raise Rejection("type", f"map key: expected str, got {_got(k)}")
    if ver is _MISSING:
        raise Rejection("missing_field", f"field 'ver': expected {WIRE_VERSION}, got nothing")
    kind = m.get("kind", _MISSING)
    if kind is _MISSING:
        raise Rejection("missing_field", f"field 'kind': expected one of {', '.join(KINDS)}, got nothing")
    if type(kind) is not str:
        raise Rejection("type", f"field 'kind': expected one of {', '.join(KINDS)}, got {_got(kind)}")
    if kind not in _FIELDS:
        raise Rejection("kind", f"field 'kind': expected one of {', '.join(KINDS)}, got {_got(kind)}")
    fields = _FIELDS[kind]
    unknown = sorted(set(m) - fields)
    if unknown:
        raise Rejection(
            "unknown_field",
            f"expected fields {', '.join(sorted(fields))}, got unknown field(s) {', '.join(map(repr, unknown))}",
        )
    missing = [f for f in (*_HEADER, "w", "v", "body") if f in fields and f not in m]
    raise Rejection("missing_field", f"field {missing[0]!r}: expected {_EXPECTED[missing[0]]}, got nothing")


def _unpack(payload: bytes) -> object:
    if type(payload) is not bytes:
        try:
            size = memoryview(payload).nbytes
        except TypeError:
            raise Rejection("type", f"payload: expected bytes, got {type(payload).__name__}") from None
    else:
        size = len(payload)
    if size > MAX_MESSAGE_BYTES:
        raise Rejection("oversize", f"payload: expected at most {MAX_MESSAGE_BYTES} bytes, got {size}")
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
    except ValueError as e:
        # strict_map_key refuses non-str/bytes keys while unpacking (it keeps hash-flooding with
        # int keys out); report those as the type error they are.
        text = str(e)
        if text.endswith(" is not allowed for map key when strict_map_key=True"):
            raise Rejection("type", f"map key: expected str, got {text.split(' ', 1)[0]}") from None
        raise Rejection("msgpack", f"payload: expected one msgpack value, got {type(e).__name__}: {e}") from None
    except Exception as e:
        # Whatever else msgpack raises on garbage (FormatError, StackError, OverflowError, ...):
        # decoding must raise Rejection only.
        raise Rejection("msgpack", f"payload: expected one msgpack value, got {type(e).__name__}: {e}") from None


_FLOAT_TYPE: Final = frozenset((float,))
_OBS_FIELDS: Final = _FIELDS["obs"]


def _fast_obs_values(m: dict[str, Any], n: int, number_types: frozenset[type]) -> list[Any] | None:
    """w + v of an "obs" map with exactly its fields when every field is exactly typed and in range
    and every value is of ``number_types``, finite and within MAX_ABS_OBS (one pass of cheap checks);
    None when any is not (the exact checks then say what is wrong)."""
    sender, inc, seq, t, sent_ns, w, v = m["id"], m["inc"], m["seq"], m["t"], m["sent_ns"], m["w"], m["v"]
    if (type(sender) is int and type(inc) is int and type(seq) is int and type(t) is float and type(sent_ns) is int
            and 0 <= sender <= _INT_MAX and 0 <= inc < SENT_NS_LIMIT and 0 <= seq < SEQ_LIMIT
            and -MAX_ABS_T <= t <= MAX_ABS_T and 0 <= sent_ns < SENT_NS_LIMIT
            and type(w) is list and type(v) is list and len(w) == n and len(v) == n):
        both: list[Any] = w + v
        if not both or (number_types.issuperset(map(type, both)) and math.isfinite(sum(both))
                        and max(both) <= MAX_ABS_OBS and min(both) >= -MAX_ABS_OBS):
            return both
    return None


# The "obs" message as this package's encoders write it: the map's fields in _HEADER order, then w
# and v; every int field a msgpack uint 64 (0xcf) and every float a float 64 (0xcb), whatever its
# value. Plain msgpack that any reader decodes, and with n fixed its values sit at fixed offsets:
# one struct unpack reads them all, and one comparison checks every byte around them (the keys,
# the markers, ver 2, kind "obs", the array lengths). A payload of that layout decodes to exactly
# what msgpack and the checks make of it; any other (another encoder's, a damaged one) goes the
# general way, which takes or names what it finds as before. Receivers: 17.0 -> 12.1 us a sample
# (a slow hour: docs/history.md).
OBS_LAYOUT_MAX_N: Final = 15  # msgpack fixarray: w and v of up to 15 items have a one-byte length


@dataclass(frozen=True, slots=True)
class _ObsLayout:
    n: int
    packer: struct.Struct
    consts: tuple[bytes, ...]  # the bytes around the values, in order (the even items of an unpack)


_LAYOUTS: dict[int, _ObsLayout] = {}


def _obs_layout(n: int) -> _ObsLayout | None:
    """The fixed layout of an "obs" message of n-vectors; None for n outside 1..OBS_LAYOUT_MAX_N."""
    lay = _LAYOUTS.get(n)
    if lay is not None or not 1 <= n <= OBS_LAYOUT_MAX_N:
        return lay
    cb, arr = b"\xcb", bytes([0x90 | n])
    consts = (b"\x89\xa3ver" + bytes([WIRE_VERSION]) + b"\xa4kind\xa3obs\xa2id\xcf", b"\xa3inc\xcf", b"\xa3seq\xcf",
              b"\xa1t" + cb, b"\xa7sent_ns\xcf", b"\xa1w" + arr + cb, *([cb] * (n - 1)), b"\xa1v" + arr + cb,
              *([cb] * (n - 1)))
    kinds = "QQQdQ" + "d" * (2 * n)
    lay = _ObsLayout(n, struct.Struct(">" + "".join(f"{len(c)}s{k}" for c, k in zip(consts, kinds, strict=True))),
                     consts)
    _LAYOUTS[n] = lay
    return lay


def obs_layout_template(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fixed layout of n-vectors for compiled readers: its bytes with zeros for the values
    (uint8), a mask of the constant bytes (1) and the offsets of the 5 + 2n big-endian 8-byte values
    (id, inc, seq, t, sent_ns, w, v; int64)."""
    lay = _obs_layout(n)
    if lay is None:
        raise ValueError(f"obs_layout_template: n: expected 1..{OBS_LAYOUT_MAX_N}, got {n!r}")
    tmpl = bytearray()
    mask = bytearray()
    slots: list[int] = []
    for c in lay.consts:
        tmpl += c
        mask += b"\x01" * len(c)
        slots.append(len(tmpl))
        tmpl += bytes(8)
        mask += bytes(8)
    return (np.frombuffer(bytes(tmpl), dtype=np.uint8).copy(), np.frombuffer(bytes(mask), dtype=np.uint8).copy(),
            np.array(slots, dtype=np.int64))


def _pack_obs(lay: _ObsLayout, args: list[Any], sender: int, inc: int, seq: int, t: float, sent_ns: int,
              both: list[Any]) -> bytes:
    """An "obs" message in ``lay`` from checked values; ``args`` is the sender's reusable argument
    list (_obs_args), its constants in place."""
    args[1], args[3], args[5], args[7], args[9] = sender, inc, seq, t, sent_ns
    args[11::2] = both
    return lay.packer.pack(*args)


def _obs_args(lay: _ObsLayout) -> list[Any]:
    args: list[Any] = [0] * (2 * len(lay.consts))
    args[0::2] = lay.consts
    return args


def _layout_values(payload: bytes, lay: _ObsLayout) -> tuple[Any, ...] | None:
    """(id, inc, seq, t, sent_ns, *w, *v) of a payload of this layout whose values pass every check
    of the general path; None when it is not of the layout or a value fails (the general path then
    says which)."""
    if len(payload) != lay.packer.size:
        return None
    u = lay.packer.unpack(payload)
    if u[0::2] != lay.consts:
        return None
    vals = u[11::2]
    # ints read as uint 64 are >= 0 and below 2**64 (the id's whole range); NaN fails every comparison
    if (u[3] < SENT_NS_LIMIT and u[5] < SEQ_LIMIT and -MAX_ABS_T <= u[7] <= MAX_ABS_T and u[9] < SENT_NS_LIMIT
            and math.isfinite(sum(vals)) and max(vals) <= MAX_ABS_OBS and min(vals) >= -MAX_ABS_OBS):
        return u[1::2]
    return None


def _checked_obs(sender: int, seq: int, t: float, sent_ns: int, both: Any, inc: int) -> ObserverMsg:
    """The message of checked values (w then v: 2n of them), read-only."""
    arr = np.array(both, dtype=np.float64)
    arr.setflags(write=False)
    return ObserverMsg(sender, seq, t, sent_ns, arr, inc)


def _layout_obs(payload: bytes, lay: _ObsLayout) -> ObserverMsg | None:
    v = _layout_values(payload, lay)
    return None if v is None else _checked_obs(v[0], v[2], v[3], v[4], v[5:], v[1])


def _structural(payload: bytes, n: int | None) -> ObserverMsg | RecordMsg:
    if n is not None and type(payload) is bytes:
        lay = _obs_layout(n)
        if lay is not None:
            msg = _layout_obs(payload, lay)
            if msg is not None:
                return msg
    m = _unpack(payload)
    if type(m) is not dict:
        raise Rejection("not_a_map", f"payload: expected a map, got {_got(m)}")
    kind = m.get("kind")
    ver = m.get("ver")
    # Fast path: right version, known kind, exactly its fields (dict keys compare as a set).
    if not (type(ver) is int and ver == WIRE_VERSION and type(kind) is str and kind in _FIELDS and m.keys() == _FIELDS[kind]):
        try:
            _field_set_error(m)
        except Rejection as r:
            raise Rejection(r.reason, r.detail, kind=kind if type(kind) is str and kind in _FIELDS else None) from None
    if kind == "obs" and n is not None:
        # the receivers' hot path: exactly typed, in-range values take one pass of cheap checks;
        # anything else goes through the exact checks below, which say what is wrong
        both = _fast_obs_values(m, n, _NUMBER_TYPES)
        if both is not None:
            return _checked_obs(m["id"], m["seq"], m["t"], m["sent_ns"], both, m["inc"])
    try:
        sender, inc, seq, t, sent_ns = _check_header(m)
        if kind == "obs":
            if n is None:
                raise ValueError("decode: n (the observer dimension) is required to decode 'obs' messages")
            w, v = _check_vectors(m, n)
            return ObserverMsg.of(sender, seq, t, sent_ns, w, v, inc)
        return RecordMsg(kind, sender, seq, t, sent_ns, _check_body(m, kind), inc)
    except Rejection as r:
        raise Rejection(r.reason, r.detail, kind=kind) from None


def decode(payload: bytes, *, n: int | None = None) -> ObserverMsg | RecordMsg:
    """Structural validation only (no key, sender or sequence checks). ``n`` is needed for "obs"."""
    if n is not None and (type(n) is not int or n < 0):
        raise ValueError(f"decode: n: expected a non-negative int, got {n!r}")
    return _structural(payload, n)


# ----------------------------------------------------------------------------------------------
# Encoders
# ----------------------------------------------------------------------------------------------


def _as_int(x: object, name: str) -> int:
    if type(x) is int:
        return x
    if isinstance(x, bool | np.bool_):
        raise Rejection("type", f"field {name!r}: expected an int, got bool")
    try:
        return operator.index(x)  # type: ignore[arg-type]  # int and numpy integers
    except TypeError:
        raise Rejection("type", f"field {name!r}: expected an int, got {type(x).__name__}") from None


def _as_float(x: object, name: str) -> float:
    if type(x) is float:
        return x
    if isinstance(x, bool | np.bool_) or not isinstance(x, int | float | np.integer | np.floating):
        raise Rejection("type", f"field {name!r}: expected a float, got {type(x).__name__}")
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            return float(x)
    except OverflowError:  # a python int beyond float range
        raise Rejection("out_of_range", f"field {name!r}: expected |t| <= {MAX_ABS_T:g}, got {x}") from None


def _as_vector(x: ArrayLike, name: str) -> list[float]:
    try:
        a = np.asarray(x)
    except (ValueError, TypeError) as e:
        raise Rejection("type", f"field {name!r}: expected a 1-D array of floats, got {type(x).__name__} ({e})") from None
    if a.dtype.kind not in "iuf":
        raise Rejection("type", f"field {name!r}: expected a 1-D array of floats, got dtype {a.dtype}")
    if a.ndim != 1:
        raise Rejection("type", f"field {name!r}: expected a 1-D array of floats, got shape {a.shape}")
    with np.errstate(over="ignore", invalid="ignore"):  # float128 overflow becomes inf, rejected below
        values: list[float] = a.astype(np.float64).tolist()
    return values


_SCALAR_TYPES: Final = frozenset((bool, int, float, str, type(None)))
_FAST_DTYPES: Final = frozenset((np.dtype(np.float64), np.dtype(np.int64), np.dtype(np.bool_)))


def _plain(x: object, depth: int) -> object:
    """numpy and container types -> the python types msgpack and the body checks know."""
    tx = type(x)
    if tx in _SCALAR_TYPES:
        return x
    # the agents' telemetry: float64 vectors and lists of plain scalars, converted without a
    # call per element (tolist of these dtypes yields python scalars, nested lists for ndim > 1)
    if tx is np.ndarray and cast(np.ndarray, x).dtype in _FAST_DTYPES:
        return cast(np.ndarray, x).tolist()
    if tx is list and _SCALAR_TYPES.issuperset(map(type, cast(list[Any], x))):
        return x
    if depth > MAX_BODY_DEPTH + 1:
        return x  # too deep for the checks anyway; stop here so cycles cannot recurse forever
    if tx is dict:  # before the Mapping check below (an abc instance check per call)
        return {(k if type(k) is str else str(k) if isinstance(k, str) else k):
                (xi if type(xi) in _SCALAR_TYPES else _plain(xi, depth + 1)) for k, xi in cast(dict[Any, Any], x).items()}
    if isinstance(x, np.ndarray):
        return _plain(x.tolist(), depth)
    if isinstance(x, np.floating):
        return float(x)  # also longdouble, whose item() stays a numpy scalar
    if isinstance(x, np.generic):
        y = x.item()
        return x if isinstance(y, np.generic) else _plain(y, depth)  # what stays numpy is rejected
    if isinstance(x, int):
        return int(x)  # IntEnum and friends
    if isinstance(x, float):
        return float(x)
    if isinstance(x, str):
        return str(x)
    if isinstance(x, Mapping):
        return {(str(k) if isinstance(k, str) else k): _plain(xi, depth + 1) for k, xi in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(xi, depth + 1) for xi in x]
    return x


def _pack(m: dict[str, Any]) -> bytes:
    try:
        payload: bytes = msgpack.packb(m, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as e:  # the checks come first: should not happen
        raise Rejection("type", f"cannot pack: {type(e).__name__}: {e}") from None
    if len(payload) > MAX_MESSAGE_BYTES:
        raise Rejection("oversize", f"payload: expected at most {MAX_MESSAGE_BYTES} bytes, got {len(payload)}")
    return payload


def encode_observer(
    sender: int, seq: int, t: float, sent_ns: int, w: ArrayLike, v: ArrayLike, *, inc: int = 0,
) -> bytes:
    """One "obs" message; raises WireError for anything the decoder would reject."""
    try:
        if (  # the agents' hot path: float64 vectors, plain python header values
            type(w) is np.ndarray and type(v) is np.ndarray and w.dtype == np.float64
            and v.dtype == np.float64 and w.ndim == 1
        ):
            wl, vl = w.tolist(), v.tolist()
        else:
            wl = _as_vector(w, "w")
            vl = _as_vector(v, "v")
        if len(wl) != len(vl):
            raise Rejection("length", f"field 'v': expected {len(wl)} floats (as many as 'w'), got {len(vl)}")
        m: dict[str, Any] = {
            "ver": WIRE_VERSION,
            "kind": "obs",
            "id": _as_int(sender, "id"),
            "inc": _as_int(inc, "inc"),
            "seq": _as_int(seq, "seq"),
            "t": _as_float(t, "t"),
            "sent_ns": _as_int(sent_ns, "sent_ns"),
            "w": wl,
            "v": vl,
        }
        sender_, inc_, seq_, t_, sent_ = _check_header(m)
        _check_vectors(m, len(wl))
        lay = _obs_layout(len(wl))
        if lay is None:  # no fixed layout for this n: msgpack's own
            return _pack(m)
        return _pack_obs(lay, _obs_args(lay), sender_, inc_, seq_, t_, sent_, [float(x) for x in wl + vl])
    except Rejection as r:
        raise WireError(f"cannot encode obs message: {r.detail}") from None


class ObserverEncoder:
    """The "obs" messages of one sender: :func:`encode_observer` for the tick's hot path. The same
    checks the decoder makes, in their cheapest form for float64 vectors of a fixed length and plain
    int/float header values (a few microseconds instead of tens); anything else, and anything a
    check refuses, goes through :func:`encode_observer`, which raises the precise WireError."""

    def __init__(self, sender: int, n: int, *, inc: int = 0) -> None:
        self.sender = _as_int(sender, "id")
        self.inc = _as_int(inc, "inc")
        if not (0 <= self.sender <= _INT_MAX and 0 <= self.inc < SENT_NS_LIMIT):
            raise WireError(f"cannot encode obs message: expected id >= 0 and inc in [0, 2**63), got {sender}, {inc}")
        self.n = int(n)
        self._lay = _obs_layout(self.n)
        self._args = _obs_args(self._lay) if self._lay is not None else []

    def encode(self, seq: int, t: float, sent_ns: int, w: FloatArray, v: FloatArray) -> bytes:
        if type(w) is np.ndarray and type(v) is np.ndarray and w.dtype == np.float64 and v.dtype == np.float64:
            wl, vl = w.tolist(), v.tolist()
            both = wl + vl
            n = self.n
            if (type(seq) is int and 0 <= seq < SEQ_LIMIT and type(t) is float and -MAX_ABS_T <= t <= MAX_ABS_T
                    and type(sent_ns) is int and 0 <= sent_ns < SENT_NS_LIMIT and len(wl) == n and len(vl) == n
                    and _NUMBER_TYPES.issuperset(map(type, both)) and math.isfinite(sum(both))
                    and max(both) <= MAX_ABS_OBS and min(both) >= -MAX_ABS_OBS and self._lay is not None):
                return _pack_obs(self._lay, self._args, self.sender, self.inc, seq, t, sent_ns, both)
        return encode_observer(self.sender, seq, t, sent_ns, w, v, inc=self.inc)


def encode_obs_log(payloads: list[bytes]) -> bytes:
    """One observer-log message: the "obs" payloads as they were put, in order."""
    if len(payloads) > MAX_OBS_LOG:
        raise WireError(f"cannot encode observer log: expected at most {MAX_OBS_LOG} samples, got {len(payloads)}")
    payload: bytes = msgpack.packb(payloads, use_bin_type=True)
    return payload


def obs_log_count(payload: bytes) -> int:
    """The number of samples an observer-log payload says it holds (its array header; 1 if it is
    not one): what a dropped one loses, without unpacking it."""
    if payload:
        b = payload[0]
        if 0x90 <= b <= 0x9F:
            return b & 0x0F
        if b == 0xDC and len(payload) >= 3:
            return int.from_bytes(payload[1:3], "big")
    return 1


class RecordEncoder:
    """The "tel"/"stats" records of one sender: :func:`encode_record` for the tick's hot path. A flat
    body of plain values (str keys; float, int, bool, None or short str; lists of floats and ints)
    is checked in one pass (every number finite and within MAX_ABS_BODY_FLOAT: a builtin sum, max
    and min over all of them) and packed with a reused packer, ~5x cheaper than the general path
    for a follower's telemetry; anything else (nested maps, numpy values, big ints, None in a list,
    a value out of range) goes through :func:`encode_record`, which converts or raises the precise
    WireError. The bytes are the same either way."""

    def __init__(self, sender: int, *, inc: int = 0) -> None:
        self.sender = _as_int(sender, "id")
        self.inc = _as_int(inc, "inc")
        if not (0 <= self.sender <= _INT_MAX and 0 <= self.inc < SENT_NS_LIMIT):
            raise WireError(f"cannot encode record: expected id >= 0 and inc in [0, 2**63), got {sender}, {inc}")
        self._packer = msgpack.Packer(use_bin_type=True, autoreset=True)

    def encode(self, kind: str, seq: int, t: float, sent_ns: int, body: dict[str, Any]) -> bytes:
        if (type(body) is dict and (kind == "tel" or kind == "stats") and type(seq) is int and 0 <= seq < SEQ_LIMIT
                and type(t) is float and -MAX_ABS_T <= t <= MAX_ABS_T and type(sent_ns) is int
                and 0 <= sent_ns < SENT_NS_LIMIT and self._plain_flat(body)):
            payload: bytes = self._packer.pack({
                "ver": WIRE_VERSION, "kind": kind, "id": self.sender, "inc": self.inc, "seq": seq, "t": t,
                "sent_ns": sent_ns, "body": body,
            })
            if len(payload) <= MAX_MESSAGE_BYTES:
                return payload
        return encode_record(kind, self.sender, seq, t, sent_ns, body, inc=self.inc)

    @staticmethod
    def _plain_flat(body: dict[str, Any]) -> bool:
        nums: list[float | int] = []
        for k, x in body.items():
            if type(k) is not str or len(k) > MAX_BODY_KEY_CHARS:
                return False
            tx = type(x)
            if tx is float or tx is int:
                nums.append(x)
            elif tx is list:
                if len(x) > MAX_BODY_LIST_ITEMS or not _NUMBER_TYPES.issuperset(map(type, x)):
                    return False
                nums.extend(x)
            elif tx is str:
                if len(x) > MAX_BODY_STR_CHARS:
                    return False
            elif x is not None and tx is not bool:
                return False
        # a nan or inf makes the sum non-finite; within the bounds nothing overflows it
        return not nums or (math.isfinite(sum(nums)) and max(nums) <= MAX_ABS_BODY_FLOAT
                            and min(nums) >= -MAX_ABS_BODY_FLOAT)


def encode_record(
    kind: str, sender: int, seq: int, t: float, sent_ns: int, body: Mapping[str, Any], *, inc: int = 0,
) -> bytes:
    """One "tel", "stats" or "epoch" message; numpy values in body become python numbers and lists."""
    if kind not in ("tel", "stats", "epoch"):
        raise WireError(f"cannot encode record: kind: expected one of tel, stats, epoch, got {kind!r}")
    try:
        if not isinstance(body, Mapping):
            raise Rejection("type", f"field 'body': expected a map, got {type(body).__name__}")
        m: dict[str, Any] = {
            "ver": WIRE_VERSION,
            "kind": kind,
            "id": _as_int(sender, "id"),
            "inc": _as_int(inc, "inc"),
            "seq": _as_int(seq, "seq"),
            "t": _as_float(t, "t"),
            "sent_ns": _as_int(sent_ns, "sent_ns"),
            "body": _plain(body, 1),
        }
        _check_header(m)
        _check_body(m, kind)
        return _pack(m)
    except Rejection as r:
        raise WireError(f"cannot encode {kind} message: {r.detail}") from None


# ----------------------------------------------------------------------------------------------
# Stateful decoder
# ----------------------------------------------------------------------------------------------


class Decoder:
    """Stateful, per receiving agent: validates structure, sender and key, and sequence order.

    ``senders`` are the ids this receiver accepts (its in-neighbours, or every swarm member for the
    recorder); None accepts any id. (inc, seq) must increase strictly per (kind, sender), so
    duplicates, reordered messages and messages of an earlier incarnation are all "replayed"; a
    larger incarnation (the sender restarted) starts its sequence afresh and is counted in
    ``restarts``.
    """

    def __init__(self, keys: SwarmKeys, n: int, senders: Iterable[int] | None = None) -> None:
        if type(n) is not int or n < 1:
            raise ValueError(f"Decoder: n: expected a positive int, got {n!r}")
        self.keys = keys
        self.n = n
        self.senders: frozenset[int] | None = None
        if senders is not None:
            ids = list(senders)
            for s in ids:
                if type(s) is not int or s < 0:
                    raise TopologyError(f"Decoder senders: expected non-negative int ids, got {s!r}")
            self.senders = frozenset(ids)
        self.rejected: Counter[str] = Counter()
        self.accepted = 0
        self._last: dict[tuple[str, int], tuple[int, int]] = {}  # (kind, sender) -> (inc, seq)
        self.restarts: Counter[int] = Counter()  # sender -> incarnations seen after its first
        self._logged_at: dict[str, float] = {}
        self._key_of: dict[str, Callable[[int], str]] = {"obs": keys.obs, "tel": keys.telemetry, "stats": keys.stats}
        self._keys: dict[tuple[str, int], str] = {}  # (kind, sender) -> its key, built once

    def last_seq(self, kind: str, sender: int) -> int | None:
        """The last accepted seq of (kind, sender) in its current incarnation, None before the first."""
        last = self._last.get((kind, sender))
        return None if last is None else last[1]

    def incarnation(self, kind: str, sender: int) -> int | None:
        """The incarnation of (kind, sender) last accepted, None before the first."""
        last = self._last.get((kind, sender))
        return None if last is None else last[0]

    def resume(self, kind: str, sender: int, inc: int, seq: int) -> None:
        """(inc, seq) of (kind, sender) was accepted elsewhere (a compiled fast path of these same
        checks, tvf_mesh.agents.inlinks): later messages are checked against it."""
        self._last[(kind, sender)] = (inc, seq)

    def decode(self, key: str, payload: bytes) -> ObserverMsg | RecordMsg:
        try:
            msg = _structural(payload, self.n)
            kind = msg.kind if isinstance(msg, RecordMsg) else "obs"
            self._admit(key, kind, msg.sender, msg.inc, msg.seq)
        except Rejection as r:
            self._reject(Rejection(r.reason, r.detail, kind=r.kind, key=key if type(key) is str else repr(key)))
        return msg

    def _admit(self, key: str, kind: str, sender: int, inc: int, seq: int) -> None:
        """The checks of a structurally valid message against the key it came on, the accepted
        senders and its sender's sequence; accepts it (raises Rejection, not yet counted, if not)."""
        # keys.parse(key) == (segment, sender) iff key equals the built key (parse is canonical),
        # and comparing strings is cheaper than parsing on the hot path.
        expected = self._keys.get((kind, sender))
        if expected is None:
            expected = self.keys.epoch if kind == "epoch" else self._key_of[kind](sender)
            if len(self._keys) < 4096:  # bounded: a flood of garbage ids cannot grow it
                self._keys[(kind, sender)] = expected
        if key != expected:
            raise Rejection("wrong_key", f"expected key {expected} for sender {sender}, got {key!r}", kind=kind)
        if self.senders is not None and sender not in self.senders:
            raise Rejection(
                "unknown_sender",
                f"sender: expected one of {sorted(self.senders)}, got {sender}",
                kind=kind,
            )
        slot = (kind, sender)
        last = self._last.get(slot)
        if last is not None:
            if (inc, seq) <= last:
                if inc < last[0]:
                    detail = f"field 'inc' of sender {sender}: expected >= {last[0]} (current incarnation), got {inc}"
                else:
                    detail = f"field 'seq' of sender {sender}: expected > {last[1]} (last accepted), got {seq}"
                raise Rejection("replayed", detail, kind=kind)
            if inc > last[0]:
                self.restarts[sender] += 1
                logger.info("%s sender %d restarted: incarnation %d after %d", kind, sender, inc, last[0])
        self._last[slot] = (inc, seq)
        self.accepted += 1

    def decode_log(self, key: str, payload: bytes) -> list[ObserverMsg]:
        """The observer samples of an observer log from ``key`` (``tvf/<swarm>/obslog/<id>``): each
        one decoded and checked as if it had arrived on ``obs/<id>``; a sample refused is counted
        and skipped, a container that is not a log of byte strings is refused whole."""
        obs_key, entries = self._log_entries(key, payload)
        out: list[ObserverMsg] = []
        for e in entries:
            try:
                m = self.decode(obs_key, e)
            except Rejection:  # counted by decode
                continue
            # only an "obs" message is accepted on an obs key (a record's key is its kind's)
            assert type(m) is ObserverMsg
            out.append(m)
        return out

    def decode_log_fields(self, key: str, payload: bytes) -> tuple[str, list[dict[str, Any]]]:
        """:meth:`decode_log` for a writer of the samples (the recorder): the ``obs/<id>`` key and each
        accepted sample as a map of its fields but ``ver`` and ``kind`` (id, inc, seq, t, sent_ns,
        w and v as lists of floats). The same checks, rejections and counts; a sample whose values
        are all floats skips the arrays (~40 % of the recorder's cost of an observer sample)."""
        obs_key, entries = self._log_entries(key, payload)
        n = self.n
        out: list[dict[str, Any]] = []
        lay = _obs_layout(n)
        for e in entries:
            try:
                u = _layout_values(e, lay) if lay is not None else None  # entries are bytes (_log_entries)
                if u is not None:
                    self._admit(obs_key, "obs", u[0], u[1], u[2])
                    out.append({"id": u[0], "inc": u[1], "seq": u[2], "t": u[3], "sent_ns": u[4],
                                "w": list(u[5:5 + n]), "v": list(u[5 + n:])})
                    continue
                m = _unpack(e)
                if (type(m) is dict and m.keys() == _OBS_FIELDS and type(m["ver"]) is int and m["ver"] == WIRE_VERSION
                        and m["kind"] == "obs" and _fast_obs_values(m, n, _FLOAT_TYPE) is not None):
                    self._admit(obs_key, "obs", m["id"], m["inc"], m["seq"])
                    del m["ver"], m["kind"]
                    out.append(m)
                    continue
            except Rejection as r:
                with contextlib.suppress(Rejection):  # counted, skipped
                    self._reject(Rejection(r.reason, r.detail, kind=r.kind, key=obs_key))
                continue
            try:  # anything else: the exact path, which converts or names what is wrong
                msg = self.decode(obs_key, e)
            except Rejection:
                continue
            assert type(msg) is ObserverMsg
            out.append({"id": msg.sender, "inc": msg.inc, "seq": msg.seq, "t": msg.t, "sent_ns": msg.sent_ns,
                        "w": msg.w.tolist(), "v": msg.v.tolist()})
        return obs_key, out

    def _log_entries(self, key: str, payload: bytes) -> tuple[str, list[bytes]]:
        try:
            parsed = self.keys.parse(key) if type(key) is str else None
            if parsed is None or parsed[0] != "obslog":
                raise Rejection("wrong_key", f"expected an observer-log key {self.keys.obslog(0)[:-1]}<id>, got {key!r}")
            entries = _unpack(payload)
            if type(entries) is not list:
                raise Rejection("type", f"payload: expected an array of obs messages, got {_got(entries)}")
            if len(entries) > MAX_OBS_LOG:
                raise Rejection("length", f"payload: expected at most {MAX_OBS_LOG} obs messages, got {len(entries)}")
            for e in entries:
                if type(e) is not bytes:
                    raise Rejection("type", f"observer log entry: expected the bytes of an obs message, got {_got(e)}")
        except Rejection as r:
            self._reject(Rejection(r.reason, r.detail, kind="obslog", key=key if type(key) is str else repr(key)))
        return self.keys.obs(int(parsed[1])), entries

    def _reject(self, r: Rejection) -> NoReturn:
        self.rejected[r.reason] += 1
        now = time.monotonic()
        last = self._logged_at.get(r.reason)
        # At most one line per reason per interval: a flood of bad messages must not flood the log.
        if last is None or now - last >= LOG_INTERVAL_S:
            self._logged_at[r.reason] = now
            logger.warning("%s (%d rejected as %r so far)", r, self.rejected[r.reason], r.reason)
        raise r
