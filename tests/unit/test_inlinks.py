"""The compiled receive path (tvf_mesh.agents.inlinks.InLinks) against its reference: the Decoder
and one LinkBuffer per link, with the selection the follower made with them before it was compiled.

Random streams for three in-links carry what a link can do to samples: gaps, duplicates,
reordering, sender restarts, samples of another encoder's layout, bit flips, foreign senders, NaN
and out-of-range values, release delays and drops of the in-process impairment, and ticks with and
without data. After every tick the step's inputs (msgs, have, t_samples) and the telemetry's ages
must be the same, and at the end every link's summary, the rejection counts and the restarts.
"""

from __future__ import annotations

import struct
from collections import Counter
from typing import Any

import msgpack
import numpy as np
import pytest

from tvf_mesh.agents.inlinks import AGE_RING, InLinks, SampleWriter
from tvf_mesh.agents.step import LinkBuffer
from tvf_mesh.errors import WireError
from tvf_mesh.net.keys import SwarmKeys
from tvf_mesh.net.wire import Decoder, ObserverEncoder, ObserverMsg, Rejection, obs_layout_template

N = 3
PERIOD = 0.005
ORDER = [2, 5, 7]
KEYS = SwarmKeys("inl")
# what a link does to a sample, and how often
MIX = {"layout": 0.6, "gap": 0.06, "dup": 0.04, "old": 0.04, "restart": 0.01, "msgpack": 0.05, "flip": 0.05,
       "foreign": 0.04, "nan": 0.03, "range": 0.03, "short": 0.05}


def layout(sender: int, inc: int, seq: int, t: float, sent_ns: int, w: np.ndarray, v: np.ndarray) -> bytes:
    """A payload of the fixed layout with any values (the encoder refuses NaN and huge ones)."""
    tmpl, _, slots = obs_layout_template(N)
    b = bytearray(tmpl.tobytes())
    ints = [sender, inc, seq]
    for q, o in enumerate(slots.tolist()):
        x = ints[q] if q < 3 else sent_ns if q == 4 else None
        b[o:o + 8] = struct.pack(">Q", x) if x is not None else struct.pack(">d", [t, *w, *v][0 if q == 3 else q - 4])
    return bytes(b)


class Reference:
    """The follower's receive path before it was compiled (Follower._drain and the selection loop
    of Follower.step at 2f65116), with the impairment's draw taken for every message of a link."""

    def __init__(self) -> None:
        self.dec = Decoder(KEYS, N, senders=set(ORDER))
        self.links = {j: LinkBuffer(j, PERIOD) for j in ORDER}
        self.msgs = np.zeros((len(ORDER), 2 * N))
        self.have = np.zeros(len(ORDER), dtype=np.bool_)
        self.ts = np.zeros(len(ORDER))
        self.tick_ages: list[int | None] = []
        self.impaired = {j: 0 for j in ORDER}
        self.edge = {KEYS.obs(j): e for e, j in enumerate(ORDER)}

    def tick(self, items: list[tuple[str, bytes, int]], t: float, now: int | None, off: int,
             delays: Any) -> tuple[list[float | None], list[float | None]]:
        for key, payload, rx in items:
            rx += off
            e = self.edge.get(key, -1)
            d = delays(e) if delays is not None and e >= 0 else 0.0
            try:
                m = self.dec.decode(key, payload)
            except Rejection as r:
                if r.reason == "replayed":
                    parsed = KEYS.parse(key)
                    if parsed is not None and parsed[1] in self.links:
                        self.links[int(parsed[1])].late()
                continue
            assert isinstance(m, ObserverMsg)
            if d != d:
                self.impaired[m.sender] += 1
                continue
            self.links[m.sender].offer(m, rx + int(d * 1e9))
        ages_tick: list[float | None] = []
        ages_rx: list[float | None] = []
        for e, j in enumerate(ORDER):
            held = self.links[j].select(t, now)
            if held is None:
                self.tick_ages.append(None)
                ages_tick.append(None)
                ages_rx.append(None)
                continue
            self.have[e] = True
            self.tick_ages.append(self.links[j].last_steps)
            self.msgs[e] = held.msg.wv
            self.ts[e] = held.msg.t
            ages_tick.append((t - held.msg.t) * 1e3)
            ages_rx.append((held.rx_ns - held.msg.sent_ns) / 1e6)
        return ages_tick, ages_rx


