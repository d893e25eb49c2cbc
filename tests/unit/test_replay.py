"""The replay twin: a recorded run's per-tick sample ages (telemetry ``tick_ages``) become a link
trace (reports.netreport.replay_trace) that the simulator replays (simulate(trace=...)).

The chain is checked against the agents' own step code: followers driven in lockstep with
irregular ages (holds, a 30-tick stall, its catch-up, losses), their ages written as the runtime
writes them, turned into a trace and replayed by the simulator, which must then compute the same
errors to rounding."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.conftest import scenario_and_gains
from tests.unit.test_compensation import run_lockstep
from tvf_mesh.errors import SimulationError
from tvf_mesh.model.local import local_view
from tvf_mesh.model.scenario import FloatArray
from tvf_mesh.protocols.impair import Impairment
from tvf_mesh.protocols.params import default_adaptation, exchange_age
from tvf_mesh.reports.netreport import replay_trace
from tvf_mesh.runfile.recording import AgentSeries, RunData
from tvf_mesh.sim.simulator import edge_pairs, simulate

DT = 0.005
TICKS = 401  # rows at 0, 4, .., 400: every tick in a row
EVERY = 4  # telemetry every 4th tick (50 Hz at 200 Hz)


def _rows(aid: int, src: list[int], ages: np.ndarray, drop: frozenset[int] = frozenset()) -> AgentSeries:
    """Telemetry rows as FollowerAgent writes them: a row at every EVERY-th tick carrying the ages
    (ticks, NaN: none yet) of the ticks since the previous row, tick-major; rows in `drop` lost."""
    K, E = ages.shape
    ks = [k for k in range(0, K, EVERY) if k not in drop]
    tick_ages = np.full((len(ks), EVERY * E), np.nan)
    for r, k in enumerate(ks):
        for q in range(EVERY):
            kk = k - (EVERY - 1) + q
            if kk >= 0:
                tick_ages[r, q * E:(q + 1) * E] = ages[kk]
    n = len(ks)
    z = np.zeros(n, dtype=np.int64)
    fields = {"src": np.tile(np.asarray(src, dtype=np.float64), (n, 1)), "tick_ages": tick_ages}
    return AgentSeries(aid, "follower", np.asarray(ks, dtype=np.float64) * DT, z, z, z, fields)


def _used(rng: np.random.Generator, stall: int) -> np.ndarray:
    """The sample (its step) an edge uses at each tick: non-decreasing and <= the tick, as
    LinkBuffer.select makes it: mostly 1 tick old, some 0 or 2, 8 % holds (a lost sample), and a
    stall of its sender for `stall` ticks from tick 150, then the catch-up."""
    used = np.full(TICKS, -1, dtype=np.int64)
    last = -1
    for k in range(TICKS):
        if k >= 1 and rng.random() > 0.08 and not 150 <= k < 150 + stall:
            last = max(last, k - int(rng.choice([0, 1, 1, 1, 2])))
        used[k] = last
    return used


def _lockstep(name: str, mode: str, seed: int, stall: int) -> tuple[FloatArray, dict[int, np.ndarray], dict[int, list[int]]]:
    """Followers and the leader stepped in lockstep; every edge irregular, and the first leader edge
    of the first follower hearing the leader stalled for `stall` ticks (beyond 40, 0.2 s, the
    follower predicts the leader: its degraded mode)."""
    sc, gains = scenario_and_gains(name)
    g = sc.graph
    assert g.leader is not None
    views = {i: local_view(sc, gains, i) for i in g.followers}
    rng = np.random.default_rng(seed)
    target = next((i, e) for i in g.followers for e, ed in enumerate(views[i].in_edges) if ed.src == g.leader)
    used = {i: np.stack([_used(rng, stall if (i, e) == target else 0) for e in range(len(views[i].in_edges))],
                        axis=1) for i in g.followers}
    err, _ = run_lockstep(name, mode, exchange_age(DT, 0.0, DT), TICKS, lambda i, e, k: int(used[i][k, e]))
    ages = {i: np.where(used[i] >= 0, np.arange(TICKS)[:, None] - used[i], np.nan) for i in g.followers}
    srcs = {i: [e.src for e in views[i].in_edges] for i in g.followers}
    return err, ages, srcs


@pytest.mark.parametrize(("name", "mode", "seed", "stall"), [
    ("example1", "derivative", 1, 30), ("example1", "none", 2, 30), ("example2", "derivative", 3, 30),
    # the leader's samples held 0.65 s (beyond the 0.2 s timeout and the 0.5 s staleness limit): the
    # follower runs on its model of the leader, and so must the twin
    ("example1", "derivative", 4, 130), ("example1", "none", 5, 130), ("example2", "derivative", 6, 130),
])
def test_the_simulator_replays_a_run_from_its_recorded_ages(name: str, mode: str, seed: int, stall: int) -> None:
    err, ages, srcs = _lockstep(name, mode, seed, stall)
    agents = {i: _rows(i, srcs[i], ages[i]) for i in ages}
    run = RunData(path=Path("synthetic.mcap"), manifest={}, agents=agents, counts={})
    trace, coverage = replay_trace(run, DT, TICKS)
    assert coverage == pytest.approx(1.0, abs=1e-12)  # every tick after each link's first sample
    sc, gains = scenario_and_gains(name)
    assert sorted(trace) == sorted(edge_pairs(sc))
    res = simulate(sc, gains, duration=TICKS * DT, dt=DT, variant="continuous", link=Impairment(delay=DT),
                   compensation=mode, trace=trace, adaptation=default_adaptation(mode))
    assert float(np.max(np.abs(err - res.err))) < 1e-8 * max(1.0, float(np.max(res.err)))
    if stall > 100:  # the twin's own prediction of the lost leader is what matched (without it: 8e-3 - 3e-2 off)
        blind = simulate(sc, gains, duration=TICKS * DT, dt=DT, variant="continuous", link=Impairment(delay=DT),
                         compensation=mode, trace=trace, adaptation=default_adaptation(mode), leader_timeout=100.0)
        assert float(np.max(np.abs(err - blind.err))) > 1e-3
    # the link model of the same run (its delay and hold share) is another run: the replay is what matches
    model = simulate(sc, gains, duration=TICKS * DT, dt=DT, variant="continuous",
                     link=Impairment(delay=DT, loss=0.08), compensation=mode, adaptation=default_adaptation(mode))
    assert float(np.max(np.abs(err - model.err))) > 1e-4


def test_each_used_sample_arrives_at_its_first_use_and_lost_rows_take_the_nominal_age() -> None:
    # one edge 0 -> 1: ticks 0-1 no sample, then 1 tick old, a stall (held sample 5 over ticks 7-12), catch-up
    used = np.array([-1, -1, 1, 2, 3, 4, 5, 5, 5, 5, 5, 5, 5, 12, 13, 14, 15, 16, 16, 18, 19, 20, 21, 22, 23])
    K = used.size
    ages = np.where(used >= 0, np.arange(K) - used, np.nan)[:, None]
    run = RunData(path=Path("s.mcap"), manifest={}, agents={1: _rows(1, [0], ages)}, counts={})
    trace, cov = replay_trace(run, DT, K)
    lat = trace[(0, 1)]
    want = np.full(K, -1)
    for k in range(K):
        s = used[k]
        if s >= 0 and want[s] < 0:
            want[s] = k - s
    assert lat.tolist() == want.tolist()
    assert lat[5] == 1 and lat[6:12].tolist() == [-1] * 6 and lat[12] == 1  # the stall: 6 .. 11 never used
    assert cov == pytest.approx(1.0)
    # the row of tick 16 (ticks 13-16) lost: those ticks take the link's most frequent age (2 ticks here)
    run = RunData(path=Path("s.mcap"), manifest={}, agents={1: _rows(1, [0], ages, drop=frozenset({16}))}, counts={})
    trace, cov = replay_trace(run, DT, K, ((0, 1, 2 * DT, 0.0),))
    lat2 = trace[(0, 1)]
    assert lat2[11:15].tolist() == [2, 2, 2, 2]  # ticks 13-16 use samples 11-14, 2 ticks old
    assert lat2[15] == -1 and lat2[16] == 1  # sample 15's first use was tick 16, in the lost row
    assert lat2[:11].tolist() == want[:11].tolist() and lat2[17:].tolist() == want[17:].tolist()
    assert cov == pytest.approx((K - 2 - 4) / (K - 2))
    # a follower without tick_ages (a run recorded before them) gives no trace
    old = AgentSeries(1, "follower", np.zeros(1), np.zeros(1, np.int64), np.zeros(1, np.int64), np.zeros(1, np.int64),
                      {"src": np.zeros((1, 1))})
    assert replay_trace(RunData(path=Path("s.mcap"), manifest={}, agents={1: old}, counts={}), DT, K) == ({}, None)


def test_a_trace_on_a_link_the_graph_lacks_is_refused() -> None:
    sc, gains = scenario_and_gains("example1")
    with pytest.raises(SimulationError, match=r"link trace: expected edges of the graph, got \[\(5, 0\)\]"):
        simulate(sc, gains, duration=0.1, dt=DT, trace={(5, 0): np.zeros(20, dtype=np.int64)})


def test_the_report_says_when_the_runs_ages_explain_its_excess(capsys: pytest.CaptureFixture[str]) -> None:
    from tvf_mesh.cli.reports import _print_network

    base = {"processes": 8, "tracking_error_max_last_10s": 0.5, "sim_tracking_error_max_last_10s": 0.25,
            "ratio_to_sim": 2.0, "replay_tracking_error_max_last_10s": 0.5, "ratio_to_replay": 1.0,
            "replay_coverage": 1.0}
    _print_network(base)
    out = capsys.readouterr().out
    assert "replay twin (every link's sample ages, tick by tick; 100 % of the ticks recorded): 0.5 (ratio 1)" in out
    assert "the 2.00x over the link model came with the ages the run had" in out
    _print_network({**base, "ratio_to_replay": 1.6})  # the replay does not explain it: no such line
    assert "came with the ages" not in capsys.readouterr().out


def test_a_diverging_simulation_names_its_first_non_finite_step() -> None:
    """A state that overflows (a leader started at 1e300: the adaptive gains square the error) is a
    SimulationDiverged carrying the first step whose error is non-finite, not the end of the
    20 000-step chunk the check runs after."""
    from dataclasses import replace

    from tvf_mesh.errors import SimulationDiverged

    sc, gains = scenario_and_gains("example1")
    huge = replace(sc, initial=replace(sc.initial, leader_x=(1e300,) * sc.dynamics.n))
    with pytest.raises(SimulationDiverged, match=r"simulation diverged at t = \d+\.\d{3} s") as e:
        simulate(huge, gains, duration=30.0, dt=DT, progress=False)
    print(f"diverged at t = {e.value.t} s")
    assert 0.0 <= e.value.t < 1.0, e.value.t
    assert f"t = {e.value.t:.3f} s" in str(e.value)


def test_the_report_says_when_a_twin_diverged(capsys: pytest.CaptureFixture[str]) -> None:
    """A twin that diverges under the run's measured links is reported as that prediction (the run's
    own figures kept), not as a failed report (netreport.compare_sim)."""
    from tvf_mesh.cli.reports import _print_network

    _print_network({"processes": 12, "tracking_error_max_last_10s": 7.5, "sim_tracking_error_max_last_10s": None,
                    "sim_diverged_at_s": 51.695, "ratio_to_sim": None, "replay_tracking_error_max_last_10s": None,
                    "replay_diverged_at_s": 55.0, "ratio_to_replay": None, "replay_coverage": 0.9})
    out = capsys.readouterr().out
    assert "digital twin: the simulator DIVERGED at t = 51.695 s under the run's measured links" in out, out
    assert "network 7.5 over the last 10 s" in out, out
    assert "replay twin (every link's sample ages, tick by tick): DIVERGED at t = 55.000 s" in out, out
