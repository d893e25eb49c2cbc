"""Delay compensation: a receiver's estimate of neighbour j's [w_j, v_j] *now* from a late sample.

Every observer sample carries its sample time, so its age at the receiver's tick is known. Modes:

* ``none``: use the sample as it is (sample-and-hold): the paper's protocol, literally.
* ``derivative`` (the agents' default): first-order extrapolation by the age, with the sender's
  derivative estimated from two received samples at least one age apart (t_p <= t_s - age):
  m_j(t) ≈ m_j(t_s) + age · (m_j(t_s) − m_j(t_p)) / (t_s − t_p). Both w_j and v_j are predicted.
  It assumes m_j is smooth over two ages (true between shape switches; right after one the slope
  is wrong for one age). Exact for a ramp, so the common motion of an accelerating leader leaves
  only a bounded error (a · age² / 2) instead of a lag that grows with its speed.
* ``align``: the sample aligned with the receiver's own observer at the same sample time,
  m_j(t) ≈ m_i(t) − [(m_i − m_j)(t_s) + age · d/dt (m_i − m_j)(t_s)]: every observer estimates the
  same leader, so the common motion cancels exactly and only the relative motion is extrapolated.
  Kept for comparison: it measured worse (Example 1 at 20 ms: 0.71 vs 0.51 over [40, 50]) because
  the receiver's own current state then cancels out of η_i, which leaves the coupling purely delayed.

The slope also feeds the tick's first-order hold (rate_out), so the neighbour sums move over the
tick instead of being held (tvf_mesh.protocols.core.integrate).

Extrapolation stops at MAX_HORIZON (25 ms): an older sample is predicted by 25 ms only. Beyond the
staleness limit a sample is no longer used: the edge is left out of the sums, as an edge that never
delivered. The leader's v_0 is 0 by the protocol and is never predicted.

The leader's edges are the exception to the cap (any mode but ``none``): the leader hears no one, so
its samples carry no feedback, and the cap's reason (a delayed loop whose adaptive gains grow on
the prediction's residual) does not apply. Beyond MAX_HORIZON a leader sample is predicted by the
full age with the leader's model, its input held at the value the last two samples imply
(:func:`predict_leader`). Holding it instead (at 25 ms) made a leader outage's first 0.2 s, before
it is declared lost, the worst of it: the followers hearing the leader braked on the held sample
and the formation error rose from 0.06 to 0.2-0.43 (in-process Example 1, leader frozen at t = 20-28 s).

Pure and compiled: the simulator's kernel and an agent's tick call the same function.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm, pinv  # at import: a first use inside an agent's tick stalled it ~1 s

from tvf_mesh.jit import jit, jit_inline
from tvf_mesh.model.scenario import FloatArray

NONE = 0
DERIVATIVE = 1
ALIGN = 2
MODES = {"none": NONE, "derivative": DERIVATIVE, "align": ALIGN}
DEFAULT_STALE = 0.5  # s: longer than any delay or loss burst of the experiments, short vs. the shapes
DEFAULT_LEADER_TIMEOUT = 0.2  # s without a new leader sample before a follower predicts the leader
# Longest extrapolation. Predicting by the full age at 50 ms made both examples diverge (the adaptive
# gains grow on the prediction's residual until the delayed loop's fast poles go unstable, t ~ 40-60 s);
# capped at 25 ms they stay stable (Example 1: 1.85 over [190, 200] instead of 3.06 held).
MAX_HORIZON = 0.025


@jit
def predict(
    mode: int, n: int, leader: bool, age: float, span: float,
    mj: FloatArray, mj_prev: FloatArray, mi: FloatArray, mi_s: FloatArray, mi_prev: FloatArray,
    out: FloatArray, rate_out: FloatArray,
) -> None:
    """out (2n,) = neighbour j's message extrapolated from its sample time t_s to now (age = now − t_s);
    rate_out (2n,) = its rate of change now (for the tick's first-order hold; 0 in mode none).

    mj, mj_prev: j's last two received samples (t_s and t_p, span = t_s − t_p; span <= 0: no
    previous sample); mi: the receiver's own message now; mi_s, mi_prev: its own at t_s and t_p."""
    m = 2 * n
    top = n if leader else m  # the leader's v_0 = 0 stays as sent
    for k in range(m):
        rate_out[k] = 0.0
    if mode != NONE and span > 0.0:
        for k in range(top):
            rate_out[k] = (mj[k] - mj_prev[k]) / span
    if mode == NONE or age <= 0.0:
        for k in range(m):
            out[k] = mj[k]
        return
    rate = age / span if span > 0.0 else 0.0
    if mode == DERIVATIVE:
        for k in range(top):
            out[k] = mj[k] + rate * (mj[k] - mj_prev[k])
    else:
        for k in range(top):
            rel = mi_s[k] - mj[k]
            rel_prev = mi_prev[k] - mj_prev[k]
            out[k] = mi[k] - (rel + rate * (rel - rel_prev))
    for k in range(top, m):
        out[k] = mj[k]


