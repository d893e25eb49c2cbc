"""Centralised fixed-step simulator: every follower runs `protocols.core.tick`, the function a
networked agent runs, inside one compiled loop over steps, agents and edges.

Per step k (t_k = k dt): measure, publish messages, (record), every follower ticks with the data its
in-edges delivered, then plants advance exactly (ZOH) under the held inputs (the unicycle with RK4
sub-steps of its linearising inner loop) and the leader's observer advances exactly.

Links: each edge can carry a constant delay (whole steps) and Bernoulli loss with sample-and-hold
(a lost sample leaves the receiver with the last one it got), seeded.
"""

from __future__ import annotations

import json
import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.linalg import expm

from tvf_mesh.errors import SimulationDiverged, SimulationError
from tvf_mesh.jit import jit
from tvf_mesh.model.design import Gains
from tvf_mesh.model.scenario import FloatArray, Scenario
from tvf_mesh.model.systems import unicycle_from_hand, unicycle_hand, unicycle_step, zoh
from tvf_mesh.protocols import core
from tvf_mesh.protocols.core import Params
from tvf_mesh.protocols.impair import Impairment
from tvf_mesh.protocols.params import (
    Adaptation,
    adaptation_for,
    build_params,
    coupling_norm,
    default_adaptation,
    exchange_age,
    leader_observer_zoh,
)
from tvf_mesh.protocols.predict import (
    DEFAULT_LEADER_TIMEOUT,
    DEFAULT_STALE,
    compensate_edge,
    leader_model,
    leader_prev,
    mode_code,
    predict_leader,
    ring_push,
    ring_slots,
)

# The simulator's link model is the shared one (tvf_mesh.protocols.impair); the old name stays for callers.
LinkImpairment = Impairment


@dataclass
class SimResult:
    summary: dict[str, Any]
    t: FloatArray  # full-rate step times (K,)
    err: FloatArray  # max_i tracking (or formation) error per step (K,)
    leader_est: FloatArray  # ||w0 - x0|| per step (K,) (NaN when not defined)
    c: FloatArray  # adaptive gains per step, sampled at record times (Kr, N)
    final_state: dict[str, FloatArray] = field(default_factory=dict)


@jit
def _aug_power(M1: FloatArray, a: int, out: FloatArray, tmp: FloatArray) -> None:
    """out = M1^a by repeated squaring (M1 = e^{[[A, B], [0, 0]] dt}: out = e^{.. a dt})."""
    m = M1.shape[0]
    sq = M1.copy()
    for r in range(m):
        for c in range(m):
            out[r, c] = 1.0 if r == c else 0.0
    while a > 0:
        if a & 1:
            tmp[:, :] = out @ sq
            out[:, :] = tmp
        a >>= 1
        if a:
            tmp[:, :] = sq @ sq
            sq[:, :] = tmp


@jit
def _leader_lost(
    P: Params, n: int, comp: int, t: float, dt: float, leader_timeout: float, esrc: np.ndarray,
    RT: FloatArray, RV: FloatArray, RP: np.ndarray, ea: FloatArray, ea_eff: FloatArray, hold: FloatArray,
    ERATE: FloatArray, TE: FloatArray, TG: FloatArray, TGp: FloatArray, M1: FloatArray,
    pm: FloatArray, px: FloatArray, out: FloatArray, rate: FloatArray,
) -> None:
    """Every leader edge whose newest sample is older than leader_timeout: its hold becomes the
    leader model's prediction (predict_leader from the last two samples), and it is not left out as
    stale. TE/TG/TGp are the follower's tables (leader_model over its compensation's ages); beyond
    them e^{A a}, Γ(a) come from M1^a, as a follower computes them for longer outages."""
    steps = TE.shape[0] - 1
    for e in range(ea.shape[0]):
        if esrc[e] >= 0:
            continue
        ts = RT[e, RP[e]]
        if ts != ts or t - ts <= leader_timeout:
            continue
        ai = int(np.rint((t - ts) / dt))
        if ai <= steps:
            Ea = TE[ai]
            Ga = TG[ai]
        else:
            _aug_power(M1, ai, pm, px)
            Ea = np.ascontiguousarray(pm[:n, :n])
            Ga = np.ascontiguousarray(pm[:n, n:])
        qq = -1
        sp = 0
        if comp != 0:
            qq, sp = leader_prev(RT[e], RP[e : e + 1], dt, steps)
        cur = RV[e, RP[e]]
        prev = RV[e, qq] if qq >= 0 else cur
        predict_leader(n, Ea, Ga, TE[sp], TGp[sp], P.A, P.B, cur, prev, qq >= 0, out, rate)
        for kk in range(n):
            hold[e, kk] = out[kk]
            hold[e, n + kk] = 0.0
        ea_eff[e] = ea[e]
        if comp != 0:
            for kk in range(2 * n):
                ERATE[e, kk] = rate[kk]


