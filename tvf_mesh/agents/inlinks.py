"""A follower's in-links, compiled: the receive path of every tick in one C call.

What :class:`tvf_mesh.agents.step.LinkBuffer` does per link (count, hold pending samples, pick the
one a tick uses, keep its ages) and what :class:`tvf_mesh.net.wire.Decoder` does per observer
sample (the fixed layout's checks, the key's sender, the (incarnation, sequence) order), for all
in-links at once, on arrays. Why: at 200 Hz every tick meets cold caches (the other processes ran
in between), and there the Python path cost 30-45 us of a 130-170 us follower tick for two
in-neighbours (decode, offer, select, copy), several times its warm cost; one compiled call touches
a fraction of the code and data.

LinkBuffer stays the reference: tests/unit/test_inlinks.py holds this to it and to the Decoder on
random sequences (gaps, duplicates, reordering, restarts, delayed release). Anything the fast path
does not take (another layout, a value out of range, a replay, a foreign sender) returns to Python
at that message, in arrival order, and goes through the Decoder, which says what is wrong and
counts it; an accepted sample of another layout is then offered as its values.
"""

from __future__ import annotations

import ctypes
import logging
import math
import struct
from array import array
from collections.abc import Callable, Sequence
from typing import Any, cast

import numpy as np

from tvf_mesh.agents.inlinks_kernel import (
    ADM_INC,
    ADM_RESTARTS,
    ADM_SEQ,
    ADMIT_ONLY,
    AGE_RING,
    EVENTS,
    FIRST,
    FLUSH,
    GAPS,
    IMPAIRED,
    INC,
    LAST,
    META,
    MISSING,
    NAGE,
    NG,
    NI,
    NRX,
    OFFER_ONLY,
    RECEIVED,
    REORDERED,
    RESTARTS,
    SPAN_BEFORE,
    SUPERSEDED,
    TA_N,
    TAKE,
)
from tvf_mesh.agents.step import age_percentiles
from tvf_mesh.net.ticker import Series
from tvf_mesh.net.wire import (
    OBS_LAYOUT_MAX_N,
    Decoder,
    ObserverEncoder,
    ObserverMsg,
    Rejection,
    obs_layout_template,
)

log = logging.getLogger(__name__)

_ABI: Any = None


def load() -> None:
    """Load the compiled kernel now (from numba's cache: ~0.1-0.4 s; compiled on a fresh clone),
    before an agent says it is ready."""
    _entry()
    _writer_entry()


def _entry() -> Any:
    global _ABI
    if _ABI is None:
        from tvf_mesh.agents.inlinks_abi import receive as fn

        proto = ctypes.CFUNCTYPE(ctypes.c_int64, ctypes.c_char_p, ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64,
                                 ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64)
        _ABI = (proto(cast(int, fn.address)), fn)  # the cfunc object stays referenced with its address
    return _ABI[0]


_WRITE: Any = None


def _writer_entry() -> Any:
    global _WRITE
    if _WRITE is None:
        from tvf_mesh.agents.inlinks_abi import write as fn

        proto = ctypes.CFUNCTYPE(ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64, ctypes.c_double,
                                 ctypes.c_int64)
        _WRITE = (proto(cast(int, fn.address)), fn)
    return _WRITE[0]


