"""Wire format: round trips, one test per rejection reason, the stateful Decoder, and fuzzing."""

from __future__ import annotations

import logging
import math
import pickle
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tvf_mesh.errors import TopologyError, WireError
from tvf_mesh.net import wire
from tvf_mesh.net.keys import SwarmKeys
from tvf_mesh.net.wire import (
    KINDS,
    MAX_MESSAGE_BYTES,
    MAX_OBS_LOG,
    REASONS,
    WIRE_VERSION,
    Decoder,
    ObserverMsg,
    RecordMsg,
    Rejection,
    decode,
    encode_obs_log,
    encode_observer,
    encode_record,
    obs_log_count,
)

KEYS = SwarmKeys("ex")
N = 6
W = [0.5, -1.25, 3.0, 0.0, -0.0, 1e-300]
V = [1.0, 2.0, -3.5, 1e12, -1e12, 5e-324]


def obs_map(**changes: Any) -> dict[str, Any]:
    m: dict[str, Any] = {"ver": 2, "kind": "obs", "id": 3, "inc": 5, "seq": 7, "t": 1.5, "sent_ns": 10**18, "w": list(W), "v": list(V)}
    m.update(changes)
    return m


def record_map(kind: str = "tel", **changes: Any) -> dict[str, Any]:
    body: dict[str, Any] = {"epoch_ns": 5} if kind == "epoch" else {"x": 1.0}
    m: dict[str, Any] = {"ver": 2, "kind": kind, "id": 3, "inc": 5, "seq": 7, "t": 1.5, "sent_ns": 10**18, "body": body}
    m.update(changes)
    return m


def pack(m: object) -> bytes:
    payload: bytes = msgpack.packb(m, use_bin_type=True)
    return payload


def rejected(payload: bytes, n: int | None = N) -> Rejection:
    with pytest.raises(Rejection) as exc:
        decode(payload, n=n)
    return exc.value


# ----------------------------------------------------------------------------------------------
# Round trips
# ----------------------------------------------------------------------------------------------


def test_observer_round_trip_bit_exact_and_read_only() -> None:
    rng = np.random.default_rng(1)
    w = np.concatenate([np.array(W), rng.normal(size=2) * 1e6])
    v = np.concatenate([np.array(V), rng.normal(size=2)])
    payload = encode_observer(3, 7, 1.5, 123_456_789, w, v)
    msg = decode(payload, n=8)
    assert isinstance(msg, ObserverMsg)
    assert (msg.sender, msg.seq, msg.t, msg.sent_ns) == (3, 7, 1.5, 123_456_789)
    assert msg.w.dtype == np.float64 and msg.w.shape == (8,) and msg.v.shape == (8,)
    assert msg.w.tobytes() == w.tobytes()  # bit-exact, including -0.0 and subnormals
    assert msg.v.tobytes() == v.tobytes()
    assert not msg.w.flags.writeable and not msg.v.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        msg.w[0] = 1.0
    with pytest.raises(ValueError):
        msg.v.setflags(write=True)
    with pytest.raises(AttributeError):
        msg.seq = 8  # type: ignore[misc]


def test_observer_equality_compares_arrays() -> None:
    a = decode(encode_observer(3, 7, 1.5, 9, W, V), n=N)
    b = decode(encode_observer(3, 7, 1.5, 9, W, V), n=N)
    c = decode(encode_observer(3, 7, 1.5, 9, W, [*V[:5], 0.0]), n=N)
    assert a == b and a != c and a != "x"
    with pytest.raises(TypeError, match="unhashable"):
        hash(a)


def test_observer_wire_layout() -> None:
    m = msgpack.unpackb(encode_observer(3, 7, 1.5, 9, np.array(W), np.array(V)))
    assert m == {"ver": WIRE_VERSION, "kind": "obs", "id": 3, "inc": 0, "seq": 7, "t": 1.5, "sent_ns": 9, "w": W, "v": V}
    assert all(type(x) is float for x in m["w"] + m["v"])


@pytest.mark.parametrize("kind", ["tel", "stats", "epoch"])
def test_record_round_trip(kind: str) -> None:
    body: dict[str, Any] = {
        "epoch_ns": 1_700_000_000_000_000_000,
        "i": -(2**63),
        "u": 2**64 - 1,
        "f": -1e15,
        "b": False,
        "none": None,
        "s": "é" * 256,
        "l": [1, 2.5, True, None, "x"],
        "empty": {},
        "links": {"2": {"rx": 10, "lat": {"p50": 0.001, "p99": [0.002, 0.003]}}},
    }
    msg = decode(encode_record(kind, 4, 9, -2.0, 11, body))
    assert msg == RecordMsg(kind, 4, 9, -2.0, 11, body)
    assert type(msg.body["u"]) is int and type(msg.body["b"]) is bool


def test_record_numpy_values_become_python() -> None:
    body = {
        "arr": np.arange(3, dtype=np.int32),
        "f": np.float32(0.5),
        "i": np.int64(-4),
        "b": np.bool_(True),
        "s": np.str_("hi"),
        "tup": (1, np.float64(2.0)),
        "ld": np.longdouble(0.25),
        "nested": {"v": np.array([1.5, 2.5])},
    }
    msg = decode(encode_record("stats", 1, 0, 0.0, 0, body))
    assert isinstance(msg, RecordMsg)
    assert msg.body == {"arr": [0, 1, 2], "f": 0.5, "i": -4, "b": True, "s": "hi", "tup": [1, 2.0], "ld": 0.25, "nested": {"v": [1.5, 2.5]}}
    assert type(msg.body["b"]) is bool and type(msg.body["f"]) is float and type(msg.body["arr"][0]) is int


def test_encoders_accept_numpy_header_values() -> None:
    payload = encode_observer(np.int64(2), np.uint32(5), np.float32(0.25), np.int64(7), [1, 2], [3.0, 4.0])  # type: ignore[arg-type]
    msg = decode(payload, n=2)
    assert isinstance(msg, ObserverMsg)
    assert (msg.sender, msg.seq, msg.t, msg.sent_ns) == (2, 5, 0.25, 7)
    assert msg.w.tolist() == [1.0, 2.0]


# ----------------------------------------------------------------------------------------------
# One test per rejection reason (stateless decode)
# ----------------------------------------------------------------------------------------------


def test_reasons_are_the_documented_codes() -> None:
    assert REASONS == (
        "oversize", "msgpack", "not_a_map", "version", "kind", "missing_field", "unknown_field",
        "type", "length", "non_finite", "out_of_range", "unknown_sender", "wrong_key", "replayed",
    )  # fmt: skip
    assert KINDS == ("obs", "tel", "stats", "epoch")
    with pytest.raises(ValueError, match="Rejection reason"):
        Rejection("bogus", "x")


def test_oversize_rejected_before_unpacking() -> None:
    r = rejected(b"\xc1" * (MAX_MESSAGE_BYTES + 1))  # garbage: it would be "msgpack" if unpacked
    assert r.reason == "oversize"
    assert str(r) == f"message: payload: expected at most {MAX_MESSAGE_BYTES} bytes, got {MAX_MESSAGE_BYTES + 1}"
    assert isinstance(r, WireError)


