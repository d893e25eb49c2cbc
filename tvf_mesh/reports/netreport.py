"""Metrics of a networked run (message accounting, link ages, scheduling) and its digital twin.

:func:`network_metrics` reads the agents' statistics and telemetry from a run file;
:func:`compare_sim` re-runs the simulator with the run's topology, gains, initial conditions and tick
rate, replaying each link as measured: the sample age a receiver used most often becomes the link's
constant delay (whole ticks), and the fraction of ticks that used an older sample (at least the
link's measured loss, 1 - delivery) becomes its Bernoulli hold probability.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from tvf_mesh.errors import RecordingError, SimulationDiverged
from tvf_mesh.runfile.recording import AgentSeries, RunData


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


AGENT_STALL_MIN_MS = 50.0
AGENT_STALLS_LISTED = 20


def agent_stalls(run: RunData, min_ms: float = AGENT_STALL_MIN_MS) -> list[dict[str, float]]:
    """Intervals (swarm time) in which one agent was behind its tick grid for at least ``min_ms``,
    whether or not the others were: a process not scheduled (a host stall) or a slow tick of its own.
    A follower stopped 160 ms lifts Example 1's error from 0.24 to 0.78 for ~0.5 s. Each: ``id``,
    ``from_t``, ``to_t``, ``ms``; ordered by ``from_t``."""
    out: list[dict[str, float]] = []
    for aid, s in run.agents.items():
        if s.get("late_ms") is None or not len(s):
            continue
        out += [{"id": float(aid), "from_t": a, "to_t": b, "ms": (b - a) * 1e3}
                for a, b in _behind(s) if (b - a) * 1e3 >= min_ms]
    return sorted(out, key=lambda x: x["from_t"])


# steal is counted in 10 ms jiffies: more than two of them in a second is the hypervisor's doing
STEAL_EXPLAINS_MS = 20.0


def agent_timing(finals: dict[int, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per agent (ids as strings, the leader included), from its final statistics: the tick's own
    CPU time (thread CPU over the tick: drain, decode, compensation, protocol step, plant, publish,
    telemetry), its longest publisher put, the CPU its 1 Hz statistics took on the tick thread
    (``stats_cpu_us``: median of the last minute's and the worst; at the tick's priority, long ones
    delay other agents' ticks), its largest lateness and whether its tick ran at
    SCHED_FIFO (``realtime``: a container or user without the privilege or a real-time budget
    ticks at the normal policy, and the report says so) and the CPUs its process could run on
    (``cpus``: one with ``tvf swarm --cpus spread``). None where a sender did not measure it (an
    older version)."""
    out: dict[str, dict[str, Any]] = {}
    for aid, st in sorted(finals.items()):
        tick: dict[str, Any] = st["tick"] if isinstance(st.get("tick"), dict) else {}
        cpu = None
        if tick.get("cpu_p50_us") is not None:
            cpu = {"median": float(tick["cpu_p50_us"]), "p99": float(tick["cpu_p99_us"]),
                   "max": float(tick.get("cpu_max_us", float("nan")))}
        put = st.get("put_max_ms")
        stats_cpu = st.get("stats_cpu_us")
        late = tick.get("late_max_ms")
        rt = st.get("realtime")
        links = st.get("zenoh_links")
        threads = st.get("zenoh_threads")
        cpus = st.get("cpus")
        out[str(aid)] = {"tick_cpu_us": cpu, "put_max_ms": None if put is None else float(put),
                         "stats_cpu_us": ({"median": float(stats_cpu["median"]), "max": float(stats_cpu["max"])}
                                          if isinstance(stats_cpu, dict) else None),
                         "tick_lateness_max_ms": None if late is None else float(late),
                         "realtime": None if rt is None else bool(rt),
                         "zenoh_links": links if isinstance(links, dict) else None,
                         "zenoh_threads": threads if isinstance(threads, dict) else None,
                         "cpus": [int(c) for c in cpus] if isinstance(cpus, list) else None}
    return out