class SampleWriter:
    """A follower's observer samples in the fixed layout, written by compiled code from where its
    step keeps them: ``wv`` (2n float64, C-contiguous, never replaced: the step's state row). The
    bytes are ObserverEncoder's (tests/unit/test_inlinks.py); a value it would refuse goes to
    ObserverEncoder, which raises the WireError that names it. Why: the Python encoder's checks and
    pack cost 8 us a sample warm and 16 cold, at every tick."""

    def __init__(self, sender: int, n: int, inc: int, wv: np.ndarray) -> None:
        if not (wv.dtype == np.float64 and wv.shape == (2 * n,) and wv.flags.c_contiguous):
            raise ValueError(f"SampleWriter: wv: expected a C-contiguous float64 array of {2 * n}, got "
                             f"{wv.dtype} {wv.shape}")
        self.n = n
        self.wv = wv
        self.fallback = ObserverEncoder(sender, n, inc=inc)  # its checks of sender and inc, once
        tmpl, _, slots = obs_layout_template(n)
        self.out = tmpl.copy()
        self.slots = slots
        self.head = np.array([sender, inc], dtype=np.int64)
        self.scratch = np.zeros(2 * n + 1)
        arrays = (self.out, self.slots, self.wv, self.head, self.scratch)
        self.a = np.array([x.ctypes.data for x in arrays], dtype=np.int64)
        self.d = np.array([self.out.shape[0], slots.shape[0]], dtype=np.int64)
        self._ad, self._dd = self.a.ctypes.data, self.d.ctypes.data
        self._fn = _writer_entry()

    @staticmethod
    def available(n: int) -> bool:
        return 1 <= n <= OBS_LAYOUT_MAX_N

    def encode(self, seq: int, t: float, sent_ns: int) -> bytes:
        if self._fn(self._ad, self._dd, seq, t, sent_ns):
            return self.out.tobytes()
        n = self.n
        return self.fallback.encode(seq, t, sent_ns, self.wv[:n].copy(), self.wv[n:].copy())


NOW_ANY = (1 << 63) - 1  # no release delay: every received sample is released