@pytest.mark.parametrize(
    ("payload", "found"),
    [
        (b"", "incomplete input"),
        (b"\xc1", "FormatError"),
        (pack(obs_map())[:-3], "incomplete input"),
        (pack(obs_map()) + b"\x00", "ExtraData"),
        (b"\xa2\xff\xfe", "UnicodeDecodeError"),
        (b"\xd4\xff\x00", "invalid timestamp"),
        (b"\x91" * 5000, "StackError"),  # nested deeper than the unpacker's stack
    ],
)
def test_msgpack_garbage(payload: bytes, found: str) -> None:
    r = rejected(payload)
    assert r.reason == "msgpack"
    assert str(r).startswith("message: payload: expected one msgpack value, got ")
    assert found in str(r)


def test_not_a_map() -> None:
    r = rejected(pack([1, 2]))
    assert r.reason == "not_a_map"
    assert str(r) == "message: payload: expected a map, got list of 2 items"
    assert rejected(pack(None)).detail == "payload: expected a map, got NoneType None"


@pytest.mark.parametrize(("ver", "got"), [(1, "int 1"), (3, "int 3"), (0, "int 0"), (True, "bool True"), (2.0, "float 2.0"), ("2", "str '2'")])
def test_version(ver: object, got: str) -> None:
    # A newer version may carry other fields: "version" wins over field complaints.
    r = rejected(pack(obs_map(ver=ver, extra=1)))
    assert r.reason == "version"
    assert r.detail == f"field 'ver': expected 2, got {got}"


def test_kind() -> None:
    r = rejected(pack(obs_map(kind="cmd")))
    assert r.reason == "kind"
    assert str(r) == "message: field 'kind': expected one of obs, tel, stats, epoch, got str 'cmd'"


@pytest.mark.parametrize(
    ("make", "detail"),
    [
        (lambda: {k: x for k, x in obs_map().items() if k != "ver"}, "field 'ver': expected 2, got nothing"),
        (lambda: {k: x for k, x in obs_map().items() if k != "kind"}, "field 'kind': expected one of obs, tel, stats, epoch, got nothing"),
        (lambda: {k: x for k, x in obs_map().items() if k != "seq"}, "field 'seq': expected an int in [0, 2**53), got nothing"),
        (lambda: {k: x for k, x in obs_map().items() if k not in ("w", "t")}, "field 't': expected a finite float, got nothing"),
        (lambda: {k: x for k, x in record_map().items() if k != "body"}, "field 'body': expected a map, got nothing"),
        (lambda: record_map("epoch", body={"x": 1}), "field 'body.epoch_ns': expected an int in [0, 2**63), got nothing"),
    ],
)
def test_missing_field(make: Callable[[], dict[str, Any]], detail: str) -> None:
    r = rejected(pack(make()))
    assert r.reason == "missing_field"
    assert r.detail == detail


def test_unknown_field() -> None:
    r = rejected(pack(obs_map(zeta=1, alpha=2)))
    assert r.reason == "unknown_field"
    assert str(r) == "obs message: expected fields id, inc, kind, sent_ns, seq, t, v, ver, w, got unknown field(s) 'alpha', 'zeta'"
    r = rejected(pack(record_map("stats", w=[1.0])))  # an obs field on a record
    assert (r.reason, r.kind) == ("unknown_field", "stats")
    assert "got unknown field(s) 'w'" in r.detail


@pytest.mark.parametrize(
    ("m", "detail"),
    [
        (obs_map(id="3"), "field 'id': expected a non-negative int, got str '3'"),
        (obs_map(id=True), "field 'id': expected a non-negative int, got bool True"),
        (obs_map(id=3.0), "field 'id': expected a non-negative int, got float 3.0"),
        (obs_map(seq=False), "field 'seq': expected an int in [0, 2**53), got bool False"),
        (obs_map(sent_ns=None), "field 'sent_ns': expected an int in [0, 2**63), got NoneType None"),
        (obs_map(t=True), "field 't': expected a finite float, got bool True"),
        (obs_map(t="1.5"), "field 't': expected a finite float, got str '1.5'"),
        (obs_map(kind=1), "field 'kind': expected one of obs, tel, stats, epoch, got int 1"),
        (obs_map(w=(b"\x00" * 4)), "field 'w': expected 6 finite floats, got bytes b'\\x00\\x00\\x00\\x00'"),
        (obs_map(v={"a": 1.0}), "field 'v': expected 6 finite floats, got dict of 1 items"),
        (obs_map(w=[1.0, 2.0, True, 4.0, 5.0, 6.0]), "field 'w'[2]: expected a finite float, got bool True"),
        (obs_map(v=[1.0, 2.0, 3.0, 4.0, "5", 6.0]), "field 'v'[4]: expected a finite float, got str '5'"),
        (obs_map(v=[1.0, 2.0, 3.0, 4.0, None, 6.0]), "field 'v'[4]: expected a finite float, got NoneType None"),
        (obs_map(v=[1.0, 2.0, 3.0, 4.0, [5.0], 6.0]), "field 'v'[4]: expected a finite float, got list of 1 items"),
        (record_map(body=[1]), "field 'body': expected a map, got list of 1 items"),
        (record_map(body={"a": {"b": b"x"}}), "field 'body.a.b': expected int, float, bool, None or str, got bytes b'x'"),
        (record_map(body={"l": [1, [2]]}), "field 'body.l[1]': expected int, float, bool, None or str, got list of 1 items"),
        (record_map(body={"l": [{"a": 1}]}), "field 'body.l[0]': expected int, float, bool, None or str, got dict of 1 items"),
        (
            record_map(body={"a": {"b": {"c": {"d": {"e": 1}}}}}),
            "field 'body.a.b.c.d': expected a scalar or list (maps nest at most 4 deep), got dict",
        ),
        (record_map("epoch", body={"epoch_ns": 1.0}), "field 'body.epoch_ns': expected an int in [0, 2**63), got float 1.0"),
        (record_map("epoch", body={"epoch_ns": True}), "field 'body.epoch_ns': expected an int in [0, 2**63), got bool True"),
    ],
)
def test_type(m: dict[str, Any], detail: str) -> None:
    r = rejected(pack(m))
    assert r.reason == "type"
    assert r.detail == detail


def test_type_of_map_keys() -> None:
    with_bytes_key: dict[Any, Any] = {b"ver": 1, **obs_map()}
    r = rejected(pack(with_bytes_key))
    assert r.reason == "type"
    assert r.detail == "map key: expected str, got bytes b'ver'"
    with_int_key: dict[Any, Any] = {**obs_map(), 5: 1}
    r = rejected(pack(with_int_key))  # refused by msgpack's strict_map_key while unpacking
    assert r.reason == "type"
    assert r.detail == "map key: expected str, got int"
    r = rejected(pack(record_map(body={"a": {b"k": 1}})))
    assert r.reason == "type"
    assert r.detail == "field 'body.a': expected str keys, got bytes b'k'"


def test_depth_four_is_allowed() -> None:
    body = {"a": {"b": {"c": {"d": 1}}}}
    assert decode(encode_record("tel", 0, 0, 0.0, 0, body)).body == body  # type: ignore[union-attr]


