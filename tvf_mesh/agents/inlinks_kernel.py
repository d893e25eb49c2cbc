"""The compiled kernel of a follower's in-links (tvf_mesh.agents.inlinks): arrays in, arrays out.

``take`` is one observer sample (the Decoder's checks of the fixed layout and its order, then
LinkBuffer.offer); ``select`` is LinkBuffer.select for every link and the step's inputs. No fast
math: the results are the Python reference's, bit for bit (tests/unit/test_inlinks.py)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from tvf_mesh.jit import jit_exact, jit_inline
from tvf_mesh.net.wire import MAX_ABS_OBS, MAX_ABS_T, SENT_NS_LIMIT, SEQ_LIMIT

# Per-link counters I[e, .]: the admission state (the Decoder's), the link's (LinkBuffer's) and the
# current sample's. -1 in ADM_INC / INC / FIRST: none yet.
(ADM_INC, ADM_SEQ, ADM_RESTARTS, INC, LAST, FIRST, RECEIVED, GAPS, RESTARTS, SPAN_BEFORE, REORDERED, MISSING,
 SUPERSEDED, NPEND, HAS_CUR, CUR_RX, CUR_SENT, NAGE, NRX, IMPAIRED, NI) = range(21)
# The global counters G[.]: entries in the tick-age buffer, restarts seen (for the log), a flush due.
TA_N, EVENTS, FLUSH, NG = range(4)
# Per-message flags (meta column 4).
TAKE, ADMIT_ONLY, OFFER_ONLY = 0, 1, 2
META = 5  # meta row: edge, receive time (ns, delay included), offset in the blob, length, flag
AGE_RING = 1024  # per link, ages kept between two statistics (1 Hz): flushed at half (FLUSH)


@jit_inline
def u64(b: Any, o: int) -> Any:
    x = np.uint64(0)
    for q in range(8):
        x = (x << np.uint64(8)) | np.uint64(b[o + q])
    return x


@jit_exact
def take(blob: Any, o: int, length: int, e: int, rx: int, flag: int, tmpl: Any, mask: Any, slots: Any,
         sender: Any, I: Any, scratch: Any, PT: Any, PRX: Any, PSENT: Any, PWV: Any, AGERX: Any,
         G: Any) -> bool:
    """One observer sample of link e (LinkBuffer.offer after Decoder.decode); False: not taken, no
    state changed (Python decides why). OFFER_ONLY: a sample the Decoder accepted, as its 5 + 2n
    values back to back (big-endian 8 bytes each), whatever its layout on the wire."""
    nv = slots.shape[0]
    if e < 0:
        return False
    if flag == OFFER_ONLY:
        if length != 8 * nv:
            return False
        for q in range(nv):
            scratch[q] = u64(blob, o + 8 * q)
    else:
        if length == 0 or length != tmpl.shape[0]:  # an empty template: no fixed layout (n > 15)
            return False
        for q in range(length):
            if mask[q] and blob[o + q] != tmpl[q]:
                return False
        for q in range(nv):
            scratch[q] = u64(blob, o + slots[q])
    fl = scratch.view(np.float64)
    if scratch[0] != np.uint64(sender[e]) or scratch[1] >= np.uint64(SENT_NS_LIMIT):
        return False
    if scratch[2] >= np.uint64(SEQ_LIMIT) or scratch[4] >= np.uint64(SENT_NS_LIMIT):
        return False
    t = fl[3]
    if not (-MAX_ABS_T <= t <= MAX_ABS_T):
        return False
    m = (slots.shape[0] - 5)
    for q in range(m):
        x = fl[5 + q]
        if not (-MAX_ABS_OBS <= x <= MAX_ABS_OBS):  # NaN fails too
            return False
    inc = np.int64(scratch[1])
    seq = np.int64(scratch[2])
    sent = np.int64(scratch[4])
    if flag != OFFER_ONLY:
        if I[e, ADM_INC] >= 0:
            if inc < I[e, ADM_INC] or (inc == I[e, ADM_INC] and seq <= I[e, ADM_SEQ]):
                return False  # replayed: the Decoder names it
            if inc > I[e, ADM_INC]:
                I[e, ADM_RESTARTS] += 1
                G[EVENTS] += 1
        I[e, ADM_INC] = inc
        I[e, ADM_SEQ] = seq
        if flag == ADMIT_ONLY:  # the in-process impairment drops it: a sequence gap
            I[e, IMPAIRED] += 1
            return True
    # the link (LinkBuffer.offer)
    I[e, RECEIVED] += 1
    if I[e, INC] >= 0 and inc > I[e, INC] and I[e, FIRST] >= 0:
        I[e, RESTARTS] += 1
        I[e, SPAN_BEFORE] += I[e, LAST] - I[e, FIRST] + 1
        I[e, FIRST] = -1
    I[e, INC] = inc
    if I[e, FIRST] < 0:
        I[e, FIRST] = seq
    elif seq > I[e, LAST] + 1:
        I[e, GAPS] += seq - I[e, LAST] - 1
    I[e, LAST] = seq
    a = I[e, NRX]
    if a < AGERX.shape[1]:
        AGERX[e, a] = (rx - sent) / 1e6
        I[e, NRX] = a + 1
        if 2 * (a + 1) >= AGERX.shape[1]:
            G[FLUSH] = 1
    p = I[e, NPEND]
    if p == PT.shape[1]:  # full (sized for the longest release delay): the oldest goes
        for q in range(p - 1):
            PT[e, q] = PT[e, q + 1]
            PRX[e, q] = PRX[e, q + 1]
            PSENT[e, q] = PSENT[e, q + 1]
            PWV[e, q, :] = PWV[e, q + 1, :]
        I[e, SUPERSEDED] += 1
        p -= 1
    PT[e, p] = t
    PRX[e, p] = rx
    PSENT[e, p] = sent
    for q in range(m):
        PWV[e, p, q] = fl[5 + q]
    I[e, NPEND] = p + 1
    return True

@jit_exact
def select(t_tick: float, tol: float, period: float, now: int, I: Any, CUR_T: Any, PT: Any, PRX: Any,
           PSENT: Any, PWV: Any, msgs: Any, have: Any, ts: Any, AGETK: Any, AGESTEP: Any, OUTF: Any, TA: Any,
           G: Any) -> None:
    """LinkBuffer.select for every link, and the step's inputs: msgs, have, t_samples."""
    for e in range(I.shape[0]):
        keep = 0
        for q in range(I[e, NPEND]):
            pt = PT[e, q]
            if pt <= t_tick + tol and PRX[e, q] <= now:
                if I[e, HAS_CUR] == 0 or pt >= CUR_T[e]:
                    I[e, HAS_CUR] = 1
                    CUR_T[e] = pt
                    I[e, CUR_RX] = PRX[e, q]
                    I[e, CUR_SENT] = PSENT[e, q]
                    msgs[e, :] = PWV[e, q, :]
                else:
                    I[e, SUPERSEDED] += 1  # released after a newer one (impairment reordering)
            else:
                if keep != q:
                    PT[e, keep] = pt
                    PRX[e, keep] = PRX[e, q]
                    PSENT[e, keep] = PSENT[e, q]
                    PWV[e, keep, :] = PWV[e, q, :]
                keep += 1
        I[e, NPEND] = keep
        steps = -1
        if I[e, HAS_CUR] == 0:
            I[e, MISSING] += 1
            OUTF[e, 0] = np.nan
            OUTF[e, 1] = np.nan
        else:
            age = t_tick - CUR_T[e]
            steps = max(0, int(math.floor(age / period + 0.5)))
            OUTF[e, 0] = age * 1e3
            OUTF[e, 1] = (I[e, CUR_RX] - I[e, CUR_SENT]) / 1e6
            a = I[e, NAGE]
            if a < AGETK.shape[1]:
                AGETK[e, a] = age * 1e3
                AGESTEP[e, a] = steps
                I[e, NAGE] = a + 1
                if 2 * (a + 1) >= AGETK.shape[1]:
                    G[FLUSH] = 1
            have[e] = True
            ts[e] = CUR_T[e]
        n = G[TA_N]
        if n < TA.shape[0]:
            TA[n] = steps
            G[TA_N] = n + 1



