"""Metrics of a networked run (message accounting, link ages, scheduling) and its digital twin.

:func:`network_metrics` reads the agents' statistics and telemetry from a run file;
:func:`compare_sim` re-runs the simulator with the run's topology, gains, initial conditions and tick
rate, replaying each link as measured: the sample age a receiver used most often becomes the link's
constant delay (whole ticks), and the fraction of ticks that used an older sample becomes its
Bernoulli hold probability.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from tvf_mesh.errors import RecordingError
from tvf_mesh.recording import AgentSeries, RunData


def _final_stats(run: RunData) -> dict[int, dict[str, Any]]:
    out: dict[int, dict[str, Any]] = {}
    for aid, msgs in run.stats.items():
        finals = [m for m in msgs if m.get("final")]
        if finals or msgs:
            out[aid] = (finals or msgs)[-1]
    return out


def _pct(values: list[float] | np.ndarray, q: float) -> float | None:
    a = np.asarray(values, dtype=np.float64)
    a = a[np.isfinite(a)]
    return float(np.percentile(a, q)) if a.size else None


def _distinct(seq: np.ndarray) -> int:
    return int(np.unique(seq[seq >= 0]).size)


def _accounted(
    seqs: np.ndarray | None, incs: np.ndarray | None, sent_final: int, inc_final: object,
) -> tuple[int, int, int]:
    """(sent, recorded, incarnations) of one stream. Each incarnation of the sender counts its own
    sequence from 0: sent is its highest recorded seq + 1, or the count in the sender's final stats
    for the incarnation that sent them (a killed incarnation never reports its count)."""
    if seqs is None or np.asarray(seqs).size == 0:
        return sent_final, 0, 0
    s_arr = np.asarray(seqs, dtype=np.float64)
    i_arr = np.zeros_like(s_arr) if incs is None else np.nan_to_num(np.asarray(incs, dtype=np.float64))
    sent = got = 0
    groups = np.unique(i_arr)
    for inc in groups:
        sel = s_arr[i_arr == inc]
        n = int(np.nanmax(sel)) + 1
        if groups.size == 1 or (isinstance(inc_final, int | float) and float(inc_final) == float(inc)):
            n = max(n, sent_final)
        sent += n
        got += _distinct(sel.astype(np.int64))
    return sent, got, int(groups.size)


def link_gaps(run: RunData) -> dict[tuple[int, int], tuple[float, float]]:
    """(src, dst) -> (longest interval without a new sample, swarm time it began), per link, from
    the receivers' telemetry.

    Each telemetry row holds, per in-link, the age of the sample in use (tick - sample time) and
    its receive - send age; a new sample's arrival is its sample time plus the latter (within a
    tick of the true swarm time: samples are stamped one period ahead; a constant clock offset
    cancels). The gap is the longest interval between successive arrivals, or from the last one to
    the receiver's last row (a link that never came back). Resolution: one telemetry period (a
    row every 20 ms by default). A hole in the recorded telemetry (a recorder down) is
    indistinguishable from a link gap and counts as one."""
    out: dict[tuple[int, int], tuple[float, float]] = {}
    for dst, series in run.agents.items():
        src, tick, rx = series.get("src"), series.get("age_tick_ms"), series.get("age_rx_ms")
        if series.role != "follower" or src is None or tick is None or rx is None or not len(series):
            continue
        if not (src.ndim == tick.ndim == rx.ndim == 2 and src.shape == tick.shape == rx.shape):
            continue
        t_end = float(np.nanmax(series.t))
        for e in range(src.shape[1]):
            ids = src[np.isfinite(src[:, e]), e]
            u = series.t - tick[:, e] / 1e3  # sample time in use
            ok = np.isfinite(u) & np.isfinite(rx[:, e])
            if ids.size == 0 or not ok.any():
                continue
            u_ok = u[ok]
            new = np.concatenate(([True], np.abs(np.diff(u_ok)) > 1e-9))
            arrivals = np.sort((u_ok + rx[ok, e] / 1e3)[new])
            ends = np.append(arrivals, max(t_end, float(arrivals[-1])))
            d = np.diff(ends)
            if d.size == 0:
                continue
            k = int(np.argmax(d))
            out[(int(ids[0]), int(dst))] = (float(d[k]), float(ends[k]))
    return out


# A stall is counted when every agent's interval behind its tick grid overlaps for at least this long.
# Telemetry (one row every 20 ms by default) starts an agent's interval at its first late row, so a
# stall shows up to one telemetry period short: a pause of 60 ms or more is counted whatever the
# agents' phases (a 75 ms one already lifts Example 1's error to its 0.6 bound, docs/benchmarks.md).
COMMON_STALL_MIN_MS = 40.0


def _behind(series: AgentSeries) -> list[tuple[float, float]]:
    """Merged swarm-time intervals [t, t + late] over one agent's telemetry rows with late >= 5 ms."""
    lt = np.asarray(series["late_ms"], dtype=np.float64).reshape(-1)
    t = np.asarray(series.t, dtype=np.float64)
    sel = np.isfinite(lt) & np.isfinite(t) & (lt >= 5.0)
    out: list[tuple[float, float]] = []
    for a, b in sorted(zip(t[sel], t[sel] + lt[sel] / 1e3, strict=True)):
        if out and a <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], float(b)))
        else:
            out.append((float(a), float(b)))
    return out