def _stream(seed: int, ticks: int, impaired: bool) -> tuple[Reference, InLinks, Counter[str]]:
    rng = np.random.default_rng(seed)
    ref = Reference()
    fast = InLinks(ORDER, N, PERIOD, Decoder(KEYS, N, senders=set(ORDER)), KEYS.obs, tick_ages_cap=64,
                   max_delay_s=0.02 if impaired else 0.0)
    inc = {j: 1_765_000_000_000_000 + j for j in ORDER}
    seq = {j: 0 for j in ORDER}
    sent: dict[int, list[bytes]] = {j: [] for j in ORDER}
    kinds: Counter[str] = Counter()
    # the impairment's draws: the same sequence for both (one per message of a link, in order)
    draws = rng.uniform(0.0, 0.015, size=100_000)
    draws[rng.random(draws.size) < 0.05] = np.nan
    pos = {"ref": 0, "fast": 0}

    def drawer(who: str) -> Any:
        def delays(e: int) -> float:
            i = pos[who]
            pos[who] = i + 1
            return float(draws[i])

        return delays if impaired else None

    off = 7_000
    slots = obs_layout_template(N)[2].tolist()
    for k in range(ticks):
        t = k * PERIOD
        items: list[tuple[str, bytes, int]] = []
        for _ in range(int(rng.choice([0, 1, 2, 3, 3, 4, 6]))):
            j = int(rng.choice(ORDER))
            kind = str(rng.choice(list(MIX), p=list(MIX.values())))
            kinds[kind] += 1
            if kind == "restart":
                inc[j] += int(rng.integers(1, 10**6))
                seq[j] = 0
            elif kind == "gap":
                seq[j] += int(rng.integers(1, 5))
            w = rng.normal(size=N)
            v = rng.normal(size=N)
            if kind == "nan":
                w[int(rng.integers(0, N))] = np.nan
            elif kind == "range":
                v[0] = 2e12
            t_s = seq[j] * PERIOD + float(rng.choice([0.0, 0.0, 0.001, 0.002, -0.004]))
            sender = j if kind != "foreign" else int(rng.choice([1, 3, j + 100]))
            sent_ns = 10**18 + k * 5_000_000
            if kind == "msgpack":  # another encoder: valid, not the fixed layout
                payload = msgpack.packb({"ver": 2, "kind": "obs", "id": sender, "inc": inc[j], "seq": seq[j], "t": t_s,
                                         "sent_ns": sent_ns, "w": w.tolist(), "v": [int(x) for x in v]})
            else:
                payload = layout(sender, inc[j], seq[j], t_s, sent_ns, w, v)
            if kind in ("dup", "old") and sent[j]:
                payload = sent[j][-1] if kind == "dup" else sent[j][int(rng.integers(0, len(sent[j])))]
            elif kind == "flip":  # anywhere but inc and seq (a huge one would reject the rest of the stream)
                b = bytearray(payload)
                at = [q for q in range(len(b)) if not slots[1] <= q < slots[3]]
                b[int(rng.choice(at))] ^= 1 << int(rng.integers(0, 8))
                payload = bytes(b)
            elif kind == "short":
                payload = payload[: int(rng.integers(0, len(payload)))]
            if kind not in ("dup", "old"):
                sent[j].append(payload)
                seq[j] += 1
            items.append((KEYS.obs(j), payload, sent_ns + int(rng.integers(0, 3_000_000))))
        now = 10**18 + k * 5_000_000 + 4_000_000 if impaired else None
        a_tick, a_rx = ref.tick(items, t, now, off, drawer("ref"))
        fast.tick(items, t, now, off, drawer("fast"))
        assert pos["ref"] == pos["fast"]
        f_tick, f_rx = fast.ages_ms()
        assert np.array_equal(fast.have, ref.have), f"tick {k}"
        assert np.array_equal(fast.msgs, ref.msgs), f"tick {k}"
        assert np.array_equal(fast.t_samples, ref.ts), f"tick {k}"
        assert f_tick == pytest.approx(a_tick, abs=1e-9) and f_rx == pytest.approx(a_rx, abs=1e-9), f"tick {k}"
        if k % 4 == 3:
            width = 4 * len(ORDER)
            assert fast.take_tick_ages(width) == [None] * (width - len(ref.tick_ages)) + ref.tick_ages
            ref.tick_ages = []
    return ref, fast, kinds