@pytest.mark.parametrize(
    ("m", "detail"),
    [
        (obs_map(w=W[:5]), "field 'w': expected 6 finite floats, got 5 items"),
        (obs_map(v=[*V, 1.0]), "field 'v': expected 6 finite floats, got 7 items"),
        (record_map(body={"s": "x" * 257}), "field 'body.s': expected at most 256 chars, got 257"),
        (record_map(body={"l": ["x" * 257]}), "field 'body.l[0]': expected at most 256 chars, got 257"),
        (record_map(body={"l": [0] * 4097}), "field 'body.l': expected at most 4096 items, got 4097"),
        (record_map(body={"k" * 65: 1}), "field 'body': expected keys of at most 64 chars, got str 'kkkkkkkkkkkkkkkkkkkkkkkkkkkkkkkkkkkk..."),
    ],
)
def test_length(m: dict[str, Any], detail: str) -> None:
    r = rejected(pack(m))
    assert r.reason == "length"
    assert r.detail == detail


def test_length_limits_are_inclusive() -> None:
    body = {"k" * 64: "x" * 256, "l": [0] * 4096}
    assert decode(encode_record("tel", 0, 0, 0.0, 0, body)).body == body  # type: ignore[union-attr]


@pytest.mark.parametrize(
    ("m", "detail"),
    [
        (obs_map(w=[1.0, 2.0, math.nan, 4.0, 5.0, 6.0]), "field 'w'[2]: expected a finite float, got nan"),
        (obs_map(v=[1.0, 2.0, 3.0, 4.0, 5.0, -math.inf]), "field 'v'[5]: expected a finite float, got -inf"),
        (obs_map(w=[math.inf, 2.0, 3.0, 4.0, 5.0, -math.inf]), "field 'w'[0]: expected a finite float, got inf"),
        (obs_map(t=math.nan), "field 't': expected a finite float, got nan"),
        (record_map(body={"a": math.inf}), "field 'body.a': expected a finite float, got inf"),
        (record_map(body={"a": {"l": [1.0, math.nan]}}), "field 'body.a.l[1]': expected a finite float, got nan"),
    ],
)
def test_non_finite(m: dict[str, Any], detail: str) -> None:
    r = rejected(pack(m))
    assert r.reason == "non_finite"
    assert r.detail == detail


@pytest.mark.parametrize(
    ("m", "detail"),
    [
        (obs_map(id=-1), "field 'id': expected a non-negative int, got -1"),
        (obs_map(seq=-1), "field 'seq': expected an int in [0, 2**53), got -1"),
        (obs_map(seq=2**53), f"field 'seq': expected an int in [0, 2**53), got {2**53}"),
        (obs_map(sent_ns=2**63), f"field 'sent_ns': expected an int in [0, 2**63), got {2**63}"),
        (obs_map(sent_ns=-5), "field 'sent_ns': expected an int in [0, 2**63), got -5"),
        (obs_map(t=1e9 + 1), "field 't': expected |t| <= 1e+09, got 1000000001.0"),
        (obs_map(t=-(10**10)), "field 't': expected |t| <= 1e+09, got -10000000000.0"),
        (obs_map(w=[1.0, 2.0, 3.0, 1.5e12, 5.0, 6.0]), "field 'w'[3]: expected |x| <= 1e+12, got 1500000000000.0"),
        (obs_map(v=[1.0, 2.0, 3.0, 4.0, 5.0, -(2**63)]), f"field 'v'[5]: expected |x| <= 1e+12, got {-(2**63)}"),
        (obs_map(w=[1e308, 1e308, 0.0, 0.0, 0.0, 0.0]), "field 'w'[0]: expected |x| <= 1e+12, got 1e+308"),  # sum overflows
        (record_map(body={"f": -1.5e15}), "field 'body.f': expected |x| <= 1e+15, got -1500000000000000.0"),
        (record_map("epoch", body={"epoch_ns": -1}), "field 'body.epoch_ns': expected an int in [0, 2**63), got -1"),
        (record_map("epoch", body={"epoch_ns": 2**63}), f"field 'body.epoch_ns': expected an int in [0, 2**63), got {2**63}"),
    ],
)
def test_out_of_range(m: dict[str, Any], detail: str) -> None:
    r = rejected(pack(m))
    assert r.reason == "out_of_range"
    assert r.detail == detail


def test_range_limits_are_inclusive() -> None:
    msg = decode(pack(obs_map(t=-1e9, seq=2**53 - 1, sent_ns=2**63 - 1, w=[1e12, -1e12, 0, 0, 0, 0])), n=N)
    assert isinstance(msg, ObserverMsg)
    assert (msg.t, msg.seq, msg.sent_ns, msg.w[0], msg.w[1]) == (-1e9, 2**53 - 1, 2**63 - 1, 1e12, -1e12)


def test_ints_accepted_as_floats() -> None:
    msg = decode(pack(obs_map(t=2, w=[1, -2, 0, 2**39, 5, 6], v=[0, 0, 0, 0, 0, -(10**12)])), n=N)
    assert isinstance(msg, ObserverMsg)
    assert type(msg.t) is float and msg.t == 2.0
    assert msg.w.dtype == np.float64 and msg.w.tolist() == [1.0, -2.0, 0.0, 2.0**39, 5.0, 6.0]
    assert msg.v[5] == -1e12


def test_bools_rejected_as_numbers() -> None:
    for m in (obs_map(w=[True] * 6), obs_map(v=[0.0] * 5 + [False]), obs_map(t=False), obs_map(id=False)):
        assert rejected(pack(m)).reason == "type"


def test_n_is_required_for_obs() -> None:
    with pytest.raises(ValueError, match=r"n \(the observer dimension\) is required"):
        decode(pack(obs_map()))
    with pytest.raises(ValueError, match="n: expected a non-negative int, got -1"):
        decode(pack(obs_map()), n=-1)
    assert isinstance(decode(pack(record_map())), RecordMsg)  # records need no n


def test_rejection_pickles() -> None:
    r = rejected(pack(obs_map(w=W[:5])))
    back = pickle.loads(pickle.dumps(r))
    assert (back.reason, back.detail, back.kind, str(back)) == (r.reason, r.detail, "obs", str(r))