class InLinks:
    """A follower's in-links j = order[e]: the messages of a tick in, the step's inputs out.

    ``msgs``/``have``/``t_samples`` are the arrays the compiled step reads (filled by :meth:`tick`);
    ``summary(j)`` is LinkBuffer.summary of link j. Each link holds up to ``pending`` samples
    waiting for a tick, plus two per period of ``max_delay_s`` (the in-process impairment's longest
    release delay): 64 is a 0.3 s stall of the tick at 200 Hz. One more drops the oldest, counted
    superseded (LinkBuffer's list has no bound; a newer sample is there)."""

    def __init__(self, order: Sequence[int], n: int, period_s: float, decoder: Decoder, obs_key: Any,
                 tick_ages_cap: int, max_delay_s: float = 0.0, pending: int = 64) -> None:
        self.order = list(order)
        E = len(self.order)
        self.E = E
        self.n = n
        self.period = float(period_s)
        self.decoder = decoder
        self.edge_of_key = {obs_key(j): e for e, j in enumerate(self.order)}
        if 1 <= n <= OBS_LAYOUT_MAX_N:
            tmpl, mask, slots = obs_layout_template(n)
        else:  # no fixed layout: every sample through the Decoder, then offered
            tmpl, mask, slots = np.zeros(0, np.uint8), np.zeros(0, np.uint8), np.zeros(5 + 2 * n, np.int64)
        self._values = struct.Struct(">QQQdQ" + "d" * (2 * n))
        self.tmpl, self.mask, self.slots = tmpl, mask, slots
        P = max(1, pending) + 2 * int(math.ceil(max(0.0, max_delay_s) / self.period))
        W = 2 * n
        self.sender = np.array(self.order, dtype=np.int64)
        self.I = np.zeros((max(E, 1), NI), dtype=np.int64)
        self.I[:, [ADM_INC, INC, FIRST]] = -1
        self.scratch = np.zeros(slots.shape[0], dtype=np.uint64)
        self.PT = np.zeros((max(E, 1), P))
        self.PRX = np.zeros((max(E, 1), P), dtype=np.int64)
        self.PSENT = np.zeros((max(E, 1), P), dtype=np.int64)
        self.PWV = np.zeros((max(E, 1), P, W))
        self.AGERX = np.zeros((max(E, 1), AGE_RING))
        self.G = np.zeros(NG, dtype=np.int64)
        self.CUR_T = np.zeros(max(E, 1))
        self.msgs = np.zeros((E, W))
        self.have = np.zeros(E, dtype=np.bool_)
        self.t_samples = np.zeros(E)
        self.AGETK = np.zeros((max(E, 1), AGE_RING))
        self.AGESTEP = np.zeros((max(E, 1), AGE_RING), dtype=np.int64)
        self.OUTF = np.zeros((max(E, 1), 2))
        self.TA = np.zeros(max(1, tick_ages_cap), dtype=np.int64)
        self.F = np.zeros(4)
        self.F[1], self.F[2] = 0.25 * self.period, self.period
        arrays = (self.tmpl, self.mask, self.slots, self.sender, self.I, self.scratch, self.PT, self.PRX, self.PSENT,
                  self.PWV, self.AGERX, self.G, self.CUR_T, self.msgs, self.have, self.t_samples, self.AGETK,
                  self.AGESTEP, self.OUTF, self.TA)
        for x in arrays:
            assert x.flags.c_contiguous
        self._arrays = arrays  # referenced here: the tables hold their addresses
        self.a = np.array([x.ctypes.data for x in arrays], dtype=np.int64)
        # d: E, P, W, ring, layout size, tick-age capacity, slots, blob length (per call: d[7])
        self.d = np.array([E, P, W, AGE_RING, tmpl.shape[0], self.TA.shape[0], slots.shape[0], 0], dtype=np.int64)
        self._ad, self._dd, self._fd = self.a.ctypes.data, self.d.ctypes.data, self.F.ctypes.data
        self._fn = _entry()
        self.age_rx = [Series(1) for _ in self.order]
        self.age_tick = [Series(2) for _ in self.order]
        self.age_steps: list[dict[int, int]] = [{} for _ in self.order]
        self.py_impaired = [0] * E
        self._events = 0

    # -- the tick ----------------------------------------------------------------------------------
    def tick(self, items: list[tuple[str, bytes, int]], t_tick: float, now_ns: int | None, rx_off: int = 0,
             delays: Callable[[int], float] | None = None) -> None:
        """Take a tick's received messages (key, payload, receive ns on the host's clock) in arrival
        order, then select each link's sample for t_tick. ``now_ns``: only samples received by then
        (None: all); ``rx_off``: the agent's clock minus the host's; ``delays(e)``: the in-process
        impairment's extra delay (s) of a sample of link e, NaN to drop it; None: no impairment."""
        meta = array("q")
        parts: list[bytes] = []
        off = 0
        edge = self.edge_of_key
        for key, payload, rx in items:
            rx += rx_off
            e = edge.get(key, -1)
            flag = TAKE
            if delays is not None and e >= 0:
                dl = delays(e)
                if dl != dl:
                    flag = ADMIT_ONLY
                else:
                    rx += int(dl * 1e9)
            meta.extend((e, rx, off, len(payload), flag))
            parts.append(payload)
            off += len(payload)
        blob = b"".join(parts)
        nmsg = len(parts)
        now = NOW_ANY if now_ns is None else now_ns
        addr = meta.buffer_info()[0] if nmsg else 0
        start = 0
        self.F[0] = t_tick
        while True:
            self.d[7] = off
            self.F[3] = 1.0
            q = self._fn(blob, addr, nmsg, start, self._ad, self._dd, self._fd, now)
            if q >= nmsg:
                break
            self._fallback(items[q][0], parts[q], meta[q * META + 1], meta[q * META + 4])  # may call offer()
            start = q + 1
        if self.G[EVENTS] != self._events:
            self._log_restarts()
        if self.G[FLUSH]:
            self.flush()

    def _fallback(self, key: str, payload: bytes, rx: int, flag: int) -> None:
        """A message the fast path did not take: the Decoder's exact checks (it counts and logs a
        rejection); an accepted sample is offered (:meth:`offer`)."""
        e = self.edge_of_key.get(key, -1)
        if e >= 0 and self.I[e, ADM_INC] >= 0:  # the Decoder checks order against the fast path's state
            self.decoder.resume("obs", self.order[e], int(self.I[e, ADM_INC]), int(self.I[e, ADM_SEQ]))
        try:
            m = self.decoder.decode(key, payload)
        except Rejection as r:
            if r.reason == "replayed" and e >= 0:
                self.I[e, REORDERED] += 1
            return
        if not isinstance(m, ObserverMsg) or e < 0:
            return
        self.I[e, ADM_INC], self.I[e, ADM_SEQ] = m.inc, m.seq
        if flag == ADMIT_ONLY:
            self.py_impaired[e] += 1
            return
        self.offer(e, m, rx)

    def offer(self, e: int, m: ObserverMsg, rx: int) -> None:
        """Link e receives m (admitted by the Decoder), without a tick's selection."""
        payload = self._values.pack(m.sender, m.inc, m.seq, m.t, m.sent_ns, *m.wv.tolist())
        meta = array("q", (e, rx, 0, len(payload), OFFER_ONLY))
        self.d[7] = len(payload)
        self.F[3] = 0.0
        q = self._fn(payload, meta.buffer_info()[0], 1, 0, self._ad, self._dd, self._fd, NOW_ANY)
        if q != 1:  # the Decoder accepted what the kernel's range checks refuse: they disagree
            log.error("link %s: an accepted sample was refused by the fast path's checks: %r", self.order[e], m)

    def _log_restarts(self) -> None:
        self._events = int(self.G[EVENTS])
        log.info("obs senders restarted so far: %s",
                 {self.order[e]: int(self.I[e, ADM_RESTARTS]) for e in range(self.E) if self.I[e, ADM_RESTARTS]})

    # -- what a tick used ---------------------------------------------------------------------------
    def ages_ms(self) -> tuple[list[float | None], list[float | None]]:
        """Per link at the last tick: tick time - sample time, receive - send (ms; None: no sample)."""
        out = self.OUTF[: self.E].tolist()
        return [None if a != a else a for a, _ in out], [None if r != r else r for _, r in out]

    def take_tick_ages(self, width: int) -> list[int | None]:
        """The ages since the last call, tick-major, padded in front with None to ``width``."""
        n = int(self.G[TA_N])
        self.G[TA_N] = 0
        a: list[int | None] = [None if s < 0 else s for s in self.TA[:n].tolist()]
        return [None] * (width - len(a)) + a

    # -- statistics -----------------------------------------------------------------------------------
    def flush(self) -> None:
        """The ages gathered since the last flush into the links' series (off the tick: 1 Hz)."""
        self.G[FLUSH] = 0
        for e in range(self.E):
            nr, na = int(self.I[e, NRX]), int(self.I[e, NAGE])
            if nr:
                self.age_rx[e].extend(self.AGERX[e, :nr])
            if na:
                self.age_tick[e].extend(self.AGETK[e, :na])
                hist = self.age_steps[e]
                steps, counts = np.unique(self.AGESTEP[e, :na], return_counts=True)
                for s, c in zip(steps.tolist(), counts.tolist(), strict=True):
                    hist[s] = hist.get(s, 0) + c
            self.I[e, NRX] = 0
            self.I[e, NAGE] = 0

    def lost(self, e: int) -> int:
        return max(0, int(self.I[e, GAPS] - self.I[e, REORDERED]))

    def delivery(self, e: int) -> float | None:
        first, last = int(self.I[e, FIRST]), int(self.I[e, LAST])
        if first < 0:
            return None
        span = int(self.I[e, SPAN_BEFORE]) + last - first + 1
        return min(1.0, int(self.I[e, RECEIVED]) / span) if span > 0 else None

    def summary(self, j: int, recent: int | None = None) -> dict[str, object]:
        """LinkBuffer.summary of link j (counters over the run, ages over the last ``recent``)."""
        self.flush()
        e = self.order.index(j)
        i = self.I[e]
        seen = int(i[RECEIVED]) > 0
        return {
            "src": j,
            "received": int(i[RECEIVED]),
            "lost": self.lost(e),
            "reordered": int(i[REORDERED]),
            "first_seq": int(i[FIRST]) if seen else None,
            "last_seq": int(i[LAST]) if seen else None,
            "restarts": int(i[RESTARTS]),
            "delivery": self.delivery(e),
            "missing_ticks": int(i[MISSING]),
            "superseded": int(i[SUPERSEDED]),
            "age_rx_ms": age_percentiles(self.age_rx[e], recent),
            "age_tick_ms": age_percentiles(self.age_tick[e], recent),
            "age_steps": {str(k): v for k, v in sorted(self.age_steps[e].items())},
        }

    def impaired_lost(self, j: int) -> int:
        e = self.order.index(j)
        return int(self.I[e, IMPAIRED]) + self.py_impaired[e]

    def restarts_seen(self) -> dict[int, int]:
        """Observer senders' restarts seen by admission (the Decoder's restarts, for these links)."""
        out = {j: n for j, n in self.decoder.restarts.items()}
        for e, j in enumerate(self.order):
            out[j] = out.get(j, 0) + int(self.I[e, ADM_RESTARTS])
        return {j: n for j, n in out.items() if n}


__all__ = ["InLinks", "SampleWriter"]