def common_stalls(run: RunData, min_ms: float = COMMON_STALL_MIN_MS) -> list[dict[str, float]]:
    """Intervals (swarm time) in which every agent, the leader included, was behind its tick grid at
    once for at least ``min_ms``: what a pause of the whole host does (every process stopped, the
    ticks caught up afterwards). A stall of the swarm's own (one slow process) is not common to all.
    Each: ``from_t``, ``to_t``, ``ms``."""
    per = [_behind(s) for s in run.agents.values() if s.get("late_ms") is not None and len(s)]
    if len(per) < 2:
        return []
    common = per[0]
    for other in per[1:]:
        both: list[tuple[float, float]] = []
        i = j = 0
        while i < len(common) and j < len(other):
            a, b = max(common[i][0], other[j][0]), min(common[i][1], other[j][1])
            if a < b:
                both.append((a, b))
            if common[i][1] < other[j][1]:
                i += 1
            else:
                j += 1
        common = both
    return [{"from_t": a, "to_t": b, "ms": (b - a) * 1e3} for a, b in common if (b - a) * 1e3 >= min_ms]


def network_metrics(run: RunData) -> dict[str, Any]:
    """Accounting and timing figures of a networked run (see the issue's list of JSON fields)."""
    finals = _final_stats(run)
    members = sorted(set(run.agents) | set(run.stats) | set(run.observers))
    if not members:
        raise RecordingError(f"run file {run.path}: expected messages of at least one agent, found none")
    procs = {(str(s.get("host")), int(s.get("pid", -1))) for s in finals.values() if s.get("pid") is not None}
    rec = run.manifest.get("recorder") or {}
    if rec.get("pid") is not None:
        procs.add((str(rec.get("host")), int(rec["pid"])))
    # delivery per link, from the receivers' final counters
    links: list[dict[str, Any]] = []
    for dst, st in finals.items():
        for ln in (st.get("links") or {}).values():
            links.append({"dst": dst, **{k: v for k, v in ln.items() if k != "age_steps"}})
    gaps = link_gaps(run)
    for ln in links:
        g = gaps.get((int(ln.get("src", -1)), int(ln["dst"])))
        ln["link_gap_max_s"], ln["link_gap_from_t"] = (g[0], g[1]) if g is not None else (None, None)
    deliveries = [float(ln["delivery"]) for ln in links if ln.get("delivery") is not None]
    # recorded / sent, per agent and stream, by sequence numbers
    sent_total = 0
    recorded_total = 0
    per_agent: dict[str, Any] = {}
    for aid in members:
        st = finals.get(aid, {})
        sent = dict(st.get("sent") or {})
        if st.get("final"):
            sent["stats"] = int(sent.get("stats", 0)) + 1  # the final message counts itself
        obs = run.observers.get(aid)
        tel = run.agents.get(aid)
        stl = run.stats.get(aid, [])
        streams = {  # (seq, incarnation) per recorded message
            "obs": (obs.fields.get("seq"), obs.fields.get("inc")) if obs is not None else (None, None),
            "tel": (tel.seq, tel.get("inc")) if tel is not None else (None, None),
            "stats": (np.array([m.get("seq", -1) for m in stl], dtype=np.float64),
                      np.array([m.get("inc", 0) for m in stl], dtype=np.float64)),
        }
        row: dict[str, Any] = {}
        for kind, (seqs, incs) in streams.items():
            n_sent, got, n_inc = _accounted(seqs, incs, int(sent.get(kind, 0)), st.get("inc"))
            sent_total += n_sent
            recorded_total += got
            row[kind] = {"sent": n_sent, "recorded": got, "incarnations": n_inc}
        per_agent[str(aid)] = row
    # ages of the data used at each tick (followers' telemetry), pooled over links
    age_rx: list[np.ndarray] = []
    age_tick: list[np.ndarray] = []
    for series in run.agents.values():
        if series.role != "follower":
            continue
        for name, acc in (("age_rx_ms", age_rx), ("age_tick_ms", age_tick)):
            a = series.get(name)
            if a is not None:
                acc.append(a.ravel())
    rx = np.concatenate(age_rx) if age_rx else np.zeros(0)
    tk = np.concatenate(age_tick) if age_tick else np.zeros(0)
    obs_age: list[np.ndarray] = [
        (o.log_time_ns - o.publish_time_ns) / 1e6 for o in run.observers.values() if len(o)
    ]
    rec_age = np.concatenate(obs_age) if obs_age else np.zeros(0)
    # each sender's clock against the recorder's: receive - send = delay - offset, so the smallest
    # value is the offset's best estimate (too small by the minimum one-way delay, ~0.1 ms on loopback)
    clock = {str(a): float(-np.min((o.log_time_ns - o.publish_time_ns) / 1e6))
             for a, o in sorted(run.observers.items()) if len(o)}
    ticks = sum(int(s.get("tick", {}).get("ticks", 0)) for s in finals.values())
    misses = sum(int(s.get("tick", {}).get("deadline_misses", 0)) for s in finals.values())
    jit = [float(s["tick"]["jitter_p99_ms"]) for s in finals.values() if isinstance(s.get("tick"), dict)]
    late = [float(s["tick"]["late_p99_ms"]) for s in finals.values() if isinstance(s.get("tick"), dict)]
    rejected: dict[str, int] = {}
    for s in finals.values():
        for k, v in (s.get("rejected") or {}).items():
            rejected[k] = rejected.get(k, 0) + int(v)
    stalls = common_stalls(run)
    return {
        "processes": len(procs),
        "agents_with_final_stats": sorted(a for a, s in finals.items() if s.get("final")),
        "observer_delivery_min": min(deliveries) if deliveries else None,
        "recorded_fraction": recorded_total / sent_total if sent_total else None,
        "messages_sent": sent_total,
        "messages_recorded": recorded_total,
        "link_age_ms": {"median": _pct(rx, 50), "p99": _pct(rx, 99), "max": _pct(rx, 100)},
        "sample_age_at_tick_ms": {"median": _pct(tk, 50), "p99": _pct(tk, 99), "max": _pct(tk, 100)},
        "recorder_age_ms": {"median": _pct(rec_age, 50), "p99": _pct(rec_age, 99)},
        "link_gap_max_s": max(g for g, _ in gaps.values()) if gaps else None,
        "clock_offset_ms": clock,
        "clock_offset_spread_ms": (max(clock.values()) - min(clock.values())) if clock else None,
        "tick_jitter_p99_ms": max(jit) if jit else None,
        "tick_lateness_p99_ms": max(late) if late else None,
        "deadline_miss_fraction": misses / ticks if ticks else None,
        "common_stalls": stalls,
        "common_stall_max_ms": max((x["ms"] for x in stalls), default=0.0),
        "ticks": ticks,
        "deadline_misses": misses,
        "rejected": rejected,
        "links": links,
        "accounting": per_agent,
    }


