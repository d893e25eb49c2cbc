"""tvf_mesh.reports.netreport.measured_links: the digital twin's per-link delay and hold probability from
the receivers' final age histograms; link_gaps: the longest interval without a new sample per link,
from the receivers' telemetry (synthetic RunData)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tvf_mesh.reports.netreport import agent_stalls, common_stalls, link_gaps, measured_links, network_metrics
from tvf_mesh.runfile.recording import AgentSeries, RunData

PERIOD = 0.005


def link(src: int, age_steps: dict[str, int]) -> dict[str, Any]:
    return {"src": src, "received": sum(age_steps.values()), "lost": 0, "delivery": 1.0, "age_steps": age_steps}


def run_with(stats: dict[int, list[dict[str, Any]]]) -> RunData:
    return RunData(path=Path("synthetic.mcap"), manifest={}, agents={}, counts={}, stats=stats)


def final(links: dict[str, dict[str, Any]], **extra: Any) -> dict[str, Any]:
    return {"final": True, "seq": 9, "links": links, **extra}


def test_mode_is_the_delay_and_older_samples_the_hold_probability() -> None:
    run = run_with({
        2: [final({"1": link(1, {"0": 90, "1": 10})})],
        3: [final({"2": link(2, {"0": 10, "1": 90})})],
        4: [final({"0": link(0, {"1": 70, "2": 20, "4": 10}), "3": link(3, {"0": 100})})],
    })
    got = measured_links(run, PERIOD)
    assert got == (
        (0, 4, 1 * PERIOD, 0.3),
        (1, 2, 0.0, 0.1),
        (2, 3, 1 * PERIOD, 0.0),  # younger samples are not holds
        (3, 4, 0.0, 0.0),
    )
    assert got[1][3] == 10 / 100
    assert got[0][2] == PERIOD


def test_ties_go_to_the_smaller_delay() -> None:
    run = run_with({
        5: [final({"1": link(1, {"1": 50, "0": 50}), "2": link(2, {"3": 40, "2": 40, "5": 20})})],
    })
    assert measured_links(run, PERIOD) == (
        (1, 5, 0.0, 0.5),
        (2, 5, 2 * PERIOD, 0.6),
    )


def test_hold_probability_is_capped() -> None:
    hist = {str(k): 1 for k in range(200)}  # all tied: delay 0, 199/200 older
    run = run_with({1: [final({"0": link(0, hist)})]})
    assert measured_links(run, PERIOD) == ((0, 1, 0.0, 0.99),)


def test_measured_loss_is_replayed_at_least() -> None:
    """A link that lost 10 % of its samples (sequence gaps) but whose histogram shows 5 % of ticks
    on older samples is replayed with 10 %; with an exchange period (holds 0 by design) too."""
    lossy = {**link(1, {"0": 95, "1": 5}), "delivery": 0.9}
    assert measured_links(run_with({2: [final({"1": lossy})]}), PERIOD) == ((1, 2, 0.0, pytest.approx(0.1)),)
    grid = {**link(1, {"0": 50, "1": 50}), "delivery": 0.8}
    assert measured_links(run_with({2: [final({"1": grid})]}), PERIOD, 2 * PERIOD) == ((1, 2, 0.0, pytest.approx(0.2)),)
    # more holds than losses (late samples): the histogram's figure stands
    late = {**link(1, {"0": 70, "1": 30}), "delivery": 0.95}
    assert measured_links(run_with({2: [final({"1": late})]}), PERIOD) == ((1, 2, 0.0, pytest.approx(0.3)),)


def test_the_final_stats_message_is_used_and_empty_histograms_skipped() -> None:
    early = {"final": False, "seq": 1, "links": {"1": link(1, {"2": 5})}}
    last = final({"1": link(1, {"0": 8, "1": 2}), "3": link(3, {})})
    later_nonfinal = {"seq": 12, "links": {"1": link(1, {"4": 99})}}
    run = run_with({2: [early, last, later_nonfinal]})
    assert measured_links(run, PERIOD) == ((1, 2, 0.0, 0.2),)
    # without a final message the latest one counts
    run = run_with({2: [early, later_nonfinal]})
    assert measured_links(run, PERIOD) == ((1, 2, 4 * PERIOD, 0.0),)
    # agents without links (the leader) and no stats at all
    assert measured_links(run_with({0: [final({})], 1: [{"final": True}]}), PERIOD) == ()
    assert measured_links(run_with({}), PERIOD) == ()


def follower_series(aid: int, t: np.ndarray, src: list[int], tick_ms: np.ndarray, rx_ms: np.ndarray) -> AgentSeries:
    n = t.size
    z = np.zeros(n, dtype=np.int64)
    fields = {"src": np.tile(np.asarray(src, dtype=np.float64), (n, 1)), "age_tick_ms": tick_ms, "age_rx_ms": rx_ms}
    return AgentSeries(aid, "follower", t, z, z, z, fields)


def test_link_gap_is_the_longest_interval_between_new_samples() -> None:
    """Telemetry every 20 ms of a follower with two in-links: link 0 -> 4 silent from 10.0 to
    15.2 s (the sample in use ages, then one arrives 30 ms after it was sent), link 3 -> 4 fine
    but dead for the last 2 s, and a third column that never received anything."""
    t = np.round(np.arange(0.0, 20.0, 0.02), 6)
    tick = np.full((t.size, 3), np.nan)
    rx = np.full((t.size, 3), np.nan)
    tick[:, :2], rx[:, :2] = 5.0, 2.0  # the newest sample: 5 ms old at the tick, received 2 ms after it was sent
    cut = (t >= 10.0) & (t < 15.2)
    tick[cut, 0] = (t[cut] - 9.995) * 1e3  # held: the sample of 9.995 s
    tick[t >= 15.2, 0], rx[t >= 15.2, 0] = 30.0, 30.0  # after the cut: 30 ms old, 30 ms in flight
    dead = t >= 18.0
    tick[dead, 1] = (t[dead] - 17.995) * 1e3
    run = RunData(path=Path("synthetic.mcap"), manifest={}, agents={4: follower_series(4, t, [0, 3, 6], tick, rx)},
                  counts={})
    gaps = link_gaps(run)
    assert sorted(gaps) == [(0, 4), (3, 4)]  # the column without a sample has no gap
    g, start = gaps[(0, 4)]
    # last arrival before the cut: 9.995 + 2 ms; first after: 15.17 + 30 ms
    assert start == pytest.approx(9.997, abs=1e-9) and g == pytest.approx(15.2 - 9.997, abs=1e-9)
    g3, start3 = gaps[(3, 4)]  # to the end of the receiver's telemetry (19.98 s)
    assert start3 == pytest.approx(17.997, abs=1e-9) and g3 == pytest.approx(19.98 - 17.997, abs=1e-9)
    # the report carries them per link and overall
    stats = {4: [final({"0": link(0, {"1": 10}), "3": link(3, {"1": 10})})]}
    m = network_metrics(RunData(path=Path("synthetic.mcap"), manifest={}, agents=run.agents, counts={}, stats=stats))
    by_src = {ln["src"]: ln for ln in m["links"]}
    assert by_src[0]["link_gap_max_s"] == pytest.approx(5.203) and by_src[0]["link_gap_from_t"] == pytest.approx(9.997)
    assert by_src[3]["link_gap_max_s"] == pytest.approx(1.983)
    assert m["link_gap_max_s"] == pytest.approx(5.203)


def late_series(aid: int, t: np.ndarray, late_ms: np.ndarray) -> AgentSeries:
    n = t.size
    return AgentSeries(id=aid, role="leader" if aid == 0 else "follower", t=t, seq=np.arange(n),
                       log_time_ns=np.zeros(n, dtype=np.int64), publish_time_ns=np.zeros(n, dtype=np.int64),
                       fields={"late_ms": late_ms})


def stalled(t: np.ndarray, start: float, ms: float, phase: float) -> np.ndarray:
    """Telemetry lateness of an agent whose rows fall at t + phase, all stopped over [start, start + ms):
    each row due in the stall starts when it ends (caught up at once), the others on time (0.1 ms)."""
    late = np.full(t.size, 0.1)
    due = t + phase
    inside = (due >= start) & (due < start + ms / 1e3)
    late[inside] = (start + ms / 1e3 - due[inside]) * 1e3
    return late


def test_a_common_stall_is_where_every_agent_was_behind_at_once() -> None:
    """Three agents, telemetry every 20 ms at phases 0, 7 and 13 ms. All three stopped over
    [5.0, 5.15) s (a host pause): one common stall, found from the latest first late row (5.013)
    to the resume. Agent 2 alone stopped 300 ms at 8 s, agents 0 and 1 together 80 ms at 11 s:
    not common to all, not counted. A 30 ms pause of everyone at 14 s is under the 40 ms floor."""
    t = np.round(np.arange(0.0, 20.0, 0.02), 6)
    phases = {0: 0.0, 1: 0.007, 2: 0.013}
    agents = {}
    for aid, ph in phases.items():
        late = stalled(t, 5.0, 150.0, ph)
        late = np.maximum(late, stalled(t, 14.0, 30.0, ph))
        if aid == 2:
            late = np.maximum(late, stalled(t, 8.0, 300.0, ph))
        else:
            late = np.maximum(late, stalled(t, 11.0, 80.0, ph))
        agents[aid] = late_series(aid, t + ph, late)
    run = RunData(path=Path("synthetic.mcap"), manifest={}, agents=agents, counts={})
    stalls = common_stalls(run)
    assert len(stalls) == 1, stalls
    (s,) = stalls
    assert s["from_t"] == pytest.approx(5.013, abs=1e-9) and s["to_t"] == pytest.approx(5.15, abs=1e-9)
    assert s["ms"] == pytest.approx(137.0, abs=1e-6)
    # with a lower floor the 30 ms one counts too (it starts at agent 2's first row in it, 14.013)
    low = common_stalls(run, min_ms=10.0)
    assert [round(x["from_t"], 3) for x in low] == [5.013, 14.013] and low[1]["ms"] == pytest.approx(17.0, abs=1e-6)
    # a single agent has nothing to be common with; rows without late_ms are ignored
    assert common_stalls(RunData(path=Path("synthetic.mcap"), manifest={}, agents={0: agents[0]}, counts={})) == []
    # the report carries them
    m = network_metrics(RunData(path=Path("synthetic.mcap"), manifest={}, agents=agents, counts={},
                                stats={1: [final({})]}))
    assert m["common_stalls"] == stalls and m["common_stall_max_ms"] == pytest.approx(137.0, abs=1e-6)
    # every agent's own stalls of 50 ms or more, common or not: the 150 ms pause for all three, agent 2's
    # 300 ms, agents 0 and 1's 80 ms (from their first late row); the 30 ms pause is under the floor
    single = agent_stalls(run)
    got = sorted((int(x["id"]), round(x["from_t"], 3), round(x["ms"])) for x in single)
    assert got == [(0, 5.0, 150), (0, 11.0, 80), (1, 5.007, 143), (1, 11.007, 73), (2, 5.013, 137),
                   (2, 8.013, 287)], got
    assert m["agent_stall_count"] == 6 and m["agent_stall_max_ms"] == pytest.approx(287.0, abs=1e-6)
    assert [x["ms"] for x in m["agent_stalls"]] == sorted((x["ms"] for x in single), reverse=True)


def _periodic(t: float, late_max: float, misses: int, steal: float, busy: int, total: int, **tick: Any) -> dict[str, Any]:
    return {"t": t, "host": "h", "host_steal_ms": steal, "host_cpu": [busy, total],
            "tick": {"late_max_ms": late_max, "deadline_misses": misses, **tick}}


def test_agent_timing_host_busy_and_the_worst_window_from_periodic_statistics() -> None:
    from tvf_mesh.reports.netreport import agent_timing, host_busy, worst_window

    # two agents on one host, statistics every second; at t = 5 agent 1 is 40 ms late with 3 new
    # misses while the host lost 60 ms to steal: that window is the worst, and the host explains it
    a0 = [_periodic(float(t), 0.4, 0, 10.0 * t, 50 * t, 200 * t) for t in range(1, 9)]
    a1 = [_periodic(float(t), 40.0 if t == 5 else 0.5, 3 if t >= 5 else 0, 10.0 * t + (60.0 if t >= 5 else 0.0),
                    50 * t + (100 if t >= 5 else 0), 200 * t) for t in range(1, 9)]
    a1.append({**a1[-1], "final": True, "put_max_ms": 0.25, "stats_cpu_us": {"median": 180.0, "max": 900.0},
               "tick": {**a1[-1]["tick"], "cpu_p50_us": 120.0, "cpu_p99_us": 300.0, "cpu_max_us": 900.0}})
    run = run_with({0: a0, 1: a1})
    w = worst_window(run, [])
    assert w is not None
    assert (w["from_t"], w["to_t"]) == (4.0, 5.0)  # the second before the statistics sent at t = 5
    assert w["late_max_ms"] == 40.0 and w["deadline_misses"] == 3
    assert w["host_steal_ms"] == pytest.approx(70.0) and w["host_explains"] is True
    # the same lateness without steal or a common stall: the swarm's own
    for m in a1:
        m["host_steal_ms"] = 10.0 * float(m["t"])
    w = worst_window(run, [])
    assert w is not None and w["host_steal_ms"] == pytest.approx(10.0) and w["host_explains"] is False
    w = worst_window(run, [{"from_t": 4.5, "to_t": 4.6, "ms": 100.0}])
    assert w is not None and w["common_stall_ms"] == pytest.approx(100.0) and w["host_explains"] is True
    assert worst_window(run_with({})) is None
    assert w["host_busy_fraction"] is not None and w["host_busy_fraction"] < 0.97 and w["saturated"] is False
    # the same second on a host 99 % busy: saturated (the host does not explain it: no steal, no stall)
    sat = [{**m, "host_cpu": [m["host_cpu"][0] + (48 if m["t"] >= 5 else 0), m["host_cpu"][1]]} for m in a1]
    w = worst_window(run_with({1: sat}), [])
    assert w is not None and w["host_explains"] is False and w["saturated"] is True, w
    assert w["host_busy_fraction"] == pytest.approx(0.99), w
    # busy fraction: the host's rows from both agents (deduplicated by jiffies), 0.25 mean to t = 4
    hb = host_busy(run)["h"]
    assert 0.25 < hb["mean"] < 0.4 and hb["max_1s"] == pytest.approx(0.75)
    timing = agent_timing({0: {"final": True, "tick": a0[-1]["tick"]}, 1: a1[-1]})
    assert timing["1"] == {"tick_cpu_us": {"median": 120.0, "p99": 300.0, "max": 900.0}, "put_max_ms": 0.25,
                           "stats_cpu_us": {"median": 180.0, "max": 900.0},
                           "tick_lateness_max_ms": 0.5, "realtime": None, "zenoh_links": None,
                           "zenoh_threads": None, "cpus": None}
    assert timing["0"]["tick_cpu_us"] is None and timing["0"]["put_max_ms"] is None
    assert timing["0"]["stats_cpu_us"] is None
    # where the process could run, as its statistics say (--cpu: one CPU)
    assert agent_timing({1: {**a1[-1], "cpus": [1]}})["1"]["cpus"] == [1]


def test_a_saturated_host_is_named_and_the_report_says_what_helps(capsys: pytest.CaptureFixture[str]) -> None:
    from tvf_mesh.cli.reports import _print_network
    from tvf_mesh.reports.netreport import SATURATED_BUSY, host_busy, saturated_hosts

    # one agent's statistics on each of two hosts: "h" 95 % busy, "b" 60 %
    run = run_with({0: [_periodic(float(t), 0.4, 0, 0.0, 95 * t, 100 * t) for t in range(1, 6)],
                    1: [{**_periodic(float(t), 0.4, 0, 0.0, 60 * t, 100 * t), "host": "b"} for t in range(1, 6)]})
    busy = host_busy(run)
    assert busy["h"]["mean"] == pytest.approx(0.95) and busy["b"]["mean"] == pytest.approx(0.6)
    assert saturated_hosts(busy) == ["h"] and saturated_hosts({"x": {"mean": SATURATED_BUSY - 1e-9, "max_1s": 1.0}}) == []
    _print_network({"processes": 12, "host_busy": busy, "hosts_saturated": saturated_hosts(busy)})
    out = capsys.readouterr().out
    assert "WARNING: host h was saturated (95 % busy over the run, 12 processes)" in out
    assert "--per-process 2" in out and "host b" in out and "WARNING: host b" not in out


def test_the_hosts_speed_from_the_agents_probes_and_a_slow_worst_second(capsys: pytest.CaptureFixture[str]) -> None:
    from tvf_mesh.cli.reports import _print_network
    from tvf_mesh.reports.netreport import REFERENCE_LOOP_NS, SLOW_HOST_FACTOR, host_speed, worst_window

    # two agents, a probe each per second: 50 ns (a fast hour) but 260-300 ns over t = 5-6, where
    # agent 1 is 30 ms late on a host 60 % busy, no steal: the slow host is the cause, not saturation
    def agent(late_at: int | None, loops: dict[int, float]) -> list[dict[str, Any]]:
        return [{**_periodic(float(t), 30.0 if t == late_at else 0.4, 0, 10.0, 120 * t, 200 * t),
                 "host_loop_ns": loops.get(t, 50.0)} for t in range(1, 9)]

    run = run_with({0: agent(None, {5: 260.0, 6: 280.0}), 1: agent(5, {5: 300.0, 6: 290.0})})
    sp = host_speed(run)["h"]
    assert sp["loop_ns"] == pytest.approx(50.0) and sp["vs_reference"] == pytest.approx(50.0 / REFERENCE_LOOP_NS)
    assert sp["loop_ns_max_1s"] == pytest.approx(285.0)  # t = 6: the median of 280 and 290
    w = worst_window(run, [])
    assert w is not None and (w["from_t"], w["to_t"]) == (4.0, 5.0)
    assert w["host_loop_ns"] == pytest.approx(280.0) and w["slow_host"] is True  # the probes at t = 5: 260, 300
    assert w["host_explains"] is False and w["saturated"] is False
    _print_network({"processes": 8, "host_busy": {"h": {"mean": 0.6, "max_1s": 0.6}}, "host_speed": {"h": sp},
                    "worst_window": w})
    out = capsys.readouterr().out
    assert "speed: a plain loop 50 ns an iteration (0.50x the reference machine's 100; slowest second 285)" in out, out
    assert "cause: a slow host (a plain loop 2.8x the reference machine's time" in out, out
    # the same second at the usual speed: the swarm's own, and the line says the speed was normal
    fast = run_with({0: agent(None, {}), 1: agent(5, {})})
    w = worst_window(fast, [])
    assert w is not None and w["slow_host"] is False and w["host_loop_ns"] == pytest.approx(50.0)
    _print_network({"processes": 8, "worst_window": w})
    assert "cause: not the host (no steal, no common stall, CPUs to spare, speed normal)" in capsys.readouterr().out
    # just under the factor is not slow; statistics without probes (an older sender): no speed at all
    edge = run_with({1: agent(5, {5: SLOW_HOST_FACTOR * REFERENCE_LOOP_NS - 1.0})})
    assert worst_window(edge, [])["slow_host"] is False  # type: ignore[index]
    old = run_with({1: [{k: v for k, v in m.items() if k != "host_loop_ns"} for m in agent(5, {})]})
    assert host_speed(old) == {} and worst_window(old, [])["host_loop_ns"] is None  # type: ignore[index]


def test_the_start_up_second_is_reported_apart_from_the_runs_worst() -> None:
    from tvf_mesh.reports.netreport import worst_window

    # statistics at t = 0.4 cover the start-up (ticks up to 48 ms late, the host 100 % busy); the
    # run's own worst second is t = 5 (9 ms): the run's window must name t = 5, not the start-up
    rows = [_periodic(0.4, 48.0, 0, 0.0, 200, 200)] + [
        _periodic(float(t), 9.0 if t == 5 else 0.3, 0, 0.0, 200 + 60 * t, 200 + 200 * t) for t in range(1, 9)]
    run = run_with({1: rows})
    w, sw = worst_window(run, []), worst_window(run, [], startup=True)
    assert w is not None and (w["from_t"], w["to_t"], w["late_max_ms"]) == (4.0, 5.0, 9.0), w
    assert sw is not None and (sw["to_t"], sw["late_max_ms"]) == (0.4, 48.0), sw
    # a run of statistics sent before t = 1 only: its one window is both
    short = run_with({1: rows[:1]})
    assert worst_window(short, [])["late_max_ms"] == 48.0  # type: ignore[index]
    assert worst_window(run_with({1: rows[1:]}), [], startup=True) is None