# ----------------------------------------------------------------------------------------------
# Encoders refuse what the decoder would reject
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: encode_observer(1, 0, 0.0, 0, [1.0, math.nan], [0.0, 0.0]), "cannot encode obs message: field 'w'[1]: expected a finite float, got nan"),
        (lambda: encode_observer(1, 0, 0.0, 0, [1.0], [0.0, 0.0]), "cannot encode obs message: field 'v': expected 1 floats (as many as 'w'), got 2"),
        (lambda: encode_observer(1, 0, 0.0, 0, [[1.0]], [[0.0]]), "cannot encode obs message: field 'w': expected a 1-D array of floats, got shape (1, 1)"),
        (lambda: encode_observer(1, 0, 0.0, 0, [True], [0.0]), "cannot encode obs message: field 'w': expected a 1-D array of floats, got dtype bool"),
        (lambda: encode_observer(1, 0, 0.0, 0, ["1"], [0.0]), "cannot encode obs message: field 'w': expected a 1-D array of floats, got dtype <U1"),
        (lambda: encode_observer(1, 0, 0.0, 0, [1.0], [2e12]), "cannot encode obs message: field 'v'[0]: expected |x| <= 1e+12, got 2000000000000.0"),
        (lambda: encode_observer(True, 0, 0.0, 0, [1.0], [0.0]), "cannot encode obs message: field 'id': expected an int, got bool"),
        (lambda: encode_observer(-1, 0, 0.0, 0, [1.0], [0.0]), "cannot encode obs message: field 'id': expected a non-negative int, got -1"),
        (lambda: encode_observer(1, 1.0, 0.0, 0, [1.0], [0.0]),  # type: ignore[arg-type]
         "cannot encode obs message: field 'seq': expected an int, got float"),
        (lambda: encode_observer(1, 2**53, 0.0, 0, [1.0], [0.0]), "cannot encode obs message: field 'seq': expected an int in [0, 2**53), got 9007199254740992"),
        (lambda: encode_observer(1, 0, math.inf, 0, [1.0], [0.0]), "cannot encode obs message: field 't': expected a finite float, got inf"),
        (lambda: encode_observer(1, 0, "0", 0, [1.0], [0.0]),  # type: ignore[arg-type]
         "cannot encode obs message: field 't': expected a float, got str"),
        (lambda: encode_observer(1, 0, 10**400, 0, [1.0], [0.0]), f"cannot encode obs message: field 't': expected |t| <= 1e+09, got {10**400}"),
        (lambda: encode_observer(2**64, 0, 0.0, 0, [1.0], [0.0]), f"cannot encode obs message: field 'id': expected a non-negative int, got {2**64}"),
        (lambda: encode_record("obs", 1, 0, 0.0, 0, {}), "cannot encode record: kind: expected one of tel, stats, epoch, got 'obs'"),
        (lambda: encode_record("tel", 1, 0, 0.0, 0, {"a": np.float64("nan")}), "cannot encode tel message: field 'body.a': expected a finite float, got nan"),
        (lambda: encode_record("tel", 1, 0, 0.0, 0, {"a": 2**64}), "cannot encode tel message: field 'body.a': expected an int in [-2**63, 2**64), got 18446744073709551616"),
        (lambda: encode_record("tel", 1, 0, 0.0, 0, {1: 2}),  # type: ignore[dict-item]
         "cannot encode tel message: field 'body': expected str keys, got int 1"),
        (lambda: encode_record("tel", 1, 0, 0.0, 0, {"a": b"x"}), "cannot encode tel message: field 'body.a': expected int, float, bool, None or str, got bytes b'x'"),
        (lambda: encode_record("tel", 1, 0, 0.0, 0, {"a": np.zeros((2, 2))}), "cannot encode tel message: field 'body.a[0]': expected int, float, bool, None or str, got list of 2 items"),
        (lambda: encode_record("stats", 1, 0, 0.0, 0, [1]),  # type: ignore[arg-type]
         "cannot encode stats message: field 'body': expected a map, got list"),
        (lambda: encode_record("epoch", 1, 0, 0.0, 0, {}), "cannot encode epoch message: field 'body.epoch_ns': expected an int in [0, 2**63), got nothing"),
    ],
)
def test_encoders_refuse_garbage(call: Callable[[], bytes], message: str) -> None:
    with pytest.raises(WireError) as exc:
        call()
    assert str(exc.value) == message
    assert not isinstance(exc.value, Rejection)


def test_encoder_refuses_cyclic_body() -> None:
    body: dict[str, Any] = {}
    body["self"] = body
    with pytest.raises(WireError, match=r"maps nest at most 4 deep"):
        encode_record("tel", 1, 0, 0.0, 0, body)


def test_encoder_refuses_oversize() -> None:
    body = {f"k{i}": "x" * 256 for i in range(4200)}  # ~1.1 MB, every field within its own limits
    with pytest.raises(WireError, match=rf"cannot encode tel message: payload: expected at most {MAX_MESSAGE_BYTES} bytes, got 1\d{{6}}"):
        encode_record("tel", 1, 0, 0.0, 0, body)


# ----------------------------------------------------------------------------------------------
# Decoder: key, sender, sequence
# ----------------------------------------------------------------------------------------------


def own_key(kind: str, sender: int) -> str:
    return KEYS.epoch if kind == "epoch" else {"obs": KEYS.obs, "tel": KEYS.telemetry, "stats": KEYS.stats}[kind](sender)


def obs_payload(sender: int = 3, seq: int = 1) -> bytes:
    return encode_observer(sender, seq, 0.5, 1, np.array(W), np.array(V))


def test_decoder_accepts_and_tracks_seq() -> None:
    d = Decoder(KEYS, N, senders=[2, 3])
    assert d.last_seq("obs", 3) is None
    msg = d.decode("tvf/ex/obs/3", obs_payload(3, 1))
    assert isinstance(msg, ObserverMsg) and msg.w.tolist() == W
    d.decode("tvf/ex/obs/3", obs_payload(3, 5))
    d.decode("tvf/ex/obs/2", obs_payload(2, 0))
    d.decode("tvf/ex/telemetry/3", encode_record("tel", 3, 0, 0.0, 0, {}))  # seq per (kind, sender)
    d.decode("tvf/ex/stats/2", encode_record("stats", 2, 9, 0.0, 0, {}))
    d.decode("tvf/ex/epoch", encode_record("epoch", 3, 4, 0.0, 0, {"epoch_ns": 0}))
    assert d.accepted == 6 and d.rejected == {}
    assert (d.last_seq("obs", 3), d.last_seq("obs", 2), d.last_seq("tel", 3), d.last_seq("stats", 2), d.last_seq("epoch", 3)) == (5, 0, 0, 9, 4)
    assert d.last_seq("tel", 2) is None


def test_decoder_wrong_key() -> None:
    d = Decoder(KEYS, N)
    with pytest.raises(Rejection) as exc:
        d.decode("tvf/ex/obs/3", obs_payload(sender=2))
    assert exc.value.reason == "wrong_key"
    assert str(exc.value) == "obs from key tvf/ex/obs/3: expected key tvf/ex/obs/2 for sender 2, got 'tvf/ex/obs/3'"
    bad = [
        ("tvf/ex/telemetry/2", obs_payload(2)),  # kind mismatch
        ("tvf/other/obs/2", obs_payload(2)),  # foreign swarm
        ("tvf/ex/obs/02", obs_payload(2)),  # non-canonical id
        ("tvf/ex/obs/2", encode_record("tel", 2, 0, 0.0, 0, {})),
        ("tvf/ex/stats/2", encode_record("tel", 2, 0, 0.0, 0, {})),
        ("tvf/ex/epoch", encode_record("stats", 2, 0, 0.0, 0, {})),
        ("tvf/ex/epoch/2", encode_record("epoch", 2, 0, 0.0, 0, {"epoch_ns": 1})),
    ]
    for key, payload in bad:
        with pytest.raises(Rejection) as exc:
            d.decode(key, payload)
        assert exc.value.reason == "wrong_key", key
    assert d.rejected == {"wrong_key": 8} and d.accepted == 0
    assert d.last_seq("obs", 2) is None  # rejected messages do not advance the sequence


def test_decoder_unknown_sender() -> None:
    d = Decoder(KEYS, N, senders=(1, 2))
    with pytest.raises(Rejection) as exc:
        d.decode("tvf/ex/obs/3", obs_payload(sender=3))
    assert exc.value.reason == "unknown_sender"
    assert str(exc.value) == "obs from key tvf/ex/obs/3: sender: expected one of [1, 2], got 3"
    assert d.rejected == {"unknown_sender": 1} and d.accepted == 0
    assert Decoder(KEYS, N).decode("tvf/ex/obs/3", obs_payload(sender=3)).sender == 3  # None accepts any id