def data_plane(timing: dict[str, dict[str, Any]]) -> dict[str, Any] | None:
    """What carried the run, from every agent's links at its end (``zenoh_links``): links per
    protocol and reliability summed over agents, and which agents had no best-effort link (their
    observer outputs then travelled on a reliable one: over TCP a lost packet holds later samples).
    None when no agent reported its links (an older version)."""
    reported = {a: t["zenoh_links"] for a, t in timing.items() if t.get("zenoh_links") is not None}
    if not reported:
        return None
    total: dict[str, dict[str, int]] = {}
    without: list[str] = []
    for aid, links in sorted(reported.items()):
        best_effort = 0
        for proto, kinds in links.items():
            by_kind = total.setdefault(proto, {})
            for kind, n in kinds.items():
                by_kind[kind] = by_kind.get(kind, 0) + int(n)
            best_effort += int(kinds.get("best_effort", 0))
        if not best_effort:
            without.append(aid)
    # the most runtime threads of each kind in one agent (its network's threads: {"app": 1} when
    # Zenoh's runtimes were handed to one, transport.ONE_THREAD_RUNTIME)
    threads: dict[str, int] = {}
    for t in timing.values():
        for pool, n in (t.get("zenoh_threads") or {}).items():
            threads[pool] = max(threads.get(pool, 0), int(n))
    return {"links": total, "agents_without_best_effort_link": without, "agents_reported": len(reported),
            "zenoh_threads_max": threads}


def _host_cpu(run: RunData) -> dict[str, list[tuple[float, int, int]]]:
    """Per host: (swarm time, busy jiffies, total jiffies) of every statistics message that has them."""
    per: dict[str, dict[int, tuple[float, int, int]]] = {}
    for msgs in run.stats.values():
        for m in msgs:
            hc, t = m.get("host_cpu"), m.get("t")
            if isinstance(hc, list) and len(hc) == 2 and isinstance(t, int | float) and math.isfinite(t):
                per.setdefault(str(m.get("host")), {})[int(hc[1])] = (float(t), int(hc[0]), int(hc[1]))
    return {h: sorted(v.values(), key=lambda r: r[2]) for h, v in per.items()}


# A host at least this busy over the run is saturated: its ticks and the recorder wait for the CPU.
# (Example 2's twelve processes at 200 Hz on this project's two cores: 0.92-0.96, c unbounded in
# most runs, the recorder seconds behind; with two followers per process 0.65-0.69 and matching
# its twin.)
SATURATED_BUSY = 0.9
# A worst second whose host was at least this busy was saturated: every process on it, the run's
# own included, waited for a CPU in it (worst_window's ``saturated``).
SATURATED_WINDOW_BUSY = 0.97


def saturated_hosts(busy: dict[str, dict[str, float]]) -> list[str]:
    """The hosts whose CPUs were at least SATURATED_BUSY busy over the run (host_busy's ``mean``)."""
    return sorted(h for h, b in busy.items() if b["mean"] >= SATURATED_BUSY)


def host_busy(run: RunData) -> dict[str, dict[str, float]]:
    """Per host, the fraction of all its CPUs busy (/proc/stat: not idle, not iowait) over the run
    (``mean``) and in its busiest 1-second stretch between two statistics (``max_1s``), from the
    agents' statistics: how close the swarm brought its host to saturation."""
    out: dict[str, dict[str, float]] = {}
    for host, rows in _host_cpu(run).items():
        if len(rows) < 2 or rows[-1][2] <= rows[0][2]:
            continue
        mean = (rows[-1][1] - rows[0][1]) / (rows[-1][2] - rows[0][2])
        worst = 0.0
        j = 0
        for i in range(1, len(rows)):
            while j < i and rows[i][0] - rows[j + 1][0] >= 1.0:  # the shortest stretch of >= 1 s
                j += 1
            dt = rows[i][2] - rows[j][2]
            if rows[i][0] - rows[j][0] >= 0.9 and dt > 0:
                worst = max(worst, (rows[i][1] - rows[j][1]) / dt)
        out[host] = {"mean": mean, "max_1s": worst}
    return out


# The host-speed probe's time (agents' statistics, runtime.host_loop_ns) on this project's 2-core VM
# on a normal day: 20 M iterations in 2 s. A host at SLOW_HOST_FACTOR times that or more is slow: its
# CPUs run everything that much slower (a tick's CPU included), with no steal to show for it.
REFERENCE_LOOP_NS = 100.0
SLOW_HOST_FACTOR = 1.5


