"""Reference implementation: the Thm 5 protocol as a plain per-step numpy loop over agents.

This is the code a researcher would write first (docs/design.md §2, discontinuous z): per step, every
follower sums its in-neighbours' (w_j, v_j), computes u_i (held over the step), integrates its
observer (w_i, v_i, c_i) over the step with explicit Euler or classical RK4 with the neighbours' data
and its own measurement held; plants advance by the exact ZOH (Phi, Gam) of `tvf_mesh.model.systems.zoh`;
the leader's observer ẇ_0 = A w_0 + B u_0 + F (C w_0 − y_0) by its ZOH as well.

It shares nothing with the compiled kernel except the initial state (`tvf_mesh.sim.simulator.initial_state`,
so both runs start from the same point), `zoh` and the gains, so it cross-validates `tvf_mesh.sim.simulator`.
h_i(t) and u_0(t) are evaluated once for the whole horizon (vectorised, inside the timed region).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

from tvf_mesh.model.design import Gains
from tvf_mesh.model.scenario import FloatArray, Scenario
from tvf_mesh.model.systems import zoh
from tvf_mesh.sim.simulator import initial_state


@dataclass
class BaselineResult:
    t: FloatArray  # (K,) step times
    err: FloatArray  # (K,) max_i ||x_i - h_i - x_0|| at t_k
    c: FloatArray  # (N,) final adaptive gains
    wall_s: float
    steps: int
    agents: int


def _z(x: FloatArray) -> FloatArray:
    nrm = float(np.linalg.norm(x))
    return x / nrm if nrm > 0.0 else np.zeros_like(x)


def simulate_numpy(
    scenario: Scenario,
    gains: Gains,
    duration: float,
    dt: float = 1e-3,
    method: Literal["rk4", "euler"] = "rk4",
) -> BaselineResult:
    """Run bounded_input_tracking (discontinuous) for `duration` seconds; see the module docstring."""
    if scenario.protocol.name != "bounded_input_tracking" or scenario.protocol.variant != "discontinuous":
        raise ValueError("the numpy baseline implements bounded_input_tracking, discontinuous variant only")
    wall0 = time.perf_counter()
    dyn = scenario.dynamics
    A, B, C = np.asarray(dyn.A), np.asarray(dyn.B), np.asarray(dyn.C)
    n, p = dyn.n, dyn.p
    K1, K2 = np.asarray(gains.K1), np.asarray(gains.K2)
    F, Q, S, Gam = np.asarray(gains.F), np.asarray(gains.Q), np.asarray(gains.S), np.asarray(gains.Gamma)
    beta = float(scenario.protocol.beta)
    BtS, BtQ, FC, CtGC = B.T @ S, B.T @ Q, F @ C, C.T @ Gam @ C

    g = scenario.graph
    N = g.N
    idx = {a: k for k, a in enumerate(g.followers)}
    nbrs: list[list[tuple[int, float]]] = [[] for _ in range(N)]  # (j, a_ij); j = -1: the leader
    for e in g.edges:
        if e.dst in idx:
            nbrs[idx[e.dst]].append((-1 if e.src == g.leader else idx[e.src], e.weight))

    ini = initial_state(scenario)
    x = [np.array(ini["X"][i]) for i in range(N)]
    x0 = np.array(ini["x0"])
    w = [np.zeros(n) for _ in range(N)]
    v = [np.zeros(n) for _ in range(N)]
    c = [float(ci) for ci in ini["c0"]]
    w0 = np.zeros(n)
    v0 = np.zeros(n)  # the leader sends v_0 = 0

    Phi, Gm = zoh(A, B, dt)
    # leader observer with y0 held over the step, as the simulator without compensation
    Pho, Go = zoh(A + FC, np.hstack([B, -F]), dt)
    Gou, Gox = Go[:, :p], Go[:, p:] @ C

    steps = round(duration / dt)
    t: FloatArray = np.arange(steps, dtype=np.float64) * dt
    H = scenario.shape.evaluate(t)  # (K, N, n)
    U0 = np.zeros((steps, p)) if scenario.leader_input.zero else scenario.leader_input.evaluate(t)
    err = np.empty(steps)

    for k in range(steps):
        h = H[k]
        err[k] = max(float(np.linalg.norm(x[i] - h[i] - x0)) for i in range(N))
        new_w, new_v, new_c, u = [], [], [], []
        for i in range(N):
            wj = [w0 if j < 0 else w[j] for j, _ in nbrs[i]]
            vj = [v0 if j < 0 else v[j] for j, _ in nbrs[i]]
            aij = [a for _, a in nbrs[i]]
            eta = np.zeros(n)
            for a, wn in zip(aij, wj, strict=True):
                eta += a * (w[i] - wn)
            ui = K1 @ h[i] + K2 @ v[i] - beta * _z(BtS @ eta)
            yi = C @ x[i]
            drive = B @ (ui - K1 @ h[i])  # B u_i - B K1 h_i, held over the step
            meas = yi - C @ h[i]

            def f(
                wi: FloatArray,
                vi: FloatArray,
                ci: float,
                wj: list[FloatArray] = wj,
                vj: list[FloatArray] = vj,
                aij: list[float] = aij,
                drive: FloatArray = drive,
                meas: FloatArray = meas,
            ) -> tuple[FloatArray, FloatArray, float]:
                eta = np.zeros(n)
                psi = np.zeros(n)
                for a, wn, vn in zip(aij, wj, vj, strict=True):
                    eta += a * (wi - wn)
                    psi += a * (vi - vn)
                rv = psi - eta
                rho = float(rv @ Q @ rv)
                innov = F @ (C @ wi - meas)
                dw = A @ wi + drive + innov
                dv = A @ vi + drive - beta * (B @ _z(BtQ @ rv)) + FC @ ((ci + rho) * rv) + innov
                dc = float(rv @ CtGC @ rv)
                return dw, dv, dc

            wi, vi, ci = w[i], v[i], c[i]
            if method == "euler":
                dw, dv, dc = f(wi, vi, ci)
                wi, vi, ci = wi + dt * dw, vi + dt * dv, ci + dt * dc
            else:
                a1 = f(wi, vi, ci)
                a2 = f(wi + 0.5 * dt * a1[0], vi + 0.5 * dt * a1[1], ci + 0.5 * dt * a1[2])
                a3 = f(wi + 0.5 * dt * a2[0], vi + 0.5 * dt * a2[1], ci + 0.5 * dt * a2[2])
                a4 = f(wi + dt * a3[0], vi + dt * a3[1], ci + dt * a3[2])
                wi = wi + dt / 6 * (a1[0] + 2 * a2[0] + 2 * a3[0] + a4[0])
                vi = vi + dt / 6 * (a1[1] + 2 * a2[1] + 2 * a3[1] + a4[1])
                ci = ci + dt / 6 * (a1[2] + 2 * a2[2] + 2 * a3[2] + a4[2])
            new_w.append(wi)
            new_v.append(vi)
            new_c.append(ci)
            u.append(ui)
        # everyone ticked on the data published at t_k; now the plants and the leader advance
        w, v, c = new_w, new_v, new_c
        for i in range(N):
            x[i] = Phi @ x[i] + Gm @ u[i]
        w0 = Pho @ w0 + Gou @ U0[k] + Gox @ x0
        x0 = Phi @ x0 + Gm @ U0[k]
    return BaselineResult(
        t=t, err=err, c=np.array(c), wall_s=time.perf_counter() - wall0, steps=steps, agents=N
    )
