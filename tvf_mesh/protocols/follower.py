"""One networked follower's whole period as one compiled call: measurement, delay compensation,
the lost-leader prediction, the protocol step (:func:`tvf_mesh.protocols.core.tick_batch`, a
batch of one), the finite-state guard and the plant.

The agents' tick made five compiled calls and ~40 small numpy operations around them; live, on a
busy 2-core host, that Python around the compiled code cost ~190 us per tick of the ~530 us a
follower spent (docs/benchmarks.md). The order and the arithmetic are those of
:class:`tvf_mesh.agents.step.FollowerStep`'s former Python tick, which the unit tests hold against
the simulator's kernel.

Counters and flags live in ``cnt`` (int64, slots below), so the call returns nothing.
"""

from __future__ import annotations

import math

import numpy as np

from tvf_mesh.jit import jit
from tvf_mesh.model.scenario import FloatArray
from tvf_mesh.model.systems import unicycle_hand, unicycle_step
from tvf_mesh.protocols import core
from tvf_mesh.protocols.predict import ALIGN, NONE, compensate_edges, leader_prev, predict_leader

# cnt slots
K_PREV = 0  # the last tick compensated (NO_TICK: none yet)
STALE = 1  # edge-ticks left out because their sample was older than the staleness limit
GUARD = 2  # ticks whose observer step came out non-finite and was refused
LOST = 3  # 1: this tick ran on a predicted leader
DEGRADED = 4  # ticks run on a predicted leader
FINITE = 5  # 1: observer and plant finite after this tick
CNT_SIZE = 6
NO_TICK = -(2**62)


@jit
def _finite(a: FloatArray) -> bool:
    for v in a.ravel():  # a loop, not all(generator): numba compiles this one  # noqa: SIM110
        if not math.isfinite(v):
            return False
    return True