def _host_loops(run: RunData) -> dict[str, dict[int, list[float]]]:
    """Per host and second of swarm time: the host-speed probes of every agent's statistics in it."""
    per: dict[str, dict[int, list[float]]] = {}
    for msgs in run.stats.values():
        for m in msgs:
            ns, t = m.get("host_loop_ns"), m.get("t")
            if (isinstance(ns, int | float) and math.isfinite(ns) and ns > 0 and isinstance(t, int | float)
                    and math.isfinite(t)):
                per.setdefault(str(m.get("host")), {}).setdefault(int(math.floor(t)), []).append(float(ns))
    return per


def host_speed(run: RunData) -> dict[str, dict[str, float]]:
    """Per host, its speed over the run from the agents' probes (ns per iteration of a plain loop):
    ``loop_ns``, the median of all of them; ``loop_ns_max_1s``, the slowest second's (the median of
    that second's probes, so one preempted or interrupted probe does not make a second); and
    ``vs_reference``, loop_ns / REFERENCE_LOOP_NS (> 1: slower than this project's VM on a normal
    day; the run's CPU figures move with it, though not only with it)."""
    out: dict[str, dict[str, float]] = {}
    for host, secs in _host_loops(run).items():
        every = [x for v in secs.values() for x in v]
        mid = float(np.median(every))
        out[host] = {"loop_ns": mid, "loop_ns_max_1s": max(float(np.median(v)) for v in secs.values()),
                     "vs_reference": mid / REFERENCE_LOOP_NS}
    return out


def worst_window(run: RunData, stalls: list[dict[str, float]] | None = None, *,
                 startup: bool = False) -> dict[str, Any] | None:
    """The run's worst 1-second window of swarm time, by the largest tick lateness of any agent (then
    by deadline misses), with what else happened in it: misses, the hosts' steal time, a common stall
    (every agent behind at once), the host's busy fraction (``saturated`` at SATURATED_WINDOW_BUSY)
    and the recorder's lag. So a bad number can be told at once to come from the host (steal, a
    pause of every process), from a host with no CPU to spare (``saturated``), from a slow one
    (``slow_host``: the agents' host-speed probes in it at SLOW_HOST_FACTOR times the reference's or
    more, ``host_loop_ns`` their median), or from the swarm itself. From the agents' per-second
    statistics (each covers the last second's ticks); None without them.

    The run's worst second is chosen among the statistics sent from t = 1 s on (their ticks all
    after t = 0); the start-up's (eight processes starting on two cores: its second was the worst
    of nearly every run, 100 % busy, and hid the run's own) is the one with ``startup``."""
    win: dict[int, dict[str, float]] = {}
    for msgs in run.stats.values():
        prev_miss: int | None = None
        prev_steal: float | None = None
        for m in sorted((x for x in msgs if not x.get("final")), key=lambda x: float(x.get("t") or 0.0)):
            t, tick = m.get("t"), m.get("tick")
            if not isinstance(t, int | float) or not math.isfinite(t) or not isinstance(tick, dict):
                continue
            w = win.setdefault(int(math.floor(t)), {"late": 0.0, "misses": 0.0, "steal": 0.0, "lo": t, "hi": t})
            w["lo"], w["hi"] = min(w["lo"], t), max(w["hi"], t)
            w["late"] = max(w["late"], float(tick.get("late_max_ms") or 0.0))
            miss = int(tick.get("deadline_misses") or 0)
            if prev_miss is not None:
                w["misses"] += max(0, miss - prev_miss)
            prev_miss = miss
            steal = m.get("host_steal_ms")
            if isinstance(steal, int | float):
                if prev_steal is not None:
                    w["steal"] = max(w["steal"], float(steal) - prev_steal)
                prev_steal = float(steal)
    keys = [i for i in win if i < 1] if startup else ([i for i in win if i >= 1] or list(win))
    if not keys:
        return None
    k = max(keys, key=lambda i: (win[i]["late"], win[i]["misses"]))
    w = win[k]
    # each agent's statistics cover the second before they were sent, on its own phase (before
    # t = 0: the start-up, the first ticks catching up to the grid)
    lo, hi = w["lo"] - 1.0, w["hi"]
    stall_ms = sum(min(hi, x["to_t"]) - max(lo, x["from_t"]) for x in (stalls or [])
                   if x["to_t"] > lo and x["from_t"] < hi) * 1e3
    rec_lag = None
    e0 = epoch_ns(run)
    if e0 is not None:  # the recorder's statistics are stamped on the wall clock
        lags = [float(r["lag_max_s"]) for r in run.recorder if isinstance(r.get("lag_max_s"), int | float)
                and isinstance(r.get("log_time_ns"), int) and lo <= (r["log_time_ns"] - e0) / 1e9 <= hi + 1.0]
        rec_lag = max(lags) if lags else None
    busy = None
    for rows in _host_cpu(run).values():
        inside = [r for r in rows if lo <= r[0] <= hi]
        if len(inside) >= 2 and inside[-1][2] > inside[0][2]:
            b = (inside[-1][1] - inside[0][1]) / (inside[-1][2] - inside[0][2])
            busy = b if busy is None else max(busy, b)
    # the probes of the statistics that made this window (each taken as its second ended)
    loops = [x for secs in _host_loops(run).values() for x in secs.get(k, [])]
    loop = float(np.median(loops)) if loops else None
    return {"from_t": lo, "to_t": hi, "late_max_ms": w["late"], "deadline_misses": int(w["misses"]),
            "host_steal_ms": w["steal"], "common_stall_ms": stall_ms, "host_busy_fraction": busy,
            "recorder_lag_max_s": rec_lag, "host_loop_ns": loop,
            "host_explains": bool(w["steal"] > STEAL_EXPLAINS_MS or stall_ms > 0.0),
            "saturated": bool(busy is not None and busy >= SATURATED_WINDOW_BUSY),
            "slow_host": bool(loop is not None and loop >= SLOW_HOST_FACTOR * REFERENCE_LOOP_NS)}


