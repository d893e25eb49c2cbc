"""Assumption checks: PBH tests, graph conditions per protocol, leader input, c_i(0), shape residual."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tvf_mesh.errors import AssumptionError
from tvf_mesh.model.checks import (
    SPANNING_TREE,
    check_assumptions,
    check_spanning_tree,
    detectable,
    require_assumptions,
    stabilizable,
    strongly_connected_components,
)
from tvf_mesh.model.scenario import Edge, Graph, Scenario
from tvf_mesh.model.shapes import fit_k1
from tvf_mesh.model.topology import load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[2]
TOPOLOGIES = sorted((ROOT / "topologies").glob("*.toml"))

EX1_EDGES = (
    "[[0, 1, 1.0], [0, 4, 1.0], [1, 2, 1.0], [2, 3, 1.0], [3, 1, 1.0], [4, 5, 1.0], [5, 6, 1.0],"
    " [6, 4, 1.0], [3, 6, 1.0]]"
)
HEXAGON = (
    'constants = { r = 2.0, w = 2.0 }\ncomponents = ["-r*cos(w*t+phi) + r*sin(w*t+phi)", "2*r*sin(w*t+phi)",'
    ' "2*r*cos(w*t+phi)", "w*r*cos(w*t+phi) + w*r*sin(w*t+phi)", "2*w*r*cos(w*t+phi)", '
    '"-2*w*r*sin(w*t+phi)"]\n'
    'phases = ["(k-1)*pi/3", "(k-1)*pi/3", "(k-1)*pi/3", "(k-1)*pi/3", "(k-1)*pi/3", "(k-1)*pi/3"]'
)


def scenario(
    protocol: str = "directed_tracking",
    edges: str = f"edges = {EX1_EDGES}",
    leader: bool = True,
    u0: str = '"zero"',
    extra_protocol: str = "",
    dynamics: str = 'preset = "example1"',
    shape: str = HEXAGON,
) -> Scenario:
    agents = ("leader = 0\n" if leader else "") + "followers = [1, 2, 3, 4, 5, 6]"
    text = (
        f"[dynamics]\n{dynamics}\n[agents]\n{agents}\n[graph]\n{edges}\n[shape]\n{shape}\n"
        f'[leader_input]\nu0 = {u0}\n[protocol]\nname = "{protocol}"\n{extra_protocol}\n'
        "[simulation]\nduration = 20.0\ndt = 0.001\n"
    )
    return parse_scenario(text, "t.toml")


def failures(s: Scenario, K1: np.ndarray | None = None) -> list[str]:
    with pytest.raises(AssumptionError) as info:
        require_assumptions(s, K1)
    msg = str(info.value)
    assert msg.startswith(
        f"t.toml: protocol {s.protocol.name}: {len(info.value.failures)} assumption(s) fail:"
    )
    for f in info.value.failures:
        assert f in msg
    return info.value.failures


# ------------------------------------------------------------------ PBH


def test_pbh_tests() -> None:
    A = np.array([[1.0, 0.0], [0.0, -1.0]])
    assert stabilizable(A, np.array([[1.0], [0.0]]))
    assert not stabilizable(A, np.array([[0.0], [1.0]]))  # the unstable mode 1 is not actuated
    assert detectable(A, np.array([[1.0, 0.0]]))
    assert not detectable(A, np.array([[0.0, 1.0]]))  # C misses the unstable mode
    # marginal (Re = 0) modes count as unstable
    H = np.array([[0.0, 1.0], [-1.0, 0.0]])
    assert not detectable(H, np.zeros((1, 2)))
    assert detectable(np.diag([-1.0, -2.0]), np.zeros((1, 2)))
    # tiny perturbations of an exactly uncontrollable pair stay uncontrollable (tolerance-aware)
    assert not stabilizable(A + 1e-14, np.array([[0.0], [1.0]]))


def test_undetectable_scenario_is_rejected() -> None:
    # C sees axes 1, 2 (position and velocity) but not axis 3: the harmonic mode +-1j of axis 3 is hidden
    dyn = (
        "A = [[0,0,0,1,0,0],[0,0,0,0,1,0],[0,0,0,0,0,1],[-1,0,0,0,0,0],[0,-1,0,0,0,0],[0,0,-1,0,0,0]]\n"
        "B = [[0,0,0],[0,0,0],[0,0,0],[1,0,0],[0,1,0],[0,0,1]]\n"
        "C = [[1,0,0,0,0,0],[0,1,0,0,0,0],[0,0,0,1,0,0],[0,0,0,0,1,0]]"
    )
    s = scenario(dynamics=dyn)
    assert failures(s) == [
        "Assumption '(A, C) detectable' fails: unobservable modes with Re >= 0: 0+1j, 0-1j"
    ]
    # the state version needs only (A, B) stabilizable
    require_assumptions(scenario("directed_tracking_state", dynamics=dyn))


# ------------------------------------------------------------------ graphs per protocol


def test_no_spanning_tree() -> None:
    edges = (
        "edges = [[0, 1, 1.0], [1, 2, 1.0], [2, 3, 1.0], [3, 1, 1.0], [4, 5, 1.0], [5, 6, 1.0], [6, 4, 1.0]]"
    )
    assert failures(scenario(edges=edges)) == [
        "Assumption 'directed spanning tree rooted at the leader' fails: followers 4, 5, 6 are not reachable "
        "from leader 0"
    ]


def test_edges_into_the_leader_are_named() -> None:
    edges = f"edges = {EX1_EDGES[:-1]}, [1, 0, 1.0], [5, 0, 2.0]]"
    assert failures(scenario(edges=edges)) == [
        "Assumption 'leader receives no information from followers' fails: leader 0 hears edges 1->0, 5->0"
    ]


def test_undirected_tracking_needs_symmetric_followers() -> None:
    ring = "[1, 2, 1.0], [2, 3, 1.0], [3, 4, 1.0], [4, 5, 1.0], [5, 6, 1.0], [6, 1, 1.0]"
    require_assumptions(
        scenario("undirected_tracking", f"edges = [[0, 1, 1.0]]\nundirected_edges = [{ring}]")
    )
    s = scenario(
        "undirected_tracking", f"edges = [[0, 1, 1.0], [1, 3, 1.0], [4, 2, 2.0]]\nundirected_edges = [{ring}]"
    )
    assert failures(s) == [
        "Assumption 'follower subgraph undirected' fails: asymmetric pairs: a_3,1 = 1 but a_1,3 = 0; "
        "a_2,4 = 2 but a_4,2 = 0"
    ]
    check = next(c for c in check_assumptions(s) if not c.ok)
    assert check.offenders == ("1-3", "2-4")


def test_undirected_stabilization_connected_and_leaderless() -> None:
    tri = "undirected_edges = [[1, 2, 1.0], [2, 3, 1.0], [3, 1, 1.0], [4, 5, 1.0], [5, 6, 1.0], [6, 4, 1.0]]"
    assert failures(scenario("undirected_stabilization", tri, leader=False)) == [
        "Assumption 'undirected graph connected' fails: 2 components {1, 2, 3}, {4, 5, 6}"
    ]
    got = failures(scenario("undirected_stabilization", tri + "\nedges = [[0, 1, 1.0]]", leader=True))
    assert (
        "Assumption 'no leader (stabilization protocol)' fails: undirected_stabilization is leaderless; "
        "leader 0 is given" in got
    )
    assert "Assumption 'graph undirected' fails: asymmetric pairs" not in " ".join(
        got
    )  # leader edges ignored


def test_directed_stabilization_strongly_connected() -> None:
    two_cycles = (
        "edges = [[1, 2, 1.0], [2, 3, 1.0], [3, 1, 1.0], [4, 5, 1.0], [5, 6, 1.0], [6, 4, 1.0], [3, 4, 1.0]]"
    )
    for proto in ("directed_stabilization", "directed_stabilization_state"):
        assert failures(scenario(proto, two_cycles, leader=False)) == [
            "Assumption 'graph strongly connected' fails: 2 strongly connected components {1, 2, 3}, {4, "
            "5, 6}; "
            "e.g. 1 is not reachable from 4"
        ]


def test_directed_full_access() -> None:
    assert failures(scenario("directed_full_access")) == [
        "Assumption 'every follower hears the leader' fails: followers 2, 3, 5, 6 do not hear leader 0"
    ]


def test_leader_protocol_without_leader() -> None:
    edges = "edges = [[1, 2, 1.0], [2, 3, 1.0], [3, 4, 1.0], [4, 5, 1.0], [5, 6, 1.0], [6, 1, 1.0]]"
    got = failures(scenario("directed_tracking", edges, leader=False))
    assert got == [
        "Assumption 'a leader exists' fails: directed_tracking tracks a leader; [agents] leader is missing"
    ]


# ------------------------------------------------------------------ leader input, c0, beta


def test_u0_above_beta() -> None:
    u0 = '["exp(-t)+1", "exp(-2*t)", "2+sin(t/2)"]'
    require_assumptions(scenario("bounded_input_tracking", u0=u0, extra_protocol="beta = 4.0"))
    got = failures(scenario("bounded_input_tracking", u0=u0, extra_protocol="beta = 3.0"))
    assert got == [
        "Assumption 'leader input bounded by beta' fails: max ||u0(t)|| = 3.17666 at t = 3.077 > beta = 3 "
        "(sampled on [0, 20])"
    ]


def test_beta_positive_and_u0_zero() -> None:
    got = failures(scenario("bounded_input_tracking"))  # beta defaults to 0
    assert got[0] == "Assumption 'beta > 0' fails: beta = 0"
    got = failures(scenario("directed_tracking", u0='["0", "0", "where(t > 5, 1, 0)"]'))
    assert got == [
        "Assumption 'leader input u0 = 0' fails: directed_tracking needs u0 = 0; max ||u0(t)|| = 1 "
        "at t = 5.001"
    ]


def test_c0_support() -> None:
    low = 'c0 = { distribution = "uniform", low = 0.5, high = 3.0 }\nbeta = 4.0'
    assert failures(scenario("bounded_input_tracking", extra_protocol=low)) == [
        "Assumption 'initial coupling weights c_i(0)' fails: bounded_input_tracking needs c_i(0) >= 1; "
        "c0 = uniform(low=0.5, high=3) has smallest value 0.5"
    ]
    normal = 'c0 = { distribution = "normal", mean = 2.0, std = 0.1 }'
    assert failures(scenario("directed_tracking", extra_protocol=normal)) == [
        "Assumption 'initial coupling weights c_i(0)' fails: directed_tracking needs c_i(0) > 0; "
        "c0 = normal(mean=2, std=0.1) is unbounded below"
    ]
    zero = 'c0 = { distribution = "constant", value = 0.0 }'
    assert failures(scenario("directed_tracking", extra_protocol=zero))[0].endswith("has smallest value 0")
    ring = "undirected_edges = [[1, 2, 1.0], [2, 3, 1.0], [3, 4, 1.0], [4, 5, 1.0], [5, 6, 1.0], [6, 1, 1.0]]"
    require_assumptions(scenario("undirected_stabilization", ring, leader=False, extra_protocol=zero))


# ------------------------------------------------------------------ shape residual


def test_shape_violating_h_dynamics() -> None:
    # t^2 grows, the harmonic closed loop cannot produce it for any K1
    shape = 'components = ["t**2", "0", "0", "2*t", "0", "0"]\nphases = ["0", "0", "0", "0", "0", "0"]'
    s = scenario(shape=shape)
    K1 = fit_k1(s.shape, s.dynamics.A, s.dynamics.B, s.simulation.duration)
    got = failures(s, K1)
    assert len(got) == 1
    assert got[0].startswith(
        "Assumption 'shape satisfies dh/dt = (A + B K1) h' fails: max relative residual "
    )
    assert "> 0.0001, worst at t = " in got[0] and "for follower " in got[0]


def test_explicit_k1_from_file_is_checked() -> None:
    s = scenario()
    bad = np.zeros((3, 6))
    got = failures(s, bad)
    assert got[0].startswith("Assumption 'shape satisfies dh/dt = (A + B K1) h' fails")
    require_assumptions(s, -3.0 * np.hstack([np.eye(3), np.zeros((3, 3))]))


def test_all_failures_listed_together() -> None:
    edges = "edges = [[0, 1, 1.0], [1, 0, 1.0]]"
    s = scenario("bounded_input_tracking", edges, u0='["9", "0", "0"]', extra_protocol="beta = 1.0")
    got = failures(s)
    names = [g.split("'")[1] for g in got]
    assert names == [
        "leader receives no information from followers",
        "directed spanning tree rooted at the leader",
        "leader input bounded by beta",
    ]
    assert "followers 2, 3, 4, 5, 6 are not reachable from leader 0" in got[1]


@pytest.mark.parametrize("path", TOPOLOGIES, ids=lambda p: p.stem)
def test_shipped_topologies_pass(path: Path) -> None:
    s = load_scenario(path)
    K1 = fit_k1(s.shape, s.dynamics.A, s.dynamics.B, s.simulation.duration)
    checks = require_assumptions(s, K1)
    assert all(c.ok for c in checks)
    assert any(c.name.startswith("shape satisfies") for c in checks)


# ------------------------------------------------------------------ properties over random graphs


@st.composite
def tree_graphs(draw: st.DrawFn) -> Graph:
    """Followers 1..N, each with a parent among the leader 0 and the followers placed before it, plus "
    "noise."""
    n = draw(st.integers(1, 9))
    order = draw(st.permutations(list(range(1, n + 1))))
    edges: dict[tuple[int, int], float] = {}
    for pos, f in enumerate(order):
        parent = draw(st.sampled_from([0, *order[:pos]]))
        edges[(parent, f)] = draw(st.floats(0.1, 5.0))
    extra = draw(st.lists(st.tuples(st.integers(1, n), st.integers(1, n)), max_size=12))
    for a, b in extra:
        if a != b:
            edges.setdefault((a, b), 1.0)
    return Graph(
        followers=tuple(range(1, n + 1)), edges=tuple(Edge(s, d, w) for (s, d), w in edges.items()), leader=0
    )