def test_decoder_replay_and_out_of_order() -> None:
    d = Decoder(KEYS, N)
    d.decode("tvf/ex/obs/3", obs_payload(seq=7))
    with pytest.raises(Rejection) as exc:
        d.decode("tvf/ex/obs/3", obs_payload(seq=7))  # duplicate
    assert exc.value.reason == "replayed"
    assert str(exc.value) == "obs from key tvf/ex/obs/3: field 'seq' of sender 3: expected > 7 (last accepted), got 7"
    with pytest.raises(Rejection) as exc:
        d.decode("tvf/ex/obs/3", obs_payload(seq=5))  # out of order
    assert exc.value.reason == "replayed"
    assert "expected > 7 (last accepted), got 5" in str(exc.value)
    assert d.decode("tvf/ex/obs/3", obs_payload(seq=8)).seq == 8
    assert d.rejected == {"replayed": 2} and d.accepted == 2 and d.last_seq("obs", 3) == 8


def test_decoder_restarted_sender_starts_a_new_incarnation() -> None:
    """A restarted sender counts seq from 0 again under a larger incarnation: accepted and counted;
    anything of the old incarnation afterwards is a replay."""
    d = Decoder(KEYS, N)
    old, new = 1_700_000_000_000_000_000, 1_700_000_005_000_000_000
    d.decode("tvf/ex/obs/3", encode_observer(3, 900, 4.5, 1, np.array(W), np.array(V), inc=old))
    assert d.decode("tvf/ex/obs/3", encode_observer(3, 0, 6.0, 2, np.array(W), np.array(V), inc=new)).inc == new
    assert d.restarts == {3: 1} and d.incarnation("obs", 3) == new and d.last_seq("obs", 3) == 0
    with pytest.raises(Rejection) as exc:
        d.decode("tvf/ex/obs/3", encode_observer(3, 901, 4.505, 3, np.array(W), np.array(V), inc=old))
    assert exc.value.reason == "replayed"
    assert str(exc.value) == (f"obs from key tvf/ex/obs/3: field 'inc' of sender 3: expected >= {new} "
                              f"(current incarnation), got {old}")
    assert d.decode("tvf/ex/obs/3", encode_observer(3, 1, 6.005, 4, np.array(W), np.array(V), inc=new)).seq == 1
    assert d.rejected == {"replayed": 1} and d.accepted == 3 and d.restarts == {3: 1}


def test_incarnation_field_is_checked() -> None:
    r = rejected(pack(obs_map(inc=-1)))
    assert (r.reason, r.detail) == ("out_of_range", "field 'inc': expected an int in [0, 2**63), got -1")
    r = rejected(pack(obs_map(inc=1.5)))
    assert (r.reason, r.detail) == ("type", "field 'inc': expected an int in [0, 2**63), got float 1.5")
    r = rejected(pack({k: x for k, x in obs_map().items() if k != "inc"}))
    assert (r.reason, r.detail) == ("missing_field", "field 'inc': expected an int in [0, 2**63), got nothing")


def test_decoder_structural_rejection_names_key() -> None:
    d = Decoder(KEYS, N)
    with pytest.raises(Rejection) as exc:
        d.decode("tvf/ex/obs/3", pack(obs_map(w=W[:5])))
    assert exc.value.reason == "length"
    assert str(exc.value) == "obs from key tvf/ex/obs/3: field 'w': expected 6 finite floats, got 5 items"
    with pytest.raises(Rejection) as exc:
        d.decode("tvf/ex/obs/3", b"\xc1")
    assert str(exc.value).startswith("message from key tvf/ex/obs/3: payload: expected one msgpack value")
    with pytest.raises(Rejection) as exc:
        d.decode("tvf/ex/obs/3", b"\x00" * (MAX_MESSAGE_BYTES + 1))
    assert exc.value.reason == "oversize"
    assert d.rejected == {"length": 1, "msgpack": 1, "oversize": 1}


def test_decoder_rate_limits_warnings(monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    clock = SimpleNamespace(now=100.0)
    monkeypatch.setattr(wire, "time", SimpleNamespace(monotonic=lambda: clock.now))
    d = Decoder(KEYS, N)
    d.decode("tvf/ex/obs/3", obs_payload(seq=9))
    caplog.set_level(logging.WARNING, logger="tvf_mesh.net.wire")
    for now in (100.0, 101.0, 104.9, 105.0, 106.0):
        clock.now = now
        with pytest.raises(Rejection):
            d.decode("tvf/ex/obs/3", obs_payload(seq=1))
    with pytest.raises(Rejection):
        d.decode("tvf/ex/obs/4", obs_payload(sender=3))  # another reason has its own budget
    lines = [(r.levelno, r.getMessage()) for r in caplog.records]
    replay = "obs from key tvf/ex/obs/3: field 'seq' of sender 3: expected > 9 (last accepted), got 1"
    assert lines == [
        (logging.WARNING, f"{replay} (1 rejected as 'replayed' so far)"),
        (logging.WARNING, f"{replay} (4 rejected as 'replayed' so far)"),
        (logging.WARNING, "obs from key tvf/ex/obs/4: expected key tvf/ex/obs/3 for sender 3, got 'tvf/ex/obs/4' (1 rejected as 'wrong_key' so far)"),
    ]
    assert d.rejected == {"replayed": 5, "wrong_key": 1}


def test_decoder_arguments() -> None:
    with pytest.raises(ValueError, match="Decoder: n: expected a positive int, got 0"):
        Decoder(KEYS, 0)
    with pytest.raises(TopologyError, match="Decoder senders: expected non-negative int ids, got -1"):
        Decoder(KEYS, N, senders=[1, -1])
    with pytest.raises(TopologyError, match="got True"):
        Decoder(KEYS, N, senders=[True])


# ----------------------------------------------------------------------------------------------
# Fuzzing: Decoder.decode returns a valid message or raises Rejection, nothing else
# ----------------------------------------------------------------------------------------------

scalars = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8)
    | st.binary(max_size=8)
)
map_keys = st.text(max_size=6) | st.integers(-(2**63), 2**64 - 1) | st.binary(max_size=4)
values = st.recursive(
    scalars,
    lambda inner: st.lists(inner, max_size=6) | st.dictionaries(map_keys, inner, max_size=6),
    max_leaves=8,
)
FIELDS = ["ver", "kind", "id", "inc", "seq", "t", "sent_ns", "w", "v", "body"]


numbers = st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=5, max_size=7) | st.lists(
    st.floats(-1e13, 1e13) | st.integers(-(2**63), 2**64 - 1), min_size=6, max_size=6
)
random_keys = st.sampled_from(["tvf/ex/obs/3", "tvf/ex/obs/0", "tvf/ex/telemetry/3", "tvf/ex/stats/1", "tvf/ex/epoch", "tvf/x/obs/3", ""])


