"""tvf_mesh.model.local: per-agent seeded initial conditions, the agent's local view, and the single-agent
(row) topology files a deployment hands each host."""

from __future__ import annotations

import copy
import re
import tomllib
from typing import Any

import numpy as np
import pytest
import tomli_w

from tests.conftest import TOPOLOGIES, scenario_and_gains
from tvf_mesh.errors import TopologyError
from tvf_mesh.model.checks import WHOLE_GRAPH, check_assumptions
from tvf_mesh.model.design import design
from tvf_mesh.model.local import (
    NETWORKED_PROTOCOLS,
    AgentInitial,
    agent_initial,
    local_view,
    own_shape,
    row_document,
    row_toml,
)
from tvf_mesh.model.scenario import Scenario
from tvf_mesh.model.topology import load_scenario, parse_scenario
from tvf_mesh.sim.simulator import initial_state

pytestmark = pytest.mark.timeout(120)

ROWS = [("example1", 2), ("example2", 7)]


def _same_initial(a: AgentInitial, b: AgentInitial) -> None:
    assert np.array_equal(a.x, b.x)
    assert a.x.dtype == np.float64 and b.x.dtype == np.float64
    assert a.c == b.c
    assert a.theta == b.theta


def _variant(sc: Scenario, followers: list[int], edges: list[list[Any]]) -> Scenario:
    """The same file with another follower set (each segment: every follower its own base shape)."""
    doc = tomllib.loads(sc.source_text)
    doc["agents"]["followers"] = followers
    doc["graph"] = {"edges": edges}
    for seg in doc["shape"]["segment"]:
        seg["average"] = [[a] for a in followers]
    return parse_scenario(tomli_w.dumps(doc), "variant.toml")


# -- agent_initial -------------------------------------------------------------------------------


def test_agent_initial_is_the_seeded_draw_of_id_and_seed() -> None:
    sc, _ = scenario_and_gains("example1")
    assert sc.initial.seed == 1
    for aid in (1, 3, 6):
        rng = np.random.default_rng([1, aid])
        x = rng.uniform(-5.0, 5.0, size=(6,))
        c = float(rng.uniform(1.0, 3.0, size=(1,))[0])
        theta = float(rng.uniform(-np.pi, np.pi, size=(1,))[0])
        got = agent_initial(sc, aid)
        _same_initial(got, AgentInitial(x=x, c=c, theta=theta))
        _same_initial(agent_initial(sc, aid), got)  # deterministic
        assert np.all(np.abs(got.x) <= 5.0) and 1.0 <= got.c <= 3.0
    # different ids draw different numbers
    assert not np.array_equal(agent_initial(sc, 1).x, agent_initial(sc, 2).x)


def test_agent_initial_depends_on_the_seed() -> None:
    sc, _ = scenario_and_gains("example1")
    doc = tomllib.loads(sc.source_text)
    doc["initial"]["seed"] = 7
    other = parse_scenario(tomli_w.dumps(doc), "seed7.toml")
    assert not np.array_equal(agent_initial(other, 3).x, agent_initial(sc, 3).x)
    rng = np.random.default_rng([7, 3])
    assert np.array_equal(agent_initial(other, 3).x, rng.uniform(-5.0, 5.0, size=(6,)))


@pytest.mark.parametrize("name", ["example1", "example2"])
def test_agent_initial_is_independent_of_the_other_followers(name: str) -> None:
    sc, _ = scenario_and_gains(name)
    g = sc.graph
    assert g.leader == 0
    alone = _variant(sc, [3], [[0, 3, 1.0]])
    pair = _variant(sc, [6, 3], [[0, 6, 1.0], [6, 3, 1.0]])
    reordered = _variant(sc, list(reversed(g.followers)), [[0, a, 1.0] for a in g.followers])
    for other in (alone, pair, reordered):
        _same_initial(agent_initial(other, 3), agent_initial(sc, 3))
        _same_initial(agent_initial(other, 0), agent_initial(sc, 0))
    _same_initial(agent_initial(pair, 6), agent_initial(sc, 6))
    for aid in g.followers:
        _same_initial(agent_initial(reordered, aid), agent_initial(sc, aid))


def test_agent_initial_explicit_leader_state() -> None:
    sc, _ = scenario_and_gains("example1")
    doc = tomllib.loads(sc.source_text)
    doc["initial"]["leader_x"] = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    other = parse_scenario(tomli_w.dumps(doc), "leader_x.toml")
    lead = agent_initial(other, 0)
    assert lead.x.tolist() == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    # c and theta are still the leader's own draws; followers are unaffected
    assert lead.c == agent_initial(sc, 0).c and lead.theta == agent_initial(sc, 0).theta
    _same_initial(agent_initial(other, 4), agent_initial(sc, 4))