@given(tree_graphs())
@settings(max_examples=60, deadline=None)
def test_random_spanning_trees_pass(g: Graph) -> None:
    c = check_spanning_tree(g)
    assert c.ok and c.name == SPANNING_TREE and c.offenders == ()


@given(tree_graphs(), st.data())
@settings(max_examples=60, deadline=None)
def test_random_unreachable_followers_are_named(g: Graph, data: st.DataObject) -> None:
    # add a nonempty group U of new followers that only hear each other or nobody, and may talk out
    n = g.N
    k = data.draw(st.integers(1, 4))
    U = list(range(n + 1, n + k + 1))
    edges = list(g.edges)
    for u in U:
        for v in data.draw(st.lists(st.sampled_from([*g.followers, *U]), max_size=3, unique=True)):
            if v != u:
                edges.append(Edge(u, v, 1.0))  # U -> anything: never into U from outside
    g2 = Graph(followers=g.followers + tuple(U), edges=tuple(edges), leader=0)
    c = check_spanning_tree(g2)
    assert not c.ok
    assert c.offenders == tuple(str(u) for u in U)
    who = "follower" if k == 1 else "followers"
    verb = "is" if k == 1 else "are"
    assert c.message() == (
        f"Assumption '{SPANNING_TREE}' fails: {who} {', '.join(map(str, U))} {verb} not "
        "reachable from leader 0"
    )