@jit
def _kernel(
    P: Params, plant: int, Phi: FloatArray, Gam: FloatArray, um: float, uJ: float, uL: float,
    has_leader: bool, x0: FloatArray, q0: FloatArray, w0: FloatArray,
    Pho: FloatArray, Gou: FloatArray, Gox: FloatArray,
    X: FloatArray, QV: FloatArray, S: FloatArray, EC: FloatArray,
    indptr: np.ndarray, esrc: np.ndarray, ea: FloatArray, eleader: np.ndarray,
    lat: np.ndarray, latr: np.ndarray, hist: FloatArray, hist_pos: int, ideal: bool,
    RT: FloatArray, RV: FloatArray, RO: FloatArray, RP: np.ndarray, hold: FloatArray, ea_eff: FloatArray,
    comp: int, stale_steps: int, MEASP: FloatArray, MRATE: FloatArray, ERATE: FloatArray,
    LE: FloatArray, LG: FloatArray, LGp: FloatArray,
    leader_timeout: float, TE: FloatArray, TG: FloatArray, TGp: FloatArray, M1: FloatArray,
    h_chunk: FloatArray, u0_chunk: FloatArray, k0: int, dt: float, rec_every: int, record: bool,
    err_out: FloatArray, lest_out: FloatArray,
    rec_t: FloatArray, rec_x: FloatArray, rec_h: FloatArray, rec_u: FloatArray, rec_s: FloatArray,
    rec_c: FloatArray, rec_err: FloatArray, rec_x0: FloatArray, rec_w0: FloatArray, rec_u0: FloatArray,
    sub_out: np.ndarray,
) -> tuple[int, int]:
    N = X.shape[0]
    n = P.n
    p = P.p
    r = P.r
    E = ea.shape[0]
    K = h_chunk.shape[0]
    H = hist.shape[0]
    proto = P.proto
    twoobs = proto >= 5
    state_meas = proto == 4 or proto == 6
    msg_now = np.zeros((N + 1, 2 * n))
    mbuf = np.zeros(2 * n)
    pred_m = np.zeros((n + p, n + p))
    pred_x = np.zeros((n + p, n + p))
    pred_out = np.zeros(2 * n)
    pred_rate = np.zeros(2 * n)
    erel = np.zeros((E, n))
    U = np.zeros((N, p))
    MEAS = np.zeros((N, n))
    ORACLE = np.zeros((N, n))
    xbar = np.zeros((N, n))
    xn = np.zeros(n)
    emax_deg = 0
    for i in range(N):
        if indptr[i + 1] - indptr[i] > emax_deg:
            emax_deg = indptr[i + 1] - indptr[i]
    ws = np.zeros(core.workspace_size(n, p, emax_deg))
    nrec = 0
    for k in range(K):
        kg = k0 + k
        t = kg * dt
        # 1. measure (unicycle: the hand state is the linear model's state)
        if plant == 1:
            for i in range(N):
                unicycle_hand(QV[i], uL, X[i])
            if has_leader:
                unicycle_hand(q0, uL, x0)
        # 2. publish
        for i in range(N):
            core.message(proto, n, S[i], h_chunk[k, i], msg_now[i])
        for kk in range(2 * n):
            msg_now[N, kk] = 0.0
        if twoobs and has_leader:
            for kk in range(n):
                msg_now[N, kk] = w0[kk]
        # 3. link layer: each sample's fate on each edge (delay in steps, -1 lost) is drawn ahead;
        # an edge holds the newest sample that has arrived, predicted to now by the compensation.
        if ideal:
            for e in range(E):
                src = esrc[e]
                j = N if src < 0 else src
                for kk in range(2 * n):
                    hold[e, kk] = msg_now[j, kk]
        else:
            hist_pos = (hist_pos + 1) % H
            for j in range(N + 1):
                for kk in range(2 * n):
                    hist[hist_pos, j, kk] = msg_now[j, kk]
            for e in range(E):
                latr[hist_pos, e] = lat[k, e]
            for i in range(N):
                for e in range(indptr[i], indptr[i + 1]):
                    src = esrc[e]
                    j = N if src < 0 else src
                    lim = H - 1 if kg >= H - 1 else kg
                    for back in range(lim + 1):
                        pos = (hist_pos - back) % H
                        lb = latr[pos, e]
                        if lb >= 0 and lb <= back:
                            s_ = kg - back
                            last = RT[e, RP[e]]
                            if last != last or s_ * dt > last + 0.5 * dt:
                                ring_push(RT[e], RV[e], RO[e], RP[e : e + 1], s_ * dt, hist[pos, j], hist[pos, i])
                            break
                    if RT[e, RP[e]] != RT[e, RP[e]]:
                        ea_eff[e] = 0.0  # nothing delivered yet: left out, as an agent does
                        continue
                    age_steps = kg - int(round(RT[e, RP[e]] / dt))
                    if comp != 0 and age_steps > stale_steps:
                        ea_eff[e] = 0.0  # stale beyond the limit: treated as lost
                        continue
                    ea_eff[e] = ea[e]
                    compensate_edge(comp, n, src < 0, kg * dt, RT[e], RV[e], RO[e], RP[e : e + 1], msg_now[i],
                                    mbuf, ERATE[e], dt, LE, LG, LGp, P.A, P.B)
                    for kk in range(2 * n):
                        hold[e, kk] = mbuf[kk]
            # the leader lost, as a follower handles it (protocols.follower.follower_tick): a leader
            # sample older than leader_timeout is replaced by the leader model's prediction
            if has_leader:
                _leader_lost(P, n, comp, kg * dt, dt, leader_timeout, esrc, RT, RV, RP, ea, ea_eff, hold, ERATE,
                             TE, TG, TGp, M1, pred_m, pred_x, pred_out, pred_rate)
        # 4. metrics at t_k
        emax = 0.0
        for i in range(N):
            for kk in range(n):
                xbar[i, kk] = X[i, kk] - h_chunk[k, i, kk]
        if not has_leader:
            for kk in range(n):
                xn[kk] = 0.0
            for i in range(N):
                for kk in range(n):
                    xn[kk] += xbar[i, kk] / N
        for i in range(N):
            acc = 0.0
            for kk in range(n):
                ref = x0[kk] if has_leader else xn[kk]
                dlt = xbar[i, kk] - ref
                acc += dlt * dlt
            ei = math.sqrt(acc)
            if ei > emax or ei != ei:  # a NaN state must not hide behind max (divergence check)
                emax = ei
            if record and kg % rec_every == 0:
                rec_err[nrec, i] = ei
        err_out[k] = emax
        if twoobs and has_leader:
            acc = 0.0
            for kk in range(n):
                acc += (w0[kk] - x0[kk]) ** 2
            lest_out[k] = math.sqrt(acc)
        else:
            lest_out[k] = np.nan
        # 5. relative measurements (sensors, not network)
        if proto <= 4:
            for i in range(N):
                for e in range(indptr[i], indptr[i + 1]):
                    src = esrc[e]
                    for kk in range(r):
                        acc = 0.0
                        for jj in range(n):
                            xj = x0[jj] if src < 0 else X[src, jj]
                            acc += P.Cm[kk, jj] * (X[i, jj] - xj)
                        erel[e, kk] = acc
        # 6. follower ticks (own measurement, held neighbour data)
        for i in range(N):
            if state_meas:
                for kk in range(n):
                    MEAS[i, kk] = X[i, kk]
            else:
                for kk in range(r):
                    acc = 0.0
                    for jj in range(n):
                        acc += P.Cm[kk, jj] * X[i, jj]
                    MEAS[i, kk] = acc
            if P.rho_mode == core.RHO_ORACLE:
                # the paper's literal rho_i needs the true state: simulator-only reference
                lo = indptr[i]
                hi = indptr[i + 1]
                if proto == 2:
                    for kk in range(n):
                        ORACLE[i, kk] = xbar[i, kk] - (x0[kk] if has_leader else 0.0) - S[i, n + kk]
                elif proto == 3:
                    for kk in range(n):
                        ORACLE[i, kk] = 0.0
                    for e in range(lo, hi):
                        src = esrc[e]
                        for kk in range(n):
                            ORACLE[i, kk] += ea[e] * (
                                (S[i, n + kk] - S[src, n + kk]) - (xbar[i, kk] - xbar[src, kk])
                            )
        if comp != 0:
            # the own measurement's rate (backward difference) for the tick's first-order hold
            for i in range(N):
                for kk in range(n):
                    MRATE[i, kk] = 0.0 if kg == 0 else (MEAS[i, kk] - MEASP[i, kk]) / dt
                    MEASP[i, kk] = MEAS[i, kk]
        core.tick_batch(P, MEAS, h_chunk[k], S, indptr, ea_eff, hold, erel, eleader, EC, ORACLE, dt, U, ws, sub_out,
                        ERATE, MRATE)
        if proto <= 1:
            for i in range(N):
                lo = indptr[i]
                hi = indptr[i + 1]
                if hi > lo:
                    acc = 0.0
                    for e in range(lo, hi):
                        acc += EC[e]
                    S[i, 2 * n] = acc / (hi - lo)
        # 7. record (t and c always: c_bounded needs the series; the rest only for an MCAP)
        if kg % rec_every == 0:
            rec_t[nrec] = t
            for i in range(N):
                rec_c[nrec, i] = S[i, 2 * n]
        if record and kg % rec_every == 0:
            for i in range(N):
                for kk in range(n):
                    rec_x[nrec, i, kk] = X[i, kk]
                    rec_h[nrec, i, kk] = h_chunk[k, i, kk]
                for kk in range(p):
                    rec_u[nrec, i, kk] = U[i, kk]
                for kk in range(S.shape[1]):
                    rec_s[nrec, i, kk] = S[i, kk]
            for kk in range(n):
                rec_x0[nrec, kk] = x0[kk]
                rec_w0[nrec, kk] = w0[kk]
            for kk in range(p):
                rec_u0[nrec, kk] = u0_chunk[k, kk]
        if kg % rec_every == 0:
            nrec += 1
        # 8. plants and the leader's observer
        for i in range(N):
            if plant == 1:
                unicycle_step(QV[i], U[i], um, uJ, uL, dt, 2)
            else:
                for kk in range(n):
                    acc = 0.0
                    for jj in range(n):
                        acc += Phi[kk, jj] * X[i, jj]
                    for jj in range(p):
                        acc += Gam[kk, jj] * U[i, jj]
                    xn[kk] = acc
                for kk in range(n):
                    X[i, kk] = xn[kk]
        if has_leader:
            if twoobs:
                # exact for u0 held: x0 and w0 are integrated jointly (y0 = Cm x0 is not held)
                for kk in range(n):
                    acc = 0.0
                    for jj in range(n):
                        acc += Pho[kk, jj] * w0[jj] + Gox[kk, jj] * x0[jj]
                    for jj in range(p):
                        acc += Gou[kk, jj] * u0_chunk[k, jj]
                    xn[kk] = acc
                for kk in range(n):
                    w0[kk] = xn[kk]
            if plant == 1:
                unicycle_step(q0, u0_chunk[k], um, uJ, uL, dt, 2)
            else:
                for kk in range(n):
                    acc = 0.0
                    for jj in range(n):
                        acc += Phi[kk, jj] * x0[jj]
                    for jj in range(p):
                        acc += Gam[kk, jj] * u0_chunk[k, jj]
                    xn[kk] = acc
                for kk in range(n):
                    x0[kk] = xn[kk]
    return nrec, hist_pos


