"""Networked benchmarks, each measured side by side in one invocation:

1. one-way observer-message age on loopback (receive - send, median and p99) of an Example 1 swarm
   at 200 Hz, next to a bare zenoh-python ping (bench/zping.py: same rate, payload size, session
   settings) run twice: alone on the machine, and alongside the swarm (same load; by default with the
   agents' thread priorities too, --alongside-sched normal for the normal policy); and, like for
   like, a leader and one follower (plus the recorder) on an otherwise idle machine next to the same
   ping with the agents' priorities;
2. tick jitter p99 and deadline misses of that swarm (200 Hz, 8 processes), and what the swarm
   costs: start-up (command -> t = 0), the tick's own CPU per agent (thread time, median and p99),
   the recorder's cost per message and worst lag, the host's busy fraction; next to the time a
   plain Python loop of 20 M additions takes in the same invocation (the machine's speed that day:
   divide by it to compare days);
3. the largest swarm this machine holds at 50 Hz with < 1 % deadline misses: directed rings of N
   followers with Example 1's dynamics, one process per follower.

    .venv/bin/python bench/net.py [--quick] [--sizes 10,20,30,40,50] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

from tvf_mesh.agents.launch import run_swarm  # noqa: E402
from tvf_mesh.agents.runtime import RunSettings, host_steal_ms  # noqa: E402
from tvf_mesh.net.sched import DEFAULT_NET_PRIORITY, NET_PRIORITY  # noqa: E402
from tvf_mesh.reports.netreport import network_metrics  # noqa: E402
from tvf_mesh.reports.report import run_metrics  # noqa: E402
from tvf_mesh.runfile.recording import read_run  # noqa: E402

OBS_BYTES = 166  # an encoded observer message of Example 1 (n = 6)


def ping(count: int, rate: float, tag: str, sched: str = "normal") -> subprocess.Popen[bytes]:
    """A bare ping's two processes; sched "agent": with the agents' thread priorities (zping.py)."""
    out = Path(tempfile.gettempdir()) / f"tvf_zping_{os.getpid()}_{tag}.json"
    key = f"bench/zping/{os.getpid()}/{tag}"
    py = sys.executable
    env = {**os.environ, "ZPING_SCHED": sched}
    sub = subprocess.Popen([py, str(HERE / "zping.py"), "sub", key, str(count), str(out)], env=env)
    time.sleep(0.5)
    pub = subprocess.Popen([py, str(HERE / "zping.py"), "pub", key, str(count), str(rate), str(OBS_BYTES)], env=env)
    pub.out = out  # type: ignore[attr-defined]
    pub.sub = sub  # type: ignore[attr-defined]
    return pub


def ping_result(p: subprocess.Popen[bytes]) -> dict[str, Any]:
    p.wait(timeout=600)
    p.sub.wait(timeout=120)  # type: ignore[attr-defined]
    lat = np.array(json.loads(Path(p.out).read_text()), dtype=np.float64) / 1e6  # type: ignore[attr-defined]
    # messages: received of those sent (best-effort: a sample lost on the way is not waited for)
    return {"messages": int(lat.size), "sent": int(p.args[4]), "median_ms": float(np.median(lat)),
            "p99_ms": float(np.percentile(lat, 99))}


def ratio(age: dict[str, float], ping: dict[str, Any], q: str) -> float:
    """Our age percentile q ("median", "p99") over the ping's."""
    return float(age[q] / ping[f"{q}_ms"])


def ring_topology(n: int, path: Path) -> Path:
    """N followers with Example 1's dynamics on a directed ring fed by the leader at follower 1 (N = 1:
    the leader and one follower, the pair held against the bare ping like for like)."""
    src = (ROOT / "topologies" / "example1.toml").read_text()
    head = src[: src.index("[agents]")]
    tail = src[src.index("[leader_input]"):]
    fol = ", ".join(str(i) for i in range(1, n + 1))
    edges = ", ".join(["[0, 1, 1.0]"] + [f"[{i}, {i % n + 1}, 1.0]" for i in range(1, n + 1) if n > 1])
    comps = src[src.index("components = ["): src.index("# phase of base shape")]
    shape = (
        "[shape]\nconstants = { r = 2.0, w = 2.0 }\n" + comps
        + "phases = [" + ", ".join([f'"(k-1)*2*pi/{n}"'] * n) + "]\n\n"
    )
    text = head.replace('name = "example1"', f'name = "bench_ring{n}"') + (
        f"[agents]\nleader = 0\nfollowers = [{fol}]\n\n[graph]\nedges = [{edges}]\n\n" + shape + tail
    )
    path.write_text(text)
    return path


