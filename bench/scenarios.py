"""Scenarios the benchmarks run: paper Example 1 and a 1000-follower sparse digraph.

Example 1 is loaded from ``topologies/example1.toml`` when `tvf_mesh.model.topology` and the file exist,
otherwise built from the scenario dataclasses (same numbers as the file). The large case is always
built programmatically: Example 1 dynamics, N phase-shifted copies of the Example 1 base shape, one
segment, a random directed spanning tree rooted at the leader plus random extra edges.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tvf_mesh.model.scenario import (
    DesignSpec,
    Dynamics,
    Edge,
    FloatArray,
    Graph,
    InitialSpec,
    K2Spec,
    LeaderInput,
    ProtocolSpec,
    Scenario,
    Segment,
    Shape,
    SimulationSpec,
)

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE1_TOML = ROOT / "topologies" / "example1.toml"

R_SHAPE = 2.0
W_SHAPE = 2.0
K2_POLES: tuple[complex, ...] = (-1, -5, -10 + 10j, -10 - 10j, -20, -50)
K1_EX1 = np.hstack([-3.0 * np.eye(3), np.zeros((3, 3))])
EX1_EDGES = ((0, 1), (0, 4), (1, 2), (2, 3), (3, 1), (4, 5), (5, 6), (6, 4), (3, 6))


def example1_dynamics() -> Dynamics:
    A = np.block([[np.zeros((3, 3)), np.eye(3)], [-np.eye(3), np.zeros((3, 3))]])
    B = np.vstack([np.zeros((3, 3)), np.eye(3)])
    C = np.hstack([np.eye(5), np.zeros((5, 1))])
    return Dynamics(A, B, C)


class HexagonBase:
    """Example 1 base shapes b_k(t) (the paper's components) at given phases: (T,) -> (T, n_base, 6)."""

    def __init__(self, phases: FloatArray) -> None:
        self.phases = np.asarray(phases, dtype=np.float64)

    def __call__(self, t: FloatArray) -> FloatArray:
        r, w = R_SHAPE, W_SHAPE
        th = w * np.asarray(t, dtype=np.float64)[:, None] + self.phases[None, :]
        c, s = np.cos(th), np.sin(th)
        comps = [-r * c + r * s, 2 * r * s, 2 * r * c, w * r * c + w * r * s, 2 * w * r * c, -2 * w * r * s]
        return np.stack(comps, axis=-1)


def leader_u0(t: FloatArray) -> FloatArray:
    t = np.asarray(t, dtype=np.float64)
    return np.stack([np.exp(-t) + 1.0, np.exp(-2.0 * t), 2.0 + np.sin(t / 2.0)], axis=-1)


def _scenario(name: str, graph: Graph, shape: Shape, duration: float) -> Scenario:
    return Scenario(
        name=name,
        path="<bench>",
        source_text="",
        dynamics=example1_dynamics(),
        graph=graph,
        shape=shape,
        leader_input=LeaderInput(fn=leader_u0, expressions=()),
        protocol=ProtocolSpec(name="bounded_input_tracking", variant="discontinuous", beta=4.0),
        initial=InitialSpec(seed=1),
        design=DesignSpec(k2=K2Spec(poles=K2_POLES), k1=K1_EX1.copy()),
        simulation=SimulationSpec(duration=duration, dt=1e-3),
    )


def example1_programmatic(duration: float = 200.0) -> Scenario:
    """Example 1 from the dataclasses (the fallback when the topology loader is unavailable)."""
    segments = (
        Segment(0.0, ((1,), (2,), (3,), (4,), (5,), (6,))),
        Segment(50.0, ((1,), (1, 3), (3,), (4,), (4, 6), (6,))),
        Segment(100.0, ((1,), (1, 3), (3,), (3, 5), (5,), (5, 1))),
        Segment(150.0, ((1,), (2,), (3,), (4,), (5,), (6,))),
    )
    shape = Shape(base=HexagonBase(np.arange(6) * np.pi / 3), segments=segments, n_base=6)
    graph = Graph(followers=(1, 2, 3, 4, 5, 6), edges=tuple(Edge(a, b, 1.0) for a, b in EX1_EDGES), leader=0)
    return _scenario("example1", graph, shape, duration)


def example1() -> tuple[Scenario, str]:
    """(scenario, where it came from)."""
    try:
        from tvf_mesh.model.topology import load_scenario
    except ImportError:
        return example1_programmatic(), "programmatic (tvf_mesh.model.topology not importable)"
    if not EXAMPLE1_TOML.exists():
        return example1_programmatic(), "programmatic (topologies/example1.toml missing)"
    return load_scenario(EXAMPLE1_TOML), "topologies/example1.toml"


def random_digraph(
    n_followers: int, mean_in_degree: float = 3.0, leader_hearers: int = 2, seed: int = 7
) -> tuple[tuple[int, int], ...]:
    """Edges (src, dst) on agents 0 (leader), 1..N: a random spanning tree rooted at 0 (followers
    1..leader_hearers hear the leader, every later follower gets one parent among the earlier
    followers), then distinct random follower-to-follower edges up to mean in-degree `mean_in_degree`."""
    rng = np.random.default_rng(seed)
    edges: list[tuple[int, int]] = []
    for k in range(1, n_followers + 1):
        parent = 0 if k <= leader_hearers else int(rng.integers(1, k))
        edges.append((parent, k))
    seen = set(edges)
    target = round(mean_in_degree * n_followers)
    while len(edges) < target:
        src, dst = (int(x) for x in rng.integers(1, n_followers + 1, size=2))
        if src == dst or (src, dst) in seen:
            continue
        seen.add((src, dst))
        edges.append((src, dst))
    return tuple(edges)


def large(n_followers: int = 1000, duration: float = 20.0, seed: int = 7) -> Scenario:
    """N followers, Example 1 dynamics, base shapes at phases 2 pi (k-1)/N, one segment."""
    phases = 2.0 * np.pi * np.arange(n_followers) / n_followers
    shape = Shape(
        base=HexagonBase(phases),
        segments=(Segment(0.0, tuple((k,) for k in range(1, n_followers + 1))),),
        n_base=n_followers,
    )
    edges = random_digraph(n_followers, seed=seed)
    graph = Graph(
        followers=tuple(range(1, n_followers + 1)),
        edges=tuple(Edge(a, b, 1.0) for a, b in edges),
        leader=0,
    )
    return _scenario(f"large{n_followers}", graph, shape, duration)