def initial_state(scenario: Scenario) -> dict[str, FloatArray]:
    """x_i(0), x_0(0), c_i(0), headings (followers, then leader): each agent's own seeded draw
    (:func:`tvf_mesh.model.local.agent_initial`), the same numbers its networked process starts from."""
    from tvf_mesh.model.local import agent_initial

    g = scenario.graph
    own = [agent_initial(scenario, a) for a in g.followers]
    # leaderless scenarios: x0 is unused; draw it under an id no follower has
    lead = agent_initial(scenario, g.leader if g.leader is not None else max(g.followers) + 1)
    X = np.array([a.x for a in own], dtype=np.float64).reshape(g.N, scenario.dynamics.n)
    c0 = np.array([a.c for a in own], dtype=np.float64)
    theta = np.array([a.theta for a in own] + [lead.theta], dtype=np.float64)
    return {"X": X, "x0": lead.x.copy(), "c0": c0, "theta": theta}


def edge_pairs(scenario: Scenario) -> list[tuple[int, int]]:
    """(src id, dst id) of every edge in the kernel's (CSR) order."""
    g = scenario.graph
    idx = {a: k for k, a in enumerate(g.followers)}
    rows: list[list[tuple[int, int]]] = [[] for _ in range(g.N)]
    for e in g.edges:
        if e.dst in idx:
            rows[idx[e.dst]].append((e.src, e.dst))
    return [p for r in rows for p in r]