@pytest.mark.parametrize("name", ["example1", "example2"])
def test_simulator_initial_state_is_every_agents_own_draw(name: str) -> None:
    sc, _ = scenario_and_gains(name)
    g = sc.graph
    ini = initial_state(sc)
    assert ini["X"].shape == (g.N, sc.dynamics.n)
    for i, aid in enumerate(g.followers):
        own = agent_initial(sc, aid)
        assert np.array_equal(ini["X"][i], own.x)
        assert ini["c0"][i] == own.c
        assert ini["theta"][i] == own.theta
    lead = agent_initial(sc, 0)
    assert np.array_equal(ini["x0"], lead.x)
    assert ini["theta"][g.N] == lead.theta
    assert ini["theta"].shape == (g.N + 1,)


# -- local_view ----------------------------------------------------------------------------------


def test_local_view_refuses_relative_output_protocols() -> None:
    sc = load_scenario(TOPOLOGIES / "undirected_tracking.toml")
    assert sc.protocol.name == "undirected_tracking"
    gains = design(sc)
    for aid in (0, 1):
        with pytest.raises(TopologyError) as ei:
            local_view(sc, gains, aid)
        msg = str(ei.value)
        assert "bounded_input_tracking" in msg
        assert "directed_tracking, directed_tracking_state, bounded_input_tracking" in msg
        assert "'undirected_tracking'" in msg
        assert "undirected_tracking.toml" in msg
    assert NETWORKED_PROTOCOLS == ("directed_tracking", "directed_tracking_state", "bounded_input_tracking")


@pytest.mark.parametrize("aid", [7, 99, 12345])
def test_local_view_unknown_id(aid: int) -> None:
    sc, gains = scenario_and_gains("example1")
    with pytest.raises(TopologyError, match=rf"got {aid}$") as ei:
        local_view(sc, gains, aid)
    assert "leader 0" in str(ei.value) and "[1, 2, 3, 4, 5, 6]" in str(ei.value)


def test_local_view_roles_edges_and_signals() -> None:
    sc, gains = scenario_and_gains("example1")
    lead = local_view(sc, gains, 0)
    assert lead.role == "leader" and lead.in_edges == () and lead.swarm == "example1"
    t = np.array([0.0, 0.5, 3.0])
    u0 = lead.signal(t)
    assert u0.shape == (3, 3)
    assert np.allclose(u0, np.stack([np.exp(-t) + 1, np.exp(-2 * t), 2 + np.sin(t / 2)], axis=1), atol=1e-15)
    v1 = local_view(sc, gains, 1)
    assert v1.role == "follower"
    assert [(e.src, e.weight, e.leader) for e in v1.in_edges] == [(0, 1.0, True), (3, 1.0, False)]
    assert v1.in_neighbours == (0, 3)
    v6 = local_view(sc, gains, 6)
    assert v6.in_neighbours == (5, 3)
    assert not any(e.leader for e in v6.in_edges)
    # h_i is this agent's column of the file's shape
    ts = np.linspace(0.0, 200.0, 401)
    full = sc.shape.evaluate(ts)
    for i, aid in enumerate(sc.graph.followers):
        h = local_view(sc, gains, aid).signal(ts)
        assert h.shape == (401, 6)
        assert np.max(np.abs(h - full[:, i])) < 1e-12


# -- row files -----------------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "aid"), ROWS)
def test_row_document_is_the_agents_row(name: str, aid: int) -> None:
    sc, _ = scenario_and_gains(name)
    doc = row_document(sc, aid)
    ins = sc.graph.in_edges(aid)
    assert doc["agents"]["followers"] == [aid]
    assert doc["agents"]["leader"] == 0
    assert doc["agents"]["external"] == sorted(e.src for e in ins if e.src != 0)
    assert doc["graph"] == {"edges": [[e.src, aid, e.weight] for e in ins]}
    idx = sc.graph.index(aid)
    assert [seg["average"] for seg in doc["shape"]["segment"]] == [
        [list(seg.groups[idx])] for seg in sc.shape.segments
    ]
    full = tomllib.loads(sc.source_text)
    for key in ("dynamics", "protocol", "initial", "design", "simulation", "leader_input"):
        assert doc[key] == full[key], key
    assert doc["scenario"]["name"] == name


def test_row_document_expected_contents() -> None:
    sc, _ = scenario_and_gains("example1")
    doc = row_document(sc, 2)
    assert doc["agents"] == {"followers": [2], "leader": 0, "external": [1]}
    assert doc["graph"] == {"edges": [[1, 2, 1.0]]}
    # follower 2 is index 1: its groups in the four segments
    assert [seg["average"] for seg in doc["shape"]["segment"]] == [[[2]], [[1, 3]], [[1, 3]], [[2]]]
    sc2, _ = scenario_and_gains("example2")
    doc2 = row_document(sc2, 7)
    assert doc2["agents"] == {"followers": [7], "leader": 0, "external": [5, 6]}
    assert doc2["graph"] == {"edges": [[6, 7, 1.0], [5, 7, 1.0]]}
    assert [seg["average"] for seg in doc2["shape"]["segment"]] == [[[7]]]
    # the source document is not modified
    assert tomllib.loads(sc.source_text)["graph"]["edges"][0] == [0, 1, 1.0]
    # a follower whose only in-edge is the leader's: no external table entry
    sc1 = _variant(sc, [3], [[0, 3, 1.0]])
    d3 = row_document(sc1, 3)
    assert d3["agents"] == {"followers": [3], "leader": 0}