@jit_inline
def put_u64(b: Any, o: int, x: Any) -> None:
    for q in range(8):
        b[o + 7 - q] = np.uint8(x & np.uint64(0xFF))
        x = x >> np.uint64(8)


@jit_exact
def write_obs(out: Any, slots: Any, wv: Any, head: Any, scratch: Any, seq: int, t: float, sent: int) -> bool:
    """An observer sample in the fixed layout: ``out`` holds its constant bytes; the header (sender,
    inc in ``head``; seq, t, sent_ns) and w, v (``wv``, 2n) go to their slots. False, nothing
    written: a value the decoder would refuse (ObserverEncoder's checks; Python then names it)."""
    if seq < 0 or seq >= SEQ_LIMIT or sent < 0 or not (-MAX_ABS_T <= t <= MAX_ABS_T):
        return False
    m = wv.shape[0]
    for q in range(m):
        x = wv[q]
        if not (-MAX_ABS_OBS <= x <= MAX_ABS_OBS):  # NaN fails too
            return False
        scratch[1 + q] = x
    scratch[0] = t
    bits = scratch.view(np.uint64)
    put_u64(out, slots[0], np.uint64(head[0]))
    put_u64(out, slots[1], np.uint64(head[1]))
    put_u64(out, slots[2], np.uint64(seq))
    put_u64(out, slots[3], bits[0])
    put_u64(out, slots[4], np.uint64(sent))
    for q in range(m):
        put_u64(out, slots[5 + q], bits[1 + q])
    return True