def _csr(scenario: Scenario) -> tuple[np.ndarray, np.ndarray, FloatArray, np.ndarray]:
    g = scenario.graph
    idx = {a: k for k, a in enumerate(g.followers)}
    rows: list[list[tuple[int, float, bool]]] = [[] for _ in range(g.N)]
    for e in g.edges:
        if e.dst not in idx:
            continue  # edges into the leader: refused by the checks; ignored here
        if e.src == g.leader:
            rows[idx[e.dst]].append((-1, e.weight, True))
        else:
            rows[idx[e.dst]].append((idx[e.src], e.weight, False))
    indptr = np.zeros(g.N + 1, dtype=np.int64)
    src: list[int] = []
    w: list[float] = []
    lead: list[bool] = []
    for i, row in enumerate(rows):
        for s_, a, ld in row:
            src.append(s_)
            w.append(a)
            lead.append(ld)
        indptr[i + 1] = len(src)
    return indptr, np.array(src, dtype=np.int64), np.array(w, dtype=np.float64), np.array(lead, dtype=np.bool_)


def simulate(
    scenario: Scenario,
    gains: Gains,
    *,
    duration: float | None = None,
    dt: float | None = None,
    variant: str | None = None,
    link: Impairment | None = None,
    compensation: str = "none",
    stale: float = DEFAULT_STALE,
    out: str | Path | None = None,
    record_rate: float | None = None,
    progress: bool | None = None,
    adaptation: str | Adaptation | None = None,
    trace: dict[tuple[int, int], np.ndarray] | None = None,
    leader_timeout: float = DEFAULT_LEADER_TIMEOUT,
) -> SimResult:
    """Run the scenario; optionally write an MCAP with the recorder's channel layout.
    ``adaptation``: the adaptive law of c_i, a mode (sized for the link's delay) or an explicit
    Adaptation; None: the default for ``compensation`` (protocols.params.default_adaptation).
    ``leader_timeout``: the age of a leader sample beyond which a follower predicts the leader with
    its model (agents' --leader-timeout). ``trace``: (src, dst) -> int array, per sample (sent at step k) its delay in steps, -1 lost;
    the links then replay it instead of drawing from ``link`` (a recorded run's own link history,
    reports.netreport.replay_trace); steps past its end are lost."""
    from tvf_mesh.runfile.progress import Progress
    from tvf_mesh.sim.metrics import series_metrics

    wall0 = time.perf_counter()
    T = float(duration if duration is not None else scenario.simulation.duration)
    h = float(dt if dt is not None else scenario.simulation.dt)
    if not (math.isfinite(T) and T > 0):
        raise SimulationError(f"--duration: expected a positive number of seconds, got {T}")
    if not (math.isfinite(h) and 0 < h <= T):
        raise SimulationError(f"--dt: expected 0 < dt <= duration ({T}), got {h}")
    if variant not in (None, "discontinuous", "continuous"):
        raise SimulationError(f"--variant: expected discontinuous or continuous, got {variant!r}")
    link = link or Impairment()
    comp = mode_code(compensation)
    xp = link.exchange_period
    if xp > 0 and (xp < h or abs(xp / h - round(xp / h)) > 1e-6):
        raise SimulationError(f"--exchange-period: expected a whole number of steps (dt = {h:g} s), got {xp:g} s")
    if not (math.isfinite(stale) and stale > 0):
        raise SimulationError(f"--stale: expected a positive number of seconds, got {stale}")
    if not (math.isfinite(leader_timeout) and leader_timeout > 0):
        raise SimulationError(f"--leader-timeout: expected a positive number of seconds, got {leader_timeout}")
    if not isinstance(adaptation, Adaptation):
        delay = max([link.delay, *(d for _, _, d, _ in link.per_edge)])
        tau = exchange_age(delay, link.jitter, max(h, link.exchange_period))
        norm_fc = coupling_norm(scenario, gains)
        adaptation = adaptation_for(adaptation or default_adaptation(compensation), norm_fc, tau)
    ad = adaptation
    P = build_params(scenario, gains, variant, dt=h, adaptation=ad)
    dyn = scenario.dynamics
    N, n, p = scenario.graph.N, dyn.n, dyn.p
    steps = int(round(T / h))
    rate = float(record_rate if record_rate is not None else scenario.simulation.record_rate)
    rec_every = max(1, int(round(1.0 / (rate * h)))) if rate > 0 else steps + 1
    record = out is not None

    ini = initial_state(scenario)
    X = np.ascontiguousarray(ini["X"].copy())
    x0 = np.ascontiguousarray(ini["x0"].copy())
    has_leader = scenario.graph.leader is not None
    plant = 1 if dyn.plant == "unicycle" else 0
    um = uJ = uL = 1.0
    QV = np.zeros((N, 5))
    q0 = np.zeros(5)
    if plant == 1:
        assert dyn.unicycle is not None
        um, uJ, uL = dyn.unicycle.mass, dyn.unicycle.inertia, dyn.unicycle.hand
        for i in range(N):
            QV[i] = unicycle_from_hand(X[i], float(ini["theta"][i]), uL)
        q0 = unicycle_from_hand(x0, float(ini["theta"][N]), uL)
    Phi, Gm = zoh(dyn.A, dyn.B, h)
    Pho, Gou, Gox = leader_observer_zoh(P, h, joint=comp != 0)
    S = np.zeros((N, 2 * n + 1))
    S[:, 2 * n] = ini["c0"]
    w0 = np.zeros(n)
    indptr, esrc, ea, eleader = _csr(scenario)
    E = ea.shape[0]
    EC = np.full(E, float(scenario.protocol.c_edge0))
    pairs = edge_pairs(scenario)
    for src, dst, _, _ in link.per_edge:
        if (src, dst) not in pairs:
            raise SimulationError(f"link impairment: expected an edge of the graph, got {src} -> {dst}")
    for src, dst in link.links:
        if (src, dst) not in pairs:
            raise SimulationError(f"link impairment: expected an edge of the graph, got {src} -> {dst}")
    samplers = [link.sampler(src, dst) for src, dst in pairs]
    traced: np.ndarray | None = None
    if trace is not None:
        unknown = sorted(set(trace) - set(pairs))
        if unknown:
            raise SimulationError(f"link trace: expected edges of the graph, got {unknown}")
        traced = np.full((steps, len(pairs)), -1, dtype=np.int64)
        for e, pr in enumerate(pairs):
            tr = np.asarray(trace.get(pr, ()), dtype=np.int64)[:steps]
            traced[: tr.size, e] = tr
    if P.proto < core.DIRECTED_TRACKING:
        comp = 0  # relative-measurement protocols exchange v_j + h_j: nothing to predict
    ideal = not link.active() and comp == 0 and traced is None
    Hh = int(math.ceil(link.max_delay() / h)) + 2 if not ideal else 1
    if traced is not None:
        Hh = int(max(0, traced.max(initial=0))) + 2
    hist = np.zeros((Hh, N + 1, 2 * n))
    latr = np.full((Hh, E), -1, dtype=np.int64)
    R = ring_slots(stale, h) if comp != 0 else 2
    RT = np.full((E, R), np.nan)  # per edge: the received samples (times, messages, own messages)
    RV = np.zeros((E, R, 2 * n))
    RO = np.zeros((E, R, 2 * n))
    RP = np.zeros(E, dtype=np.int64)
    hold = np.zeros((E, 2 * n))
    ea_eff = ea.copy()
    hist_pos = 0
    stale_steps = int(math.floor(stale / h + 1e-9))
    # the leader's model over every age an edge may still use (leader edges beyond the horizon)
    LE, LG, LGp = leader_model(P.A, P.B, h, stale_steps if comp != 0 and has_leader else 0)
    # a lost leader's prediction: the follower's own tables (agents.step.FollowerStep) and, for
    # longer outages, the one-step exponential of the augmented model
    TE, TG, TGp = leader_model(P.A, P.B, h, int(math.ceil(stale / h)) + 1 if comp != 0 else 0)
    Maug = np.zeros((n + p, n + p))
    Maug[:n, :n], Maug[:n, n:] = P.A, P.B
    M1 = np.ascontiguousarray(expm(Maug * h))
    MEASP = np.zeros((N, n))
    MRATE = np.zeros((N, n))
    ERATE = np.zeros((E, 2 * n))

    def fates(start: int, K: int) -> np.ndarray:
        if traced is not None:
            return np.ascontiguousarray(traced[start : start + K])
        lat = np.full((K, E), -1, dtype=np.int64)
        m = max(1, int(round(link.exchange_period / h))) if link.exchange_period > 0 else 1
        grid = (start + np.arange(K)) % m == 0  # the rule of on_exchange_grid, vectorised
        for e, smp in enumerate(samplers):
            d = smp.draw(K)
            ok = np.isfinite(d) & grid
            lat[ok, e] = np.rint(d[ok] / h).astype(np.int64)
        return lat

    chunk = int(max(256, min(20000, 4_000_000 // max(1, N * n))))
    err = np.empty(steps)
    lest = np.empty(steps)
    sub = np.zeros(3, dtype=np.int64)
    rec: dict[str, list[FloatArray]] = {k: [] for k in ("t", "x", "h", "u", "s", "c", "err", "x0", "w0", "u0")}
    bar = Progress(steps, "simulate", enabled=progress)
    def inputs(start: int) -> tuple[FloatArray, FloatArray]:
        K = min(chunk, steps - start)
        tk = np.asarray((start + np.arange(K)) * h, dtype=np.float64)
        hc = np.ascontiguousarray(scenario.shape.evaluate(tk))
        uc = np.ascontiguousarray(
            np.zeros((K, p)) if scenario.leader_input.zero else scenario.leader_input.evaluate(tk)
        )
        return hc, uc

    # h(t) and u0(t) of the next chunk are evaluated on a worker thread while the compiled kernel
    # (which releases the GIL) runs the current one.
    pool = ThreadPoolExecutor(max_workers=1)
    try:
        pending = pool.submit(inputs, 0)
        k0 = 0
        while k0 < steps:
            K = min(chunk, steps - k0)
            hc, uc = pending.result()
            if k0 + K < steps:
                pending = pool.submit(inputs, k0 + K)
            lat = fates(k0, K) if not ideal else np.zeros((1, 1), dtype=np.int64)
            nc = (K + rec_every - 1) // rec_every + 1
            nr = nc if record else 1
            bufs = {
                "t": np.zeros(nc), "x": np.zeros((nr, N, n)), "h": np.zeros((nr, N, n)),
                "u": np.zeros((nr, N, p)), "s": np.zeros((nr, N, 2 * n + 1)), "c": np.zeros((nc, N)),
                "err": np.zeros((nr, N)), "x0": np.zeros((nr, n)), "w0": np.zeros((nr, n)), "u0": np.zeros((nr, p)),
            }
            nrec, hist_pos = _kernel(
                P, plant, Phi, Gm, um, uJ, uL, has_leader, x0, q0, w0, Pho, Gou, Gox,
                X, QV, S, EC, indptr, esrc, ea, eleader, lat, latr, hist, hist_pos, ideal,
                RT, RV, RO, RP, hold, ea_eff, comp, stale_steps, MEASP, MRATE, ERATE, LE, LG, LGp,
                float(leader_timeout), TE, TG, TGp, M1, hc, uc, k0, h, rec_every, record, err[k0 : k0 + K], lest[k0 : k0 + K],
                bufs["t"], bufs["x"], bufs["h"], bufs["u"], bufs["s"], bufs["c"], bufs["err"],
                bufs["x0"], bufs["w0"], bufs["u0"], sub,
            )
            for key, arr in bufs.items():
                if record or key in ("t", "c"):
                    rec[key].append(arr[:nrec].copy())
            if not np.isfinite(err[k0 + K - 1]):
                t_bad = (k0 + int(np.flatnonzero(~np.isfinite(err[k0 : k0 + K]))[0])) * h
                raise SimulationDiverged(
                    f"simulation diverged at t = {t_bad:.3f} s (non-finite state); "
                    "expected finite gains and dt small enough for the plant", t_bad)
            k0 += K
            bar.update(K)
        bar.close()
    finally:
        pool.shutdown(cancel_futures=True)

    t = np.asarray(np.arange(steps) * h, dtype=np.float64)
    c_rec = np.concatenate(rec["c"])
    c_t = np.concatenate(rec["t"])
    summary = series_metrics(
        t, err, _resample(c_t, c_rec, t),
        lest if has_leader and P.proto >= 5 else None,
        scenario.shape.segment_starts(), float(t[-1]),
    )
    summary.update(
        {
            "scenario": scenario.name,
            "protocol": scenario.protocol.name,
            "variant": "continuous" if P.continuous else "discontinuous",
            "duration": T,
            "dt": h,
            "steps": steps,
            "link": link.to_json(),
            "compensation": compensation if comp else "none",
            "adaptation": ad.to_json(),
            "stale": stale,
            "rk4_substeps_mean": float(sub[0]) / max(1, steps * N),
            "rk4_substeps_max": int(sub[1]),
            "exp_euler_fraction": float(sub[2]) / max(1, steps * N),
            "wall_s": time.perf_counter() - wall0,
        }
    )
    if out is not None:
        _write_mcap(Path(out), scenario, gains, P, rec, summary)
        summary["out"] = str(out)
    summary["wall_s"] = time.perf_counter() - wall0
    if plant == 1:  # the kernel measures hand states at the start of a step: measure after the last
        for i in range(N):
            unicycle_hand(QV[i], uL, X[i])
        if has_leader:
            unicycle_hand(q0, uL, x0)
    final = {"X": X.copy(), "x0": x0.copy(), "S": S.copy(), "w0": w0.copy(), "EC": EC.copy()}
    return SimResult(summary=summary, t=t, err=err, leader_est=lest, c=c_rec, final_state=final)


def _resample(tc: FloatArray, c: FloatArray, t: FloatArray) -> FloatArray:
    """c sampled at record times, held to the full-rate grid (series_metrics wants one time base)."""
    idx = np.clip(np.searchsorted(tc, t, side="right") - 1, 0, tc.shape[0] - 1)
    return np.asarray(c[idx], dtype=np.float64)


def _write_mcap(
    path: Path, scenario: Scenario, gains: Gains, P: Params, rec: dict[str, list[FloatArray]],
    summary: dict[str, Any],
) -> None:
    from tvf_mesh.runfile.recording import RunWriter

    data = {k: np.concatenate(v) for k, v in rec.items()}
    n = P.n
    settings = {
        "dt": summary["dt"], "duration": summary["duration"], "variant": summary["variant"],
        "record_rate": 1.0 / max(1e-12, float(np.median(np.diff(data["t"])))) if data["t"].size > 1 else 0.0,
        "link": summary["link"], "adaptation": summary["adaptation"]["mode"],
    }
    from tvf_mesh.runfile.manifest import manifest

    man = manifest(scenario, gains, settings, "simulator")
    man["adaptation"] = summary["adaptation"]
    man["summary_at_write"] = json.loads(json.dumps(summary, default=float))
    swarm = scenario.name
    g = scenario.graph
    Cm = P.Cm
    two = P.proto >= 5
    t0_ns = 0
    with RunWriter(path, man) as wr:
        for k in range(data["t"].shape[0]):
            t = float(data["t"][k])
            stamp = t0_ns + int(round(t * 1e9))
            if g.leader is not None:
                x0 = data["x0"][k]
                wr.write_telemetry(swarm, g.leader, {
                    "id": g.leader, "role": "leader", "seq": k, "t": t,
                    "x": x0.tolist(), "y": (scenario.dynamics.C @ x0).tolist(),
                    "w": data["w0"][k].tolist() if two else [], "u": data["u0"][k].tolist(),
                }, stamp, stamp)
            for i, aid in enumerate(g.followers):
                x = data["x"][k, i]
                s = data["s"][k, i]
                wr.write_telemetry(swarm, aid, {
                    "id": aid, "role": "follower", "seq": k, "t": t,
                    "x": x.tolist(), "y": (Cm @ x if Cm.shape[0] != n else scenario.dynamics.C @ x).tolist(),
                    "h": data["h"][k, i].tolist(), "u": data["u"][k, i].tolist(),
                    "w": s[:n].tolist() if two else [], "v": s[n : 2 * n].tolist(),
                    "c": float(data["c"][k, i]), "tracking_error": float(data["err"][k, i]),
                }, stamp, stamp)