def network_metrics(run: RunData) -> dict[str, Any]:
    """Accounting and timing figures of a networked run (see the issue's list of JSON fields)."""
    finals = _final_stats(run)
    timing = agent_timing(finals)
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
    single = agent_stalls(run)
    busy = host_busy(run)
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
        "agent_stall_count": len(single),
        "agent_stall_max_ms": max((x["ms"] for x in single), default=0.0),
        "agent_stalls": sorted(single, key=lambda x: -x["ms"])[:AGENT_STALLS_LISTED],
        "startup_s": startup_seconds(run),
        **leader_awaited(finals, run.leader),
        "agent_timing": timing,
        "data_plane": data_plane(timing),
        # every agent's tick at SCHED_FIFO (False: at least one ran at the normal policy; None: not reported)
        "realtime_all": (all(bool(f.get("realtime")) for f in finals.values())
                         if finals and all("realtime" in f for f in finals.values()) else None),
        "host_busy": busy,
        "hosts_saturated": saturated_hosts(busy),
        "host_speed": host_speed(run),
        "worst_window": worst_window(run, stalls),
        "startup_window": worst_window(run, stalls, startup=True),
        "ticks": ticks,
        "deadline_misses": misses,
        "rejected": rejected,
        "links": links,
        "accounting": per_agent,
        **recorder_metrics(run),  # the recorder's lag, queue, cost, drops (defined at the end)
    }


def leader_awaited(finals: dict[int, dict[str, Any]], leader: int | None) -> dict[str, Any]:
    """What the leader waited for before fixing the epoch: ``leader_awaited`` (the members it was
    told to await), ``leader_started_without`` (those still absent when its wait ran out: the run went
    on without them) and ``leader_waited_s``; None where the leader said nothing (older runs)."""
    aw = finals[leader].get("awaited") if leader is not None and leader in finals else None
    if not isinstance(aw, dict):
        return {"leader_awaited": None, "leader_started_without": None, "leader_waited_s": None}
    return {"leader_awaited": aw.get("members"), "leader_started_without": aw.get("missing"),
            "leader_waited_s": aw.get("waited_s")}