def steal_ms() -> float:
    """Time the hypervisor took the CPUs away since boot (the agents' stats carry the same figure)."""
    v = host_steal_ms()
    return float("nan") if v is None else v


def python_loop_s() -> float:
    """Seconds for 20 M additions in a plain Python loop, best of three: this machine's speed today."""
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        acc = 0
        for i in range(20_000_000):
            acc += i
        best = min(best, time.perf_counter() - t0)
    return best


def cost_figures(m: dict[str, Any]) -> dict[str, Any]:
    """What a swarm run cost, from its report: start-up, tick CPU (followers and leader), recorder."""
    timing = m.get("agent_timing") or {}
    cpu = {a: t["tick_cpu_us"] for a, t in timing.items() if t.get("tick_cpu_us")}
    busy = m.get("host_busy") or {}
    return {
        "startup_s": m.get("startup_s"),
        "tick_cpu_us_median": {a: c["median"] for a, c in cpu.items()},
        "tick_cpu_us_median_max": max((c["median"] for c in cpu.values()), default=None),
        "tick_cpu_us_p99_max": max((c["p99"] for c in cpu.values()), default=None),
        "put_max_ms": max(((t.get("put_max_ms") or 0.0) for t in timing.values()), default=None),
        # the 1 Hz statistics' CPU on the tick thread (one step under the ticks, each agent on its slot)
        "stats_cpu_us_median_max": max((t["stats_cpu_us"]["median"] for t in timing.values()
                                        if t.get("stats_cpu_us")), default=None),
        "tick_jitter_p99_ms": m.get("tick_jitter_p99_ms"),
        "recorder_lag_max_s": m.get("recorder_lag_max_s"),
        "recorder_cost_us": m.get("recorder_cost_us"),
        "host_busy_mean": max((b["mean"] for b in busy.values()), default=None),
        "host_busy_max_1s": max((b["max_1s"] for b in busy.values()), default=None),
        # the host's speed during the run (the agents' probes: ns per iteration of a plain loop, 100 =
        # this VM on a normal day): the tick's and the recorder's CPU scale with it
        "host_loop_ns": max((h["loop_ns"] for h in (m.get("host_speed") or {}).values()), default=None),
        "worst_window": m.get("worst_window"),
    }


