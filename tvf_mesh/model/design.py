"""Gain design: the paper's LMIs (cvxpy), F, F~, Gamma, K1, K2, S, with certificates.

Every function returns gains plus the numbers that prove the conditions of the theorem used
(eigenvalues, LMI margins); tests assert those, never stored matrices.

LMI normalisation (the paper leaves it open). eq:lmi (X = P^-1) and eq:lmi_stabilication (X = Q) are
the same LMI  X A + A^T X - 2 C^T C < 0;  eq:lmi_stabilication_state is its dual with (A^T, B^T).
Any feasible X can be scaled towards large values, which makes F = -X^-1 C^T small and the observer
slow (the paper's printed Q gives A+FC poles at -0.07 +- 1j). We solve

    minimise trace(X)  s.t.  X >= q_min I,  X A + A^T X - 2 C^T C + 2 decay X <= -margin I

which picks the smallest X (fastest observer) the floor q_min allows; `decay` > 0 additionally
certifies Re eig(A + F C) <= -decay.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg as sla  # agents need it anyway (tvf_mesh.model.systems, protocols.predict)

from tvf_mesh.errors import DesignError
from tvf_mesh.model.scenario import STATE_PROTOCOLS, FloatArray, ObserverSpec, Scenario

log = logging.getLogger(__name__)

# Paper, Example 1 (printed to 3-4 digits).
PAPER_EXAMPLE1: dict[str, list[list[float]]] = {
    "Q": [
        [7.314, -0.000, -0.000, -0.000, 0.000, 0.000],
        [-0.000, 7.314, -0.000, -0.000, 0.000, -0.000],
        [-0.000, -0.000, 7.412, -0.000, 0.000, -0.487],
        [-0.000, -0.000, -0.000, 7.314, -0.000, -0.000],
        [0.000, 0.000, 0.000, -0.000, 7.314, -0.000],
        [0.000, -0.000, -0.487, -0.000, -0.000, 7.412],
    ],
    "F": [
        [-0.1367, -0.0000, -0.0000, -0.0000, 0.0000],
        [-0.0000, -0.1367, -0.0000, -0.0000, 0.0000],
        [-0.0000, -0.0000, -0.1355, -0.0000, 0.0000],
        [-0.0000, -0.0000, -0.0000, -0.1367, -0.0000],
        [0.0000, 0.0000, 0.0000, -0.0000, -0.1367],
        [0.0000, -0.0000, -0.0089, -0.0000, -0.0000],
    ],
    "K2": [
        [-111.3, 21.8, 10.7, -13.8, -11.3, -11.0],
        [56.3, -159.0, -10.9, -1.8, -25.5, -2.5],
        [107.6, -78.1, -71.1, 29.2, -32.4, -56.7],
    ],
    "S": [
        [2319.3, -422.9, -383.7, 21.1, -7.4, 21.7],
        [-422.9, 2453.7, 186.0, -11.3, 9.3, -16.2],
        [-383.7, 186.0, 1167.9, -6.1, 3.1, 3.9],
        [21.1, -11.3, -6.1, 24.6, -0.7, -0.2],
        [-7.4, 9.3, 3.1, -0.7, 19.5, -1.0],
        [21.7, -16.2, 3.9, -0.2, -1.0, 16.9],
    ],
    "K1": [[-3, 0, 0, 0, 0, 0], [0, -3, 0, 0, 0, 0], [0, 0, -3, 0, 0, 0]],
}
GAINS_PRESETS = ("paper_example1",)


def _sym(M: FloatArray) -> FloatArray:
    return np.asarray(0.5 * (M + M.T), dtype=np.float64)


def _eigs(M: FloatArray) -> list[complex]:
    return [complex(z) for z in np.linalg.eigvals(M)]


def _max_eig_sym(M: FloatArray) -> float:
    return float(np.linalg.eigvalsh(_sym(M)).max())


def observer_lmi_lhs(X: FloatArray, A: FloatArray, C: FloatArray) -> FloatArray:
    """X A + A^T X - 2 C^T C (eq:lmi with X = P^-1, eq:lmi_stabilication with X = Q)."""
    return _sym(X @ A + A.T @ X - 2.0 * C.T @ C)


def solve_observer_lmi(A: FloatArray, C: FloatArray, spec: ObserverSpec, label: str = "Q") -> FloatArray:
    """Smallest-trace X > 0 with X A + A^T X - 2 C^T C < 0 (see module docstring)."""
    import cvxpy as cp  # heavy import kept local: agents that load gains never need it

    n = A.shape[0]
    X = cp.Variable((n, n), symmetric=True)
    lhs = X @ A + A.T @ X - 2.0 * C.T @ C + 2.0 * spec.decay * X
    cons = [X >> spec.q_min * np.eye(n), 0.5 * (lhs + lhs.T) << -spec.margin * np.eye(n)]
    prob = cp.Problem(cp.Minimize(cp.trace(X)), cons)  # type: ignore[attr-defined]
    status = "not solved"
    for solver in ("CLARABEL", "SCS"):
        try:
            prob.solve(solver=solver)  # type: ignore[no-untyped-call]
        except Exception as exc:  # solver missing or numerical failure: try the next one
            status = f"{solver}: {exc}"
            continue
        status = str(prob.status)
        if prob.status in ("optimal", "optimal_inaccurate") and X.value is not None:
            break
    if X.value is None or prob.status not in ("optimal", "optimal_inaccurate"):
        raise DesignError(
            f"LMI for {label} ({label} A + A^T {label} - 2 C^T C + 2*{spec.decay} {label} <= "
            f"-{spec.margin} I, {label} >= {spec.q_min} I) is infeasible: solver status {status}. "
            "Expected (A, C) detectable; lower observer.decay or observer.margin."
        )
    Xv = _sym(np.asarray(X.value, dtype=np.float64))
    # The interior-point answer can sit a hair outside the margin; certify the strict LMI.
    if _max_eig_sym(observer_lmi_lhs(Xv, A, C)) >= 0 or np.linalg.eigvalsh(Xv).min() <= 0:
        raise DesignError(f"LMI for {label}: solver returned {prob.status} but the strict LMI fails")
    return Xv


def place_k2(A: FloatArray, B: FloatArray, poles: tuple[complex, ...]) -> FloatArray:
    """K2 with eig(A + B K2) = poles (scipy's place_poles returns K for A - B K)."""
    import scipy.signal as ssig  # 1.4 s of import: only where a design runs, never in an agent given gains

    try:
        res = ssig.place_poles(A, B, np.array(poles, dtype=np.complex128))
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise DesignError(f"K2 pole placement at {list(poles)} failed: {exc}") from exc
    return np.asarray(-res.gain_matrix, dtype=np.float64)


def lqr_k2(A: FloatArray, B: FloatArray, qd: tuple[float, ...], rd: tuple[float, ...]) -> FloatArray:
    n, p = B.shape
    Qw = np.diag(qd) if qd else np.eye(n)
    Rw = np.diag(rd) if rd else np.eye(p)
    try:
        X = sla.solve_continuous_are(A, B, Qw, Rw)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise DesignError(f"K2 by LQR failed (expected (A, B) stabilizable): {exc}") from exc
    return np.asarray(-np.linalg.solve(Rw, B.T @ X), dtype=np.float64)


def solve_s(Acl: FloatArray, rhs: float) -> FloatArray:
    """S > 0 with S Acl + Acl^T S = -rhs I (eq:S); needs Acl Hurwitz."""
    if np.max(np.linalg.eigvals(Acl).real) >= 0:
        raise DesignError("eq:S needs A + B K2 Hurwitz; it is not (check the K2 design)")
    S = sla.solve_continuous_lyapunov(Acl.T, -rhs * np.eye(Acl.shape[0]))
    return _sym(np.asarray(S, dtype=np.float64))


@dataclass(frozen=True)
class Gains:
    """Everything a protocol step needs, plus where it came from."""

    K1: FloatArray
    K2: FloatArray
    F: FloatArray  # n x q (output protocols); for state protocols F = B F~ (n x n)
    Gamma: FloatArray  # q x q (output) or n x n (state)
    Q: FloatArray  # the LMI matrix whose quadratic form is rho_i (Q, P^-1 or Q~^-1)
    S: FloatArray
    F_tilde: FloatArray | None = None  # p x n (state protocols)
    Q_tilde: FloatArray | None = None
    source: str = "designed"
    certificate: dict[str, Any] = field(default_factory=dict)


def certificate(
    A: FloatArray, B: FloatArray, C: FloatArray, g: Gains, state: bool
) -> dict[str, Any]:
    """The defining properties of each gain, as numbers."""
    Acl = A + B @ g.K2
    cert: dict[str, Any] = {
        "eig_A_BK2": _eigs(Acl),
        "max_re_eig_A_BK2": float(np.max(np.linalg.eigvals(Acl).real)),
        "eig_S": [float(x) for x in np.linalg.eigvalsh(g.S)],
        "max_eig_S_lmi": _max_eig_sym(g.S @ Acl + Acl.T @ g.S),
    }
    if state:
        assert g.Q_tilde is not None and g.F_tilde is not None
        Acl_obs = A + B @ g.F_tilde
        cert["eig_A_BFt"] = _eigs(Acl_obs)
        cert["max_re_eig_A_BFt"] = float(np.max(np.linalg.eigvals(Acl_obs).real))
        cert["max_eig_Qt_lmi"] = _max_eig_sym(A @ g.Q_tilde + g.Q_tilde @ A.T - 2 * B @ B.T)
        cert["eig_Qt"] = [float(x) for x in np.linalg.eigvalsh(g.Q_tilde)]
    else:
        Acl_obs = A + g.F @ C
        cert["eig_A_FC"] = _eigs(Acl_obs)
        cert["max_re_eig_A_FC"] = float(np.max(np.linalg.eigvals(Acl_obs).real))
        cert["max_eig_Q_lmi"] = _max_eig_sym(observer_lmi_lhs(g.Q, A, C))
        cert["eig_Q"] = [float(x) for x in np.linalg.eigvalsh(g.Q)]
        # How far the printed/designed F is from the theorem's F = -Q^-1 C^T.
        cert["F_residual"] = float(np.abs(g.F + np.linalg.solve(g.Q, C.T)).max())
    ok = cert["max_re_eig_A_BK2"] < 0 and cert["max_eig_S_lmi"] < 0 and min(cert["eig_S"]) > 0
    if state:
        ok = ok and cert["max_eig_Qt_lmi"] < 0 and min(cert["eig_Qt"]) > 0
    else:
        ok = ok and cert["max_eig_Q_lmi"] < 0 and min(cert["eig_Q"]) > 0 and cert["F_residual"] < 1e-3
    cert["conditions_hold"] = bool(ok)
    return cert


def design(scenario: Scenario, K1: FloatArray | None = None) -> Gains:
    """All gains of the scenario's protocol; K1 from the file or fitted from the shape."""
    dyn, spec = scenario.dynamics, scenario.design
    A, B, C = dyn.A, dyn.B, dyn.C
    state = scenario.protocol.name in STATE_PROTOCOLS
    if K1 is None and spec.k1 is None:
        from tvf_mesh.model.shapes import fit_k1

        K1 = fit_k1(scenario.shape, A, B, scenario.simulation.duration)
    elif K1 is None:
        K1 = spec.k1
    K1 = np.asarray(K1, dtype=np.float64)

    if spec.gains_preset is not None:
        if spec.gains_preset != "paper_example1":
            raise DesignError(f"[design] gains_preset: expected one of {GAINS_PRESETS}, got {spec.gains_preset!r}")
        P = {k: np.array(v, dtype=np.float64) for k, v in PAPER_EXAMPLE1.items()}
        if state or P["K2"].shape != B.T.shape or P["F"].shape != C.T.shape:
            raise DesignError(
                "[design] gains_preset 'paper_example1': expected an output protocol on the Example 1 "
                f"dynamics (n=6, p=3, q=5), got n={dyn.n}, p={dyn.p}, q={dyn.q}, protocol "
                f"{scenario.protocol.name}"
            )
        g = Gains(K1=P["K1"], K2=P["K2"], F=P["F"], Gamma=np.eye(dyn.q), Q=_sym(P["Q"]), S=_sym(P["S"]),
                  source="paper_example1")
        return _with_cert(A, B, C, g, state)

    if spec.k2.method == "poles":
        K2 = place_k2(A, B, spec.k2.poles)
    else:
        K2 = lqr_k2(A, B, spec.k2.lqr_q, spec.k2.lqr_r)
    S = solve_s(A + B @ K2, spec.s_rhs)
    if state:
        # eq:lmi_stabilication_state is eq:lmi for the dual pair (A^T, B^T).
        Qt = solve_observer_lmi(A.T, B.T, spec.observer, label="Q~")
        Qti = np.asarray(np.linalg.inv(Qt), dtype=np.float64)
        Ft = -B.T @ Qti
        Gam = np.eye(dyn.n) if scenario.protocol.gamma == "identity" else _sym(Qti @ B @ B.T @ Qti)
        g = Gains(K1=K1, K2=K2, F=np.asarray(B @ Ft, dtype=np.float64), Gamma=Gam, Q=_sym(Qti), S=S,
                  F_tilde=np.asarray(Ft, dtype=np.float64), Q_tilde=Qt)
    else:
        Q = solve_observer_lmi(A, C, spec.observer, label="Q")
        if scenario.protocol.gamma == "state":
            raise DesignError(
                f"[protocol] gamma: expected 'auto' or 'identity' for the output protocol "
                f"{scenario.protocol.name}, got 'state' (Gamma = Q~^-1 B B^T Q~^-1 belongs to Cor 2 / Cor 3)"
            )
        g = Gains(K1=K1, K2=K2, F=np.asarray(-np.linalg.solve(Q, C.T), dtype=np.float64), Gamma=np.eye(dyn.q),
                  Q=Q, S=S)
    return _with_cert(A, B, C, g, state)


def _with_cert(A: FloatArray, B: FloatArray, C: FloatArray, g: Gains, state: bool) -> Gains:
    return Gains(**{**g.__dict__, "certificate": certificate(A, B, C, g, state)})


def gains_to_json(g: Gains) -> dict[str, Any]:
    def m(x: FloatArray | None) -> Any:
        return None if x is None else np.asarray(x).tolist()

    cert = {
        k: ([[z.real, z.imag] for z in v] if isinstance(v, list) and v and isinstance(v[0], complex) else v)
        for k, v in g.certificate.items()
    }
    return {
        "source": g.source,
        "K1": m(g.K1), "K2": m(g.K2), "F": m(g.F), "Gamma": m(g.Gamma), "Q": m(g.Q), "S": m(g.S),
        "F_tilde": m(g.F_tilde), "Q_tilde": m(g.Q_tilde),
        "certificate": cert,
    }


def gains_from_json(d: Any, where: str = "gains") -> Gains:
    """Inverse of :func:`gains_to_json` (certificate kept as written). DesignError names a bad field."""
    if not isinstance(d, dict):
        raise DesignError(f"{where}: expected a JSON object of gain matrices, got {type(d).__name__}")

    def m(key: str, required: bool = True) -> FloatArray | None:
        v = d.get(key)
        if v is None:
            if required:
                raise DesignError(f"{where}: field {key!r}: expected a matrix (list of rows), got nothing")
            return None
        try:
            a = np.array(v, dtype=np.float64)
        except (TypeError, ValueError):
            raise DesignError(f"{where}: field {key!r}: expected a numeric matrix, got {v!r:.80}") from None
        if a.ndim != 2 or not np.all(np.isfinite(a)):
            raise DesignError(f"{where}: field {key!r}: expected a finite 2-D matrix, got shape {a.shape}")
        return a

    K1, K2, F, Gam, Q, S = (m(k) for k in ("K1", "K2", "F", "Gamma", "Q", "S"))
    assert K1 is not None and K2 is not None and F is not None and Gam is not None and Q is not None and S is not None
    cert = d.get("certificate")
    return Gains(
        K1=K1, K2=K2, F=F, Gamma=Gam, Q=Q, S=S, F_tilde=m("F_tilde", False), Q_tilde=m("Q_tilde", False),
        source=str(d.get("source", "file")), certificate=dict(cert) if isinstance(cert, dict) else {},
    )


def _fitted_k1(scenario: Scenario) -> FloatArray:
    """K1 as `design` takes it when none is given: from the file, else fitted from the shape."""
    if scenario.design.k1 is not None:
        return np.asarray(scenario.design.k1, dtype=np.float64)
    from tvf_mesh.model.shapes import fit_k1

    dyn = scenario.dynamics
    return np.asarray(fit_k1(scenario.shape, dyn.A, dyn.B, scenario.simulation.duration), dtype=np.float64)


def design_key(scenario: Scenario, K1: FloatArray) -> str:
    """sha256 (hex) of every input of `design(scenario, K1)` and of the code that computes it.

    Covers: K1 (its float64 bytes: whatever shape, duration and fit produced it), A, B, C (bytes and
    shapes), the [design] options `design` reads (K2 by poles or LQR with its weights, the observer
    LMI's q_min, margin and decay, s_rhs, gains_preset), the protocol's name and gamma (state or
    output LMI, Gamma), the package's sources (`tvf_mesh.source_hash`: any code change re-solves) and
    the installed numpy, scipy, cvxpy and clarabel versions (a solver upgrade re-solves). Nothing else
    enters `design`: not the graph, the initial conditions, the shape beyond K1, or any run setting."""
    from importlib import metadata

    from tvf_mesh import __version__, source_hash
    h = hashlib.sha256()

    def arr(name: str, a: FloatArray) -> None:
        b = np.ascontiguousarray(a, dtype=np.float64)
        h.update(f"{name}{b.shape}".encode())
        h.update(b.tobytes())

    for name, a in (("K1", K1), ("A", scenario.dynamics.A), ("B", scenario.dynamics.B), ("C", scenario.dynamics.C)):
        arr(name, a)
    spec = scenario.design
    versions: dict[str, str | None] = {}
    for dist in ("numpy", "scipy", "cvxpy", "clarabel"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = None
    opts = {
        "k2": [spec.k2.method, [[complex(z).real, complex(z).imag] for z in spec.k2.poles], list(spec.k2.lqr_q),
               list(spec.k2.lqr_r)],
        "observer": [spec.observer.q_min, spec.observer.margin, spec.observer.decay],
        "s_rhs": spec.s_rhs, "gains_preset": spec.gains_preset,
        "protocol": [scenario.protocol.name, scenario.protocol.gamma],
        "code": [__version__, source_hash()], "versions": versions,
    }
    h.update(json.dumps(opts, sort_keys=True).encode())  # floats as repr: exact
    return h.hexdigest()


def design_cache_dir() -> Path:
    from tvf_mesh import cache_base
    return cache_base() / "gains"


def design_cached(scenario: Scenario, cache_dir: Path | None = None) -> Gains:
    """`design(scenario)`, read from `<cache_dir>/<design_key>.json` when an earlier one wrote it.

    The LMI solve (with cvxpy's import) is most of a swarm launcher's start-up; the gains depend on
    nothing but what `design_key` covers, so a hit returns the very matrices a new design would (JSON
    floats round-trip exactly) with the certificate recomputed from them. A cache that cannot be read
    or written, or a corrupt entry, is logged and the gains designed: the cache never fails a run."""
    if scenario.design.gains_preset is not None:
        return design(scenario)  # the printed numbers: nothing to solve
    K1 = _fitted_k1(scenario)
    key = design_key(scenario, K1)
    path = (cache_dir if cache_dir is not None else design_cache_dir()) / f"{key}.json"
    dyn = scenario.dynamics
    state = scenario.protocol.name in STATE_PROTOCOLS
    try:
        text = path.read_text()
    except FileNotFoundError:
        pass
    except OSError as e:
        log.warning("design cache: cannot read %s (%s); designing", path, e.strerror or e)
    else:
        try:
            doc = json.loads(text)
            if not isinstance(doc, dict) or doc.get("key") != key:
                raise DesignError(f"expected an entry with key {key}, got {str(doc)[:60]!r}")
            g = gains_from_json(doc.get("gains"), f"design cache {path}")
            if not np.array_equal(g.K1, K1) or g.K2.shape != dyn.B.T.shape or g.Q.shape[0] != dyn.n:
                raise DesignError("expected the key's K1 and matrices of the scenario's dimensions")
            return _with_cert(dyn.A, dyn.B, dyn.C, g, state)
        except (ValueError, TypeError, DesignError) as e:
            log.warning("design cache: ignoring corrupt entry %s (%s); designing again", path, e)
    g = design(scenario)  # fits the very K1 of the key again (deterministic, ~30 ms)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"key": key, "gains": gains_to_json(g)}, default=float))
        os.replace(tmp, path)  # atomic: a concurrent reader sees the old entry or the whole new one
    except OSError as e:
        log.warning("design cache: cannot write %s (%s); the gains are designed, not cached", path, e.strerror or e)
    return g