def measured_links(
    run: RunData, period: float, exchange_period: float = 0.0,
) -> tuple[tuple[int, int, float, float], ...]:
    """(src, dst, delay s, hold probability) per link from the receivers' age histograms.

    Every tick: the most frequent age is the delay, older ones are holds. With an exchange period
    of m ticks the ages cycle through d .. d + m - 1 by design: the delay is then the youngest age
    seen at a grid share of the ticks, and the grid itself is replayed by the simulator."""
    m = max(1, int(round(exchange_period / period))) if exchange_period > 0 else 1
    out: list[tuple[int, int, float, float]] = []
    for dst, st in _final_stats(run).items():
        for ln in (st.get("links") or {}).values():
            hist = {int(k): int(v) for k, v in (ln.get("age_steps") or {}).items()}
            total = sum(hist.values())
            if total == 0:
                continue
            if m == 1:
                d = max(hist, key=lambda k: (hist[k], -k))
                older = sum(v for k, v in hist.items() if k > d)
                hold = min(0.99, older / total)
            else:
                d = min(k for k, v in hist.items() if v >= 0.5 * total / m)
                hold = 0.0
            out.append((int(ln["src"]), int(dst), d * period, hold))
    return tuple(sorted(out))


def compare_sim(run: RunData, measured: dict[str, Any] | None = None) -> dict[str, Any]:
    """Simulate the run's configuration with its measured links; both errors and their ratio."""
    from tvf_mesh.design import gains_from_json
    from tvf_mesh.impair import Impairment
    from tvf_mesh.protocols.predict import DEFAULT_STALE
    from tvf_mesh.report import run_metrics
    from tvf_mesh.sim import simulate
    from tvf_mesh.topology import parse_scenario

    man = run.manifest
    scen = man.get("scenario") or {}
    if not isinstance(scen, dict) or "toml" not in scen:
        raise RecordingError(f"run file {run.path}: manifest.scenario.toml: expected the topology text, found none")
    sc = parse_scenario(str(scen["toml"]), str(scen.get("path", "manifest")))
    gains = gains_from_json(man.get("gains"), f"run file {run.path}: manifest.gains")
    settings = man.get("settings") or {}
    rate = float(settings.get("rate", 200.0))
    dt = 1.0 / rate
    m = measured if measured is not None else run_metrics(run)
    leader = run.agents.get(run.leader) if run.leader is not None else None
    t_end = float(np.nanmax(leader.t)) if leader is not None and len(leader) else float(m.get("t_end", 0.0))
    if not (math.isfinite(t_end) and t_end > dt):
        raise RecordingError(f"run file {run.path}: expected telemetry spanning more than one tick, got t_end {t_end}")
    imp = settings.get("impairment") or {}
    xp = float(imp.get("exchange_period", 0.0)) if isinstance(imp, dict) else 0.0
    comp = str(settings.get("compensation", "none"))
    stale = float(settings.get("stale", DEFAULT_STALE))
    links = measured_links(run, dt, xp)
    duration = round(t_end / dt) * dt + dt
    res = simulate(sc, gains, duration=duration, dt=dt, variant=settings.get("variant"),
                   link=Impairment(per_edge=links, exchange_period=xp), compensation=comp, stale=stale)
    sim_last = res.summary.get("tracking_error_max_last_10s")
    net_last = m.get("tracking_error_max_last_10s")
    ratio = (float(net_last) / float(sim_last)) if net_last is not None and sim_last else None
    return {
        "sim_tracking_error_max_last_10s": sim_last,
        "sim_tracking_error_final": res.summary.get("tracking_error_final"),
        "sim_segments": res.summary.get("segments"),
        "sim_c_bounded": res.summary.get("c_bounded"),
        "ratio_to_sim": ratio,
        "sim_settings": {"dt": dt, "duration": duration, "variant": settings.get("variant"),
                         "compensation": comp, "exchange_period": xp, "links": [list(x) for x in links]},
    }


__all__ = ["compare_sim", "link_gaps", "measured_links", "network_metrics"]