def swarm_case(
    topo: Path, out: Path, duration: float, rate: float, telemetry: float, net_priority: int, per_process: int = 1,
) -> dict[str, Any]:
    t0 = time.monotonic()
    st0 = steal_ms()
    settings = RunSettings(rate=rate, duration=duration, telemetry_rate=telemetry, wait=120.0, net_priority=net_priority)
    res = run_swarm(str(topo), str(out), settings, grace_s=120.0, per_process=per_process)
    run = read_run(out)
    m = {**run_metrics(run), **network_metrics(run)}
    m["wall_s"] = time.monotonic() - t0
    m["steal_ms"] = steal_ms() - st0
    m["exit_codes"] = sorted({str(c) for c in res.codes.values()})
    return m


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--sizes", default="10,20,30,40,50")
    ap.add_argument("--packed-sizes", default="50,100", help="sizes run with --per-process PACK")
    ap.add_argument("--pack", type=int, default=10)
    ap.add_argument("--alongside-sched", choices=["agent", "normal"], default="agent",
                    help="thread priorities of the ping run alongside the swarm (default: the agents')")
    ap.add_argument("--net-priority", type=int, default=NET_PRIORITY,
                    help=f"the agents' --net-priority (default {NET_PRIORITY}, the low-latency setting; "
                         f"the product's default is {DEFAULT_NET_PRIORITY})")
    ap.add_argument("--json")
    args = ap.parse_args()
    dur = 15.0 if args.quick else 30.0
    work = Path(tempfile.mkdtemp(prefix="tvf_bench_net_"))
    out: dict[str, Any] = {"machine": f"{os.cpu_count()} cores", "duration_s": dur, "net_priority": args.net_priority}
    out["python_loop_20M_s"] = python_loop_s()
    print(f"0. machine speed: 20 M additions in a Python loop take {out['python_loop_20M_s']:.2f} s", flush=True)

    print("1. bare zenoh ping alone, 200 Hz ...", flush=True)
    alone = ping_result(ping(int(dur * 200), 200.0, "alone"))
    print(f"   median {alone['median_ms']:.3f} ms, p99 {alone['p99_ms']:.3f} ms")

    print("1b. like for like: the same ping with the agents' priorities, then a leader and one follower (+ recorder) "
          "at 200 Hz, each alone on the machine ...", flush=True)
    alone_agent = ping_result(ping(int(dur * 200), 200.0, "alone_agent", "agent"))
    pair = swarm_case(ring_topology(1, work / "pair.toml"), work / "pair.mcap", dur, 200.0, 50.0, args.net_priority)
    pa = pair["link_age_ms"]
    out["ping_alone_agent_sched"] = alone_agent
    out["pair"] = {k: pair[k] for k in ("processes", "link_age_ms", "tick_jitter_p99_ms", "deadline_miss_fraction",
                                        "observer_delivery_min", "wall_s", "steal_ms", "common_stalls")}
    out["pair_ratio_median_vs_alone_agent"] = ratio(pa, alone_agent, "median")
    out["pair_ratio_p99_vs_alone_agent"] = ratio(pa, alone_agent, "p99")
    out["pair_ratio_p99_vs_alone"] = ratio(pa, alone, "p99")
    print(f"   bare (agents' priorities): median {alone_agent['median_ms']:.3f} ms, p99 {alone_agent['p99_ms']:.3f} ms; "
          f"ours (leader -> follower): median {pa['median']:.3f} ms, p99 {pa['p99']:.3f} ms -> ratios "
          f"{out['pair_ratio_median_vs_alone_agent']:.2f}, {out['pair_ratio_p99_vs_alone_agent']:.2f} "
          f"(p99 vs the normal-policy ping {out['pair_ratio_p99_vs_alone']:.2f})")

    print(f"2. Example 1 swarm, 200 Hz, {dur:g} s, --net-priority {args.net_priority}, with the bare ping alongside ...",
          flush=True)
    side = ping(int((dur + 12) * 200), 200.0, "alongside", args.alongside_sched)
    ex1 = swarm_case(ROOT / "topologies" / "example1.toml", work / "ex1.mcap", dur, 200.0, 50.0, args.net_priority)
    along = ping_result(side)
    age = ex1["link_age_ms"]
    out["ping_alone"] = alone
    out["ping_alongside"] = {**along, "sched": args.alongside_sched}
    out["example1"] = {k: ex1[k] for k in ("processes", "link_age_ms", "tick_jitter_p99_ms", "tick_lateness_p99_ms",
                                           "deadline_miss_fraction", "observer_delivery_min", "recorded_fraction",
                                           "tracking_error_max_last_10s", "wall_s", "steal_ms", "common_stalls",
                                           "common_stall_max_ms")}
    out["example1_cost"] = cost_figures(ex1)
    for q in ("median", "p99"):
        out[f"ratio_{q}_vs_alongside"] = ratio(age, along, q)
        out[f"ratio_{q}_vs_alone"] = ratio(age, alone, q)
    print(f"   ours: median {age['median']:.3f} ms, p99 {age['p99']:.3f} ms; bare alongside ({args.alongside_sched} priorities): median "
          f"{along['median_ms']:.3f}, p99 {along['p99_ms']:.3f} -> ratios {out['ratio_median_vs_alongside']:.2f}, "
          f"{out['ratio_p99_vs_alongside']:.2f} (vs bare alone {out['ratio_median_vs_alone']:.2f}, "
          f"{out['ratio_p99_vs_alone']:.2f})")
    print(f"   tick jitter p99 {ex1['tick_jitter_p99_ms']:.3f} ms, lateness p99 {ex1['tick_lateness_p99_ms']:.3f} ms, "
          f"deadline misses {100 * ex1['deadline_miss_fraction']:.3f} % (hypervisor steal during the run: "
          f"{ex1['steal_ms']:.0f} ms)")
    c = out["example1_cost"]
    def g(x: Any, unit: str = "") -> str:
        return "n/a" if x is None else f"{x:.3g}{unit}"
    print(f"   cost: start-up {g(c['startup_s'], ' s')}; tick CPU median up to {g(c['tick_cpu_us_median_max'], ' us')} "
          f"(p99 up to {g(c['tick_cpu_us_p99_max'], ' us')}); recorder {g(c['recorder_cost_us'], ' us')} per message, "
          f"worst lag {g(c['recorder_lag_max_s'], ' s')}; host busy {g(c['host_busy_mean'])} "
          f"(busiest second {g(c['host_busy_max_1s'])}); the host's loop during the run {g(c['host_loop_ns'], ' ns')} an "
          "iteration")
    if ex1["common_stalls"]:  # a pause of the whole machine shows in every figure above; name it
        print("   common stalls (every agent behind at once: the machine paused): " + ", ".join(
            f"t = {x['from_t']:.2f} s, {x['ms']:.0f} ms" for x in ex1["common_stalls"]))

    def ladder(sizes: list[int], pack: int) -> list[dict[str, Any]]:
        rows: list[dict[str, Any]] = []
        for n in sizes:
            how = "one process each" if pack == 1 else f"{pack} per process"
            print(f"3. ring of {n} followers at 50 Hz, {dur:g} s, {how} ...", flush=True)
            topo = ring_topology(n, work / f"ring{n}_{pack}.toml")
            try:
                m = swarm_case(topo, work / f"ring{n}_{pack}.mcap", dur, 50.0, 10.0, args.net_priority, pack)
            except Exception as e:  # a size that fails is a result
                rows.append({"followers": n, "per_process": pack, "error": str(e)[:300]})
                print(f"   failed: {str(e)[:200]}")
                break
            row = {"followers": n, "per_process": pack, "processes": m["processes"],
                   "deadline_miss_fraction": m["deadline_miss_fraction"], "tick_jitter_p99_ms": m["tick_jitter_p99_ms"],
                   "observer_delivery_min": m["observer_delivery_min"], "recorded_fraction": m["recorded_fraction"],
                   "link_age_ms": m["link_age_ms"], "wall_s": m["wall_s"], "steal_ms": m["steal_ms"]}
            rows.append(row)
            print(f"   processes {row['processes']}, deadline misses {100 * (row['deadline_miss_fraction'] or 0):.3f} %, "
                  f"jitter p99 {row['tick_jitter_p99_ms']:.3f} ms, delivery {row['observer_delivery_min']}, "
                  f"wall {row['wall_s']:.0f} s, steal {row['steal_ms']:.0f} ms", flush=True)
            if (row["deadline_miss_fraction"] or 0) >= 0.01:
                break
        return rows

    def largest(rows: list[dict[str, Any]]) -> int | None:
        ok = [r["followers"] for r in rows if "error" not in r and (r["deadline_miss_fraction"] or 0) < 0.01]
        return max(ok) if ok else None

    sizes = [int(s) for s in args.sizes.split(",") if s] if not args.quick else [10]
    packed = [int(s) for s in args.packed_sizes.split(",") if s] if not args.quick else []
    out["scale_50hz"] = ladder(sizes, 1)
    out["largest_ok_50hz"] = largest(out["scale_50hz"])
    out["scale_50hz_packed"] = ladder(packed, args.pack) if packed else []
    out["largest_ok_50hz_packed"] = largest(out["scale_50hz_packed"])
    print(f"largest swarm at 50 Hz with < 1 % deadline misses: {out['largest_ok_50hz']} followers (one process "
          f"each); {out['largest_ok_50hz_packed']} followers ({args.pack} per process)")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