def measured_links(
    run: RunData, period: float, exchange_period: float = 0.0,
) -> tuple[tuple[int, int, float, float], ...]:
    """(src, dst, delay s, hold probability) per link from the receivers' age histograms.

    Every tick: the most frequent age is the delay, older ones are holds. With an exchange period
    of m ticks the ages cycle through d .. d + m - 1 by design: the delay is then the youngest age
    seen at a grid share of the ticks, and the grid itself is replayed by the simulator. A lost
    sample (a sequence gap: 1 - delivery) is one the twin must lose too: the hold probability is
    at least the link's measured loss (over datagrams a lost sample is gone, not late)."""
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
            delivery = ln.get("delivery")
            if isinstance(delivery, (int, float)) and math.isfinite(delivery):
                hold = min(0.99, max(hold, 1.0 - float(delivery)))
            out.append((int(ln["src"]), int(dst), d * period, hold))
    return tuple(sorted(out))


def replay_trace(
    run: RunData, period: float, steps: int, links: tuple[tuple[int, int, float, float], ...] = (),
) -> tuple[dict[tuple[int, int], np.ndarray], float | None]:
    """Each link's history as the receiver lived it, for the simulator to replay: (src, dst) -> per
    sample (sent at step s) the step it was first used minus s (its delay in steps), -1 never used;
    and the coverage (the share of the links' ticks whose ages the telemetry carried).

    The telemetry's ``tick_ages`` hold the age of the sample every in-link used at every tick
    (agents.runtime.FollowerAgent). An agent uses the newest sample with a time <= its tick's, so
    the samples used form a non-decreasing sequence, and marking each as arriving at its first use
    (every other sample lost) makes the simulator use exactly the same ones, whatever the host did
    to the ticks (a stall is a run of older samples, its catch-up a jump). Ticks whose row is
    missing (a row dropped by a recorder under load) take the link's most frequent age from
    ``links`` (measured_links)."""
    nominal = {(int(a), int(b)): int(round(d / period)) for a, b, d, _ in links}
    trace: dict[tuple[int, int], np.ndarray] = {}
    known_ticks = total_ticks = 0
    for dst, series in run.agents.items():
        src, ages = series.get("src"), series.get("tick_ages")
        if series.role != "follower" or src is None or ages is None or not len(series):
            continue
        if src.ndim != 2 or ages.ndim != 2 or src.shape[1] == 0 or ages.shape[1] % src.shape[1]:
            continue
        E = src.shape[1]
        m = ages.shape[1] // E
        rows = np.rint(series.t / period)
        ok = np.isfinite(rows)
        for e in range(E):
            ids = src[np.isfinite(src[:, e]), e]
            if ids.size == 0:
                continue
            at = np.full(steps, np.nan)  # the age used at each tick (NaN: not known)
            for q in range(m):
                k = rows[ok].astype(np.int64) - (m - 1) + q
                a = ages[ok, q * E + e]
                keep = (k >= 0) & (k < steps)
                at[k[keep]] = a[keep]
            known = np.flatnonzero(np.isfinite(at))
            if known.size == 0:
                continue
            k_first = int(known[0])
            lat = np.full(steps, -1, dtype=np.int64)
            a_k = at[known].astype(np.int64)
            used = known - a_k
            first_use = np.unique(used, return_index=True)[1]
            good = used[first_use] >= 0
            lat[used[first_use][good]] = a_k[first_use][good]
            key = (int(ids[0]), int(dst))
            d = nominal.get(key, 1)
            gaps = np.flatnonzero(~np.isfinite(at[k_first:])) + k_first - d
            gaps = gaps[(gaps >= 0) & (lat[np.clip(gaps, 0, steps - 1)] < 0)]
            lat[gaps] = d
            trace[key] = lat
            known_ticks += known.size
            total_ticks += steps - k_first
    return trace, (known_ticks / total_ticks if total_ticks else None)