@pytest.mark.parametrize("impaired", [False, True])
def test_compiled_receive_path_matches_decoder_and_link_buffers(impaired: bool) -> None:
    ref, fast, kinds = _stream(20261224 + impaired, 3000, impaired)
    for j in ORDER:
        want = ref.links[j].summary()
        got = fast.summary(j)
        for name in ("age_rx_ms", "age_tick_ms"):
            assert got.pop(name) == pytest.approx(want.pop(name), abs=1e-9), (j, name)
        assert got == want, j
        assert fast.impaired_lost(j) == ref.impaired[j]
    assert fast.decoder.rejected == ref.dec.rejected
    assert fast.restarts_seen() == {j: n for j, n in ref.dec.restarts.items() if n}
    # the streams did what they are for (seeded): every kind, and the paths they exercise
    assert set(kinds) >= {"layout", "gap", "dup", "old", "restart", "msgpack", "flip", "foreign", "nan", "range",
                          "short"}
    assert {"replayed", "wrong_key", "non_finite", "out_of_range", "msgpack"} <= set(ref.dec.rejected)
    assert fast.decoder.accepted > 100  # samples of another layout: accepted by the Decoder, then offered
    summ = [ref.links[j].summary() for j in ORDER]
    assert all(s["lost"] > 0 and s["reordered"] > 0 and s["restarts"] > 0 for s in summ)  # type: ignore[operator]
    if impaired:
        assert all(ref.impaired[j] > 0 for j in ORDER)
        assert sum(int(s["superseded"]) for s in summ) > 0  # type: ignore[call-overload]


def test_statistics_survive_more_ages_than_a_ring_holds() -> None:
    """Ages gathered over more ticks than AGE_RING are flushed into the series, none lost."""
    fast = InLinks([4], N, PERIOD, Decoder(KEYS, N, senders={4}), KEYS.obs, tick_ages_cap=8)
    enc = ObserverEncoder(4, N, inc=1)
    ticks = 3 * AGE_RING + 17
    for k in range(ticks):
        payload = enc.encode(k, k * PERIOD, 10**18 + k * 5_000_000, np.ones(N), np.zeros(N))
        fast.tick([(KEYS.obs(4), payload, 10**18 + k * 5_000_000 + 250_000)], k * PERIOD, None)
        fast.take_tick_ages(1)
    s = fast.summary(4)
    assert (s["received"], s["lost"], s["delivery"], s["age_steps"]) == (ticks, 0, 1.0, {"0": ticks})
    assert fast.age_rx[0].count == ticks and fast.age_tick[0].count == ticks
    assert s["age_rx_ms"] == pytest.approx({"p50": 0.25, "p99": 0.25, "max": 0.25})


def test_layout_template_is_the_encoders_bytes() -> None:
    tmpl, mask, slots = obs_layout_template(N)
    payload = ObserverEncoder(9, N, inc=3).encode(11, 0.5, 42, np.arange(N, dtype=float), -np.ones(N))
    b = np.frombuffer(payload, dtype=np.uint8)
    assert b.shape == tmpl.shape and np.array_equal(b[mask == 1], tmpl[mask == 1])
    assert slots.shape == (5 + 2 * N,) and np.all(mask[slots] == 0)
    assert [int.from_bytes(payload[o:o + 8], "big") for o in slots[:3]] == [9, 3, 11]
    with pytest.raises(ValueError, match=r"expected 1\.\.15"):
        obs_layout_template(16)