def leader_model_at(A: FloatArray, B: FloatArray, age: float) -> tuple[FloatArray, FloatArray]:
    """e^{A age} and Γ(age) = ∫_0^age e^{A τ} dτ B, from one exponential of [[A, B], [0, 0]]."""
    n, p = B.shape
    M = np.zeros((n + p, n + p))
    M[:n, :n] = A
    M[:n, n:] = B
    X = expm(M * age)
    return np.ascontiguousarray(X[:n, :n]), np.ascontiguousarray(X[:n, n:])


def leader_model(A: FloatArray, B: FloatArray, dt: float, steps: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The leader's model over 0..steps ticks: E[s] = e^{A s dt}, G[s] = Γ(s dt) and Gp[s] = G[s]⁺
    (Gp[0] = 0), for :func:`predict_leader`. (steps + 1, n, n), (.., n, p), (.., p, n)."""
    n, p = B.shape
    E = np.zeros((steps + 1, n, n))
    G = np.zeros((steps + 1, n, p))
    Gp = np.zeros((steps + 1, p, n))
    for s in range(steps + 1):
        E[s], G[s] = leader_model_at(A, B, s * dt)
        if s:
            Gp[s] = pinv(G[s])
    return E, G, Gp


@jit_inline
def _affine(M: FloatArray, x: FloatArray, G: FloatArray, u: FloatArray, add: bool, out: FloatArray) -> None:
    """out = M x, plus G u when ``add`` (M is rows x cols; x, out may be longer)."""
    for k in range(M.shape[0]):
        acc = 0.0
        for j in range(M.shape[1]):
            acc += M[k, j] * x[j]
        if add:
            for q in range(G.shape[1]):
                acc += G[k, q] * u[q]
        out[k] = acc


@jit
def predict_leader(
    n: int, Ea: FloatArray, Ga: FloatArray, Es: FloatArray, Gps: FloatArray, A: FloatArray, B: FloatArray,
    mj: FloatArray, mj_prev: FloatArray, use_prev: bool, out: FloatArray, rate_out: FloatArray,
) -> None:
    """A leader sample mj = [w_0(t_s), v_0] predicted by an age a with the leader's model: once its
    observer has converged, w_0' = A w_0 + B u_0, so w_0(t_s + a) = e^{A a} w_0(t_s) + Γ(a) û_0 with
    û_0 = Γ(s)⁺ (w_0(t_s) − e^{A s} w_0(t_s − s)) from the previous sample mj_prev, s earlier (exact for
    an input constant between them; 0 without one). Ea, Ga: e^{A a}, Γ(a); Es, Gps: e^{A s}, Γ(s)⁺.
    rate_out = A out + B û_0 (the tick's hold follows the model); v_0 stays as sent."""
    u = np.zeros(B.shape[1])
    if use_prev:
        d = np.empty(n)
        _affine(Es, mj_prev, B, u, False, d)
        for k in range(n):
            d[k] = mj[k] - d[k]
        _affine(Gps, d, B, u, False, u)
    _affine(Ea, mj, Ga, u, True, out)
    _affine(A, out, B, u, True, rate_out)
    for k in range(n, 2 * n):
        out[k] = mj[k]
        rate_out[k] = 0.0


@jit
def leader_prev(rt: FloatArray, pos: np.ndarray, dt: float, steps: int) -> tuple[int, int]:
    """(slot, ticks before the newest) of a leader edge's previous sample for the input estimate;
    (-1, 0) when there is none within ``steps`` ticks."""
    p = int(pos[0])
    q = ring_prev(rt, pos, float(rt[p]) - 0.5 * dt)
    if q < 0:
        return -1, 0
    s = int(round((float(rt[p]) - float(rt[q])) / dt))
    if s < 1 or s > steps:
        return -1, 0
    return q, s


@jit
def ring_push(rt: FloatArray, rv: FloatArray, ro: FloatArray, pos: np.ndarray, t: float, v: FloatArray,
              own: FloatArray) -> None:
    """Append a received sample (time t, message v, the receiver's own message at t) to an edge's
    ring: rt (R,) times (NaN: empty), rv / ro (R, 2n), pos (1,) the newest slot."""
    R = rt.shape[0]
    q = (pos[0] + 1) % R
    rt[q] = t
    for k in range(rv.shape[1]):
        rv[q, k] = v[k]
        ro[q, k] = own[k]
    pos[0] = q


@jit
def ring_prev(rt: FloatArray, pos: np.ndarray, t_max: float) -> int:
    """Slot of the newest sample with time <= t_max, else of the oldest one kept; -1: none older."""
    R = rt.shape[0]
    p = int(pos[0])
    cur = float(rt[p])
    best = -1
    for j in range(1, R):
        q = int((p - j) % R)
        tq = float(rt[q])
        if tq != tq or tq >= cur:  # empty, or wrapped around to newer samples
            break
        best = q
        if tq <= t_max:
            return q
        cur = tq
    return best


@jit
def compensate_edge(
    mode: int, n: int, leader: bool, now: float, rt: FloatArray, rv: FloatArray, ro: FloatArray,
    pos: np.ndarray, own_now: FloatArray, out: FloatArray, rate_out: FloatArray,
    dt: float, LE: FloatArray, LG: FloatArray, LGp: FloatArray, A: FloatArray, B: FloatArray,
) -> float:
    """Predict an edge's newest sample to ``now``; returns its age (NaN: nothing received yet).

    A leader edge older than MAX_HORIZON is predicted by the leader's model (:func:`predict_leader`)
    from the tables LE, LG, LGp of :func:`leader_model`, for ages they cover (else as the others).

    The slope comes from the newest sample and the newest one at least one age older (span >= age):
    extrapolating by the age over a shorter span would amplify the samples' high-frequency content
    by up to 1 + 2 age / span (101 at a 50 ms age from 1 ms samples), and that destabilised the loop's
    fast poles (Example 1 diverged after a shape switch)."""
    p = int(pos[0])
    ts = float(rt[p])
    if ts != ts:
        return ts
    age = now - ts
    if leader and mode != NONE and age > MAX_HORIZON:
        steps = LE.shape[0] - 1
        a = int(round(age / dt))
        if a <= steps:
            q, s = leader_prev(rt, pos, dt, steps)
            qq = q if q >= 0 else p
            predict_leader(n, LE[a], LG[a], LE[s], LGp[s], A, B, rv[p], rv[qq], q >= 0, out, rate_out)
            return age
    if age > MAX_HORIZON:
        age = MAX_HORIZON
    q = ring_prev(rt, pos, ts - (age if age > 0.0 else 0.0) - 1e-12)
    if q < 0:
        predict(mode, n, leader, age, 0.0, rv[p], rv[p], own_now, ro[p], ro[p], out, rate_out)
    else:
        predict(mode, n, leader, age, ts - rt[q], rv[p], rv[q], own_now, ro[p], ro[q], out, rate_out)
    return age


@jit
def compensate_edges(
    mode: int, n: int, now: float, dt: float, stale: float, have: np.ndarray, t_samples: FloatArray,
    msgs: FloatArray, eleader: np.ndarray, RT: FloatArray, RV: FloatArray, RO: FloatArray, RP: np.ndarray,
    ring: FloatArray, ring_k: np.ndarray, own: FloatArray, emsg: FloatArray, ERATE: FloatArray, ea: FloatArray,
    LE: FloatArray, LG: FloatArray, LGp: FloatArray, A: FloatArray, B: FloatArray,
) -> int:
    """One receiver's compensation of every in-edge at one tick (an agent's tick makes one compiled
    call instead of two per edge: each call costs microseconds of argument checks). Per edge e with
    data: a sample newer than the edge's ring (by half a period) is pushed with the receiver's own
    message at its sample time (from ``ring``/``ring_k``, else the current one); an edge whose newest
    sample is older than ``stale`` is left out (``ea[e] = 0``); the others are predicted to ``now``
    by :func:`compensate_edge`. Returns how many edges were left out as stale."""
    left_out = 0
    ring_len = ring_k.shape[0]
    for e in range(have.shape[0]):
        if not have[e]:
            continue
        ts = t_samples[e]
        last = RT[e, RP[e]]
        if last != last or ts > last + 0.5 * dt:
            ks = int(np.rint(ts / dt))  # half to even, as Python's round
            rs = ks % ring_len
            own_s = ring[rs] if ring_k[rs] == ks else own
            ring_push(RT[e], RV[e], RO[e], RP[e : e + 1], ts, msgs[e], own_s)
        if now - RT[e, RP[e]] > stale + 1e-9:
            ea[e] = 0.0  # stale beyond the limit: treated as lost
            left_out += 1
            continue
        compensate_edge(mode, n, eleader[e], now, RT[e], RV[e], RO[e], RP[e : e + 1], own, emsg[e], ERATE[e], dt,
                        LE, LG, LGp, A, B)
    return left_out


def ring_slots(stale: float, dt: float) -> int:
    """Ring length: a span of up to one staleness limit behind a sample that is itself that old."""
    return int(np.ceil(2.0 * stale / dt)) + 3


def mode_code(name: str) -> int:
    from tvf_mesh.errors import SimulationError

    if name not in MODES:
        raise SimulationError(f"--compensation: expected one of {', '.join(MODES)}, got {name!r}")
    return MODES[name]


def predict_np(mode: int, n: int, leader: bool, age: float, span: float, mj: FloatArray, mj_prev: FloatArray,
               mi: FloatArray, mi_s: FloatArray, mi_prev: FloatArray) -> FloatArray:
    """Allocating wrapper (tests, tools)."""
    out = np.empty(2 * n)
    predict(mode, n, leader, age, span, mj, mj_prev, mi, mi_s, mi_prev, out, np.empty(2 * n))
    return out


__all__ = ["ALIGN", "DEFAULT_LEADER_TIMEOUT", "DEFAULT_STALE", "DERIVATIVE", "MODES", "NONE", "compensate_edge", "compensate_edges", "leader_model",
           "leader_model_at", "leader_prev", "mode_code", "predict", "predict_leader", "predict_np", "ring_prev",
           "ring_push", "ring_slots"]
