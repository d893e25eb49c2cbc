"""Design tests assert the certificate (eigenvalues, LMI margins), never stored matrices."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from tests.conftest import TOPOLOGIES, scenario_and_gains
from tvf_mesh.errors import DesignError
from tvf_mesh.model.design import (
    design,
    observer_lmi_lhs,
    place_k2,
    solve_observer_lmi,
    solve_s,
)
from tvf_mesh.model.scenario import K2Spec, ObserverSpec
from tvf_mesh.model.topology import load_scenario

EX1_POLES = (-1, -5, -10 + 10j, -10 - 10j, -20, -50)


def test_example1_certificate(example1):
    sc, g = example1
    A, B, C = sc.dynamics.A, sc.dynamics.B, sc.dynamics.C
    eig = np.sort_complex(np.linalg.eigvals(A + B @ g.K2))
    assert np.allclose(eig, np.sort_complex(np.array(EX1_POLES)), atol=1e-6)
    # eq:lmi_stabilication with the documented margin, Q >= q_min I, F = -Q^-1 C^T
    assert np.linalg.eigvalsh(observer_lmi_lhs(g.Q, A, C)).max() <= -1e-3 * 0.99
    assert np.linalg.eigvalsh(g.Q).min() >= 1.0 - 1e-6
    assert np.allclose(g.F, -np.linalg.solve(g.Q, C.T), atol=1e-9)
    # usable observer: A + FC decays at least like exp(-0.4 t) (the paper's printed Q: -0.07)
    assert np.linalg.eigvals(A + g.F @ C).real.max() < -0.4
    # eq:S: S > 0 and S Acl + Acl^T S < 0
    Acl = A + B @ g.K2
    assert np.linalg.eigvalsh(g.S).min() > 0
    assert np.linalg.eigvalsh(g.S @ Acl + Acl.T @ g.S).max() < -0.99
    assert np.allclose(g.K1, [[-3, 0, 0, 0, 0, 0], [0, -3, 0, 0, 0, 0], [0, 0, -3, 0, 0, 0]], atol=1e-6)
    cert = g.certificate
    assert cert["conditions_hold"] is True
    assert cert["max_eig_Q_lmi"] < 0 and cert["max_eig_S_lmi"] < 0 and cert["max_re_eig_A_BK2"] < 0


def test_paper_preset_is_reported_against_its_conditions():
    sc = load_scenario(TOPOLOGIES / "example1.toml")
    sc = replace(sc, design=replace(sc.design, gains_preset="paper_example1"))
    g = design(sc)
    cert = g.certificate
    assert g.source == "paper_example1"
    # The printed Q satisfies eq:lmi_stabilication; F matches -Q^-1 C^T to 4 digits; K2's poles only
    # to rounding; S satisfies eq:S.
    assert cert["max_eig_Q_lmi"] < 0
    assert cert["F_residual"] < 2e-4
    assert cert["max_eig_S_lmi"] < 0 and min(cert["eig_S"]) > 0
    poles = np.sort_complex(np.array([complex(z) for z in cert["eig_A_BK2"]]))
    assert np.abs(poles - np.sort_complex(np.array(EX1_POLES))).max() < 0.05
    assert cert["conditions_hold"] is True
    # ... and the printed observer is the slow one docs/design.md §3 warns about
    assert -0.1 < cert["max_re_eig_A_FC"] < 0


@pytest.mark.parametrize(
    "name",
    ["directed_stabilization_state", "directed_tracking_state"],
)
def test_state_protocol_certificate(name):
    sc, g = scenario_and_gains(name)
    A, B = sc.dynamics.A, sc.dynamics.B
    assert g.Q_tilde is not None and g.F_tilde is not None
    lhs = A @ g.Q_tilde + g.Q_tilde @ A.T - 2 * B @ B.T  # eq:lmi_stabilication_state
    assert np.linalg.eigvalsh(0.5 * (lhs + lhs.T)).max() < 0
    assert np.allclose(g.F_tilde, -B.T @ np.linalg.inv(g.Q_tilde))
    Qi = np.linalg.inv(g.Q_tilde)
    assert np.allclose(g.Gamma, Qi @ B @ B.T @ Qi)
    assert np.linalg.eigvals(A + B @ g.F_tilde).real.max() < 0
    assert g.certificate["conditions_hold"] is True


def test_decay_option_certifies_observer_rate():
    sc = load_scenario(TOPOLOGIES / "example2.toml")
    A, C = sc.dynamics.A, sc.dynamics.C
    X = solve_observer_lmi(A, C, ObserverSpec(q_min=0.1, margin=1e-3, decay=0.3))
    F = -np.linalg.solve(X, C.T)
    assert np.linalg.eigvals(A + F @ C).real.max() <= -0.3 + 1e-6


def test_infeasible_lmi_names_solver_status():
    # (A, C) not detectable: an unstable mode the output does not see
    A = np.array([[1.0, 0.0], [0.0, -1.0]])
    C = np.array([[0.0, 1.0]])
    with pytest.raises(DesignError, match=r"infeasible: solver status (infeasible|infeasible_inaccurate)"):
        solve_observer_lmi(A, C, ObserverSpec())


def test_lqr_and_pole_placement_k2():
    sc = load_scenario(TOPOLOGIES / "example2.toml")
    A, B = sc.dynamics.A, sc.dynamics.B
    K = place_k2(A, B, (-1, -2, -3, -4))
    assert np.allclose(np.sort(np.linalg.eigvals(A + B @ K).real), [-4, -3, -2, -1], atol=1e-8)
    sc2 = replace(sc, design=replace(sc.design, k2=K2Spec(method="lqr", lqr_q=(1, 1, 1, 1), lqr_r=(1, 1))))
    g = design(sc2)
    assert g.certificate["max_re_eig_A_BK2"] < 0


def test_s_needs_hurwitz():
    with pytest.raises(DesignError, match="Hurwitz"):
        solve_s(np.eye(2), 1.0)