def test_without_a_fixed_layout_every_sample_goes_through_the_decoder() -> None:
    """n > 15 has no fixed layout: each sample is decoded by the Decoder, then offered."""
    n = 16
    fast = InLinks([4], n, PERIOD, Decoder(KEYS, n, senders={4}), KEYS.obs, tick_ages_cap=8)
    enc = ObserverEncoder(4, n, inc=1)
    payload = b""
    for k in range(50):
        w = np.full(n, float(k))
        payload = enc.encode(k, k * PERIOD, 10**18 + k, w, -w)
        fast.tick([(KEYS.obs(4), payload, 10**18 + k + 1_000)], k * PERIOD, None)
        fast.take_tick_ages(1)
        assert fast.have[0] and fast.msgs[0, 0] == k and fast.msgs[0, n] == -k and fast.t_samples[0] == k * PERIOD
    fast.tick([(KEYS.obs(4), payload, 10**18)], 50 * PERIOD, None)  # a replay
    s = fast.summary(4)
    assert (s["received"], s["reordered"], s["delivery"]) == (50, 1, 1.0)
    assert fast.decoder.accepted == 50 and fast.decoder.rejected == {"replayed": 1}
    assert s["age_rx_ms"] == pytest.approx({"p50": 0.001, "p99": 0.001, "max": 0.001})


def test_sample_writer_writes_the_encoders_bytes_and_refuses_what_it_refuses() -> None:
    rng = np.random.default_rng(7)
    row = np.zeros(2 * N + 1)  # a follower's state row: w, v, c
    wv = row[: 2 * N]
    writer = SampleWriter(9, N, 1_765_000_000_123_456, wv)
    enc = ObserverEncoder(9, N, inc=1_765_000_000_123_456)
    for k in range(500):
        row[:] = rng.normal(scale=10.0 ** float(rng.integers(-3, 12)), size=2 * N + 1)
        t, sent = float(rng.uniform(-1e9, 1e9)), int(rng.integers(0, 2**63 - 1))
        assert writer.encode(k, t, sent) == enc.encode(k, t, sent, wv[:N].copy(), wv[N:].copy())
    for bad in (np.nan, np.inf, 1.5e12):
        row[1] = bad
        with pytest.raises(WireError, match="field 'w'"):
            writer.encode(1, 0.0, 0)
    row[1] = 0.0
    for seq, t, sent in ((-1, 0.0, 0), (2**53, 0.0, 0), (1, 2e9, 0), (1, float("nan"), 0), (1, 0.0, -5)):
        with pytest.raises(WireError):
            writer.encode(seq, t, sent)
    assert writer.encode(3, 0.25, 7) == enc.encode(3, 0.25, 7, wv[:N].copy(), wv[N:].copy())
    with pytest.raises(ValueError, match="C-contiguous float64"):
        SampleWriter(9, N, 1, np.zeros((2, 2 * N))[:, 0])


def test_a_full_link_drops_its_oldest_sample_counted_superseded() -> None:
    """Room for ``pending`` samples waiting for a tick: one more drops the oldest (a newer one is
    there), counted superseded; the tick still takes the newest."""
    fast = InLinks([4], N, PERIOD, Decoder(KEYS, N, senders={4}), KEYS.obs, tick_ages_cap=8, pending=2)
    enc = ObserverEncoder(4, N, inc=1)
    items = [(KEYS.obs(4), enc.encode(k, k * PERIOD, 10**18, np.full(N, float(k)), np.zeros(N)), 10**18)
             for k in range(3)]
    fast.tick(items, 2 * PERIOD, None)
    s = fast.summary(4)
    assert (s["received"], s["superseded"], fast.msgs[0, 0], fast.t_samples[0]) == (3, 1, 2.0, 2 * PERIOD)