def compare_sim(run: RunData, measured: dict[str, Any] | None = None, *, link_model: bool = True) -> dict[str, Any]:
    """Simulate the run's configuration with its measured links; both errors and their ratio. Two
    twins: the link model (``ratio_to_sim``: each link's most frequent age and its hold share, what
    an experiment compares with) and the replay (``ratio_to_replay``: every link's sample ages
    tick by tick, see replay_trace): the replay removes the host from the comparison, so a ratio
    near 1 there with a large one against the model says the excess came from the ages the host
    and the network produced, not from the control. ``link_model=False``: the replay only (an
    experiment grid has its own prediction at the nominal profile)."""
    from tvf_mesh.model.design import gains_from_json
    from tvf_mesh.model.topology import parse_scenario
    from tvf_mesh.protocols.impair import Impairment
    from tvf_mesh.protocols.params import Adaptation
    from tvf_mesh.protocols.predict import DEFAULT_LEADER_TIMEOUT, DEFAULT_STALE
    from tvf_mesh.reports.report import run_metrics, tracking_errors
    from tvf_mesh.sim.simulator import simulate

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
    leader_timeout = float(settings.get("leader_timeout", DEFAULT_LEADER_TIMEOUT))
    links = measured_links(run, dt, xp)
    duration = round(t_end / dt) * dt + dt
    # the adaptive law the followers ran (runs recorded before it was recorded ran the paper's)
    law = man.get("adaptation")
    ad = Adaptation.from_json(law)
    net_last = m.get("tracking_error_max_last_10s")

    def twin(trace: dict[tuple[int, int], np.ndarray] | None) -> Any:
        return simulate(sc, gains, duration=duration, dt=dt, variant=settings.get("variant"),
                        link=Impairment(per_edge=links, exchange_period=xp), compensation=comp, stale=stale,
                        adaptation=ad, trace=trace, leader_timeout=leader_timeout)

    out: dict[str, Any] = {}
    if link_model:
        # A twin that diverges is a prediction (these links make this configuration unstable), so it is
        # reported as one, with the run's own figures kept, rather than ending the report (a saturated
        # Example 2 held 76-88 % of its ticks on every link, and its replay diverged at 51.7 s)
        out = {"sim_tracking_error_max_last_10s": None, "sim_tracking_error_final": None, "sim_segments": None,
               "sim_c_bounded": False, "ratio_to_sim": None, "sim_diverged_at_s": None,
               "sim_settings": {"dt": dt, "duration": duration, "variant": settings.get("variant"),
                                "compensation": comp, "adaptation": ad.to_json(), "exchange_period": xp,
                                "links": [list(x) for x in links]}}
        try:
            res = twin(None)
        except SimulationDiverged as e:
            out["sim_diverged_at_s"] = e.t
        else:
            sim_last = res.summary.get("tracking_error_max_last_10s")
            out.update(sim_tracking_error_max_last_10s=sim_last,
                       sim_tracking_error_final=res.summary.get("tracking_error_final"),
                       sim_segments=res.summary.get("segments"), sim_c_bounded=res.summary.get("c_bounded"),
                       ratio_to_sim=(float(net_last) / float(sim_last)) if net_last is not None and sim_last else None)
    steps = int(round(duration / dt))
    trace, coverage = replay_trace(run, dt, steps, links)
    replay: dict[str, Any] = {"replay_tracking_error_max_last_10s": None, "replay_c_bounded": None,
                              "ratio_to_replay": None, "replay_coverage": coverage, "replay_diverged_at_s": None}
    rp = None
    if trace:
        try:
            rp = twin(trace)
        except SimulationDiverged as e:
            replay.update(replay_c_bounded=False, replay_diverged_at_s=e.t)
    if rp is not None:
        # judged at the run's own samples (its telemetry rows, 50 Hz by default), not every step: at
        # 10 ms / 5 % the error's ripple between rows alone made the two maxima 5e-4 apart
        t_net, _, _ = tracking_errors(run)
        k = np.rint(t_net / dt).astype(np.int64)
        sel = (k >= 0) & (k < rp.err.size) & (t_net >= float(t_net[-1]) - 10.0)
        rp_last = float(np.nanmax(rp.err[k[sel]])) if sel.any() else None
        replay.update(replay_tracking_error_max_last_10s=rp_last, replay_c_bounded=rp.summary.get("c_bounded"),
                      ratio_to_replay=(float(net_last) / float(rp_last)) if net_last is not None and rp_last else None)
    return {**replay, **out}


__all__ = ["compare_sim", "link_gaps", "measured_links", "network_metrics", "replay_trace"]