@st.composite
def mutated(draw: st.DrawFn) -> tuple[str, bytes]:
    """A valid message, on its own key, with a few fields dropped, replaced or corrupted, maybe truncated."""
    kind = draw(st.sampled_from(KINDS))
    sender = draw(st.sampled_from([0, 1, 3, 4]))
    m = obs_map(id=sender) if kind == "obs" else record_map(kind, id=sender)
    for name in draw(st.lists(st.sampled_from(FIELDS), max_size=2)):
        action = draw(st.sampled_from(["drop", "replace", "numbers", "corrupt"]))
        if action == "drop":
            m.pop(name, None)
        elif action == "replace":
            m[name] = draw(values)
        elif action == "numbers":
            m[name] = draw(numbers)
        elif isinstance(m.get(name), list) and m[name]:
            m[name][draw(st.integers(0, len(m[name]) - 1))] = draw(scalars)
        elif isinstance(m.get(name), dict):
            m[name][draw(st.text(max_size=6))] = draw(values)
    if draw(st.integers(0, 7)) == 0:
        m[draw(st.text(max_size=6))] = draw(scalars)
    payload = pack(m)
    if draw(st.integers(0, 3)) == 0:
        payload = payload[: draw(st.integers(0, len(payload)))]
    return (own_key(kind, sender) if draw(st.integers(0, 4)) else draw(random_keys)), payload


cases = st.tuples(random_keys, st.binary(max_size=200) | values.map(pack)) | mutated()


@settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=cases)
def test_fuzz_decoder_never_raises_anything_but_rejection(case: tuple[str, bytes]) -> None:
    key, payload = case
    d = Decoder(KEYS, N, senders=[0, 1, 3])
    try:
        msg = d.decode(key, payload)
    except Rejection as r:
        assert r.reason in REASONS
        assert d.rejected == {r.reason: 1} and d.accepted == 0
        return
    assert d.accepted == 1
    if isinstance(msg, ObserverMsg):
        assert msg.w.shape == (N,) and msg.v.shape == (N,)
        assert msg.w.dtype == np.float64 and msg.v.dtype == np.float64
        assert np.isfinite(msg.w).all() and np.isfinite(msg.v).all()
        assert not msg.w.flags.writeable
    else:
        assert isinstance(msg, RecordMsg) and msg.kind in ("tel", "stats", "epoch")
        assert isinstance(msg.body, dict)
    assert key == own_key(msg.kind if isinstance(msg, RecordMsg) else "obs", msg.sender)


def test_observer_log_carries_obs_messages_checked_as_if_on_their_own_key() -> None:
    d = Decoder(KEYS, N, senders=[2, 3])
    log = encode_obs_log([obs_payload(3, 1), obs_payload(3, 2), obs_payload(2, 0), b"\xc1", obs_payload(3, 2),
                          encode_record("tel", 3, 0, 0.0, 0, {})])
    got = d.decode_log("tvf/ex/obslog/3", log)
    assert [(m.sender, m.seq) for m in got] == [(3, 1), (3, 2)] and got[0].w.tolist() == W
    # 2's sample and a record are on the wrong key, garbage is garbage, a repeat is a replay
    assert d.rejected == {"wrong_key": 2, "msgpack": 1, "replayed": 1} and d.accepted == 2
    assert d.last_seq("obs", 3) == 2  # the same sequence as obs/3's
    with pytest.raises(Rejection) as exc:
        d.decode("tvf/ex/obs/3", obs_payload(3, 2))
    assert exc.value.reason == "replayed"
    for key, payload, reason in [
        ("tvf/ex/obs/3", encode_obs_log([obs_payload(3, 9)]), "wrong_key"),  # a log on a stream's key
        ("tvf/ex/obslog/03", encode_obs_log([obs_payload(3, 9)]), "wrong_key"),
        ("tvf/ex/obslog/3", pack({"a": 1}), "type"),
        ("tvf/ex/obslog/3", pack([obs_payload(3, 9), "text"]), "type"),
        ("tvf/ex/obslog/3", pack([b""] * (MAX_OBS_LOG + 1)), "length"),
        ("tvf/ex/obslog/3", b"\x92\xc4", "msgpack"),
    ]:
        before = d.rejected[reason]
        with pytest.raises(Rejection) as exc:
            d.decode_log(key, payload)
        assert exc.value.reason == reason and d.rejected[reason] == before + 1, (key, payload[:8], exc.value)
    assert d.last_seq("obs", 3) == 2
    assert str(exc.value).startswith("obslog from key tvf/ex/obslog/3: ")
    with pytest.raises(WireError, match="at most 1024 samples, got 1025"):
        encode_obs_log([b""] * (MAX_OBS_LOG + 1))


def _as_fields(m: ObserverMsg) -> dict[str, object]:
    return {"id": m.sender, "inc": m.inc, "seq": m.seq, "t": m.t, "sent_ns": m.sent_ns, "w": m.w.tolist(), "v": m.v.tolist()}


def test_observer_log_fields_are_what_decode_log_decodes_with_the_same_rejections() -> None:
    ints = pack({"ver": WIRE_VERSION, "kind": "obs", "id": 3, "inc": 0, "seq": 5, "t": 0.5, "sent_ns": 7,
                 "w": [1] * N, "v": [0.5] * N})  # ints where floats are expected: the exact path converts them
    log = encode_obs_log([obs_payload(3, 1), obs_payload(3, 2), obs_payload(2, 0), b"\xc1", obs_payload(3, 2),
                          encode_record("tel", 3, 0, 0.0, 0, {}), ints,
                          pack({"ver": WIRE_VERSION, "kind": "obs", "id": 3, "inc": 0, "seq": 6, "t": 0.5,
                                "sent_ns": 7, "w": [float("nan")] * N, "v": [0.5] * N})])
    a, b = Decoder(KEYS, N, senders=[2, 3]), Decoder(KEYS, N, senders=[2, 3])
    expected = [_as_fields(m) for m in a.decode_log("tvf/ex/obslog/3", log)]
    topic, got = b.decode_log_fields("tvf/ex/obslog/3", log)
    assert topic == "tvf/ex/obs/3" and got == expected and [m["seq"] for m in got] == [1, 2, 5]
    assert [list(m) for m in got] == [["id", "inc", "seq", "t", "sent_ns", "w", "v"]] * 3  # the recorder's field order
    assert got[2]["w"] == [1.0] * N and all(type(x) is float for x in got[2]["w"])
    assert b.rejected == a.rejected == {"wrong_key": 2, "msgpack": 1, "replayed": 1, "non_finite": 1}
    assert b.accepted == a.accepted == 3 and b.last_seq("obs", 3) == 5
    with pytest.raises(Rejection) as exc:
        b.decode_log_fields("tvf/ex/obs/3", log)
    assert exc.value.reason == "wrong_key" and b.rejected["wrong_key"] == 3


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(entries=st.lists(st.builds(obs_payload, st.sampled_from([3, 1]), st.integers(0, 4)) | cases.map(lambda c: c[1])
                        | st.binary(max_size=40) | values, max_size=6))
def test_fuzz_observer_log_fields_agree_with_decode_log(entries: list[object]) -> None:
    payload = pack([e if isinstance(e, bytes) else pack(e) for e in entries])
    a, b = Decoder(KEYS, N, senders=[0, 1, 3]), Decoder(KEYS, N, senders=[0, 1, 3])
    try:
        expected = [_as_fields(m) for m in a.decode_log("tvf/ex/obslog/3", payload)]
    except Rejection as r:
        with pytest.raises(Rejection) as exc:
            b.decode_log_fields("tvf/ex/obslog/3", payload)
        assert exc.value.reason == r.reason
        return
    assert b.decode_log_fields("tvf/ex/obslog/3", payload)[1] == expected
    assert b.rejected == a.rejected and b.accepted == a.accepted


