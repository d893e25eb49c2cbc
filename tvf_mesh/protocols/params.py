"""Per-agent constants of the compiled protocol steps: what the simulator and the networked agents
both build from a scenario and its gains (so they run the same numbers), and the leader observer's
exact discretisation. Pure: arrays in, arrays out."""

from __future__ import annotations

from typing import Any

import numpy as np

from tvf_mesh.model.design import Gains
from tvf_mesh.model.scenario import PROTOCOLS, STATE_PROTOCOLS, FloatArray, Scenario
from tvf_mesh.model.systems import zoh
from tvf_mesh.protocols import core
from tvf_mesh.protocols.core import Params

UNICYCLE_SUBSTEPS = 2


def build_params(scenario: Scenario, gains: Gains, variant: str | None = None, dt: float = 1e-3) -> Params:
    """Flatten scenario + gains into the constant tuple the compiled protocol step takes."""
    dyn = scenario.dynamics
    spec = scenario.protocol
    A, B, C = dyn.A, dyn.B, dyn.C
    n, p = dyn.n, dyn.p
    state = spec.name in STATE_PROTOCOLS
    if state:
        Cm = np.eye(n)
        Fm = np.asarray(gains.F, dtype=np.float64)  # = B F~
    else:
        Cm = np.asarray(C, dtype=np.float64)
        Fm = np.asarray(gains.F, dtype=np.float64)
    r = Cm.shape[0]
    Q = np.asarray(gains.Q, dtype=np.float64)
    Gam = np.asarray(gains.Gamma, dtype=np.float64)
    FC = Fm @ Cm
    Rq = np.linalg.inv(Cm @ np.linalg.solve(Q, Cm.T))
    var = variant or spec.variant
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = A + FC
    M[n:, :n] = FC
    M[n:, n:] = A
    Ed, Pd = zoh(M, np.eye(2 * n), dt)
    rho_mode = {"output": core.RHO_OUTPUT, "oracle": core.RHO_ORACLE, "zero": core.RHO_ZERO}[spec.rho]

    def c(a: Any) -> FloatArray:
        return np.ascontiguousarray(np.asarray(a, dtype=np.float64))

    return Params(
        proto=PROTOCOLS.index(spec.name), n=n, p=p, r=r,
        A=c(A), B=c(B), Cm=c(Cm), Fm=c(Fm), K1=c(gains.K1), K2=c(gains.K2), Q=c(Q),
        BtQ=c(B.T @ Q), BtS=c(B.T @ gains.S), FC=c(FC), AFC=c(A + FC), Mc=c(Cm.T @ Gam @ Cm),
        Gam=c(Gam), Rq=c(0.5 * (Rq + Rq.T)),
        beta=float(spec.beta), delta=float(spec.delta), eps=float(spec.epsilon),
        continuous=(var == "continuous"), rho_mode=rho_mode, k_edge=float(spec.k_edge),
        norm_fc=float(np.linalg.norm(FC, 2)), norm_a=float(np.linalg.norm(A, 2)),
        norm_bbq=float(np.linalg.norm(B @ B.T @ Q, 2)),
        dt_exp=float(dt), Ed=c(Ed), Pd=c(Pd),
    )


def leader_observer_zoh(P: Params, dt: float, joint: bool = False) -> tuple[FloatArray, FloatArray, FloatArray]:
    """w0+ = Pho w0 + Gou u0 + Gox x0 for w0' = (A + Fm Cm) w0 + B u0 - Fm Cm x0.

    joint (with compensation): integrated jointly with x0' = A x0 + B u0, exact for u0 held. Else
    y0 = Cm x0 is held over the step like every other sampled quantity of the paper's protocol; the
    followers then hold theirs too, and the two lags match (an exact leader observer beside held
    followers left Example 2 an error that grows with the leader's speed: 0.026 -> 0.062 at t = 200)."""
    n, p = P.n, P.p
    if not joint:
        Bo = np.hstack([P.B, -P.Fm])
        Pho, G = zoh(P.AFC, Bo, dt)
        return (np.ascontiguousarray(Pho), np.ascontiguousarray(G[:, :p]),
                np.ascontiguousarray(G[:, p:] @ P.Cm))
    Aa = np.zeros((2 * n, 2 * n))
    Aa[:n, :n] = P.A
    Aa[n:, :n] = -P.Fm @ P.Cm
    Aa[n:, n:] = P.AFC
    Ba = np.vstack([P.B, P.B])
    Pa, Ga = zoh(Aa, Ba, dt)
    return (np.ascontiguousarray(Pa[n:, n:]), np.ascontiguousarray(Ga[n:, :p]),
            np.ascontiguousarray(Pa[n:, :n]))


__all__ = ["UNICYCLE_SUBSTEPS", "build_params", "leader_observer_zoh"]
