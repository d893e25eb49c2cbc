"""Topology loader: the shipped files, and every malformed input rejected by a located message."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from tvf_mesh.errors import ExpressionError, TopologyError
from tvf_mesh.model.scenario import Edge
from tvf_mesh.model.topology import PRESETS, load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[2]
TOPOLOGIES = sorted((ROOT / "topologies").glob("*.toml"))
FILE = "base.toml"

# A small valid scenario; tests replace or extend single tables.
BASE: dict[str, str] = {
    "scenario": 'name = "base"',
    "dynamics": 'preset = "example1"',
    "agents": "leader = 0\nfollowers = [1, 2, 3, 4, 5, 6]",
    "graph": "edges = [[0, 1, 1.0], [0, 4, 1.0], [1, 2, 1.0], [2, 3, 1.0], [3, 1, 1.0], [4, 5, 1.0],"
    " [5, 6, 1.0], [6, 4, 1.0], [3, 6, 1.0]]",
    "shape": 'constants = { r = 2.0, w = 2.0 }\ncomponents = ["-r*cos(w*t+phi) + r*sin(w*t+phi)",'
    ' "2*r*sin(w*t+phi)", "2*r*cos(w*t+phi)", "w*r*cos(w*t+phi) + w*r*sin(w*t+phi)",'
    ' "2*w*r*cos(w*t+phi)", "-2*w*r*sin(w*t+phi)"]\nphases = ["(k-1)*pi/3", "(k-1)*pi/3", "(k-1)*pi/3",'
    ' "(k-1)*pi/3", "(k-1)*pi/3", "(k-1)*pi/3"]',
    "leader_input": 'u0 = ["exp(-t)+1", "exp(-2*t)", "2+sin(t/2)"]',
    "protocol": 'name = "bounded_input_tracking"\nbeta = 4.0',
    "design": 'k2 = { method = "poles", poles = ["-1", "-5", "-10+10j", "-10-10j", "-20", "-50"] }',
    "simulation": "duration = 5.0\ndt = 0.01",
}


def make(
    replace: dict[str, str | None] | None = None, extra: dict[str, str] | None = None, tail: str = ""
) -> str:
    tables = dict(BASE)
    for k, v in (replace or {}).items():
        if v is None:
            tables.pop(k, None)
        else:
            tables[k] = v
    for k, v in (extra or {}).items():
        tables[k] = tables.get(k, "") + "\n" + v
    return "\n".join(f"[{k}]\n{v}\n" for k, v in tables.items()) + tail


def err(text: str) -> str:
    with pytest.raises(TopologyError) as info:
        parse_scenario(text, FILE)
    return str(info.value)


def test_base_is_valid() -> None:
    s = parse_scenario(make(), FILE)
    assert s.name == "base" and s.path == FILE and s.source_text == make()


@pytest.mark.parametrize("path", TOPOLOGIES, ids=lambda p: p.stem)
def test_shipped_topologies_load(path: Path) -> None:
    s = load_scenario(path)
    assert s.name == path.stem
    assert s.simulation.dt == 1e-3
    h = s.shape.evaluate(np.array([0.0, 1.0]))
    assert h.shape == (2, s.graph.N, s.dynamics.n) and np.all(np.isfinite(h))


def test_shipped_set_is_complete() -> None:
    names = {p.stem for p in TOPOLOGIES}
    assert names >= {
        "example1",
        "example2",
        "undirected_tracking",
        "undirected_stabilization",
        "directed_full_access",
        "directed_stabilization",
        "directed_stabilization_state",
        "directed_tracking",
        "directed_tracking_state",
    }


def test_example1_is_the_paper() -> None:
    s = load_scenario(ROOT / "topologies" / "example1.toml")
    A, B, C = PRESETS["example1"]
    I3 = np.eye(3)
    np.testing.assert_array_equal(A, np.block([[np.zeros((3, 3)), I3], [-I3, np.zeros((3, 3))]]))
    np.testing.assert_array_equal(B, np.vstack([np.zeros((3, 3)), I3]))
    np.testing.assert_array_equal(C, np.hstack([np.eye(5), np.zeros((5, 1))]))
    assert s.dynamics.preset == "example1" and s.dynamics.plant == "linear"
    np.testing.assert_array_equal(s.dynamics.A, A)
    assert s.graph.leader == 0 and s.graph.followers == (1, 2, 3, 4, 5, 6)
    assert {(e.src, e.dst) for e in s.graph.edges} == {
        (0, 1),
        (0, 4),
        (1, 2),
        (2, 3),
        (3, 1),
        (4, 5),
        (5, 6),
        (6, 4),
        (3, 6),
    }
    assert all(e.weight == 1.0 for e in s.graph.edges)
    assert s.shape.segment_starts() == (0.0, 50.0, 100.0, 150.0)
    assert s.shape.segments[1].groups == ((1,), (1, 3), (3,), (4,), (4, 6), (6,))
    assert s.shape.segments[2].groups == ((1,), (1, 3), (3,), (3, 5), (5,), (5, 1))
    assert s.shape.segments[3].groups == s.shape.segments[0].groups == tuple((k,) for k in range(1, 7))
    # h_i with r = 2, w = 2, phase (i-1) pi/3, as printed in the paper
    t = np.array([0.3])
    th = 2 * t[0] + np.pi / 3
    h2 = s.shape.evaluate(t)[0, 1]
    np.testing.assert_allclose(
        h2,
        [
            -2 * np.cos(th) + 2 * np.sin(th),
            4 * np.sin(th),
            4 * np.cos(th),
            4 * np.cos(th) + 4 * np.sin(th),
            8 * np.cos(th),
            -8 * np.sin(th),
        ],
        rtol=1e-12,
    )
    # parallelogram member 2 is the mean of b_1 and b_3
    b = s.shape.base(np.array([60.0]))[0]
    np.testing.assert_allclose(s.shape.evaluate(np.array([60.0]))[0, 1], (b[0] + b[2]) / 2, rtol=1e-12)
    np.testing.assert_allclose(s.leader_input.evaluate(np.array([0.0])), [[2.0, 1.0, 2.0]])
    p = s.protocol
    assert (p.name, p.variant, p.beta, p.delta, p.epsilon) == (
        "bounded_input_tracking",
        "discontinuous",
        4.0,
        0.01,
        1e-3,
    )
    assert (p.c0.kind, p.c0.low, p.c0.high) == ("uniform", 1.0, 3.0)
    assert (s.initial.x.kind, s.initial.x.low, s.initial.x.high) == ("uniform", -5.0, 5.0)
    assert sorted(s.design.k2.poles, key=lambda z: (z.real, z.imag)) == [
        -50,
        -20,
        complex(-10, -10),
        complex(-10, 10),
        -5,
        -1,
    ]
    assert (s.simulation.duration, s.simulation.dt) == (200.0, 1e-3)


def test_example2_is_the_paper() -> None:
    s = load_scenario(ROOT / "topologies" / "example2.toml")
    assert s.dynamics.plant == "unicycle" and s.dynamics.unicycle is not None
    u = s.dynamics.unicycle
    assert (u.mass, u.inertia, u.hand) == (10.1, 0.13, 0.12)
    assert (s.dynamics.n, s.dynamics.p, s.dynamics.q) == (4, 2, 3)
    assert s.graph.N == 10 and s.graph.leader == 0
    assert {e.dst for e in s.graph.edges if e.src == 0} == {1, 6}
    assert (5, 7) in {(e.src, e.dst) for e in s.graph.edges}
    assert s.shape.n_base == 10
    np.testing.assert_allclose(s.leader_input.evaluate(np.array([np.pi])), [[np.exp(-np.pi), 1.0]])
    assert s.design.k2.poles == (-1, -1.5, -2, -2.5)
    assert s.report.position == (0, 1)
    assert s.initial.theta.low == pytest.approx(-np.pi)


def test_arrays_are_read_only() -> None:
    s = parse_scenario(make(), FILE)
    with pytest.raises(ValueError):
        s.dynamics.A[0, 0] = 1.0


def test_undirected_edges_add_both_directions_and_leader_in_edges_are_loaded() -> None:
    s = parse_scenario(
        make({"graph": "edges = [[0, 1, 1.0], [2, 0, 1.0]]\nundirected_edges = [[1, 2, 0.5]]"}), FILE
    )
    assert s.graph.edges == (Edge(0, 1, 1.0), Edge(2, 0, 1.0), Edge(1, 2, 0.5), Edge(2, 1, 0.5))


def test_default_segment_and_zero_input() -> None:
    s = parse_scenario(make({"leader_input": 'u0 = "zero"'}), FILE)
    assert s.shape.segments[0].start == 0.0 and s.shape.segments[0].groups == tuple((k,) for k in range(1, 7))
    assert s.leader_input.zero
    assert s.leader_input.evaluate(np.zeros(4)).shape == (4, 3)
    assert parse_scenario(make({"leader_input": None}), FILE).leader_input.zero


def test_default_k2_is_identity_lqr() -> None:
    k2 = parse_scenario(make({"design": None}), FILE).design.k2
    assert (k2.method, k2.lqr_q, k2.lqr_r) == ("lqr", (1.0,) * 6, (1.0,) * 3)


def test_explicit_matrices_and_design_options() -> None:
    dyn = "A = [[0.0, 1.0], [0.0, 0.0]]\nB = [[0.0], [1.0]]\nC = [[1.0, 0.0]]"
    text = make(
        {
            "dynamics": dyn,
            "agents": "followers = [1, 2]",
            "graph": "undirected_edges = [[1, 2, 1.0]]",
            "shape": 'components = ["cos(t+phi)", "-sin(t+phi)"]\nphases = ["0", "pi"]',
            "leader_input": None,
            "protocol": 'name = "undirected_stabilization"',
            "design": 'k2 = { method = "lqr", q = [1, 2], r = [3] }\nk1 = [[-1.0, 0.0]]\n'
            "observer = { q_min = 2.0 }\ns_rhs = 2.0",
        }
    )
    s = parse_scenario(text, FILE)
    assert (s.dynamics.n, s.dynamics.p, s.dynamics.q) == (2, 1, 1) and s.dynamics.preset is None
    assert s.design.k2.method == "lqr" and s.design.k2.lqr_q == (1.0, 2.0) and s.design.k2.lqr_r == (3.0,)
    assert s.design.k1 is not None and s.design.k1.shape == (1, 2)
    assert s.design.observer.q_min == 2.0 and s.design.observer.margin == 1e-3 and s.design.s_rhs == 2.0
    assert s.graph.leader is None


EX1_Q4 = (
    "A = [[0,0,0,1,0,0],[0,0,0,0,1,0],[0,0,0,0,0,1],[-1,0,0,0,0,0],[0,-1,0,0,0,0],[0,0,-1,0,0,0]]\n"
    "B = [[0,0,0],[0,0,0],[0,0,0],[1,0,0],[0,1,0],[0,0,1]]\n"
    "C = [[1,0,0,0,0,0],[0,1,0,0,0,0],[0,0,1,0,0,0],[0,0,0,1,0,0]]"
)
POLES6 = '["-1", "-5", "-10+10j", "-10-10j", "-20", "-50"]'


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            make(tail="[bogus]\nx = 1\n"),
            "base.toml: [bogus]: expected one of the tables scenario, dynamics, agents, graph, shape, "
            "leader_input, "
            "protocol, initial, design, simulation, report, got unknown table 'bogus'",
        ),
        (
            make(extra={"protocol": "bogus = 1"}),
            "base.toml: [protocol] bogus: expected one of the keys name, variant, beta, delta, epsilon, "
            "gamma, rho, "
            "k_edge, c_edge0, c0, got unknown key 'bogus'",
        ),
        (
            make(extra={"protocol": 'c0 = { distribution = "uniform", low = 1.0, high = 2.0, mode = 1 }'}),
            "base.toml: [protocol] c0.mode: expected one of the keys distribution, low, high, got unknown "
            "key 'mode'",
        ),
        (
            make(extra={"shape": "[[shape.segment]]\nstart = 0.0\naverage = [[1]]\nend = 3"}),
            "base.toml: [shape.segment[0]] end: expected one of the keys start, average, got unknown key "
            "'end'",
        ),
        (
            make({"protocol": None}),
            "base.toml: [protocol]: expected a [protocol] table (required), got nothing",
        ),
        (
            make({"agents": "leader = 0"}),
            "base.toml: [agents] followers: expected a value (required), got nothing",
        ),
        (
            make({"dynamics": 'preset = "example3"'}),
            "base.toml: [dynamics] preset: expected one of 'example1', 'example2', got string 'example3'",
        ),
        (
            make({"dynamics": 'preset = "example1"\nA = [[1.0]]'}),
            "base.toml: [dynamics] A: expected either preset or explicit A, B, C, not both",
        ),
        (
            make({"dynamics": "A = [[0.0, 1.0]]\nB = [[0.0]]\nC = [[1.0]]"}),
            "base.toml: [dynamics] A: expected a square (n x n) matrix, got a 1 x 2 matrix",
        ),
        (
            make({"dynamics": "A = [[0.0, 1.0], [0.0, 0.0]]\nB = [[0.0, 1.0]]\nC = [[1.0, 0.0]]"}),
            "base.toml: [dynamics] B: expected a (n x p) = (2 x p) matrix (an array of rows of "
            "numbers), got a 1 "
            "x 2 matrix",
        ),
        (
            make({"dynamics": "A = [[0.0, 1.0], [0.0, 0.0]]\nB = [[0.0], [1.0]]\nC = [[1.0, 0.0, 0.0]]"}),
            "base.toml: [dynamics] C: expected a (q x n) = (q x 2) matrix (an array of rows of "
            "numbers), got a 1 "
            "x 3 matrix",
        ),
        (
            make({"dynamics": "A = [[0.0, 1.0], [0.0]]\nB = [[0.0], [1.0]]\nC = [[1.0, 0.0]]"}),
            "base.toml: [dynamics] A: expected a square (n x n) matrix (an array of rows of "
            "numbers), got rows "
            "of unequal",
        ),
        (
            make({"dynamics": 'A = [[0.0, "x"], [0.0, 0.0]]\nB = [[0.0], [1.0]]\nC = [[1.0, 0.0]]'}),
            "base.toml: [dynamics] A[0][1]: expected a finite number, got string 'x'",
        ),
        (
            make({"dynamics": "B = [[0.0], [1.0]]\nC = [[1.0, 0.0]]"}),
            "base.toml: [dynamics] A: expected a matrix (or a preset: example1, example2), got nothing",
        ),
        (
            make(
                {
                    "dynamics": 'preset = "example1"\nplant = "unicycle"\n[dynamics.unicycle]\nmass = 1.0\n'
                    "inertia = 1.0\nhand = 1.0"
                }
            ),
            "base.toml: [dynamics] plant: expected A, B of the 2-D double integrator",
        ),
        (
            make({"dynamics": 'preset = "example2"\nplant = "unicycle"'}),
            "base.toml: [dynamics] unicycle: expected a [dynamics.unicycle] table for plant = 'unicycle', "
            "got nothing",
        ),
        (
            make(
                {
                    "dynamics": 'preset = "example2"\nplant = "unicycle"\n[dynamics.unicycle]\nmass = '
                    "1.0\nhand = 1.0"
                }
            ),
            "base.toml: [dynamics.unicycle] inertia: expected a value (required), got nothing",
        ),
        (
            make(
                {
                    "dynamics": 'preset = "example2"\nplant = "unicycle"\n[dynamics.unicycle]\nmass = -1.0\n'
                    "inertia = 1.0\nhand = 1.0"
                }
            ),
            "base.toml: [dynamics.unicycle] mass: expected a number > 0, got float -1.0",
        ),
        (
            make(
                {
                    "dynamics": 'preset = "example1"\n[dynamics.unicycle]\nmass = 1.0\ninertia = 1.0\nhand '
                    "= 1.0"
                }
            ),
            "base.toml: [dynamics] unicycle: expected no [dynamics.unicycle] table for plant = 'linear', "
            "got a [dynamics.unicycle] table",
        ),
        (
            make({"agents": "leader = 0\nfollowers = [1, 2, 2, 4, 5, 6]"}),
            "base.toml: [agents] followers[2]: expected unique follower ids, got id 2 twice",
        ),
        (
            make({"agents": "leader = 1\nfollowers = [1, 2, 3, 4, 5, 6]"}),
            "base.toml: [agents] followers[0]: expected follower ids other than the leader 1, got id 1",
        ),
        (
            make({"agents": 'leader = 0\nfollowers = [1, 2, "3", 4, 5, 6]'}),
            "base.toml: [agents] followers[2]: expected a non-negative integer id, got string '3'",
        ),
        (
            make({"agents": "leader = 0\nfollowers = []"}),
            "base.toml: [agents] followers: expected a non-empty array of integer ids, got array []",
        ),
        (
            make({"agents": "leader = 0.5\nfollowers = [1]"}),
            "base.toml: [agents] leader: expected an integer, got float 0.5",
        ),
        (
            make({"graph": "edges = [[0, 9, 1.0]]"}),
            "base.toml: [graph] edges[0]: expected agent ids among [0, 1, 2, 3, 4, 5, 6], got unknown id 9 "
            "in [0, 9, 1.0]",
        ),
        (
            make({"graph": "edges = [[0, 1, 1.0], [2, 2, 1.0]]"}),
            "base.toml: [graph] edges[1]: expected an edge between two different agents, got self-loop [2, "
            "2, 1.0]",
        ),
        (
            make({"graph": "edges = [[0, 1, 0.0]]"}),
            "base.toml: [graph] edges[0]: expected a finite weight > 0, got weight 0.0 in [0, 1, 0.0]",
        ),
        (
            make({"graph": "edges = [[0, 1, -2]]"}),
            "base.toml: [graph] edges[0]: expected a finite weight > 0, got weight -2 in [0, 1, -2]",
        ),
        (
            make({"graph": "edges = [[0, 1, inf]]"}),
            "base.toml: [graph] edges[0]: expected a finite weight > 0, got weight inf",
        ),
        (
            make({"graph": "edges = [[0, 1]]"}),
            "base.toml: [graph] edges[0]: expected [from, to, weight] with integer ids and a number "
            "weight, got array",
        ),
        (
            make({"graph": "edges = [[0, 1, 1.0], [0, 1, 2.0]]"}),
            "base.toml: [graph] edges[1]: expected no duplicate edges, got edge 0 -> 1 again (first at "
            "edges[0])",
        ),
        (
            make({"graph": "edges = [[1, 2, 1.0]]\nundirected_edges = [[2, 1, 1.0]]"}),
            "base.toml: [graph] undirected_edges[0]: expected no duplicate edges, got edge 1 -> 2 again",
        ),
        (
            make({"graph": "edge = [[0, 1, 1.0]]"}),
            "base.toml: [graph] edge: expected one of the keys edges, undirected_edges, got unknown key "
            "'edge'",
        ),
        (
            make(
                {
                    "design": 'k2 = { method = "poles", poles = ["-1", "-5", "-10+10j", "-10-9j", "-20", '
                    '"-50"] }'
                }
            ),
            "base.toml: [design] k2.poles: expected n = 6 poles closed under conjugation, got ['-1', '-5', "
            "'-10+10j', '-10-9j', '-20', '-50'] (-10+10j has no conjugate)",
        ),
        (
            make({"design": 'k2 = { method = "poles", poles = ["-1", "-5"] }'}),
            "base.toml: [design] k2.poles: expected n = 6 poles closed under conjugation, got 2: ['-1', "
            "'-5']",
        ),
        (
            make(
                {
                    "design": 'k2 = { method = "poles", poles = ["-1", "-5", "-10+10j", "-10-10j", "-20", '
                    '"x"] }'
                }
            ),
            'base.toml: [design] k2.poles[5]: expected a complex number string such as "-10+10j", got '
            "string 'x'",
        ),
        (
            make(
                {
                    "design": 'k2 = { method = "poles", poles = ["1", "-5", "-10+10j", "-10-10j", "-20", '
                    '"-50"] }'
                }
            ),
            "base.toml: [design] k2.poles: expected poles with negative real part (A + B K2 Hurwitz)",
        ),
        (
            make({"design": 'k2 = { method = "place", poles = ' + POLES6 + " }"}),
            "base.toml: [design] k2.method: expected method 'poles' or 'lqr', got string 'place'",
        ),
        (
            make({"design": 'k2 = { method = "lqr", q = [1, 1, 1], r = [1, 1, 1] }'}),
            "base.toml: [design] k2.q: expected an array of 6 finite numbers, got 3 entries",
        ),
        (
            make({"design": "k1 = [[1.0, 0.0]]"}),
            "base.toml: [design] k1: expected a (p x n) = (3 x 6) matrix (an array of rows of "
            "numbers), got a 1 x "
            "2 matrix",
        ),
        (
            make({"design": 'gains_preset = "paper_example1"', "dynamics": EX1_Q4}),
            "base.toml: [design] gains_preset: expected dynamics with (n, p, q) = (6, 3, 5) for "
            "'paper_example1', "
            "got (n, p, q) = (6, 3, 4)",
        ),
        (
            make({"design": 'gains_preset = "paper"'}),
            "base.toml: [design] gains_preset: expected one of 'paper_example1', got string 'paper'",
        ),
        (
            make({"shape": BASE["shape"].replace('"-2*w*r*sin(w*t+phi)"', "")}),
            "base.toml: [shape] components: expected n = 6 expression strings, got 5 entries",
        ),
        (
            make({"shape": BASE["shape"].replace('"2*r*sin(w*t+phi)"', '"log(t-1)"')}),
            "base.toml: [shape] components[1]: expected finite values of 'log(t-1)' on [0, 5], got nan at "
            "t = 0 for "
            "base shape k = 1",
        ),
        (
            make({"shape": BASE["shape"].replace('"2*r*sin(w*t+phi)"', "2.0")}),
            "base.toml: [shape] components[1]: expected an expression string, got float 2.0",
        ),
        (
            make({"shape": BASE["shape"].replace('["(k-1)*pi/3", ', '["t", ')}),
            "base.toml: [shape] phases[0]: expected an expression of k and the constants (not of t), got "
            "string 't'",
        ),
        (
            make({"shape": BASE["shape"].replace('["(k-1)*pi/3", "(k-1)*pi/3", ', "[")}),
            "base.toml: [shape] phases: expected at least N = 6 base shapes when no [[shape.segment]] is "
            "given, got 4",
        ),
        (
            make({"shape": BASE["shape"].replace("r = 2.0", "sin = 2.0")}),
            "base.toml: [shape] constants.sin: expected an identifier that is not t, a variable, a "
            "function, pi or e",
        ),
        (
            make({"shape": BASE["shape"].replace("r = 2.0", "pi = 2.0")}),
            "base.toml: [shape] constants.pi: expected an identifier",
        ),
        (
            make(extra={"shape": "[[shape.segment]]\nstart = 1.0\naverage = [[1], [2], [3], [4], [5], [6]]"}),
            "base.toml: [shape.segment[0]] start: expected 0 for the first segment, got float 1.0",
        ),
        (
            make(
                extra={
                    "shape": "[[shape.segment]]\nstart = 0.0\naverage = [[1], [2], [3], [4], [5], [6]]\n"
                    "[[shape.segment]]\nstart = 0.0\naverage = [[1], [2], [3], [4], [5], [6]]"
                }
            ),
            "base.toml: [shape.segment[1]] start: expected a start > the previous segment's 0, got float 0.0",
        ),
        (
            make(extra={"shape": "[[shape.segment]]\nstart = 0.0\naverage = [[1], [2]]"}),
            "base.toml: [shape.segment[0]] average: expected N = 6 lists of base-shape indices (one per "
            "follower), "
            "got 2 entries",
        ),
        (
            make(extra={"shape": "[[shape.segment]]\nstart = 0.0\naverage = [[1], [2], [3], [4], [5], [7]]"}),
            "base.toml: [shape.segment[0]] average[5]: expected a non-empty list of base-shape indices in "
            "1..6, "
            "got array [7]",
        ),
        (
            make({"leader_input": 'u0 = ["1", "2"]'}),
            'base.toml: [leader_input] u0: expected p = 3 expression strings or "zero", got 2 entries',
        ),
        (
            make({"leader_input": 'u0 = ["1", "2", "1/(t-t)"]'}),
            "base.toml: [leader_input] u0[2]: expected finite values of '1/(t-t)' on [0, 5], got inf at t "
            "= 0",
        ),
        (
            make({"leader_input": 'u0 = "none"'}),
            "base.toml: [leader_input] u0: expected p = 3 expression strings or \"zero\", got string 'none'",
        ),
        (
            make({"protocol": 'name = "magic"'}),
            "base.toml: [protocol] name: expected one of 'undirected_tracking',",
        ),
        (
            make({"protocol": 'name = "bounded_input_tracking"\nbeta = -1.0'}),
            "base.toml: [protocol] beta: expected a number >= 0, got float -1.0",
        ),
        (
            make({"protocol": 'name = "bounded_input_tracking"\nbeta = "4"'}),
            "base.toml: [protocol] beta: expected a finite number, got string '4'",
        ),
        (
            make({"protocol": 'name = "bounded_input_tracking"\nvariant = "smooth"'}),
            "base.toml: [protocol] variant: expected one of 'discontinuous', 'continuous', got string "
            "'smooth'",
        ),
        (
            make({"protocol": 'name = "bounded_input_tracking"\nc0 = { distribution = "beta" }'}),
            "base.toml: [protocol] c0.distribution: expected one of 'uniform', 'normal', 'constant', got "
            "string 'beta'",
        ),
        (
            make(
                {
                    "protocol": 'name = "bounded_input_tracking"\nc0 = { distribution = "uniform", low = '
                    "3, high = 1 }"
                }
            ),
            "base.toml: [protocol] c0.high: expected a number >= low = 3, got integer 1",
        ),
        (
            make({"protocol": 'name = "bounded_input_tracking"\nc0 = { distribution = "normal", mean = 1 }'}),
            "base.toml: [protocol] c0.std: expected a value (required), got nothing",
        ),
        (
            make(extra={"initial": "leader_x = [1.0, 2.0]"}),
            "base.toml: [initial] leader_x: expected an array of 6 finite numbers, got 2 entries",
        ),
        (
            make(extra={"initial": "seed = -1"}),
            "base.toml: [initial] seed: expected an integer >= 0, got integer -1",
        ),
        (
            make({"simulation": 'duration = "long"'}),
            "base.toml: [simulation] duration: expected a finite number, got string 'long'",
        ),
        (
            make({"simulation": "duration = 1.0\ndt = 2.0"}),
            "base.toml: [simulation] dt: expected a step <= duration = 1, got 2",
        ),
        (
            make({"simulation": "duration = 0.0"}),
            "base.toml: [simulation] duration: expected a number > 0, got float 0.0",
        ),
        (
            make(extra={"report": "position = [0, 6]"}),
            "base.toml: [report] position: expected two distinct state indices in 0..5, got array [0, 6]",
        ),
        (
            make(extra={"report": "snapshots = [1.0, 9.0]"}),
            "base.toml: [report] snapshots[1]: expected a time in [0, 5], got 9",
        ),
        ("[protocol\n", "base.toml: expected valid TOML, got a syntax error"),
    ],
)
def test_rejected(text: str, message: str) -> None:
    got = err(text)
    assert message in got, got


def test_unsafe_expression_in_file_names_location() -> None:
    with pytest.raises(ExpressionError) as info:
        parse_scenario(make({"leader_input": 'u0 = ["1", "__import__(\'os\')", "0"]'}), FILE)
    assert str(info.value).startswith(
        "base.toml: [leader_input] u0[1]: expected a math function (no Python builtins), got dunder name '__import__'"
    )
    with pytest.raises(
        ExpressionError, match=re.escape("base.toml: [shape] components[0]: expected numbers, names, operators, comparisons and function calls, got attribute access")
    ):
        parse_scenario(
            make({"shape": BASE["shape"].replace('"-r*cos(w*t+phi) + r*sin(w*t+phi)"', '"t.real"')}), FILE
        )


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(TopologyError, match="expected a readable UTF-8 TOML file, got FileNotFoundError"):
        load_scenario(tmp_path / "nope.toml")


def test_load_reads_file(tmp_path: Path) -> None:
    p = tmp_path / "mine.toml"
    p.write_text(make({"scenario": None}))
    s = load_scenario(p)
    assert s.name == "mine" and s.path == str(p)


# Found by tests/unit/test_fuzz_topology.py.


@pytest.mark.parametrize(
    ("sim", "message"),
    [
        # dt = 1e-9 asked numpy for a 37 GiB validation grid (MemoryError, or the OOM killer)
        ("duration = 5.0\ndt = 1e-9", "[simulation] dt: expected duration / min(dt, 0.01) <= 1e+06 (the loader "
         "checks every expression on that grid), got 5 / 1e-09 = 5e+09 steps"),
        ("duration = 1e300", "[simulation] duration: expected duration / min(dt, 0.01) <= 1e+06"),
        ("duration = 20000.0\ndt = 0.01", "got 20000 / 0.01 = 2e+06 steps"),
    ],
)
def test_horizon_beyond_the_validation_grid_is_refused(sim: str, message: str) -> None:
    assert message in err(make({"simulation": sim}))


@pytest.mark.parametrize("value", ["[" * 3000 + "]" * 3000, "{a = " * 3000 + "1" + "}" * 3000])
def test_deep_nesting_is_a_located_topology_error(value: str) -> None:
    # tomllib recursed into a RecursionError
    got = err(make(extra={"report": f"snapshots = {value}"}))
    assert got.startswith("base.toml: expected valid TOML, got arrays or inline tables nested too deeply for the "
                          "parser (3000 levels at line ")


def test_weights_whose_row_sum_overflows_are_refused() -> None:
    # two finite 1.7e308 weights into follower 1 made an infinite Laplacian row
    edges = BASE["graph"].replace("[3, 1, 1.0]", "[3, 1, 1.7e308], [2, 1, 1.7e308]")
    assert err(make({"graph": edges})) == (
        "base.toml: [graph] edges[5]: expected weights whose sum into agent 1 is finite (a row of the "
        "Laplacian), got weight 1.7e+308 in [2, 1, 1.7e+308], which makes the sum overflow"
    )


def test_the_grid_check_runs_once_per_text_and_a_file_that_fails_it_is_never_marked(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """load_scenario evaluates the expressions on the grid once per text (and version of the code):
    a mark in the cache directory records the pass, a failing text gets none and fails every time."""
    from tvf_mesh.model import topology

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    marks = tmp_path / "cache" / "tvf_mesh" / "grid-checked"
    good, bad = tmp_path / "good.toml", tmp_path / "bad.toml"
    good.write_text(make())
    bad.write_text(make({"leader_input": 'u0 = ["1", "1", "1/(t-t)"]'}))
    grids: list[float] = []
    real_grid = topology._grid
    monkeypatch.setattr(topology, "_grid", lambda d, dt: grids.append(d) or real_grid(d, dt))
    first = load_scenario(good)
    assert len(list(marks.iterdir())) == 1 and grids == [5.0]
    topology._LOADED.clear()  # a new process
    again = load_scenario(good)
    assert grids == [5.0], "the marked text's grid was evaluated again"
    t = np.linspace(0.0, 5.0, 11)
    assert np.array_equal(again.shape.base(t), first.shape.base(t))
    assert np.array_equal(again.leader_input.fn(t), first.leader_input.fn(t))
    moved = tmp_path / "moved.toml"  # the same text elsewhere: the mark holds (the path only names it)
    moved.write_text(make())
    load_scenario(moved)
    assert grids == [5.0]
    good.write_text(make() + "\n# an edit\n")  # another text: checked again, marked again
    load_scenario(good)
    assert grids == [5.0, 5.0] and len(list(marks.iterdir())) == 2
    for _ in range(2):
        topology._LOADED.clear()
        with pytest.raises(TopologyError, match=r"u0\[2\]: expected finite values of '1/\(t-t\)'"):
            load_scenario(bad)
    assert grids == [5.0, 5.0, 5.0, 5.0] and len(list(marks.iterdir())) == 2