@pytest.mark.parametrize("n", [0, 1, 4, 15, 16, 300, MAX_OBS_LOG])
def test_obs_log_count_reads_the_array_header(n: int) -> None:
    assert obs_log_count(encode_obs_log([obs_payload(3, i) for i in range(n)])) == n


def test_obs_log_count_of_garbage_is_one() -> None:
    assert obs_log_count(b"") == 1 and obs_log_count(b"\x01") == 1 and obs_log_count(pack({"a": 1})) == 1


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(entries=st.lists(cases.map(lambda c: c[1]) | st.binary(max_size=40) | values, max_size=5), raw=st.booleans())
def test_fuzz_observer_log_never_raises_anything_but_rejection(entries: list[object], raw: bool) -> None:
    d = Decoder(KEYS, N, senders=[0, 1, 3])
    payload = pack(entries) if not raw else b"".join(e for e in entries if isinstance(e, bytes))
    try:
        got = d.decode_log("tvf/ex/obslog/3", payload)
    except Rejection as r:
        assert r.reason in REASONS and d.accepted == 0
        return
    assert all(isinstance(m, ObserverMsg) and m.sender == 3 for m in got) and d.accepted == len(got)
    assert set(d.rejected) <= set(REASONS)


def test_the_observer_encoder_packs_what_encode_observer_packs_and_refuses_the_same() -> None:
    from tvf_mesh.net.wire import ObserverEncoder

    enc = ObserverEncoder(3, 2, inc=77)
    w, v = np.array([0.5, -1.0]), np.array([2.0, 3.0])
    assert enc.encode(5, 0.125, 10**18, w, v) == encode_observer(3, 5, 0.125, 10**18, w, v, inc=77)
    assert decode(enc.encode(6, 0.13, 1, w, v), n=2) == decode(encode_observer(3, 6, 0.13, 1, w, v, inc=77), n=2)
    # everything the fast path does not take goes through encode_observer: same result or same error
    assert enc.encode(7, 1, 2, [1, 2], (3.0, 4.0)) == encode_observer(3, 7, 1, 2, [1, 2], (3.0, 4.0), inc=77)  # type: ignore[arg-type]
    for bad_w, t, seq in ((np.array([np.nan, 0.0]), 0.0, 1), (np.array([1e13, 0.0]), 0.0, 1),
                          (w, float("inf"), 1), (w, 0.0, -1), (np.zeros(3), 0.0, 1)):
        with pytest.raises(WireError):
            enc.encode(seq, t, 1, bad_w, v)
    with pytest.raises(WireError):
        ObserverEncoder(-1, 2)


def test_record_encoder_writes_encode_records_bytes_and_refuses_what_it_refuses() -> None:
    from tvf_mesh.net.wire import RecordEncoder, WireError, decode, encode_record

    enc = RecordEncoder(4, inc=77)
    tel = {"role": "follower", "x": [0.1, -2.5, 3.0, 4.0], "c": 1.25, "src": [0, 6], "age_rx_ms": [0.3, 0.2],
           "degraded": 0, "ok": True, "none": None}
    fast = enc.encode("tel", 9, 0.045, 123, tel)
    assert fast == encode_record("tel", 4, 9, 0.045, 123, tel, inc=77)  # the same bytes
    m = decode(fast)
    assert m.kind == "tel" and m.seq == 9 and m.inc == 77 and m.body == tel
    # what the fast path does not take still encodes as before (numpy values, None in a list,
    # nested maps, ints past its bounds) ...
    other = {"x": np.array([1.0, 2.0]), "ages": [None, 1.0], "links": {"0": {"lost": 0}}, "epoch_ns": 1 << 60}
    assert enc.encode("stats", 1, 0.5, 7, other) == encode_record("stats", 4, 1, 0.5, 7, other, inc=77)
    # ... and what the decoder would reject is refused with the precise error
    for bad, why in (({"x": [1.0, math.nan]}, "expected a finite float"), ({"x": [1e16]}, "1e\\+15"),
                     ({"k" * 65: 1.0}, "64 chars")):
        with pytest.raises(WireError, match=why):
            enc.encode("tel", 2, 0.5, 7, bad)


def _exact_check_map(d: dict[Any, Any], path: str, depth: int) -> None:
    """The body check without its fast paths: every field and item through wire._check_scalar."""
    for k, x in d.items():
        if type(k) is not str:
            raise Rejection("type", f"field {path!r}: expected str keys, got {wire._got(k)}")
        if len(k) > wire.MAX_BODY_KEY_CHARS:
            raise Rejection("length", f"field {path!r}: expected keys of at most {wire.MAX_BODY_KEY_CHARS} chars, "
                                      f"got {wire._got(k)}")
        p = f"{path}.{k}"
        if type(x) is dict:
            if depth >= wire.MAX_BODY_DEPTH:
                raise Rejection("type", f"field {p!r}: expected a scalar or list (maps nest at most "
                                        f"{wire.MAX_BODY_DEPTH} deep), got dict")
            _exact_check_map(x, p, depth + 1)
        elif type(x) is list:
            if len(x) > wire.MAX_BODY_LIST_ITEMS:
                raise Rejection("length", f"field {p!r}: expected at most {wire.MAX_BODY_LIST_ITEMS} items, got {len(x)}")
            for i, xi in enumerate(x):
                if type(xi) is list or type(xi) is dict:
                    raise Rejection("type", f"field {f'{p}[{i}]'!r}: expected int, float, bool, None or str, "
                                            f"got {wire._got(xi)}")
                wire._check_scalar(xi, f"{p}[{i}]")
        else:
            wire._check_scalar(x, p)


_body_scalars = (st.none() | st.booleans() | st.integers(-(1 << 65), 1 << 65) | st.floats(allow_nan=True, allow_infinity=True)
                 | st.sampled_from([1e15, -1e15, 1.0000001e15, -2e15]) | st.text(max_size=3)
                 | st.sampled_from(["x" * 256, "x" * 257]) | st.binary(max_size=2))
_body_values = st.recursive(_body_scalars | st.lists(_body_scalars, max_size=6),
                            lambda inner: st.dictionaries(st.text(max_size=3) | st.sampled_from(["k" * 65]), inner,
                                                          max_size=4) | st.lists(inner, max_size=3), max_leaves=12)


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(body=st.dictionaries(st.text(max_size=4) | st.integers(0, 3), _body_values, max_size=6))
def test_fuzz_body_fast_paths_accept_and_refuse_what_the_exact_checks_do(body: dict[Any, Any]) -> None:
    """The body check's fast paths (floats, number lists checked by sum/min/max, ints, bools and None
    without building a path) against every value through the exact checks: the same verdict and
    the same first complaint, word for word."""
    try:
        _exact_check_map(body, "body", 1)
    except Rejection as r:
        with pytest.raises(Rejection) as exc:
            wire._check_map(body, "body", 1)
        assert (exc.value.reason, exc.value.detail) == (r.reason, r.detail)
        return
    wire._check_map(body, "body", 1)