def startup_seconds(run: RunData) -> float | None:
    """Command -> t = 0 in s: the leader's epoch (metadata tvf.epoch, epoch_ns) minus the wall-clock
    time of the command that launched the run (manifest recorder.launched_ns, given by `tvf swarm`).
    None when the run has either (a recorder started by hand, no epoch recorded)."""
    rec = run.manifest.get("recorder")
    launched = rec.get("launched_ns") if isinstance(rec, dict) else None
    epoch = epoch_ns(run)
    if not isinstance(launched, int) or epoch is None:
        return None
    return (epoch - launched) / 1e9


def epoch_ns(run: RunData) -> int | None:
    """The run's t = 0 on the wall clock (metadata tvf.epoch, as the recorder received it), or None."""
    import json

    # a restarted recorder's part names its records tvf.epoch@<part file>
    names = sorted(k for k in run.metadata if k == "tvf.epoch" or k.startswith("tvf.epoch@"))
    if not names:
        return None
    try:
        epoch = json.loads(run.metadata[names[0]]["json"]).get("epoch_ns")
    except (KeyError, ValueError, AttributeError):
        return None
    return int(epoch) if isinstance(epoch, int) else None


__all__ += ["startup_seconds"]


def recorder_metrics(run: RunData) -> dict[str, Any]:
    """The recorder's own figures over the run, from its 1 Hz tvf.RecorderStats (every recorder of
    the run: a restarted one counts its seq and drops from 0 again): worst lag (what a kill -9 would
    have lost) against RECORDER_LAG_BOUND_S, largest queue, per-message cost (median of the
    per-second means, us of drain-thread CPU), drops by kind, CPU share, RSS. None/empty for runs
    whose recorder wrote no statistics (simulator runs, older files)."""
    from tvf_mesh.runfile.recording import RECORDER_LAG_BOUND_S

    rows = run.recorder
    lags = [float(r["lag_max_s"]) for r in rows if isinstance(r.get("lag_max_s"), int | float)]
    costs = [float(r["cost_us"]) for r in rows if isinstance(r.get("cost_us"), int | float)]
    cpu = [float(r["cpu_share"]) for r in rows if isinstance(r.get("cpu_share"), int | float) and not r.get("final")]
    dropped: dict[str, int] = {}
    last: dict[str, Any] | None = None
    for r in [*rows, None]:  # the drop counters are cumulative per recorder: add up each one's last
        if last is not None and (r is None or int(r.get("seq", 0)) <= int(last.get("seq", 0))):
            for k, v in (last.get("dropped") or {}).items():
                dropped[k] = dropped.get(k, 0) + int(v)
        last = r
    lag_max = max(lags) if lags else None
    return {
        "recorder_lag_max_s": lag_max,
        "recorder_lag_bound_s": RECORDER_LAG_BOUND_S,
        "recorder_lag_exceeded": lag_max is not None and lag_max > RECORDER_LAG_BOUND_S,
        "recorder_queue_max": max((int(r.get("queue_max", 0)) for r in rows), default=None),
        "recorder_cost_us": float(np.median(costs)) if costs else None,
        "recorder_dropped": dropped,
        "recorder_cpu_share": float(np.median(cpu)) if cpu else None,
        "recorder_rss_mb_max": _row_max(rows, "rss_mb", float),
        # the drain thread raised above Zenoh's threads while behind (agents.recorder): how often, how long
        "recorder_boosted_s": _row_max(rows, "boosted_s", float),
        "recorder_boosts": _row_max(rows, "boosts", int),
        # ... of which Zenoh's receive thread raised it: the drain thread itself got no CPU to notice
        "recorder_boosts_from_rx": _row_max(rows, "boosts_from_rx", int),
        # where it ran (its last statistics': one CPU with tvf swarm --cpus spread), as agent_timing's cpus
        "recorder_cpus": next(([int(c) for c in r["cpus"]] for r in reversed(rows) if isinstance(r.get("cpus"), list)),
                              None),
    }


def _row_max(rows: list[dict[str, Any]], key: str, kind: type[int] | type[float]) -> Any:
    """The largest ``key`` over the recorder's statistics that carry it as a ``kind`` (a float: an int
    too), converted to ``kind``; None when none does."""
    ok = (int, float) if kind is float else (int,)
    return max((kind(r[key]) for r in rows if isinstance(r.get(key), ok)), default=None)


__all__ += ["recorder_metrics"]
