"""Per-agent constants of the compiled protocol steps: what the simulator and the networked agents
both build from a scenario and its gains (so they run the same numbers), and the leader observer's
exact discretisation. Pure: arrays in, arrays out."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from tvf_mesh.errors import DesignError
from tvf_mesh.model.design import Gains
from tvf_mesh.model.scenario import PROTOCOLS, STATE_PROTOCOLS, FloatArray, Scenario
from tvf_mesh.model.systems import zoh
from tvf_mesh.protocols import core
from tvf_mesh.protocols.core import ADAPTATIONS, Params

UNICYCLE_SUBSTEPS = 2


@dataclass(frozen=True)
class Adaptation:
    """The adaptive law of the tracking protocols' c_i and its constants (tvf_mesh.protocols.core,
    ADAPT_*): ``mode`` one of ADAPTATIONS; ``sigma`` the leakage rate [1/s], ``dz`` the dead-zone
    [1/s], ``c_bar`` the projection's bound for an agent of in-degree 1 (an agent divides it by its
    own in-degree: tvf_mesh.protocols.core.gain_bound); ``eps_scale`` scales the continuous variant's
    own leakage ε (the topology's; no effect on the discontinuous variant)."""

    mode: str = "paper"
    sigma: float = 0.0
    dz: float = 0.0
    c_bar: float = math.inf
    eps_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.mode not in ADAPTATIONS:
            raise DesignError(f"adaptation: expected one of {', '.join(ADAPTATIONS)}, got {self.mode!r}")
        for name in ("sigma", "dz", "eps_scale"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise DesignError(f"adaptation {name}: expected a finite number >= 0, got {v}")
        if not (self.c_bar >= 1.0):
            raise DesignError(f"adaptation c_bar: expected >= 1 (c_i(0) >= 1), got {self.c_bar}")

    def to_json(self) -> dict[str, Any]:
        return {"mode": self.mode, "sigma": self.sigma, "dz": self.dz,
                "c_bar": None if math.isinf(self.c_bar) else self.c_bar, "eps_scale": self.eps_scale}

    @classmethod
    def from_json(cls, law: Any) -> Adaptation:
        """The law a manifest recorded (to_json); None or a non-dict: the paper's (runs recorded before
        the law was); eps_scale absent: 1 (recorded before it existed)."""
        if not isinstance(law, dict):
            return cls()
        return cls(str(law["mode"]), float(law["sigma"]), float(law["dz"]),
                   math.inf if law.get("c_bar") is None else float(law["c_bar"]), float(law.get("eps_scale", 1.0)))


# Sizing of the robust laws from the delay tau the exchange adds (docs/delay.md, "The adaptive gain
# over long runs"). The projection's bound is a quarter of a delay margin: the coupling
# F C (c_i + rho_i) rho_i acts on data tau old, and a loop of gain g through a delay tau keeps its
# phase margin while g tau < pi / 2; with g = ||F C|| deg_i c_i, c_i <= pi / (8 ||F C|| deg_i tau)
# (core.gain_bound divides by the agent's own in-degree). Leakage and dead-zone are sized like the
# residual a delay leaves: sigma ~ tau, dz ~ tau^2 (their constants fitted on Example 1 at 20 ms).
# Under the projection the continuous variant's own leakage ε (1e-3 in the paper's examples) is
# scaled by min(1, FULL_LEAK_AGE_S / tau): the paper's for data up to that age, weaker beyond it,
# where c_bar (~ 1 / tau) is what bounds c_i. Leakage toward 1 holds c_i at 1 + r / ε for a residual
# r, reached over 1 / ε (1000 s): at 20 ms Example 2's c_i crept to c_bar over 40 min (c_growth
# 1.34), and any ε that settles it sooner holds it where the error is larger (2.25e-3: 0.88 against
# 0.63). With no link delay the leakage is what stops the boundary layer's residual creeping c_i up
# (without it: 3.6 -> 4.3 over an hour). docs/delay.md, "The adaptive gain over long runs".
PROJECTION_MARGIN = 4.0  # the bound is the delay margin pi / (2 g tau) over this
FULL_LEAK_AGE_S = 5e-3  # eps_scale = min(1, FULL_LEAK_AGE_S / tau)  [s]
LEAKAGE_PER_S = 0.5  # sigma = LEAKAGE_PER_S * tau  [1/s]
DEADZONE_PER_S2 = 50.0  # dz = DEADZONE_PER_S2 * tau^2  [1/s]


def exchange_age(delay_s: float, jitter_s: float, period_s: float) -> float:
    """The age of the neighbours' data a tick uses on average: the link's delay and jitter, and
    half a period of holding (a sample is used until the next arrives)."""
    return max(0.0, delay_s) + max(0.0, jitter_s) + 0.5 * max(0.0, period_s)


def coupling_norm(scenario: Scenario, gains: Gains) -> float:
    """||F C||_2 (||B F~||_2 in the state protocols): Params.norm_fc without building the Params
    (what the adaptive law's sizing needs, before the Params that carry it exist)."""
    dyn = scenario.dynamics
    Cm = np.eye(dyn.n) if scenario.protocol.name in STATE_PROTOCOLS else np.asarray(dyn.C, dtype=np.float64)
    return float(np.linalg.norm(np.asarray(gains.F, dtype=np.float64) @ Cm, 2))


def adaptation_for(mode: str, norm_fc: float, tau: float) -> Adaptation:
    """The adaptive law ``mode`` sized for data tau seconds old, for a design whose ||F C||_2 is
    norm_fc (tvf_mesh.protocols.core.Params.norm_fc)."""
    if not (math.isfinite(tau) and tau >= 0.0):
        raise DesignError(f"adaptation delay: expected a finite number of seconds >= 0, got {tau}")
    if mode == "paper":
        return Adaptation()
    if mode == "leakage":
        return Adaptation("leakage", sigma=LEAKAGE_PER_S * tau)
    if mode == "deadzone":
        return Adaptation("deadzone", dz=DEADZONE_PER_S2 * tau * tau)
    if mode == "projection":
        bound = math.inf if tau <= 0.0 or norm_fc <= 0.0 else math.pi / (2.0 * PROJECTION_MARGIN * norm_fc * tau)
        return Adaptation("projection", c_bar=max(1.0, bound), eps_scale=min(1.0, FULL_LEAK_AGE_S / tau) if tau > 0 else 1.0)
    return Adaptation(mode)  # raises the DesignError naming the modes


def default_adaptation(compensation: str) -> str:
    """The paper's law with the paper's held exchange; the projection wherever the exchange is
    compensated (the agents' default): the comparison in docs/delay.md."""
    return "paper" if compensation == "none" else "projection"


def build_params(scenario: Scenario, gains: Gains, variant: str | None = None, dt: float = 1e-3,
                 adaptation: Adaptation | None = None) -> Params:
    """Flatten scenario + gains into the constant tuple the compiled protocol step takes
    (``adaptation``: the adaptive law of c_i; None: the paper's)."""
    ad = adaptation or Adaptation()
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
        # always a fresh writable C-ordered copy: numba types a read-only array (a scenario loaded
        # from a topology file) apart from a writable one (built in code), and a second type
        # compiles the whole kernel chain again (~40 s: the benchmark smoke test, before)
        return np.array(a, dtype=np.float64, order="C")

    return Params(
        proto=PROTOCOLS.index(spec.name), n=n, p=p, r=r,
        A=c(A), B=c(B), Cm=c(Cm), Fm=c(Fm), K1=c(gains.K1), K2=c(gains.K2), Q=c(Q),
        BtQ=c(B.T @ Q), BtS=c(B.T @ gains.S), FC=c(FC), AFC=c(A + FC), Mc=c(Cm.T @ Gam @ Cm),
        Gam=c(Gam), Rq=c(0.5 * (Rq + Rq.T)),
        beta=float(spec.beta), delta=float(spec.delta), eps=float(spec.epsilon) * ad.eps_scale,
        continuous=(var == "continuous"), adapt=ADAPTATIONS.index(ad.mode), sigma=float(ad.sigma),
        dz=float(ad.dz), c_bar=float(ad.c_bar), rho_mode=rho_mode, k_edge=float(spec.k_edge),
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


__all__ = ["UNICYCLE_SUBSTEPS", "Adaptation", "adaptation_for", "build_params", "coupling_norm", "default_adaptation", "exchange_age",
           "leader_observer_zoh"]
