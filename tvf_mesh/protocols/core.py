"""Pure per-agent protocol steps of every protocol in the paper (compiled with numba).

One agent's tick is `tick(P, meas, h, s, ea, emsg, erel, eleader, ec, oracle, dt, u_out, ws)`:
  - local data only: own measurement `meas` (y_i, or x_i for state protocols), own shape h_i(t),
    own observer state `s`, and its in-edges (weights `ea`, the latest message of each in-neighbour
    `emsg`, relative measurements `erel` for relative-output protocols, a leader flag per edge);
  - no N, no Laplacian, no other agent's row.
The simulator calls it once per follower per step; a networked follower calls it once per tick.

Conventions
  s = [w (n), v (n), c (1)]; protocols without the local observer w keep w = 0.
  A message of agent j is [a_j (n), b_j (n)]:
    - tracking protocols with two observers (Thm 4, Thm 5, Cor 3): a = w_j, b = v_j; leader: w_0, 0.
    - relative-output/state protocols (Thm 1, Cor 1, Thm 2, Thm 3, Cor 2): a = v_j + h_j, b = 0;
      leader: 0 (the leader runs no observer there).
  erel[e] = measured relative output y_i - y_j (Thm 1, Cor 1, Thm 2, Thm 3) or relative state
    x_i - x_j (Cor 2), first r entries used; unused by the tracking protocols.
  "Cm" is C for output protocols and I for state protocols; "Fm" is F, resp. B F~; so Cor 2/Cor 3
  run the same code as Thm 3/Thm 4 with (C, F, Gamma, Q) -> (I, B F~, Q~^-1 B B^T Q~^-1, Q~^-1).

Time discretisation (docs/design.md §4): over a tick the agent holds its measurement, h_i, the applied
input u_i (zero-order hold, what the plant really gets) and its neighbours' data, and integrates its
observer ODE with classical RK4 in m sub-steps, m chosen from a bound on the stiffest rate so that
|lambda| * dt/m <= RK4_STAB (inside RK4's real-axis stability interval, 2.78).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from tvf_mesh.jit import jit, jit_inline
from tvf_mesh.model.scenario import FloatArray

# Adaptive laws of c_i (tracking protocols): the paper's (Thm 5; the continuous variant adds its
# -eps (c_i - 1)), and three robust remedies for a residual that a delayed or sampled exchange never
# lets reach zero (docs/delay.md, "The adaptive gain over long runs"):
ADAPT_PAPER = 0  # c' = rho^T Mc rho
ADAPT_LEAKAGE = 1  # ... - sigma (c - 1): sigma-modification toward 1, the least c_i(0) Thm 5 admits
ADAPT_DEADZONE = 2  # max(rho^T Mc rho - dz, 0): no adaptation on the residual the delay explains
ADAPT_PROJECTION = 3  # c_i kept at most c_bar / deg_i: the paper's law inside, stopped at the bound
ADAPTATIONS = ("paper", "leakage", "deadzone", "projection")

# Protocol ids (order of scenario.PROTOCOLS).
UNDIRECTED_TRACKING = 0
UNDIRECTED_STABILIZATION = 1
DIRECTED_FULL_ACCESS = 2
DIRECTED_STABILIZATION = 3
DIRECTED_STABILIZATION_STATE = 4
DIRECTED_TRACKING = 5
DIRECTED_TRACKING_STATE = 6
BOUNDED_INPUT_TRACKING = 7

RHO_OUTPUT = 0  # rho from the measured part only (Thm 2/3; docs/design.md §3)
RHO_ORACLE = 1  # the paper's literal rho with the true state (simulator only)
RHO_ZERO = 2

RK4_STAB = 2.0
MAX_SUBSTEPS = 4096
EXP_EULER_STAB = 1.0  # held-coupling step: |lambda_nl| dt <= 1 (explicit-Euler-type bound, margin 2x)


class Params(NamedTuple):
    """Everything constant a protocol step needs (arrays float64, C-contiguous)."""

    proto: int
    n: int
    p: int
    r: int  # rows of Cm
    A: FloatArray
    B: FloatArray
    Cm: FloatArray  # (r, n)
    Fm: FloatArray  # (n, r)
    K1: FloatArray  # (p, n)
    K2: FloatArray  # (p, n)
    Q: FloatArray  # (n, n) quadratic form of rho
    BtQ: FloatArray  # (p, n)
    BtS: FloatArray  # (p, n)
    FC: FloatArray  # (n, n) Fm Cm
    AFC: FloatArray  # (n, n) A + Fm Cm
    Mc: FloatArray  # (n, n) Cm^T Gamma Cm
    Gam: FloatArray  # (r, r) Gamma
    Rq: FloatArray  # (r, r) (Cm Q^-1 Cm^T)^-1: min of x^T Q x over x with Cm x = m
    beta: float
    delta: float
    eps: float
    continuous: bool
    adapt: int  # ADAPT_* (tracking protocols)
    sigma: float  # leakage rate [1/s] (ADAPT_LEAKAGE)
    dz: float  # dead-zone on rho^T Mc rho [1/s] (ADAPT_DEADZONE)
    c_bar: float  # ADAPT_PROJECTION: the bound of c_i for in-degree 1 (gain_bound divides by deg_i)
    rho_mode: int
    k_edge: float
    norm_fc: float  # ||Fm Cm||_2, for the stiffness bound
    norm_a: float  # ||A||_2
    norm_bbq: float  # ||B B^T Q||_2
    # Exponential-Euler matrices for the tick length dt_exp (tracking protocols): the linear part
    # z' = M z + f of z = [w, v], M = [[A + FC, 0], [FC, A]], is integrated exactly,
    # z+ = Ed z + Pd f with Ed = e^{M dt}, Pd = int_0^dt e^{M s} ds; only the adaptive/nonlinear
    # coupling in f is held over the tick (first order), and only while it is not stiff.
    dt_exp: float
    Ed: FloatArray  # (2n, 2n)
    Pd: FloatArray  # (2n, 2n)


@jit_inline
def _matvec(M: FloatArray, x: FloatArray, out: FloatArray) -> None:
    rows, cols = M.shape
    for i in range(rows):
        acc = 0.0
        for j in range(cols):
            acc += M[i, j] * x[j]
        out[i] = acc


@jit_inline
def _quad(M: FloatArray, x: FloatArray) -> float:
    rows, cols = M.shape
    acc = 0.0
    for i in range(rows):
        row = 0.0
        for j in range(cols):
            row += M[i, j] * x[j]
        acc += x[i] * row
    return acc


@jit_inline
def zfun(x: FloatArray, continuous: bool, delta: float, out: FloatArray) -> None:
    """z(x) = x/||x|| (0 at 0); continuous variant x / max(||x||, delta)."""
    nrm = 0.0
    for i in range(x.shape[0]):
        nrm += x[i] * x[i]
    nrm = math.sqrt(nrm)
    if continuous:
        d = nrm if nrm > delta else delta
    else:
        d = nrm
    if d == 0.0:
        for i in range(x.shape[0]):
            out[i] = 0.0
    else:
        for i in range(x.shape[0]):
            out[i] = x[i] / d


@jit
def message(proto: int, n: int, s: FloatArray, h: FloatArray, out: FloatArray) -> None:
    """What follower j publishes: [w_j, v_j] or [v_j + h_j, 0]."""
    if proto >= DIRECTED_TRACKING:
        for k in range(n):
            out[k] = s[k]
            out[n + k] = s[n + k]
    else:
        for k in range(n):
            out[k] = s[n + k] + h[k]
            out[n + k] = 0.0


@jit
def aggregate(
    P: Params,
    ea: FloatArray,
    emsg: FloatArray,
    erel: FloatArray,
    eleader: np.ndarray,
    agg: FloatArray,
    ek: FloatArray,
) -> None:
    """Fold the in-edges into the sums the protocol needs (held over the tick).

    agg = [deg, S1 (n), S2 (n), kL (n), hasL]:
      tracking (Thm 4/5, Cor 3): S1 = sum a_ij w_j, S2 = sum a_ij v_j;
      relative (Thm 1-3, Cor 1-2): k_e = Cm a_j + rel_e per edge (into ek), S1 = sum a_e k_e,
      kL = k of the leader edge (y_i0 for Thm 2), hasL = 1 if the agent hears the leader.
    """
    n = P.n
    r = P.r
    for k in range(agg.shape[0]):
        agg[k] = 0.0
    E = ea.shape[0]
    if P.proto >= DIRECTED_TRACKING:
        for e in range(E):
            a = ea[e]
            agg[0] += a
            for k in range(n):
                agg[1 + k] += a * emsg[e, k]
                agg[1 + n + k] += a * emsg[e, n + k]
        return
    for e in range(E):
        a = ea[e]
        agg[0] += a
        for i in range(r):
            acc = 0.0
            for j in range(n):
                acc += P.Cm[i, j] * emsg[e, j]
            kv = acc + erel[e, i]
            ek[e, i] = kv
            agg[1 + i] += a * kv
            if eleader[e]:
                agg[1 + 2 * n + i] = kv
        if eleader[e]:
            agg[1 + 3 * n] = 1.0


@jit
def control(P: Params, h: FloatArray, s: FloatArray, agg: FloatArray, u: FloatArray, work: FloatArray) -> None:
    """u_i = K1 h_i + K2 v_i  (- beta z(B^T S eta_i) for Thm 5), at the start of the tick."""
    n = P.n
    p = P.p
    v = s[n : 2 * n]
    for i in range(p):
        acc = 0.0
        for j in range(n):
            acc += P.K1[i, j] * h[j] + P.K2[i, j] * v[j]
        u[i] = acc
    if P.proto == BOUNDED_INPUT_TRACKING:
        deg = agg[0]
        eta = work[0:n]
        for k in range(n):
            eta[k] = deg * s[k] - agg[1 + k]
        bts = work[n : n + p]
        _matvec(P.BtS, eta, bts)
        z = work[n + p : n + 2 * p]
        zfun(bts, P.continuous, P.delta, z)
        for i in range(p):
            u[i] -= P.beta * z[i]


@jit_inline
def gain_bound(P: Params, deg: float) -> float:
    """ADAPT_PROJECTION's upper bound of c_i for an agent of in-degree deg (the sum of its in-edge
    weights, known locally): P.c_bar / deg, at least 1."""
    b = P.c_bar / (deg if deg > 1.0 else 1.0)
    return b if b > 1.0 else 1.0


@jit_inline
def adapt_rate(P: Params, c: float, dc: float, deg: float) -> float:
    """dc_i/dt of the tracking protocols' adaptive gain under P.adapt, from the paper's rate
    dc = rho^T Mc rho (>= 0) at gain c, for an agent of in-degree deg."""
    if P.adapt == ADAPT_DEADZONE:
        dc = dc - P.dz if dc > P.dz else 0.0
    if P.continuous:
        dc -= P.eps * (c - 1.0)
    if P.adapt == ADAPT_LEAKAGE:
        dc -= P.sigma * (c - 1.0)
    elif P.adapt == ADAPT_PROJECTION and dc > 0.0 and c >= gain_bound(P, deg):
        dc = 0.0
    return dc


@jit_inline
def project_gain(P: Params, c: float, deg: float) -> float:
    """c after a step: at most the bound under ADAPT_PROJECTION (a step may overshoot it by one
    step's growth, and a c_i(0) above it starts at it), unchanged otherwise."""
    if P.adapt == ADAPT_PROJECTION:
        b = gain_bound(P, deg)
        if c > b:
            return b
    return c


@jit
def rhs(
    P: Params,
    s: FloatArray,
    ec: FloatArray,
    base_w: FloatArray,
    base_v: FloatArray,
    agg: FloatArray,
    ea: FloatArray,
    ek: FloatArray,
    h: FloatArray,
    oracle: FloatArray,
    ds: FloatArray,
    dec: FloatArray,
    work: FloatArray,
) -> float:
    """Observer derivative ds (and per-edge gain derivative dec); returns c + rho (for stiffness).

    base_w, base_v: the parts that are constant over the tick (input and measurement terms).
    work: scratch of length >= 4 n + 2 p (no allocation on this hot path).
    """
    n = P.n
    r = P.r
    proto = P.proto
    c = s[2 * n]
    w = s[0:n]
    v = s[n : 2 * n]
    t1 = work[0:n]
    t2 = work[n : 2 * n]
    if proto >= DIRECTED_TRACKING:
        deg = agg[0]
        rho_vec = work[2 * n : 3 * n]
        for k in range(n):
            rho_vec[k] = (deg * v[k] - agg[1 + n + k]) - (deg * w[k] - agg[1 + k])
        rho = _quad(P.Q, rho_vec)
        gain = c + rho
        # dw = (A + FC) w + base_w
        _matvec(P.AFC, w, t1)
        for k in range(n):
            ds[k] = t1[k] + base_w[k]
        # dv = A v + FC w + base_v + FC (c + rho) rho_vec [- beta B z(B^T Q rho_vec)]
        _matvec(P.A, v, t1)
        for k in range(n):
            t2[k] = w[k] + gain * rho_vec[k]
        tmp = work[3 * n : 4 * n]
        _matvec(P.FC, t2, tmp)
        for k in range(n):
            ds[n + k] = t1[k] + tmp[k] + base_v[k]
        if proto == BOUNDED_INPUT_TRACKING:
            p = P.p
            bq = work[4 * n : 4 * n + p]
            _matvec(P.BtQ, rho_vec, bq)
            z = work[4 * n + p : 4 * n + 2 * p]
            zfun(bq, P.continuous, P.delta, z)
            for k in range(n):
                acc = 0.0
                for j in range(p):
                    acc += P.B[k, j] * z[j]
                ds[n + k] -= P.beta * acc
        ds[2 * n] = adapt_rate(P, c, _quad(P.Mc, rho_vec), deg)
        return float(gain)

    # Relative-output / relative-state protocols: v only.
    for k in range(n):
        ds[k] = 0.0
        t1[k] = v[k] + h[k]
    cbar = work[2 * n : 3 * n]  # Cm (v + h), r entries
    for i in range(r):
        acc = 0.0
        for j in range(n):
            acc += P.Cm[i, j] * t1[j]
        cbar[i] = acc
    _matvec(P.A, v, t2)
    for k in range(n):
        ds[n + k] = t2[k] + base_v[k]
    m = work[3 * n : 4 * n]  # innovation, r entries
    if proto <= UNDIRECTED_STABILIZATION:
        # Thm 1 / Cor 1: sum_j a_ij c_ij (cbar_ij - y_ij), c_ij per edge.
        for i in range(r):
            m[i] = 0.0
        for e in range(ea.shape[0]):
            a = ea[e]
            q = 0.0
            for i in range(r):
                err = cbar[i] - ek[e, i]
                m[i] += a * ec[e] * err
                row = 0.0
                for j in range(r):
                    row += P.Gam[i, j] * (cbar[j] - ek[e, j])
                q += err * row
            dec[e] = P.k_edge * a * q
        gmax = 1.0
        for e in range(ea.shape[0]):
            gmax = max(gmax, ec[e])
        for k in range(n):
            acc = 0.0
            for i in range(r):
                acc += P.Fm[k, i] * m[i]
            ds[n + k] += acc
        ds[2 * n] = 0.0
        return gmax
    rho_out = 0.0
    deg = agg[0]
    for i in range(r):
        m[i] = deg * cbar[i] - agg[1 + i]  # = Cm rho_i (Thm 3) or -Cm (L^ e)_i (Thm 2)
    if proto == DIRECTED_FULL_ACCESS:
        # rho_i = e_i^T P^-1 e_i; measured part Cm e_i = y_i0 - cbar_i.
        dc = 0.0
        if agg[1 + 3 * n] > 0.5:
            ce = t2[0:r]
            for i in range(r):
                ce[i] = agg[1 + 2 * n + i] - cbar[i]
            dc = _quad(P.Gam, ce)
            if P.rho_mode == RHO_OUTPUT:
                rho_out = _quad(P.Rq, ce)
        if P.rho_mode == RHO_ORACLE:
            rho_out = _quad(P.Q, oracle)
    else:
        # Thm 3 / Cor 2: rho_i = rho_vec^T Q rho_vec; Cm rho_vec = m measured.
        dc = _quad(P.Gam, m[0:r])
        if proto == DIRECTED_STABILIZATION_STATE:
            rho_out = _quad(P.Q, m[0:n])  # relative states: rho_vec fully measured
        elif P.rho_mode == RHO_OUTPUT:
            rho_out = _quad(P.Rq, m[0:r])
        elif P.rho_mode == RHO_ORACLE:
            rho_out = _quad(P.Q, oracle)
    gain = c + rho_out
    for k in range(n):
        acc = 0.0
        for i in range(r):
            acc += P.Fm[k, i] * m[i]
        ds[n + k] += gain * acc
    ds[2 * n] = dc
    return float(gain)


@jit
def _base_terms(
    P: Params, meas: FloatArray, h: FloatArray, u: FloatArray, base_w: FloatArray, base_v: FloatArray,
    work: FloatArray,
) -> None:
    """Tick-constant parts: base_w = B (u - K1 h) - Fm (meas - Cm h); base_v likewise (Thm 4/5, Cor 3)
    or B (u - K1 h) for the others (their v-dynamics are (A + B K2) v with u = K1 h + K2 v held)."""
    n = P.n
    p = P.p
    r = P.r
    du = work[0:p]
    for i in range(p):
        acc = 0.0
        for j in range(n):
            acc += P.K1[i, j] * h[j]
        du[i] = u[i] - acc
    for k in range(n):
        acc = 0.0
        for i in range(p):
            acc += P.B[k, i] * du[i]
        base_w[k] = acc
        base_v[k] = acc
    if P.proto >= DIRECTED_TRACKING:
        innov = work[p : p + r]
        for i in range(r):
            acc = 0.0
            for j in range(n):
                acc += P.Cm[i, j] * h[j]
            innov[i] = meas[i] - acc
        for k in range(n):
            acc = 0.0
            for i in range(r):
                acc += P.Fm[k, i] * innov[i]
            base_w[k] -= acc
            base_v[k] -= acc


@jit
def substeps(P: Params, gain: float, deg: float, dt: float) -> int:
    """RK4 sub-steps so that dt/m times a bound on the fastest rate stays in RK4's stability interval."""
    lam = P.norm_a + P.norm_fc * (1.0 + abs(gain) * 3.0 * max(deg, 1.0))
    if P.proto == BOUNDED_INPUT_TRACKING and P.continuous:
        lam += P.beta * P.norm_bbq * max(deg, 1.0) / P.delta
    m = int(math.ceil(lam * dt / RK4_STAB))
    if m < 1:
        m = 1
    if m > MAX_SUBSTEPS:
        m = MAX_SUBSTEPS
    return m


@jit
def workspace_size(n: int, p: int, E: int) -> int:
    """Scratch floats one tick needs (agents allocate it once)."""
    S = 2 * n + 1
    general = 2 * (3 * n + 2) + E * n + 2 * n + (4 * n + 2 * p + n) + 5 * S + 5 * E + (3 * n + 2) + 3 * n
    fast = 8 * n + 3 * p + n + 8
    return general if general > fast else fast


@jit_inline
def _hold_at(
    agg: FloatArray, dagg: FloatArray, base_w: FloatArray, base_v: FloatArray, dbase: FloatArray, tau: float,
    agg_t: FloatArray, bw_t: FloatArray, bv_t: FloatArray,
) -> None:
    agg_t[0] = agg[0]
    for k in range(1, agg.shape[0]):
        agg_t[k] = agg[k] + tau * dagg[k]
    for k in range(base_w.shape[0]):
        bw_t[k] = base_w[k] + tau * dbase[k]
        bv_t[k] = base_v[k] + tau * dbase[k]


@jit
def integrate(
    P: Params,
    s: FloatArray,
    ec: FloatArray,
    meas: FloatArray,
    h: FloatArray,
    u: FloatArray,
    agg: FloatArray,
    ea: FloatArray,
    ek: FloatArray,
    oracle: FloatArray,
    dt: float,
    ws: FloatArray,
    dagg: FloatArray,
    mrate: FloatArray,
) -> int:
    """Advance (s, ec) over one tick with RK4 sub-steps; returns the number of sub-steps used.

    First-order hold: the neighbour sums move as agg + tau dagg and the own measurement as
    meas + tau mrate over the tick (tau from t_k), so a common motion of the swarm (the leader's,
    at any speed) is integrated consistently; all-zero rates are the zero-order hold.
    ws: scratch laid out by `workspace_size` (after the agg / ek part used by `tick`).
    """
    n = P.n
    p = P.p
    S = s.shape[0]
    E = ec.shape[0]
    o = 0
    base_w = ws[o : o + n]
    o += n
    base_v = ws[o : o + n]
    o += n
    work = ws[o : o + 5 * n + 2 * p]
    o += 5 * n + 2 * p
    k1 = ws[o : o + S]
    o += S
    k2 = ws[o : o + S]
    o += S
    k3 = ws[o : o + S]
    o += S
    k4 = ws[o : o + S]
    o += S
    st = ws[o : o + S]
    o += S
    e1 = ws[o : o + E]
    o += E
    e2 = ws[o : o + E]
    o += E
    e3 = ws[o : o + E]
    o += E
    e4 = ws[o : o + E]
    o += E
    et = ws[o : o + E]
    o += E
    na = agg.shape[0]
    agg_t = ws[o : o + na]
    o += na
    bw_t = ws[o : o + n]
    o += n
    bv_t = ws[o : o + n]
    o += n
    dbase = ws[o : o + n]
    for k in range(E):
        e1[k] = 0.0
        e2[k] = 0.0
        e3[k] = 0.0
        e4[k] = 0.0
    _base_terms(P, meas, h, u, base_w, base_v, work)
    foh = False
    for k in range(P.r):
        if mrate[k] != 0.0:
            foh = True
    for k in range(1, na):
        if dagg[k] != 0.0:
            foh = True
    # d/dtau of the base terms: only the measurement moves (-Fm meas' for the tracking protocols)
    for k in range(n):
        acc = 0.0
        if P.proto >= DIRECTED_TRACKING:
            for i in range(P.r):
                acc -= P.Fm[k, i] * mrate[i]
        dbase[k] = acc
    for k in range(na):
        agg_t[k] = agg[k]
    for k in range(n):
        bw_t[k] = base_w[k]
        bv_t[k] = base_v[k]
    gain = rhs(P, s, ec, bw_t, bv_t, agg_t, ea, ek, h, oracle, k1, e1, work)
    m = substeps(P, gain, agg[0], dt)
    hs = dt / m
    for it in range(m):
        t0 = it * hs
        if it > 0:
            if foh:
                _hold_at(agg, dagg, base_w, base_v, dbase, t0, agg_t, bw_t, bv_t)
            rhs(P, s, ec, bw_t, bv_t, agg_t, ea, ek, h, oracle, k1, e1, work)
        if foh:
            _hold_at(agg, dagg, base_w, base_v, dbase, t0 + 0.5 * hs, agg_t, bw_t, bv_t)
        for k in range(S):
            st[k] = s[k] + 0.5 * hs * k1[k]
        for k in range(E):
            et[k] = ec[k] + 0.5 * hs * e1[k]
        rhs(P, st, et, bw_t, bv_t, agg_t, ea, ek, h, oracle, k2, e2, work)
        for k in range(S):
            st[k] = s[k] + 0.5 * hs * k2[k]
        for k in range(E):
            et[k] = ec[k] + 0.5 * hs * e2[k]
        rhs(P, st, et, bw_t, bv_t, agg_t, ea, ek, h, oracle, k3, e3, work)
        if foh:
            _hold_at(agg, dagg, base_w, base_v, dbase, t0 + hs, agg_t, bw_t, bv_t)
        for k in range(S):
            st[k] = s[k] + hs * k3[k]
        for k in range(E):
            et[k] = ec[k] + hs * e3[k]
        rhs(P, st, et, bw_t, bv_t, agg_t, ea, ek, h, oracle, k4, e4, work)
        for k in range(S):
            s[k] += hs / 6.0 * (k1[k] + 2.0 * k2[k] + 2.0 * k3[k] + k4[k])
        for k in range(E):
            ec[k] += hs / 6.0 * (e1[k] + 2.0 * e2[k] + 2.0 * e3[k] + e4[k])
        if P.proto >= DIRECTED_TRACKING:
            s[2 * n] = project_gain(P, s[2 * n], agg[0])
    return m


@jit
def _tick_tracking_fast(
    P: Params, MEAS: FloatArray, H: FloatArray, S: FloatArray, i: int, lo: int, hi: int,
    ea: FloatArray, emsg: FloatArray, dt: float, U: FloatArray, ws: FloatArray, MRATE: FloatArray,
) -> bool:
    """Thm 4 / Thm 5 / Cor 3 tick of agent i of a batch, in one pass (exponential Euler).

    Returns False (nothing changed) when the held-coupling step would not be stable or dt differs
    from the one Ed/Pd were made for; the caller then takes the general RK4 path. Same equations as
    aggregate + control + rhs; fused and index-based because call and slicing overhead is most of a
    6-state agent's tick otherwise (docs/benchmarks.md).
    ws layout (offsets): sw 0, sv n, rv 2n, eta 3n, du 4n, zb 4n+p, zq 4n+2p, f 4n+3p (2n),
    innov 6n+3p (r), zn 6n+3p+r (2n).
    """
    n = P.n
    p = P.p
    r = P.r
    n2 = 2 * n
    oDU = 4 * n
    oZB = oDU + p
    oZQ = oZB + p
    oF = oZQ + p
    oIN = oF + n2
    oZN = oIN + r
    deg = 0.0
    for k in range(n2):
        ws[k] = 0.0
    for e in range(lo, hi):
        a = ea[e]
        deg += a
        for k in range(n):
            ws[k] += a * emsg[e, k]
            ws[n + k] += a * emsg[e, n + k]
    c = S[i, n2]
    rho = 0.0
    for k in range(n):
        eta = deg * S[i, k] - ws[k]
        ws[3 * n + k] = eta
        ws[n2 + k] = (deg * S[i, n + k] - ws[n + k]) - eta
    for a_ in range(n):
        acc = 0.0
        for j in range(n):
            acc += P.Q[a_, j] * ws[n2 + j]
        rho += ws[n2 + a_] * acc
    gain = c + rho
    deg1 = deg if deg > 1.0 else 1.0
    lam = P.norm_fc * (c + 3.0 * rho) * deg1
    bounded = P.proto == BOUNDED_INPUT_TRACKING
    if bounded and P.continuous:
        lam += P.beta * P.norm_bbq * deg1 / P.delta
    if lam * dt > EXP_EULER_STAB or abs(dt - P.dt_exp) > 1e-12 * dt:
        return False
    for a_ in range(p):
        acc = 0.0
        for j in range(n):
            acc += P.K2[a_, j] * S[i, n + j]
        ws[oDU + a_] = acc
    if bounded:
        nb = 0.0
        nq = 0.0
        for a_ in range(p):
            acc = 0.0
            acc2 = 0.0
            for j in range(n):
                acc += P.BtS[a_, j] * ws[3 * n + j]
                acc2 += P.BtQ[a_, j] * ws[n2 + j]
            ws[oZB + a_] = acc
            ws[oZQ + a_] = acc2
            nb += acc * acc
            nq += acc2 * acc2
        nb = math.sqrt(nb)
        nq = math.sqrt(nq)
        if P.continuous:
            nb = nb if nb > P.delta else P.delta
            nq = nq if nq > P.delta else P.delta
        for a_ in range(p):
            ws[oZB + a_] = ws[oZB + a_] / nb if nb > 0.0 else 0.0
            ws[oZQ + a_] = ws[oZQ + a_] / nq if nq > 0.0 else 0.0
            ws[oDU + a_] -= P.beta * ws[oZB + a_]
    for a_ in range(p):
        acc = 0.0
        for j in range(n):
            acc += P.K1[a_, j] * H[i, j]
        U[i, a_] = acc + ws[oDU + a_]
    for a_ in range(r):
        acc = 0.0
        for j in range(n):
            acc += P.Cm[a_, j] * H[i, j]
        # the held innovation at mid-tick: the measurement's first-order hold, integrated (O(dt^2))
        ws[oIN + a_] = MEAS[i, a_] + 0.5 * dt * MRATE[i, a_] - acc
    for k in range(n):
        acc = 0.0
        for a_ in range(p):
            acc += P.B[k, a_] * ws[oDU + a_]
        for a_ in range(r):
            acc -= P.Fm[k, a_] * ws[oIN + a_]
        g = 0.0
        for j in range(n):
            g += P.FC[k, j] * ws[n2 + j]
        g *= gain
        if bounded:
            for a_ in range(p):
                g -= P.beta * P.B[k, a_] * ws[oZQ + a_]
        ws[oF + k] = acc
        ws[oF + n + k] = acc + g
    dc = 0.0
    for a_ in range(n):
        acc = 0.0
        for j in range(n):
            acc += P.Mc[a_, j] * ws[n2 + j]
        dc += ws[n2 + a_] * acc
    dc = adapt_rate(P, c, dc, deg)
    # z+ = Ed z + Pd f; both are block lower-triangular ([[*, 0], [*, *]]).
    Ed = P.Ed
    Pd = P.Pd
    for k in range(n):
        acc = 0.0
        for j in range(n):
            acc += Ed[k, j] * S[i, j] + Pd[k, j] * ws[oF + j]
        ws[oZN + k] = acc
    for k in range(n, n2):
        acc = 0.0
        for j in range(n2):
            acc += Ed[k, j] * S[i, j] + Pd[k, j] * ws[oF + j]
        ws[oZN + k] = acc
    for k in range(n2):
        S[i, k] = ws[oZN + k]
    S[i, n2] = project_gain(P, c + dt * dc, deg)
    return True


@jit
def tick_batch(
    P: Params,
    MEAS: FloatArray,
    H: FloatArray,
    S: FloatArray,
    indptr: np.ndarray,
    ea: FloatArray,
    emsg: FloatArray,
    erel: FloatArray,
    eleader: np.ndarray,
    EC: FloatArray,
    ORACLE: FloatArray,
    dt: float,
    U: FloatArray,
    ws: FloatArray,
    stats: np.ndarray,
    ERATE: FloatArray,
    MRATE: FloatArray,
) -> None:
    """Tick every agent of a batch: agent i's in-edges are indptr[i]:indptr[i+1] of the edge arrays.

    A networked agent is a batch of one (indptr = [0, E]). stats += [RK4 sub-steps, max sub-steps,
    exponential-Euler ticks].
    """
    N = S.shape[0]
    for i in range(N):
        lo = indptr[i]
        hi = indptr[i + 1]
        if P.proto >= DIRECTED_TRACKING and _tick_tracking_fast(P, MEAS, H, S, i, lo, hi, ea, emsg, dt, U, ws,
                                                                 MRATE):
            stats[2] += 1
            continue
        m = tick(P, MEAS[i], H[i], S[i], ea[lo:hi], emsg[lo:hi], erel[lo:hi], eleader[lo:hi],
                 EC[lo:hi], ORACLE[i], dt, U[i], ws, ERATE[lo:hi], MRATE[i])
        stats[0] += m
        if m > stats[1]:
            stats[1] = m


@jit
def tick(
    P: Params,
    meas: FloatArray,
    h: FloatArray,
    s: FloatArray,
    ea: FloatArray,
    emsg: FloatArray,
    erel: FloatArray,
    eleader: np.ndarray,
    ec: FloatArray,
    oracle: FloatArray,
    dt: float,
    u: FloatArray,
    ws: FloatArray,
    erate: FloatArray,
    mrate: FloatArray,
) -> int:
    """One follower tick: aggregate in-neighbour data, compute u (held), integrate the observer.

    erate (E, 2n), mrate (r,): d/dt of the neighbour messages and of the own measurement at t_k
    (zeros: zero-order hold); see `integrate`.

    Mutates s and ec in place, writes u; returns the RK4 sub-steps used. The general path:
    `tick_batch` takes the fused exponential-Euler path first where it applies.
    ws: scratch of at least `workspace_size(n, p, len(ea))` floats.
    """
    n = P.n
    E = ea.shape[0]
    agg = ws[0 : 3 * n + 2]
    o = 3 * n + 2
    ek = ws[o : o + E * n].reshape((E, n))
    o += E * n
    aggregate(P, ea, emsg, erel, eleader, agg, ek)
    dagg = ws[o : o + 3 * n + 2]
    o += 3 * n + 2
    for k in range(3 * n + 2):
        dagg[k] = 0.0
    if P.proto >= DIRECTED_TRACKING:
        for e in range(E):
            a = ea[e]
            for k in range(2 * n):
                dagg[1 + k] += a * erate[e, k]
    control(P, h, s, agg, u, ws[o:])
    return integrate(P, s, ec, meas, h, u, agg, ea, ek, oracle, dt, ws[o:], dagg, mrate)
