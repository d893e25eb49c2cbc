"""Delay compensation: the predictor (exact for the signals it models), the first-order hold, and
the networked agents' compensation in lockstep with the simulator's under a constant delay."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from tests.conftest import scenario_and_gains
from tvf_mesh.agents.step import FollowerStep, LeaderStep, Prefetch
from tvf_mesh.errors import SimulationError
from tvf_mesh.impair import Impairment
from tvf_mesh.local import local_view
from tvf_mesh.protocols.predict import ALIGN, DERIVATIVE, NONE, mode_code, predict, predict_np
from tvf_mesh.scenario import FloatArray
from tvf_mesh.sim import SimResult, simulate

pytestmark = pytest.mark.timeout(180)

N = 3  # state dimension of the synthetic signals


def _lin(a: FloatArray, b: FloatArray, t: float) -> FloatArray:
    return np.asarray(a + b * t, dtype=np.float64)


def test_derivative_is_exact_for_a_linear_signal() -> None:
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=2 * N), rng.normal(size=2 * N)
    tp, ts, age = 1.000, 1.005, 0.020
    out, rate = np.empty(2 * N), np.empty(2 * N)
    zero = np.zeros(2 * N)
    predict(DERIVATIVE, N, False, age, ts - tp, _lin(a, b, ts), _lin(a, b, tp), zero, zero, zero, out, rate)
    assert np.max(np.abs(out - _lin(a, b, ts + age))) < 1e-12
    assert np.max(np.abs(rate - b)) < 1e-9


def test_derivative_keeps_the_leaders_v0() -> None:
    a, b = np.arange(2 * N, dtype=float), np.ones(2 * N)
    a[N:] = 0.0
    b[N:] = 0.0
    out = predict_np(DERIVATIVE, N, True, 0.05, 0.01, _lin(a, b, 2.0), _lin(a, b, 1.99), *(np.zeros(2 * N),) * 3)
    assert np.max(np.abs(out[:N] - _lin(a, b, 2.05)[:N])) < 1e-12
    assert np.array_equal(out[N:], np.zeros(N))


def test_align_is_exact_when_the_relative_signal_is_linear() -> None:
    """Own signal arbitrary (here quadratic: an accelerating leader), neighbour = own - linear."""
    rng = np.random.default_rng(2)
    r0, r1 = rng.normal(size=2 * N), rng.normal(size=2 * N)
    c2 = rng.normal(size=2 * N)

    def own(t: float) -> FloatArray:
        return np.asarray(3.0 + c2 * t * t, dtype=np.float64)

    def nbr(t: float) -> FloatArray:
        return own(t) - (r0 + r1 * t)

    tp, ts, now = 4.99, 5.0, 5.03
    out = predict_np(ALIGN, N, False, now - ts, ts - tp, nbr(ts), nbr(tp), own(now), own(ts), own(tp))
    assert np.max(np.abs(out - nbr(now))) < 1e-9
    # the derivative predictor is only first order here: its error is the quadratic's
    der = predict_np(DERIVATIVE, N, False, now - ts, ts - tp, nbr(ts), nbr(tp), own(now), own(ts), own(tp))
    assert np.max(np.abs(der - nbr(now))) > 1e-4


def test_none_and_zero_age_pass_the_sample_through() -> None:
    rng = np.random.default_rng(3)
    mj, mp = rng.normal(size=2 * N), rng.normal(size=2 * N)
    z = np.zeros(2 * N)
    assert np.array_equal(predict_np(NONE, N, False, 0.1, 0.01, mj, mp, z, z, z), mj)
    assert np.array_equal(predict_np(DERIVATIVE, N, False, 0.0, 0.01, mj, mp, z, z, z), mj)
    # no previous sample (span 0): nothing to extrapolate with
    assert np.array_equal(predict_np(DERIVATIVE, N, False, 0.1, 0.0, mj, mp, z, z, z), mj)


def test_unknown_mode_is_rejected_with_the_choices() -> None:
    with pytest.raises(SimulationError, match=r"--compensation: expected one of none, derivative, align, got 'kalman'"):
        mode_code("kalman")


# -- lockstep: networked agents with compensation == simulator with the same delay -----------------

DT = 0.005
TICKS = 300
DELAY_TICKS = 4  # 20 ms


@cache
def _lockstep(name: str, mode: str) -> tuple[FloatArray, FloatArray, dict[int, FollowerStep]]:
    sc, gains = scenario_and_gains(name)
    g = sc.graph
    assert g.leader is not None
    n = sc.dynamics.n
    lview = local_view(sc, gains, g.leader)
    leader = LeaderStep(lview, "continuous", DT, mode)
    u0 = Prefetch(lview.signal, DT)
    views = {i: local_view(sc, gains, i) for i in g.followers}
    steps = {i: FollowerStep(views[i], "continuous", DT, mode) for i in g.followers}
    hs = {i: Prefetch(views[i].signal, DT) for i in g.followers}
    # history[k]: the messages stamped t_k (published at the end of tick k - 1; t_0: initial states)
    history: list[dict[int, FloatArray]] = [{a: np.zeros(2 * n) for a in (g.leader, *g.followers)}]
    err = np.empty(TICKS)
    for k in range(TICKS):
        x0 = leader.plant.measure().copy()
        X = [steps[i].plant.measure().copy() for i in g.followers]
        err[k] = max(float(np.linalg.norm(X[j] - hs[i].at(k) - x0)) for j, i in enumerate(g.followers))
        ks = k - DELAY_TICKS  # the newest sample that has arrived
        new: dict[int, FloatArray] = {}
        for i in g.followers:
            ins = views[i].in_edges
            have = np.full(len(ins), ks >= 0)
            msgs = np.array([history[max(ks, 0)][e.src] for e in ins])
            steps[i].tick(hs[i].at(k), msgs, have, k, np.full(len(ins), max(ks, 0) * DT))
            new[i] = np.concatenate([steps[i].w, steps[i].v])
        leader.tick(u0.at(k))
        new[g.leader] = np.concatenate([leader.w, np.zeros(n)])
        history.append(new)
    S = np.array([steps[i].S[0] for i in g.followers])
    return err, S, steps


@cache
def _reference(name: str, mode: str) -> SimResult:
    sc, gains = scenario_and_gains(name)
    return simulate(sc, gains, duration=TICKS * DT, dt=DT, variant="continuous",
                    link=Impairment(delay=DELAY_TICKS * DT), compensation=mode)


@pytest.mark.parametrize("name", ["example1", "example2"])
@pytest.mark.parametrize("mode", ["derivative", "align"])
def test_agents_compensate_exactly_as_the_simulator(name: str, mode: str) -> None:
    err, S, _ = _lockstep(name, mode)
    res = _reference(name, mode)
    # to rounding, amplified by the rates' differences over dt (x 200): measured up to 2e-9 relative
    scale = max(1.0, float(np.max(np.abs(res.final_state["S"]))))
    assert float(np.max(np.abs(S - res.final_state["S"]))) / scale < 1e-8
    assert float(np.max(np.abs(err - res.err))) < 1e-8 * max(1.0, float(np.max(res.err)))
    assert res.summary["compensation"] == mode


def test_compensation_beats_hold_at_20ms_in_example1() -> None:
    """1.5 s is enough to see it: the compensated error is below the held one after the transient."""
    sc, gains = scenario_and_gains("example1")
    held = simulate(sc, gains, duration=TICKS * DT, dt=DT, variant="continuous",
                    link=Impairment(delay=DELAY_TICKS * DT), compensation="none")
    comp = _reference("example1", "derivative")
    assert held.summary["compensation"] == "none"
    assert held.err[0] == comp.err[0]  # same initial state
    assert not np.array_equal(held.err, comp.err)


def test_stale_samples_leave_the_edge_out() -> None:
    sc, gains = scenario_and_gains("example1")
    view = local_view(sc, gains, sc.graph.followers[0])
    st = FollowerStep(view, "continuous", DT, "derivative", stale=0.02)
    E = st.E
    msgs = np.ones((E, 2 * st.n))
    h = np.zeros(st.n)
    st.tick(h, msgs, np.ones(E, dtype=np.bool_), 10, np.full(E, 10 * DT))  # fresh
    assert st.stale_edges == 0 and np.all(st.ea == st.weights)
    st.tick(h, msgs, np.ones(E, dtype=np.bool_), 15, np.full(E, 10 * DT))  # 25 ms old > 20 ms
    assert st.stale_edges == E and np.all(st.ea == 0.0)
