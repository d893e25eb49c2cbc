"""Fuzzing the receive path with 100 000 generated inputs: the decoder never raises anything but a
counted Rejection, and an Example 1 follower fed every accepted message keeps a finite state.

A seeded generator (not hypothesis: 100 000 hypothesis examples take minutes) draws from the
families the issue names: random bytes, truncated and oversized msgpack, wrong types and lengths,
NaN/Inf and huge values, unknown versions, kinds, fields and senders, wrong keys, and replayed or
out-of-order sequence numbers (one stateful Decoder sees them all, as an agent would).
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import msgpack
import numpy as np
import pytest

from tests.conftest import scenario_and_gains
from tvf_mesh.agents.inlinks import InLinks
from tvf_mesh.agents.step import FollowerStep, LinkBuffer
from tvf_mesh.model.local import local_view
from tvf_mesh.net.keys import SwarmKeys
from tvf_mesh.net.wire import MAX_MESSAGE_BYTES, REASONS, Decoder, ObserverMsg, Rejection

pytestmark = pytest.mark.timeout(300)

INPUTS = 100_000
DT = 0.005


def _values(rng: np.random.Generator) -> Any:
    pick = int(rng.integers(0, 12))
    return [
        None, True, int(rng.integers(-(2**62), 2**62)), float("nan"), float("inf"), -float("inf"), 1e308,
        "x" * int(rng.integers(0, 9)), b"\x00\xff", [1.0] * int(rng.integers(0, 9)), {"a": 1}, 2**64 - 1,
    ][pick]


def _numbers(rng: np.random.Generator, n: int) -> list[Any]:
    k = int(rng.choice([n, n, n, n - 1, n + 1, 0]))
    out: list[Any] = list(rng.normal(scale=10.0 ** float(rng.integers(-3, 15)), size=k))
    if out and rng.random() < 0.5:
        out[int(rng.integers(0, len(out)))] = _values(rng)
    return out


def test_100k_generated_inputs_zero_crashes_finite_agent(capsys: pytest.CaptureFixture[str]) -> None:
    sc, gains = scenario_and_gains("example1")
    n = sc.dynamics.n
    me = 1
    view = local_view(sc, gains, me)
    ins = view.in_neighbours
    keys = SwarmKeys(sc.name)
    dec = Decoder(keys, n, senders=set(ins))
    step = FollowerStep(view, "continuous", DT, "derivative")
    links = {j: LinkBuffer(j, DT) for j in ins}
    # the agents' path: the compiled in-links with their own Decoder, fed the same messages, ticking
    # a second step; it must select what the Decoder + LinkBuffer path selects, tick by tick
    # (this stream ticks once per 50-200 inputs: room for all of them, as LinkBuffer's list has)
    fast = InLinks(ins, n, DT, Decoder(keys, n, senders=set(ins)), keys.obs, tick_ages_cap=64, pending=4096)
    step2 = FollowerStep(view, "continuous", DT, "derivative")
    batch: list[tuple[str, bytes, int]] = []
    rng = np.random.default_rng(20261214)
    seq = {j: 0 for j in ins}
    inc = {j: 1_765_000_000_000_000 for j in ins}  # per-sender incarnation (start time, us)
    restarts = 0
    heard: set[int] = set()
    families: Counter[str] = Counter()
    crashes: list[str] = []
    accepted = 0
    k = 0
    for i in range(INPUTS):
        fam = str(rng.choice(["bytes", "valid", "truncated", "flipped", "mutated", "replay", "restart", "key",
                              "oversize"], p=[0.15, 0.15, 0.15, 0.15, 0.24, 0.08, 0.01, 0.05, 0.02]))
        families[fam] += 1
        j = int(rng.choice(ins)) if rng.random() < 0.9 else int(rng.integers(0, 9))
        key = keys.obs(j)
        m: dict[str, Any] = {"ver": 2, "kind": "obs", "id": j, "inc": inc.get(j, 1), "seq": seq.get(j, 0) + 1, "t": k * DT,
                             "sent_ns": 10**18 + i, "w": list(rng.normal(size=n)), "v": list(rng.normal(size=n))}
        if fam == "bytes":
            payload = rng.bytes(int(rng.integers(0, 300)))
        elif fam == "oversize":
            payload = msgpack.packb({**m, "w": [0.0] * (MAX_MESSAGE_BYTES // 8)}, use_bin_type=True)
        else:
            if fam == "mutated":
                for _ in range(int(rng.integers(1, 4))):
                    f = str(rng.choice(["ver", "kind", "id", "inc", "seq", "t", "sent_ns", "w", "v", "extra", "drop"]))
                    if f in ("w", "v"):
                        m[f] = _numbers(rng, n)
                    elif f == "drop":
                        m.pop(str(rng.choice(list(m))), None)
                    elif f == "extra":
                        m[str(rng.integers(0, 99))] = _values(rng)
                    elif f == "ver":
                        m[f] = int(rng.choice([0, 1, 3, 255]))
                    else:
                        m[f] = _values(rng)
            elif fam == "replay":
                if rng.random() < 0.5:
                    m["seq"] = max(0, seq.get(j, 0) - int(rng.integers(0, 3)))  # duplicate or older
                else:
                    m["inc"] = max(0, inc.get(j, 1) - int(rng.integers(1, 10**6)))  # an earlier incarnation
            elif fam == "restart":  # the sender came back: a larger incarnation counting from 0
                m["inc"], m["seq"] = inc.get(j, 1) + int(rng.integers(1, 10**7)), 0
            elif fam == "key":
                key = str(rng.choice([keys.obs(j + 1), keys.telemetry(j), "tvf/other/obs/1", keys.epoch, ""]))
            payload = msgpack.packb(m, use_bin_type=True)
            if fam == "truncated":
                payload = payload[: int(rng.integers(0, len(payload)))]
            elif fam == "flipped":
                b = bytearray(payload)
                for _ in range(int(rng.integers(1, 4))):
                    b[int(rng.integers(0, len(b)))] ^= 1 << int(rng.integers(0, 8))
                payload = bytes(b)
        if type(key) is str and type(payload) is bytes:
            batch.append((key, payload, 10**18 + i))
        try:
            msg = dec.decode(key, payload)
        except Rejection as r:
            if r.reason not in REASONS:
                crashes.append(f"input {i} ({fam}): unknown reason {r.reason}")
            continue
        except Exception as e:  # anything but a Rejection is a crash
            crashes.append(f"input {i} ({fam}): {type(e).__name__}: {e}")
            continue
        accepted += 1
        if isinstance(msg, ObserverMsg):
            if msg.inc != inc[msg.sender]:  # the first message of a sender sets its incarnation
                restarts += msg.sender in heard
                inc[msg.sender], seq[msg.sender] = msg.inc, msg.seq
            heard.add(msg.sender)
            seq[msg.sender] = max(seq[msg.sender], msg.seq)
            links[msg.sender].offer(msg, 10**18 + i)
        if i % 50 == 0:  # the agent ticks on whatever it kept
            msgs = np.zeros((len(ins), 2 * n))
            have = np.zeros(len(ins), dtype=np.bool_)
            ts = np.zeros(len(ins))
            for e, jj in enumerate(ins):
                held = links[jj].select(k * DT)
                if held is not None:
                    msgs[e] = np.concatenate([held.msg.w, held.msg.v])
                    have[e] = True
                    ts[e] = held.msg.t
            step.tick(np.zeros(n), msgs, have, k, ts)
            try:
                fast.tick(batch, k * DT, None)
            except Exception as e:  # the compiled path must not raise either
                crashes.append(f"inputs to {i}: InLinks: {type(e).__name__}: {e}")
            batch = []
            assert np.array_equal(fast.have, have) and np.array_equal(fast.t_samples[have], ts[have]), f"input {i}"
            assert np.array_equal(fast.msgs[have], msgs[have]), f"input {i}"
            step2.tick(np.zeros(n), fast.msgs, fast.have, k, fast.t_samples)
            k += 1
            assert step.finite() and step2.finite(), f"agent state non-finite after input {i}"
    fast.tick(batch, k * DT, None)  # the inputs after the last tick, on both paths
    for jj in ins:
        links[jj].select(k * DT)
    rejected = sum(dec.rejected.values())
    with capsys.disabled():
        print(f"\nfuzz: {INPUTS} inputs tried ({dict(families)}); accepted {accepted}, rejected {rejected} "
              f"by reason {dict(dec.rejected)}; crashes {len(crashes)}; agent ticks {k}, state finite, "
              f"non-finite steps refused by the guard {step.guard_rejects}")
    assert crashes == []
    assert accepted + rejected == INPUTS
    assert dec.accepted == accepted
    # every family was generated and several reasons fired
    assert set(families) == {"bytes", "valid", "truncated", "flipped", "mutated", "replay", "restart", "key",
                             "oversize"}
    assert restarts > 100 and sum(dec.restarts.values()) == restarts
    assert {"msgpack", "oversize", "replayed", "wrong_key", "non_finite", "length", "version"} <= set(dec.rejected)
    assert accepted > 10_000
    assert step.finite()
    assert step.guard_rejects > 0  # the huge-but-finite inputs did reach the guard (seeded: 14)
    # the compiled path counted what the Decoder + LinkBuffer path counted
    assert fast.decoder.rejected == dec.rejected
    for j in ins:
        want, got = links[j].summary(), fast.summary(j)
        for f in ("received", "first_seq", "last_seq", "restarts", "delivery", "missing_ticks", "superseded",
                  "age_steps"):
            assert got[f] == want[f], (j, f)
