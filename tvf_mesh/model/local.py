"""What one agent knows: its own row of the graph, its dynamics and gains, its h_i(t) or u0(t), and
its own initial condition. Networked agents are built from a :class:`LocalView` only.

Initial conditions are seeded per agent (``rng = default_rng([seed, id])``), so an agent can draw
its own x_i(0), c_i(0) and heading without knowing how many agents there are; the simulator uses the
same draws, so a networked run and its digital twin start from the same state.

:func:`row_document` writes the single-agent topology file of one agent (``[agents] external``): the
rest of the graph removed, which is what a deployment gives each host.
"""

from __future__ import annotations

import copy
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from tvf_mesh.errors import TopologyError
from tvf_mesh.model.design import Gains
from tvf_mesh.model.scenario import FloatArray, Scenario

# Protocols that exchange observer states over the network (Thm 4, Cor 3, Thm 5). The others use
# measured relative outputs/states, i.e. sensors, which a network cannot provide.
NETWORKED_PROTOCOLS = ("directed_tracking", "directed_tracking_state", "bounded_input_tracking")


@dataclass(frozen=True)
class InEdge:
    src: int
    weight: float
    leader: bool


@dataclass(frozen=True)
class AgentInitial:
    x: FloatArray  # x_i(0) (the hand state for unicycles)
    c: float  # c_i(0)
    theta: float  # heading (unicycle)


def agent_initial(scenario: Scenario, agent_id: int) -> AgentInitial:
    """x_i(0), c_i(0), theta_i(0) of one agent, drawn from default_rng([seed, id]) in that order."""
    ini = scenario.initial
    rng = np.random.default_rng([int(ini.seed), int(agent_id)])
    n = scenario.dynamics.n
    x = ini.x.sample(rng, (n,))
    c = float(scenario.protocol.c0.sample(rng, (1,))[0])
    theta = float(ini.theta.sample(rng, (1,))[0])
    if agent_id == scenario.graph.leader and ini.leader_x is not None:
        x = np.array(ini.leader_x, dtype=np.float64)
    return AgentInitial(x=np.asarray(x, dtype=np.float64), c=c, theta=theta)


def own_shape(scenario: Scenario, agent_id: int) -> Callable[[FloatArray], FloatArray]:
    """h_i at times t (T,) -> (T, n): the mean of agent i's base shapes of the active segment."""
    shape = scenario.shape
    idx = scenario.graph.index(agent_id)
    starts = np.array(shape.segment_starts())
    groups = [np.array(seg.groups[idx], dtype=np.int64) - 1 for seg in shape.segments]

    def h(t: FloatArray) -> FloatArray:
        t = np.asarray(t, dtype=np.float64)
        b = shape.base(t)  # (T, n_base, n)
        seg = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(starts) - 1)
        out = np.empty((t.shape[0], b.shape[2]))
        for k, grp in enumerate(groups):
            m = seg == k
            if np.any(m):
                out[m] = b[m][:, grp].mean(axis=1)
        return out

    return h


@dataclass(frozen=True)
class LocalView:
    """Everything an agent process may use. Built by :func:`local_view`; nothing else of the file."""

    swarm: str
    agent_id: int
    role: Literal["leader", "follower"]
    scenario: Scenario  # for dynamics/protocol/design parameters only (build_params); never its graph
    gains: Gains
    in_edges: tuple[InEdge, ...]
    initial: AgentInitial
    signal: Callable[[FloatArray], FloatArray]  # h_i(t) (T, n) for a follower, u0(t) (T, p) for the leader

    @property
    def in_neighbours(self) -> tuple[int, ...]:
        return tuple(e.src for e in self.in_edges)


def local_view(scenario: Scenario, gains: Gains, agent_id: int) -> LocalView:
    """Agent ``agent_id``'s view; TopologyError when the id is unknown or the protocol cannot run
    over a network."""
    g = scenario.graph
    proto = scenario.protocol.name
    if proto not in NETWORKED_PROTOCOLS:
        raise TopologyError(
            f"{scenario.path}: [protocol] name: expected one of {', '.join(NETWORKED_PROTOCOLS)} for a "
            f"networked run (they exchange observer states), got {proto!r}, which needs measured relative "
            "outputs; run it with `tvf simulate`"
        )
    if agent_id == g.leader:
        lu = scenario.leader_input

        def u0(t: FloatArray) -> FloatArray:
            tt = np.asarray(t, dtype=np.float64)
            return np.zeros((tt.shape[0], scenario.dynamics.p)) if lu.zero else np.asarray(lu.evaluate(tt))

        return LocalView(scenario.name, agent_id, "leader", scenario, gains, (), agent_initial(scenario, agent_id), u0)
    if agent_id not in g.followers:
        raise TopologyError(
            f"{scenario.path}: --id: expected the leader {g.leader} or a follower among {list(g.followers)}, "
            f"got {agent_id}"
        )
    edges = tuple(InEdge(e.src, float(e.weight), e.src == g.leader) for e in g.in_edges(agent_id))
    if not edges:
        raise TopologyError(
            f"{scenario.path}: [graph] edges: expected at least one edge into follower {agent_id} "
            "(it would hear nobody), got none"
        )
    return LocalView(
        scenario.name, agent_id, "follower", scenario, gains, edges, agent_initial(scenario, agent_id),
        own_shape(scenario, agent_id),
    )


def row_document(scenario: Scenario, agent_id: int) -> dict[str, Any]:
    """The single-agent topology document of follower ``agent_id``: [agents] followers = [id],
    external = its follower in-neighbours, [graph] edges = its in-edges, each shape segment = its
    own averaging group. Everything else (dynamics, protocol, design, seeds) is kept."""
    g = scenario.graph
    if agent_id not in g.followers:
        raise TopologyError(f"{scenario.path}: --id: expected a follower among {list(g.followers)}, got {agent_id}")
    doc = tomllib.loads(scenario.source_text)
    out = copy.deepcopy(doc)
    idx = g.index(agent_id)
    ins = g.in_edges(agent_id)
    agents: dict[str, Any] = {"followers": [agent_id]}
    if g.leader is not None:
        agents["leader"] = g.leader
    ext = sorted({e.src for e in ins if e.src != g.leader})
    if ext:
        agents["external"] = ext
    out["agents"] = agents
    out["graph"] = {"edges": [[e.src, e.dst, e.weight] for e in ins]}
    shape = out["shape"]
    if "segment" in shape:
        for seg, parsed in zip(shape["segment"], scenario.shape.segments, strict=True):
            seg["average"] = [list(parsed.groups[idx])]
    else:
        shape["segment"] = [{"start": 0.0, "average": [[idx + 1]]}]
    out.setdefault("scenario", {})["name"] = scenario.name
    return out


def row_toml(scenario: Scenario, agent_id: int) -> str:
    import tomli_w

    head = (
        f"# Single-agent view of follower {agent_id} of {scenario.path}: its own row of the graph only\n"
        "# (written by `tvf export-row`).\n"
    )
    return head + tomli_w.dumps(row_document(scenario, agent_id))


__all__ = [
    "NETWORKED_PROTOCOLS", "AgentInitial", "InEdge", "LocalView", "agent_initial", "local_view", "own_shape",
    "row_document", "row_toml",
]