def test_row_document_refuses_the_leader_and_unknown_ids() -> None:
    sc, _ = scenario_and_gains("example1")
    for aid in (0, 9):
        with pytest.raises(TopologyError, match=rf"expected a follower among \[1, 2, 3, 4, 5, 6\], got {aid}$"):
            row_document(sc, aid)
        with pytest.raises(TopologyError, match=rf"got {aid}$"):
            row_toml(sc, aid)


@pytest.mark.parametrize(("name", "aid"), ROWS)
def test_row_file_gives_the_same_local_view(name: str, aid: int) -> None:
    sc, gains = scenario_and_gains(name)
    text = row_toml(sc, aid)
    assert text.startswith(f"# Single-agent view of follower {aid} of ")
    row = parse_scenario(text, f"{name}-row{aid}.toml")
    assert row.graph.followers == (aid,)
    assert row.graph.external == tuple(sorted(e.src for e in sc.graph.in_edges(aid) if e.src != 0))
    assert row.name == sc.name
    full_view = local_view(sc, gains, aid)
    row_view = local_view(row, gains, aid)
    assert row_view.in_edges == full_view.in_edges
    assert row_view.role == "follower" and row_view.swarm == full_view.swarm
    _same_initial(row_view.initial, full_view.initial)
    t = np.linspace(0.0, 200.0, 2000)
    h_full = full_view.signal(t)
    h_row = row_view.signal(t)
    assert h_full.shape == h_row.shape == (2000, sc.dynamics.n)
    assert float(np.max(np.abs(h_row - h_full))) < 1e-12
    assert np.array_equal(own_shape(row, aid)(t), h_row)
    assert np.array_equal(row.dynamics.A, sc.dynamics.A)
    assert np.array_equal(row.dynamics.B, sc.dynamics.B)
    assert np.array_equal(row.dynamics.C, sc.dynamics.C)
    assert row.dynamics.plant == sc.dynamics.plant
    assert row.dynamics.unicycle == sc.dynamics.unicycle
    assert row.protocol == sc.protocol
    assert row.initial == sc.initial
    assert row.simulation == sc.simulation
    # the leader's view of the row file: same input, same initial state
    lr, lf = local_view(row, gains, 0), local_view(sc, gains, 0)
    assert np.array_equal(lr.signal(t), lf.signal(t))
    _same_initial(lr.initial, lf.initial)


@pytest.mark.parametrize(("name", "aid"), ROWS)
def test_row_file_fails_the_whole_graph_check(name: str, aid: int) -> None:
    sc, _ = scenario_and_gains(name)
    row = parse_scenario(row_toml(sc, aid), "row.toml")
    checks = check_assumptions(row)
    failing = [c for c in checks if not c.ok]
    assert [c.name for c in failing] == [WHOLE_GRAPH]
    assert WHOLE_GRAPH == "the whole graph is described"
    ext = [str(a) for a in row.graph.external]
    assert failing[0].offenders == tuple(ext)
    assert f"external = [{', '.join(ext)}]" in failing[0].detail
    # the full file passes all of its checks
    assert all(c.ok for c in check_assumptions(sc))


def test_row_file_with_an_edge_into_an_external_agent_is_rejected() -> None:
    sc, _ = scenario_and_gains("example1")
    doc = copy.deepcopy(row_document(sc, 2))
    doc["graph"]["edges"].append([2, 1, 1.0])
    with pytest.raises(TopologyError, match=re.escape("got edge 2 -> 1")) as ei:
        parse_scenario(tomli_w.dumps(doc), "bad-row.toml")
    assert "bad-row.toml" in str(ei.value) and "external = [1]" in str(ei.value)
    # an edge from an agent the row does not list is an unknown id
    doc = copy.deepcopy(row_document(sc, 2))
    doc["graph"]["edges"].append([5, 2, 1.0])
    with pytest.raises(TopologyError, match="unknown id 5"):
        parse_scenario(tomli_w.dumps(doc), "bad-row.toml")


@pytest.mark.parametrize(("name", "aid"), ROWS)
def test_row_file_designs_the_same_gains(name: str, aid: int) -> None:
    sc, gains = scenario_and_gains(name)
    row = parse_scenario(row_toml(sc, aid), "row.toml")
    rg = design(row)
    for key in ("K1", "K2", "F", "Gamma"):
        a, b = getattr(rg, key), getattr(gains, key)
        assert a.shape == b.shape, key
        assert float(np.max(np.abs(a - b))) < 1e-6, key
