"""The compiled per-agent protocol step: local data only, same answers through every path."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.conftest import scenario_and_gains
from tvf_mesh.errors import AssumptionError
from tvf_mesh.model.checks import require_assumptions
from tvf_mesh.model.design import design
from tvf_mesh.model.scenario import Edge, Graph, Segment
from tvf_mesh.protocols import core
from tvf_mesh.sim.simulator import build_params, simulate


def test_zfun_both_variants():
    out = np.empty(3)
    core.zfun(np.array([3.0, 4.0, 0.0]), False, 0.01, out)
    assert np.allclose(out, [0.6, 0.8, 0.0])
    core.zfun(np.zeros(3), False, 0.01, out)
    assert np.all(out == 0.0)
    core.zfun(np.array([0.003, 0.004, 0.0]), True, 0.01, out)  # inside the boundary layer: x / delta
    assert np.allclose(out, [0.3, 0.4, 0.0])


def _one_agent_inputs(P, rng, E=2):
    n = P.n
    meas = rng.normal(size=(1, n))
    H = rng.normal(size=(1, n))
    S = np.concatenate([rng.normal(size=2 * n) * 0.1, [1.5]])[None, :]
    ea = np.ones(E)
    emsg = rng.normal(size=(E, 2 * n)) * 0.1
    return meas, H, S, ea, emsg


def test_exponential_euler_matches_rk4_path():
    """The fused tick (exponential Euler) and the general RK4 tick integrate the same ODE."""
    sc, g = scenario_and_gains("example1")
    P = build_params(sc, g, dt=1e-3)
    rng = np.random.default_rng(3)
    meas, H, S, ea, emsg = _one_agent_inputs(P, rng)
    n, p = P.n, P.p
    ws = np.zeros(core.workspace_size(n, p, 2))
    erel = np.zeros((2, n))
    lead = np.zeros(2, dtype=np.bool_)
    S1, S2 = S.copy(), S.copy()
    U1, U2 = np.zeros((1, p)), np.zeros((1, p))
    stats = np.zeros(3, dtype=np.int64)
    core.tick_batch(P, meas, H, S1, np.array([0, 2]), ea, emsg, erel, lead, np.ones(2), np.zeros((1, n)),
                    1e-3, U1, ws, stats, np.zeros((2, 2 * n)), np.zeros((1, n)))
    assert stats[2] == 1  # took the fused path
    core.tick(P, meas[0], H[0], S2[0], ea, emsg, erel, lead, np.ones(2), np.zeros(n), 1e-3, U2[0], ws,
              np.zeros((2, 2 * n)), np.zeros(n))
    assert np.allclose(U1, U2, atol=1e-12)
    # one step: the held coupling costs O(dt^2) locally (dt = 1e-3): agree to 10 dt^2
    assert np.abs(S1 - S2).max() <= 10 * (1e-3) ** 2


def test_agent_is_a_batch_of_one():
    """Ticking agents one at a time (as networked agents do) equals the batched simulator step."""
    sc, g = scenario_and_gains("example1")
    P = build_params(sc, g, dt=1e-3)
    rng = np.random.default_rng(4)
    N, n, p = 3, P.n, P.p
    indptr = np.array([0, 1, 3, 4])
    E = 4
    meas = rng.normal(size=(N, n))
    H = rng.normal(size=(N, n))
    S = np.concatenate([rng.normal(size=(N, 2 * n)), np.full((N, 1), 2.0)], axis=1)
    ea = np.array([1.0, 0.5, 2.0, 1.0])
    emsg = rng.normal(size=(E, 2 * n))
    erel = np.zeros((E, n))
    lead = np.zeros(E, dtype=np.bool_)
    ws = np.zeros(core.workspace_size(n, p, 2))
    Sb, Ub = S.copy(), np.zeros((N, p))
    stats = np.zeros(3, dtype=np.int64)
    er, mr = np.zeros((E, 2 * n)), np.zeros((N, n))
    core.tick_batch(P, meas, H, Sb, indptr, ea, emsg, erel, lead, np.ones(E), np.zeros((N, n)), 1e-3, Ub, ws, stats,
                    er, mr)
    for i in range(N):
        lo, hi = indptr[i], indptr[i + 1]
        Si, Ui = S[i : i + 1].copy(), np.zeros((1, p))
        core.tick_batch(P, meas[i : i + 1], H[i : i + 1], Si, np.array([0, hi - lo]), ea[lo:hi], emsg[lo:hi],
                        erel[lo:hi], lead[lo:hi], np.ones(hi - lo), np.zeros((1, n)), 1e-3, Ui, ws, stats,
                        er[lo:hi], mr[i : i + 1])
        assert np.array_equal(Si[0], Sb[i]) and np.array_equal(Ui[0], Ub[i])


def test_stiff_start_takes_rk4_substeps():
    sc, g = scenario_and_gains("example1")
    P = build_params(sc, g, dt=1e-3)
    n = P.n
    m = core.substeps(P, 5000.0, 2.0, 1e-3)
    assert m > 1
    assert core.substeps(P, 1.0, 1.0, 1e-3) == 1
    assert n == 6


def test_rho_choice_for_theorem_2_is_selectable():
    """Thm 2's rho_i = e_i^T P^-1 e_i needs the unmeasured observer error e_i. Measured on the shipped
    scenario (per-agent seeded initial state): at t = 90 s output-only rho (the default) 0.016, the
    paper's literal rho with the true e_i (simulator-only oracle) 0.088, rho = 0: 0.21; at 150 s
    0.0042, 0.0045, 0.030. All converge with bounded c_i; the default converges fastest."""
    sc, _ = scenario_and_gains("directed_full_access")
    errs = {}
    for rho in ("output", "oracle", "zero"):
        sc_r = replace(sc, protocol=replace(sc.protocol, rho=rho))
        res = simulate(sc_r, design(sc_r), duration=150.0, progress=False)
        errs[rho] = (res.err[0], res.err[int(len(res.err) * 0.6)], res.err[-1])
        assert res.summary["c_bounded"]
    assert errs["output"][2] < 0.01
    # at t = 90 s (60 % of the run) the default is the fastest, rho = 0 the slowest
    assert errs["output"][1] < errs["oracle"][1] < errs["zero"][1]
    assert all(last < 0.01 * first for first, _, last in errs.values())


# ---- property test: random graphs ------------------------------------------------------------

def _random_tree_graph(draw, N):
    """A directed spanning tree rooted at the leader (0) plus random extra follower edges."""
    edges = set()
    for k in range(1, N + 1):
        parent = draw(st.integers(0, k - 1))
        edges.add((parent, k))
    extra = draw(st.lists(st.tuples(st.integers(1, N), st.integers(1, N)), max_size=2 * N))
    for a, b in extra:
        if a != b:
            edges.add((a, b))
    return edges


@st.composite
def good_graphs(draw):
    N = draw(st.integers(2, 6))
    return N, _random_tree_graph(draw, N)


@st.composite
def bad_graphs(draw):
    """Like good_graphs but one follower (and everything only it reaches) is cut off."""
    N, edges = draw(good_graphs())
    victim = draw(st.integers(1, N))
    return N, victim, {(a, b) for (a, b) in edges if b != victim}


def _scenario_on(graph_edges, N):
    sc, _ = scenario_and_gains("directed_tracking")
    followers = tuple(range(1, N + 1))
    g = Graph(followers=followers, edges=tuple(Edge(a, b, 1.0) for a, b in sorted(graph_edges)), leader=0)
    seg = Segment(0.0, tuple((k,) for k in range(1, N + 1)))
    shape = replace(sc.shape, segments=(seg,))
    return replace(sc, graph=g, shape=shape)


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(good_graphs())
def test_random_spanning_tree_graphs_converge(case):
    N, edges = case
    sc = _scenario_on(edges, N)
    g = design(sc)
    require_assumptions(sc, g.K1)
    res = simulate(sc, g, duration=40.0, progress=False)
    assert res.err[-1] < 0.05 * max(1.0, res.err[0]), (sorted(edges), res.err[-1])
    assert res.summary["c_bounded"]


@settings(max_examples=50, deadline=None)
@given(bad_graphs())
def test_graphs_without_spanning_tree_are_refused(case):
    N, victim, edges = case
    sc = _scenario_on(edges, N)
    with pytest.raises(AssumptionError, match="directed spanning tree rooted at the leader") as info:
        require_assumptions(sc, np.asarray(sc.design.k1) if sc.design.k1 is not None else None)
    assert str(victim) in str(info.value)
