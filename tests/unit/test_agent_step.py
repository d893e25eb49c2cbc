"""tvf_mesh.agents.step: the per-agent machinery of the networked processes.

The lockstep tests run one LeaderStep and one FollowerStep per follower, each built from its own
LocalView only, with the publish-ahead exchange done by hand, and compare against the centralised
simulator: the two must agree to rounding (measured: ~1e-14).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import scenario_and_gains
from tvf_mesh.agents.step import FollowerStep, LeaderStep, LinkBuffer, Prefetch
from tvf_mesh.model.local import local_view
from tvf_mesh.model.scenario import FloatArray
from tvf_mesh.net.wire import ObserverMsg
from tvf_mesh.sim.simulator import SimResult, simulate

pytestmark = pytest.mark.timeout(120)

DT = 0.005
TICKS = 400
TOL = 1e-9


@dataclass
class Lockstep:
    leader: LeaderStep
    followers: dict[int, FollowerStep]
    err: FloatArray  # max_i ||x_i - h_i - x_0|| at t_k, before tick k (TICKS,)
    pre_last_X: FloatArray  # followers' measured states at t_{K-1} (before the last tick)
    pre_last_x0: FloatArray


@cache
def lockstep(name: str) -> Lockstep:
    sc, gains = scenario_and_gains(name)
    g = sc.graph
    assert g.leader is not None
    n = sc.dynamics.n
    lview = local_view(sc, gains, g.leader)
    leader = LeaderStep(lview, "continuous", DT)
    u0 = Prefetch(lview.signal, DT)
    views = {i: local_view(sc, gains, i) for i in g.followers}
    steps = {i: FollowerStep(views[i], "continuous", DT) for i in g.followers}
    hs = {i: Prefetch(views[i].signal, DT) for i in g.followers}
    # the messages published at the end of tick k - 1 (stamped t_k); before tick 0 all zeros
    out: dict[int, FloatArray] = {a: np.zeros(2 * n) for a in (g.leader, *g.followers)}
    err = np.empty(TICKS)
    pre_X = np.zeros((g.N, n))
    pre_x0 = np.zeros(n)
    for k in range(TICKS):
        x0 = leader.plant.measure().copy()
        X = np.array([steps[i].plant.measure().copy() for i in g.followers])
        err[k] = max(float(np.linalg.norm(X[j] - hs[i].at(k) - x0)) for j, i in enumerate(g.followers))
        pre_X, pre_x0 = X, x0
        new: dict[int, FloatArray] = {}
        for i in g.followers:
            ins = views[i].in_edges
            msgs = np.array([out[e.src] for e in ins])
            steps[i].tick(hs[i].at(k), msgs, np.ones(len(ins), dtype=np.bool_))
            new[i] = np.concatenate([steps[i].w, steps[i].v])
        leader.tick(u0.at(k))
        new[g.leader] = np.concatenate([leader.w, np.zeros(n)])
        out = new
    return Lockstep(leader, steps, err, pre_X, pre_x0)


@cache
def reference(name: str) -> SimResult:
    sc, gains = scenario_and_gains(name)
    return simulate(sc, gains, duration=TICKS * DT, dt=DT, variant="continuous")


def _close(a: FloatArray, b: FloatArray) -> float:
    """Max abs difference relative to max(1, scale)."""
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


@pytest.mark.parametrize("name", ["example1", "example2"])
def test_lockstep_observers_match_simulator(name: str) -> None:
    sc, _ = scenario_and_gains(name)
    ls, res = lockstep(name), reference(name)
    S = np.array([ls.followers[i].S[0] for i in sc.graph.followers])
    fin = res.final_state
    assert S.shape == fin["S"].shape == (sc.graph.N, 2 * sc.dynamics.n + 1)
    assert _close(S, fin["S"]) < TOL
    assert _close(ls.leader.w, fin["w0"]) < TOL
    EC = np.concatenate([ls.followers[i].EC for i in sc.graph.followers])
    assert np.array_equal(EC, fin["EC"])
    # non-trivial states: the observers moved away from their zero initial condition
    assert float(np.max(np.abs(fin["S"][:, : 2 * sc.dynamics.n]))) > 0.1
    assert float(np.max(np.abs(fin["w0"]))) > 0.1


@pytest.mark.parametrize("name", ["example1", "example2"])
def test_lockstep_tracking_error_series_matches_simulator(name: str) -> None:
    ls, res = lockstep(name), reference(name)
    assert res.err.shape == ls.err.shape == (TICKS,)
    assert float(np.max(np.abs(ls.err - res.err))) < TOL * max(1.0, float(np.max(res.err)))
    assert res.err[0] > 1.0  # random initial states: far from the formation at t = 0


def test_lockstep_linear_plants_match_simulator() -> None:
    sc, _ = scenario_and_gains("example1")
    ls, res = lockstep("example1"), reference("example1")
    X = np.array([ls.followers[i].plant.measure() for i in sc.graph.followers])
    assert X.shape == res.final_state["X"].shape == (6, 6)
    assert _close(X, res.final_state["X"]) < TOL
    assert _close(ls.leader.plant.measure(), res.final_state["x0"]) < TOL


def test_lockstep_unicycles_match_simulator_until_the_last_tick() -> None:
    # The hand states at t_{K-1} agree; together with the error series (which is computed from the
    # hand states at every t_k) this covers the unicycle plants tick by tick.
    ls, res = lockstep("example2"), reference("example2")
    sc, _ = scenario_and_gains("example2")
    X = np.array([ls.followers[i].plant.measure() for i in sc.graph.followers])
    assert _close(X, res.final_state["X"]) < TOL


def test_lockstep_unicycle_final_hand_states_match_simulator() -> None:
    sc, _ = scenario_and_gains("example2")
    ls, res = lockstep("example2"), reference("example2")
    X = np.array([ls.followers[i].plant.measure() for i in sc.graph.followers])
    assert _close(X, res.final_state["X"]) < TOL
    assert _close(ls.leader.plant.measure(), res.final_state["x0"]) < TOL


@pytest.mark.parametrize("name", ["example1", "example2"])
def test_the_state_an_agent_reports_is_its_state_now(name: str) -> None:
    """``.x`` (what the telemetry of t_k carries next to h(t_k)) is the plant's state after the last
    tick, as the simulator's: a unicycle's hand state used to be the one measured at the tick before
    (Example 2's networked error then read 1.3-1.45x its twin's)."""
    sc, _ = scenario_and_gains(name)
    ls, res = lockstep(name), reference(name)
    X = np.array([ls.followers[i].x for i in sc.graph.followers])
    assert _close(X, res.final_state["X"]) < TOL
    assert _close(ls.leader.x, res.final_state["x0"]) < TOL


# -- warm() --------------------------------------------------------------------------------------


def _drive(step: FollowerStep, h: Prefetch, k0: int, ticks: int) -> None:
    for k in range(k0, k0 + ticks):
        msgs = np.full((step.E, 2 * step.n), 0.1 * (k + 1))
        step.tick(h.at(k), msgs, np.ones(step.E, dtype=np.bool_))


def _snapshot(step: FollowerStep) -> list[FloatArray]:
    return [step.S.copy(), step.EC.copy(), step.plant.x.copy(), step.plant.q.copy(), step.stats.copy()]


@pytest.mark.parametrize("name", ["example1", "example2"])
def test_warm_on_a_fresh_step_changes_nothing(name: str) -> None:
    sc, gains = scenario_and_gains(name)
    view = local_view(sc, gains, 2)
    step = FollowerStep(view, "continuous", DT)
    before = _snapshot(step)
    assert before[0][0, 2 * step.n] == view.initial.c
    step.warm()
    after = _snapshot(step)
    for a, b in zip(before, after, strict=True):
        assert np.array_equal(a, b)
    # and it runs exactly like a step that was never warmed
    cold = FollowerStep(view, "continuous", DT)
    h = Prefetch(view.signal, DT)
    _drive(step, h, 0, 30)
    _drive(cold, h, 0, 30)
    for a, b in zip(_snapshot(step), _snapshot(cold), strict=True):
        assert np.array_equal(a, b)
    assert np.array_equal(step.U, cold.U)


@pytest.mark.parametrize("name", ["example1", "example2"])
def test_warm_of_a_compensating_step_that_hears_the_leader_leaves_no_trace(name: str) -> None:
    """warm() also runs the predictor and the lost-leader prediction once (so that no tick loads
    them); none of it shows: state, counters, rings and degraded mode are as before, and the step
    then runs exactly like one never warmed."""
    sc, gains = scenario_and_gains(name)
    view = local_view(sc, gains, 1)
    assert any(e.leader for e in view.in_edges)
    step = FollowerStep(view, "continuous", DT, "derivative")
    before = _snapshot(step)
    step.warm()
    for a, b in zip(before, _snapshot(step), strict=True):
        assert np.array_equal(a, b)
    assert (step.degraded_ticks, step.leader_lost, step.stale_edges, step.guard_rejects) == (0, False, 0, 0)
    cold = FollowerStep(view, "continuous", DT, "derivative")
    h = Prefetch(view.signal, DT)
    for st in (step, cold):
        for k in range(80):
            ts = np.full(st.E, k * DT)
            ts[st.eleader] = min(k, 20) * DT  # the leader's samples stop at t = 0.1 s: lost after 0.3 s
            st.tick(h.at(k), np.full((st.E, 2 * st.n), 0.1 * (min(k, 20) + 1)), np.ones(st.E, dtype=np.bool_), k, ts)
    for a, b in zip(_snapshot(step), _snapshot(cold), strict=True):
        assert np.array_equal(a, b)
    assert step.degraded_ticks == cold.degraded_ticks == 80 - 61


@pytest.mark.parametrize("name", ["example1", "example2"])
def test_warm_after_ticks_keeps_state(name: str) -> None:
    sc, gains = scenario_and_gains(name)
    view = local_view(sc, gains, 2)
    step = FollowerStep(view, "continuous", DT)
    _drive(step, Prefetch(view.signal, DT), 0, 5)
    before = _snapshot(step)
    assert not np.array_equal(before[0][0, : 2 * step.n], np.zeros(2 * step.n))
    step.warm()
    after = _snapshot(step)
    for a, b in zip(before[:4], after[:4], strict=True):
        assert np.array_equal(a, b)


def test_warm_after_ticks_keeps_stats() -> None:
    sc, gains = scenario_and_gains("example1")
    view = local_view(sc, gains, 2)
    step = FollowerStep(view, "continuous", DT)
    _drive(step, Prefetch(view.signal, DT), 0, 5)
    before = step.stats.copy()
    assert before.tolist() == [10, 2, 0]
    step.warm()
    assert step.stats.tolist() == before.tolist()


@pytest.mark.parametrize("name", ["example1", "example2"])
def test_rejoin_takes_the_plant_over_and_starts_the_observer_from_the_measurement(name: str) -> None:
    sc, gains = scenario_and_gains(name)
    view = local_view(sc, gains, 3)
    old = FollowerStep(view, "continuous", DT)
    h = Prefetch(view.signal, DT)
    _drive(old, h, 0, 40)
    saved = old.plant_state()
    new = FollowerStep(view, "continuous", DT)
    new.rejoin(saved, 25, h.at(65))
    # the plant ran 25 ticks uncontrolled from where the old process left it
    ref = FollowerStep(view, "continuous", DT)
    ref.plant.x, ref.plant.q = saved[: ref.n].copy(), saved[ref.n :].copy()
    for _ in range(25):
        ref.plant.advance(np.zeros(ref.p))
    ref.plant.measure()  # the unicycle's hand state follows from q
    assert np.array_equal(new.plant_state(), ref.plant_state())
    # w = v = C+ (y - C h): consistent with the own measurement, c as at the start
    C = new.P.Cm
    y = C @ new.plant.measure()
    assert np.allclose(C @ new.w, y - C @ h.at(65), atol=1e-12)
    assert np.array_equal(new.w, new.v) and new.c == view.initial.c
    with pytest.raises(ValueError, match="finite plant state"):
        new.rejoin(np.full(saved.size, np.nan), 1, h.at(0))


@pytest.mark.parametrize("comp", ["none", "derivative"])
def test_a_lost_leader_is_replaced_by_its_model(comp: str) -> None:
    """Follower 1 hears the leader (edge 0). A leader sample older than the timeout stands in as
    e^{A age} w_0 (v_0 = 0) instead of being used as is or left out; a fresh one ends it."""
    from scipy.linalg import expm

    sc, gains = scenario_and_gains("example1")
    view = local_view(sc, gains, 1)
    step = FollowerStep(view, "continuous", DT, comp, leader_timeout=0.2)
    e0 = int(np.flatnonzero(step.eleader)[0])
    h = Prefetch(view.signal, DT)
    msgs = np.zeros((step.E, 2 * step.n))
    w0 = np.linspace(1.0, 2.0, step.n)
    msgs[e0, : step.n] = w0
    have = np.ones(step.E, dtype=np.bool_)
    ts = np.zeros(step.E)
    step.tick(h.at(0), msgs, have, 0, ts)  # fresh
    assert not step.leader_lost and step.degraded_ticks == 0
    k = 50  # 0.25 s after the sample
    ts[:] = k * DT  # the other edges are fresh
    ts[e0] = 0.0
    step.tick(h.at(k), msgs, have, k, ts)
    assert step.leader_lost and step.degraded_ticks == 1
    assert np.allclose(step.emsg[e0, : step.n], expm(sc.dynamics.A * k * DT) @ w0, atol=1e-12)
    assert np.array_equal(step.emsg[e0, step.n :], np.zeros(step.n)) and step.ea[e0] == step.weights[e0]
    ts[e0] = (k + 1) * DT
    step.tick(h.at(k + 1), msgs, have, k + 1, ts)
    assert not step.leader_lost and step.degraded_ticks == 1


def test_plant_state_file_survives_its_process(tmp_path: Path) -> None:
    from tvf_mesh.agents.runtime import PlantStateFile

    f = PlantStateFile(tmp_path / "s" / "follower-3.state", 11)
    assert f.saved is None
    f.save(1234, 77, np.arange(11.0))
    del f  # the memory map goes away with the process; the page cache keeps the stores
    g = PlantStateFile(tmp_path / "s" / "follower-3.state", 11)
    assert g.saved is not None and g.saved[:2] == (1234, 77) and np.array_equal(g.saved[2], np.arange(11.0))
    # a file of another size, or one never saved into, is not taken over
    assert PlantStateFile(tmp_path / "s" / "follower-3.state", 12).saved is None
    assert PlantStateFile(tmp_path / "s" / "follower-3.state", 12).saved is None


def test_the_compiled_tick_stores_the_plant_state_it_reaches(tmp_path: Path) -> None:
    """The follower's tick writes the plant's state at t_{k+1} into the bound state file (the
    same format PlantStateFile.save writes), and nothing once the state is no longer finite."""
    from tvf_mesh.agents.runtime import PlantStateFile

    sc, gains = scenario_and_gains("example1")
    step = FollowerStep(local_view(sc, gains, 4), "continuous", DT, "derivative")
    path = tmp_path / "follower-4.state"
    f = PlantStateFile(path, step.plant_state().size)
    step.store_plant_state(f.head, f.vals, 1234, PlantStateFile.MAGIC)
    E, n = step.E, step.n
    msgs, have = np.full((E, 2 * n), 0.1), np.ones(E, dtype=np.bool_)
    for k in range(3):
        assert step.tick(np.zeros(n), msgs, have, k, np.full(E, k * DT))
    after = step.plant_state()
    g = PlantStateFile(path, after.size)
    assert g.saved is not None and g.saved[:2] == (1234, 3) and np.array_equal(g.saved[2], after)
    with pytest.raises(ValueError, match="store_plant_state"):
        step.store_plant_state(f.head, f.vals[:-1], 1, 2)


def test_follower_step_refuses_the_leader_view() -> None:
    sc, gains = scenario_and_gains("example1")
    with pytest.raises(ValueError, match="follower"):
        FollowerStep(local_view(sc, gains, 0), "continuous", DT)


# -- Prefetch ------------------------------------------------------------------------------------


def test_prefetch_matches_direct_evaluation_across_blocks() -> None:
    calls: list[tuple[float, int]] = []

    def fn(t: FloatArray) -> FloatArray:
        calls.append((float(t[0]), t.shape[0]))
        return np.stack([np.sin(3.0 * t) + t, t * t, np.exp(-t)], axis=1)

    dt = 0.0137
    pf = Prefetch(fn, dt, block=8)
    order = [*range(0, 21), 20, 17, 9, 8, 7, 3, 0, 15, 16, 40, 39]
    for k in order:
        want = fn(np.array([k * dt]))[0]
        calls.pop()  # the direct evaluation is not a block
        got = pf.at(k)
        assert got.shape == (3,)
        assert np.array_equal(got, want), k
    # blocks start at the first tick that missed the current one
    starts = [round(t0 / dt) for t0, _ in calls]
    assert starts == [0, 8, 16, 9, 8, 7, 3, 0, 15, 40, 39]
    assert all(size == 8 for _, size in calls)


def test_prefetch_of_a_shape_is_its_value_at_tick_times() -> None:
    sc, gains = scenario_and_gains("example1")
    view = local_view(sc, gains, 5)
    pf = Prefetch(view.signal, DT, block=8)
    ks = [0, 7, 8, 9, 23, 24, 5, 10_000, 9_999, 19_999, 20_000]  # 20_000 * 5 ms = 100 s: a segment start
    for k in ks:
        assert np.array_equal(pf.at(k), view.signal(np.array([k * DT]))[0]), k


# -- LinkBuffer ----------------------------------------------------------------------------------

PERIOD = 0.01


def msg(seq: int, t: float, sent_ns: int = 0, sender: int = 3, inc: int = 0) -> ObserverMsg:
    w = np.array([float(seq), t, 1.0])
    v = np.array([-float(seq), 2.0, 0.5])
    return ObserverMsg.of(sender=sender, seq=seq, t=t, sent_ns=sent_ns, w=w, v=v, inc=inc)


def test_link_restarted_sender_is_downtime_not_loss() -> None:
    """Sender 3 sends seq 0..99, is killed, and comes back 2 s later counting from 0 under a new
    incarnation: no sample is lost, delivery stays 1, the restart is counted."""
    lb = LinkBuffer(3, PERIOD)
    for seq in range(100):
        lb.offer(msg(seq, seq * PERIOD, inc=10), 0)
    for seq in range(50):
        lb.offer(msg(seq, 3.0 + seq * PERIOD, inc=20), 0)
    assert (lb.restarts, lb.lost, lb.received, lb.delivery()) == (1, 0, 150, 1.0)
    lb.offer(msg(52, 3.52, inc=20), 0)  # a real gap within the new incarnation is loss
    assert (lb.lost, lb.delivery()) == (2, 151 / 153)
    held = lb.select(3.52)
    assert held is not None and held.msg.inc == 20 and held.msg.seq == 52


def test_link_gap_counts_lost_and_late_arrivals_count_down() -> None:
    lb = LinkBuffer(3, PERIOD)
    assert lb.delivery() is None and lb.lost == 0
    for seq in (0, 1, 2, 5):
        lb.offer(msg(seq, seq * PERIOD), 0)
    assert (lb.received, lb.gaps, lb.lost, lb.reordered) == (4, 2, 2, 0)
    assert (lb.first_seq, lb.last_seq) == (0, 5)
    assert lb.delivery() == pytest.approx(4 / 6, abs=1e-15)
    lb.late()  # seq 3 turned up after 5
    assert (lb.lost, lb.reordered) == (1, 1)
    lb.late()  # and seq 4
    assert (lb.lost, lb.reordered) == (0, 2)
    lb.late()  # a replay of something never missing: lost does not go negative
    assert (lb.lost, lb.reordered) == (0, 3)
    assert lb.delivery() == pytest.approx(4 / 6, abs=1e-15)
    lb.offer(msg(6, 6 * PERIOD), 0)
    assert lb.delivery() == pytest.approx(5 / 7, abs=1e-15)
    assert lb.gaps == 2


def test_link_delivery_is_capped_at_one() -> None:
    lb = LinkBuffer(3, PERIOD)
    for seq in (4, 5, 5, 6):  # a duplicate counts as received
        lb.offer(msg(seq, seq * PERIOD), 0)
    assert lb.delivery() == 1.0
    assert lb.lost == 0


def test_link_select_publish_ahead_keeps_future_samples_pending() -> None:
    lb = LinkBuffer(3, PERIOD)
    # tick 0 at t = 0: the sample stamped t_1 = 0.01 (sent at the end of the sender's tick 0) is
    # already here but must not be used at tick 0
    lb.offer(msg(1, 0.01), 0)
    assert lb.select(0.0) is None
    assert lb.missing_ticks == 1
    assert len(lb.pending) == 1
    held = lb.select(0.01)
    assert held is not None and held.msg.seq == 1 and held.msg.t == 0.01
    assert lb.pending == []
    assert lb.missing_ticks == 1
    assert lb.age_steps == {0: 1}
    # newest not later than the tick is used, even when offered out of order
    lb.offer(msg(4, 0.04), 0)
    lb.offer(msg(3, 0.03), 0)
    lb.offer(msg(2, 0.02), 0)
    lb.offer(msg(5, 0.05), 0)
    held = lb.select(0.03)
    assert held is not None and held.msg.seq == 3
    assert [h.msg.seq for h in lb.pending] == [4, 5]
    # tolerance: a quarter period
    lb.offer(msg(6, 0.06 + 0.2 * PERIOD), 0)
    lb.offer(msg(7, 0.07 + 0.3 * PERIOD), 0)
    held = lb.select(0.06)
    assert held is not None and held.msg.seq == 6
    assert [h.msg.seq for h in lb.pending] == [7]
    held = lb.select(0.07)
    assert held is not None and held.msg.seq == 6  # 7 is still 0.3 periods in the future
    held = lb.select(0.08)
    assert held is not None and held.msg.seq == 7
    assert lb.pending == []
    # the selected sample's arrays are the message's
    assert np.array_equal(held.msg.w, [7.0, 0.07 + 0.3 * PERIOD, 1.0])
    assert np.array_equal(held.msg.v, [-7.0, 2.0, 0.5])


def test_link_ages_histogram_and_missing_ticks() -> None:
    lb = LinkBuffer(3, PERIOD)
    assert lb.select(0.0) is None
    assert lb.select(0.01) is None
    assert lb.missing_ticks == 2
    # a sample stamped t = 0.02, sent at 15 ms, received at 16.5 ms
    lb.offer(msg(0, 0.02, sent_ns=15_000_000), 16_500_000)
    for t in (0.02, 0.03, 0.05):  # used 0, 1 and 3 periods old
        held = lb.select(t)
        assert held is not None and held.msg.seq == 0 and held.rx_ns == 16_500_000
    assert lb.missing_ticks == 2
    assert lb.age_steps == {0: 1, 1: 1, 3: 1}
    assert list(lb.age_tick_ms) == pytest.approx([0.0, 10.0, 30.0], abs=1e-9)
    assert list(lb.age_rx_ms) == [1.5]
    s = lb.summary()
    assert s["age_steps"] == {"0": 1, "1": 1, "3": 1}
    tick = s["age_tick_ms"]
    assert isinstance(tick, dict)
    assert tick["p50"] == pytest.approx(10.0, abs=1e-9)
    assert tick["p99"] == pytest.approx(10.0 + 0.98 * 20.0, abs=1e-9)
    assert tick["max"] == pytest.approx(30.0, abs=1e-9)


def test_link_summary_fields() -> None:
    lb = LinkBuffer(4, PERIOD)
    empty = lb.summary()
    assert empty == {
        "src": 4, "received": 0, "lost": 0, "reordered": 0, "first_seq": None, "last_seq": None,
        "restarts": 0, "delivery": None, "missing_ticks": 0, "superseded": 0,
        "age_rx_ms": {"p50": None, "p99": None, "max": None},
        "age_tick_ms": {"p50": None, "p99": None, "max": None},
        "age_steps": {},
    }
    lb.select(0.0)  # nothing yet
    for seq, rx_ms in ((10, 1.0), (11, 2.0), (13, 4.0)):
        lb.offer(msg(seq, seq * PERIOD, sent_ns=seq * 10_000_000), seq * 10_000_000 + int(rx_ms * 1e6))
    lb.late()
    lb.select(0.13)
    lb.select(0.14)
    s = lb.summary()
    assert s["src"] == 4
    assert s["received"] == 3
    assert s["lost"] == 0
    assert s["reordered"] == 1
    assert s["first_seq"] == 10 and s["last_seq"] == 13
    assert s["delivery"] == pytest.approx(3 / 4, abs=1e-15)
    assert s["missing_ticks"] == 1
    rx = s["age_rx_ms"]
    assert isinstance(rx, dict)
    assert rx["p50"] == pytest.approx(2.0, abs=1e-9)
    assert rx["p99"] == pytest.approx(2.0 + 0.98 * 2.0, abs=1e-9)
    assert rx["max"] == pytest.approx(4.0, abs=1e-9)
    assert s["age_steps"] == {"0": 1, "1": 1}