@given(st.integers(2, 8), st.data())
@settings(max_examples=50, deadline=None)
def test_random_rings_are_strongly_connected(n: int, data: st.DataObject) -> None:
    perm = data.draw(st.permutations(list(range(1, n + 1))))
    edges = [Edge(perm[i], perm[(i + 1) % n], 1.0) for i in range(n)]
    g = Graph(followers=tuple(range(1, n + 1)), edges=tuple(edges))
    assert strongly_connected_components(g) == [tuple(range(1, n + 1))]
    # dropping one ring edge leaves a path: every node its own component
    g2 = Graph(followers=g.followers, edges=tuple(edges[1:]))
    assert len(strongly_connected_components(g2)) == n


# Found by tests/unit/test_fuzz_topology.py (pytest turns the RuntimeWarning one raised into an error).


def test_overflowing_u0_fails_the_bound_without_a_warning() -> None:
    s = scenario("bounded_input_tracking", u0='["1e308", "1e308", "0"]', extra_protocol="beta = 4.0")
    (bound,) = [c for c in check_assumptions(s) if c.name == "leader input bounded by beta"]
    assert not bound.ok and "max ||u0(t)|| = inf at t = 0 > beta = 4" in bound.detail


def test_shape_residual_on_a_horizon_too_short_is_a_failed_check() -> None:
    text = scenario().source_text.replace("duration = 20.0\ndt = 0.001", "duration = 1e-4\ndt = 1e-5")
    s = parse_scenario(text, "t.toml")  # check_assumptions raised the sampler's ValueError
    (shape,) = [c for c in check_assumptions(s, np.zeros((3, 6))) if c.name.startswith("shape satisfies")]
    assert not shape.ok and shape.detail.startswith("the residual cannot be sampled: shape samples: expected a "
                                                    "segment longer than 0.0002 s inside [0, 0.0001]")