def test_telemetry_body_with_missing_ages_is_accepted_and_a_bad_age_named() -> None:
    body = {"role": "follower", "age_tick_ms": [None, 5.0], "tick_ages": [1, None, 0, 2], "src": [0, 6]}
    wire._check_map(body, "body", 1)
    for bad, detail in (([None, math.inf], "field 'body.age_tick_ms[1]': expected a finite float, got inf"),
                        ([None, 2e15], "field 'body.age_tick_ms[1]': expected |x| <= 1e+15, got 2000000000000000.0"),
                        ([None, b"x"], "field 'body.age_tick_ms[1]': expected int, float, bool, None or str, got bytes")):
        with pytest.raises(Rejection) as exc:
            wire._check_map({**body, "age_tick_ms": bad}, "body", 1)
        assert exc.value.detail.startswith(detail), exc.value.detail


# -- the fixed layout of "obs" messages (wire._obs_layout) ---------------------------------------

_EDGE_FLOATS = st.sampled_from([0.0, -0.0, 1e12, -1e12, 1e12 * (1 + 1e-15), math.inf, -math.inf, math.nan, 5e-324, 1.5])
_VALUES = st.floats(allow_nan=True, allow_infinity=True, width=64) | _EDGE_FLOATS
_UINTS = st.sampled_from([0, 1, 127, 128, 2**32, 2**53 - 1, 2**53, 2**63 - 1, 2**63, 2**64 - 1]) | st.integers(0, 2**64 - 1)


def _general(payload: bytes, n: int, monkeypatch: pytest.MonkeyPatch) -> tuple[str, Any]:
    """What the general path (msgpack and the checks) makes of a payload: ("ok", msg) or (reason, detail)."""
    with monkeypatch.context() as mp:
        mp.setattr(wire, "_obs_layout", lambda _n: None)
        try:
            return "ok", decode(payload, n=n)
        except Rejection as r:
            return r.reason, r.detail


def _verdict(payload: bytes, n: int) -> tuple[str, Any]:
    try:
        return "ok", decode(payload, n=n)
    except Rejection as r:
        return r.reason, r.detail


def _layout_payload(n: int, head: tuple[int, int, int, float, int], vals: list[float]) -> bytes:
    """A payload of the layout with any values, the checks bypassed (what a faulty sender could put)."""
    lay = wire._obs_layout(n)
    assert lay is not None
    return wire._pack_obs(lay, wire._obs_args(lay), head[0], head[1], head[2], head[3], head[4], vals)


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(n=st.integers(1, 4), data=st.data())
def test_fuzz_the_obs_layout_decodes_what_the_general_path_does(n: int, data: st.DataObject,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """Payloads of the fixed layout with any header values and vector values (out of range, NaN,
    inf, the bounds) and then damaged (a byte changed, cut, extended): the layout's fast path and the
    general path (msgpack and the exact checks) reach the same verdict, the same message when they
    accept and the same first complaint when they refuse, word for word."""
    if data.draw(st.integers(0, 3)):  # mostly a valid header and in-range values, one of them perhaps bad
        head = (data.draw(_UINTS), data.draw(st.integers(0, 2**63 - 1)), data.draw(st.integers(0, 2**53 - 1)),
                data.draw(st.floats(-1e9, 1e9)), data.draw(st.integers(0, 2**63 - 1)))
        vals = data.draw(st.lists(st.floats(-1e12, 1e12), min_size=2 * n, max_size=2 * n))
        if data.draw(st.booleans()):
            vals[data.draw(st.integers(0, 2 * n - 1))] = data.draw(_VALUES)
    else:
        head = (data.draw(_UINTS), data.draw(_UINTS), data.draw(_UINTS), data.draw(_VALUES), data.draw(_UINTS))
        vals = data.draw(st.lists(_VALUES, min_size=2 * n, max_size=2 * n))
    payload = _layout_payload(n, head, vals)
    how = data.draw(st.sampled_from(["as is", "byte", "cut", "extend", "other n"]))
    if how == "byte":
        i = data.draw(st.integers(0, len(payload) - 1))
        payload = payload[:i] + bytes([data.draw(st.integers(0, 255))]) + payload[i + 1:]
    elif how == "cut":
        payload = payload[: data.draw(st.integers(0, len(payload) - 1))]
    elif how == "extend":
        payload = payload + data.draw(st.binary(min_size=1, max_size=9))
    m = n + 1 if how == "other n" else n
    fast, general = _verdict(payload, m), _general(payload, m, monkeypatch)
    assert fast[0] == general[0], (fast, general)
    assert fast[1] == general[1], (fast, general)  # ObserverMsg.__eq__ compares the arrays too
    if fast[0] == "ok":
        assert fast[1].w.flags.writeable is False and fast[1].v.flags.writeable is False


def test_the_obs_layout_is_plain_msgpack_and_both_encoders_write_it() -> None:
    from tvf_mesh.net.wire import OBS_LAYOUT_MAX_N, ObserverEncoder

    w, v = np.array([0.5, -1.0, 2.0]), np.array([3.0, 1e-300, -7.25])
    fast = ObserverEncoder(6, 3, inc=1_797_942_425_039_320).encode(42, 0.21, 1_797_942_425_039_320_869, w, v)
    assert fast == encode_observer(6, 42, 0.21, 1_797_942_425_039_320_869, w, v, inc=1_797_942_425_039_320)
    lay = wire._obs_layout(3)
    assert lay is not None and len(fast) == lay.packer.size
    # any msgpack reader: the same map a minimal encoding gives (ints are ints, whatever their width)
    assert msgpack.unpackb(fast) == {"ver": 2, "kind": "obs", "id": 6, "inc": 1_797_942_425_039_320, "seq": 42,
                                     "t": 0.21, "sent_ns": 1_797_942_425_039_320_869, "w": w.tolist(), "v": v.tolist()}
    # a minimal encoding (another sender's) takes the general path to the same message
    minimal = msgpack.packb(msgpack.unpackb(fast))
    assert minimal != fast and decode(minimal, n=3) == decode(fast, n=3)
    # beyond a fixarray's 15 items: msgpack's own encoding, decoded the general way
    big = np.arange(OBS_LAYOUT_MAX_N + 1, dtype=np.float64)
    wide = ObserverEncoder(1, OBS_LAYOUT_MAX_N + 1).encode(0, 0.0, 1, big, big)
    assert wire._obs_layout(OBS_LAYOUT_MAX_N + 1) is None and wide == msgpack.packb(msgpack.unpackb(wide))
    assert decode(wide, n=OBS_LAYOUT_MAX_N + 1).w.tolist() == big.tolist()


def test_the_recorders_log_decode_takes_the_layout_and_still_counts_replays_and_damage() -> None:
    keys = SwarmKeys("lay")
    d = Decoder(keys, 2, senders=[3])
    enc = wire.ObserverEncoder(3, 2, inc=5)
    good = [enc.encode(k, 0.005 * k, 10 + k, np.array([k, 1.0]), np.array([2.0, -k])) for k in range(4)]
    bad = _layout_payload(2, (3, 5, 9, math.nan, 1), [0.0] * 4)  # the layout, t NaN: non_finite
    log = wire.encode_obs_log([good[0], good[2], good[1], bad, good[3]])  # good[1] arrives late: replayed
    key, rows = d.decode_log_fields(keys.obslog(3), log)
    assert key == keys.obs(3) and [r["seq"] for r in rows] == [0, 2, 3]
    assert rows[1] == {"id": 3, "inc": 5, "seq": 2, "t": 0.01, "sent_ns": 12, "w": [2.0, 1.0], "v": [2.0, -2.0]}
    assert dict(d.rejected) == {"replayed": 1, "non_finite": 1} and d.accepted == 3