@jit
def follower_tick(
    P: core.Params, MEAS: FloatArray, H: FloatArray, S: FloatArray, indptr: np.ndarray, ea: FloatArray,
    emsg: FloatArray, erel: FloatArray, eleader: np.ndarray, EC: FloatArray, ORACLE: FloatArray, dt: float,
    U: FloatArray, ws: FloatArray, stats: np.ndarray, ERATE: FloatArray, MRATE: FloatArray,
    h: FloatArray, msgs: FloatArray, have: np.ndarray, weights: FloatArray, k: int, t_samples: FloatArray,
    use_t: bool, comp: int, stale: float, RT: FloatArray, RV: FloatArray, RO: FloatArray, RP: np.ndarray,
    ring: FloatArray, ring_k: np.ndarray, own: FloatArray, meas_prev: FloatArray, LE: FloatArray, LG: FloatArray,
    LGp: FloatArray, leader_idx: np.ndarray, leader_timeout: float, PE: FloatArray, PG: FloatArray,
    pred_out: FloatArray, pred_rate: FloatArray, saved_S: FloatArray, saved_EC: FloatArray, last_u: FloatArray,
    cnt: np.ndarray, x: FloatArray, q: FloatArray, Phi: FloatArray, Gam: FloatArray, unicycle: bool, um: float,
    uJ: float, uL: float, substeps: int, state_meas: bool,
    store_head: np.ndarray, store_vals: FloatArray, store_epoch: int, store_magic: int,
) -> None:
    """Measure at t_k, compute u_k, integrate the observer to t_{k+1}, advance the plant.

    msgs (E, 2n) the latest [w_j, v_j] per in-edge, have (E,) edges with any data yet, t_samples
    (E,) their sample times (used when ``use_t``; the compensation predicts from them to t_k).
    A leader edge in ``leader_idx`` older than ``leader_timeout`` is replaced by the leader model's
    prediction; for an age beyond the tables LE/LG the caller has put e^{A a}, Γ(a) in PE[e], PG[e].
    A non-empty ``store_vals`` (a memory-mapped plant-state file: [x, q]) gets the plant's state
    at t_{k+1} when it is finite, then its header (epoch, k + 1, magic): values before the tick
    number, so a reader never pairs a new k with old values."""
    n = P.n
    n2 = 2 * n
    E = ea.shape[0]
    t = k * dt
    # measurement at t_k
    if unicycle:
        unicycle_hand(q, uL, x)
    if state_meas:
        for a in range(n):
            MEAS[0, a] = x[a]
    else:
        for r in range(P.Cm.shape[0]):
            acc = 0.0
            for a in range(n):
                acc += P.Cm[r, a] * x[a]
            MEAS[0, r] = acc
    for a in range(n):
        H[0, a] = h[a]
    for e in range(E):
        ea[e] = weights[e] if have[e] else 0.0
    # delay compensation
    if comp == NONE or not use_t:
        for e in range(E):
            for a in range(n2):
                emsg[e, a] = msgs[e, a]
    else:
        for a in range(n2):
            own[a] = S[0, a]
        if comp == ALIGN:  # only align needs the own message at each sample time
            slot = k % ring.shape[0]
            for a in range(n2):
                ring[slot, a] = own[a]
            ring_k[slot] = k
        # own measurement's rate for the tick's first-order hold (backward difference)
        if cnt[K_PREV] != NO_TICK and k == cnt[K_PREV] + 1:
            for a in range(MEAS.shape[1]):
                MRATE[0, a] = (MEAS[0, a] - meas_prev[a]) / dt
        else:
            for a in range(MEAS.shape[1]):
                MRATE[0, a] = 0.0
        for a in range(MEAS.shape[1]):
            meas_prev[a] = MEAS[0, a]
        cnt[K_PREV] = k
        cnt[STALE] += compensate_edges(comp, n, t, dt, stale, have, t_samples, msgs, eleader, RT, RV, RO, RP, ring,
                                       ring_k, own, emsg, ERATE, ea, LE, LG, LGp, P.A, P.B)
    # the leader lost: its last sample older than leader_timeout is replaced by the model's prediction
    if use_t:
        lost = False
        steps = LE.shape[0] - 1
        for li in range(leader_idx.shape[0]):
            e = leader_idx[li]
            if not have[e]:
                continue
            age = t - t_samples[e]
            if age <= leader_timeout:
                continue
            lost = True
            ai = int(np.rint(age / dt))
            if ai <= steps:
                Ea = LE[ai]
                Ga = LG[ai]
            else:
                Ea = PE[e]
                Ga = PG[e]
            qq = -1
            sp = 0
            if comp != NONE:
                qq, sp = leader_prev(RT[e], RP[e : e + 1], dt, steps)
            prev = RV[e, qq] if qq >= 0 else msgs[e]
            predict_leader(n, Ea, Ga, LE[sp], LGp[sp], P.A, P.B, msgs[e], prev, qq >= 0, pred_out, pred_rate)
            for a in range(n):
                emsg[e, a] = pred_out[a]
                emsg[e, n + a] = 0.0
            ea[e] = weights[e]  # not left out as stale: the prediction stands in
            if comp != NONE:
                for a in range(n2):
                    ERATE[e, a] = pred_rate[a]  # the hold over the tick follows the model
        cnt[LOST] = 1 if lost else 0
        cnt[DEGRADED] += 1 if lost else 0
    saved_S[:] = S
    saved_EC[:] = EC
    core.tick_batch(P, MEAS, H, S, indptr, ea, emsg, erel, eleader, EC, ORACLE, dt, U, ws, stats, ERATE, MRATE)
    if not (_finite(S) and _finite(U) and _finite(EC)):
        # Numerical guard: finite but absurd neighbour data (or a diverging loop) made this tick's
        # observer step non-finite. Refuse the step: keep the observer, hold the last input.
        S[:] = saved_S
        EC[:] = saved_EC
        for a in range(U.shape[1]):
            U[0, a] = last_u[a]
        cnt[GUARD] += 1
    for a in range(U.shape[1]):
        last_u[a] = U[0, a]
    # the plant over the period, u held
    if unicycle:
        unicycle_step(q, U[0], um, uJ, uL, dt, substeps)
    else:
        nxt = np.empty(x.shape[0])
        for a in range(x.shape[0]):
            acc = 0.0
            for b in range(x.shape[0]):
                acc += Phi[a, b] * x[b]
            for b in range(Gam.shape[1]):
                acc += Gam[a, b] * U[0, b]
            nxt[a] = acc
        x[:] = nxt
    cnt[FINITE] = 1 if (_finite(S) and _finite(x)) else 0
    if store_vals.shape[0] > 0 and cnt[FINITE] == 1:
        nx = x.shape[0]
        for a in range(nx):
            store_vals[a] = x[a]
        for a in range(q.shape[0]):
            store_vals[nx + a] = q[a]
        store_head[1] = store_epoch
        store_head[2] = k + 1
        store_head[0] = store_magic
