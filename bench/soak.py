"""A long networked soak: Example 1 on loopback at 200 Hz with the default settings, then at a 20 ms
in-process delay; a table per minute of what must not grow.

    .venv/bin/python bench/soak.py                       # 60 min ideal + 30 min at 20 ms (the benchmark)
    .venv/bin/python bench/soak.py --minutes 10 --delay-minutes 5 --json soak.json   # a shorter check

Each run is `tvf swarm topologies/example1.toml --duration T` (plus `--delay 20ms` for the second).
While it runs, every minute: the RSS of every process of the swarm (from /proc) and the size of the
growing MCAP, and what the host's other processes used (CPU beyond the swarm's own). Afterwards,
from the run file: per minute the tracking error (max), c_max, the recorder's worst lag, and the
deadline misses of every agent. Verdicts: RSS flat within 10 % after the first minute (each
process against its own minute-1 value), c bounded (never above the projection's bound from the
manifest, and settled: the last quarter's c_max within 5 % of the quarter before), the recorder's
lag within its 1 s bound, MCAP growth linear (every minute's growth within 25 % of the median
minute's). Exit 1 when a verdict fails.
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

from tvf_mesh.reports.report import tracking_errors  # noqa: E402
from tvf_mesh.runfile.recording import RECORDER_LAG_BOUND_S, read_run  # noqa: E402

RSS_GROWTH = 1.10
C_GROWTH = 1.05
MCAP_SPREAD = 0.25


def swarm_pids(out: Path) -> dict[int, str]:
    """pid -> role of every process of this run: the launcher and its children all name a file in
    the run's own folder (the run file, its gains, its state folder)."""
    found: dict[int, str] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{d}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if "tvf_mesh.cli" not in cmd or str(out.parent) not in cmd:
            continue
        words = cmd.split()
        role = next((w for w in ("record", "leader", "agent", "swarm") if w in words), "other")
        if role == "agent" and "--id" in words:
            role = f"follower-{words[words.index('--id') + 1]}"
        found[int(d)] = role
    return found


def missed_until(records: list[dict[str, Any]], t: float) -> int:
    """An agent's deadline misses up to swarm time t: its statistics count them over the run."""
    n = 0
    for st in records:
        tick = st.get("tick")
        if isinstance(tick, dict) and float(st.get("t", -1.0)) < t:
            n = max(n, int(tick.get("deadline_misses", 0)))
    return n


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def cpu_s(pids: list[int]) -> float:
    """CPU seconds (user + system) the processes have used so far."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for pid in pids:
        try:
            f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        total += (int(f[11]) + int(f[12])) / tick
    return total


def host_cpu() -> tuple[float, float]:
    """(busy, total) CPU seconds of the host since boot, from /proc/stat (steal counts as busy)."""
    v = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:9]]
    tick = os.sysconf("SC_CLK_TCK")
    idle = v[3] + v[4]
    return (sum(v) - idle) / tick, sum(v) / tick


def soak(minutes: float, extra: list[str], out: Path) -> dict[str, Any]:
    argv = [sys.executable, "-m", "tvf_mesh.cli", "swarm", str(ROOT / "topologies" / "example1.toml"),
            "--duration", str(minutes * 60), "--out", str(out), "--json", *extra]
    t0 = time.monotonic()
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    samples: list[dict[str, Any]] = []
    next_at = t0 + 60.0
    busy0, total0 = host_cpu()
    swarm0 = 0.0
    while proc.poll() is None:
        time.sleep(1.0)
        if time.monotonic() < next_at:
            continue
        next_at += 60.0
        pids = swarm_pids(out)
        rss = {f"{role}:{pid}": r for pid, role in pids.items() if (r := rss_mb(pid)) is not None}
        size = out.stat().st_size if out.exists() else 0
        # what else the host did this minute: its busy CPU beyond the swarm's own (a neighbour's
        # load, e.g. a pip install beside the run, shows here and explains misses and lag)
        busy, total = host_cpu()
        swarm = cpu_s(list(pids))
        d_swarm, d_busy, d_total = max(0.0, swarm - swarm0), busy - busy0, total - total0
        busy0, total0, swarm0 = busy, total, swarm
        others = max(0.0, d_busy - d_swarm) / 60.0  # cores, on average over the minute
        samples.append({"minute": len(samples) + 1, "rss_mb": rss, "mcap_mb": size / 2**20,
                        "host_busy": d_busy / d_total if d_total > 0 else None,
                        "swarm_cpu_cores": d_swarm / 60.0, "other_cpu_cores": others})
        print(f"  minute {len(samples)}: {len(rss)} processes, RSS total {sum(rss.values()):.0f} MB, "
              f"MCAP {size / 2**20:.1f} MB, host busy {100 * d_busy / max(d_total, 1e-9):.0f} %, "
              f"other processes {others:.2f} cores", flush=True)
    so, se = proc.communicate()
    if proc.returncode != 0:
        raise SystemExit(f"soak: the swarm exited {proc.returncode}: {se[-2000:]}")
    report = json.loads(so)
    run = read_run(out)
    t, _, err = tracking_errors(run)
    # swarm time of a log time: the leader's telemetry pairs the two
    lead = run.agents[run.leader] if run.leader is not None else next(iter(run.agents.values()))
    epoch_ns = float(np.median(lead.log_time_ns - lead.t * 1e9))
    rows = []
    t_end = float(np.nanmax(lead.t))
    for s in samples:
        if (s["minute"] - 1) * 60.0 >= t_end or not s["rss_mb"]:
            continue  # sampled after the run's end
        lo, hi = (s["minute"] - 1) * 60.0, s["minute"] * 60.0
        m = (t >= lo) & (t < hi)
        cmax = max((float(np.nanmax(a["c"][(a.t >= lo) & (a.t < hi)], initial=np.nan))
                    for a in run.agents.values() if a.role == "follower" and a.get("c") is not None), default=np.nan)
        lag = max((float(r["lag_max_s"]) for r in run.recorder
                   if lo <= (int(r.get("log_time_ns", 0)) - epoch_ns) / 1e9 < hi
                   and isinstance(r.get("lag_max_s"), int | float)), default=None)
        misses = sum(missed_until(recs, hi) - missed_until(recs, lo) for recs in run.stats.values())
        rows.append({**s, "error_max": float(np.nanmax(err[m])) if m.any() else None,
                     "c_max": cmax, "recorder_lag_max_s": lag, "misses": misses})
    law = run.manifest.get("adaptation")
    c_bar = law.get("c_bar") if isinstance(law, dict) else None
    return {"minutes": minutes, "argv": argv, "wall_s": time.monotonic() - t0, "rows": rows, "c_bar": c_bar, "report": {
        k: report.get(k) for k in ("tracking_error_max_last_10s", "c_max", "c_bounded", "c_growth",
                                   "c_max_first_half", "c_max_second_half", "recorder_lag_max_s",
                                   "deadline_miss_fraction", "ratio_to_sim", "observer_delivery_min")}}


def verdicts(res: dict[str, Any]) -> dict[str, tuple[bool, str]]:
    rows = res["rows"]
    out: dict[str, tuple[bool, str]] = {}
    if len(rows) >= 2:
        first = rows[0]["rss_mb"]
        worst = max((r["rss_mb"].get(k, 0.0) / v for r in rows[1:] for k, v in first.items() if v > 0), default=1.0)
        out["rss flat"] = (worst <= RSS_GROWTH, f"largest RSS / its minute-1 value {worst:.3f} (bound {RSS_GROWTH})")
        growth = np.diff([r["mcap_mb"] for r in rows])
        med = float(np.median(growth)) if growth.size else 0.0
        spread = float(np.max(np.abs(growth - med)) / med) if med > 0 else 0.0
        out["mcap linear"] = (spread <= MCAP_SPREAD, f"growth {med:.1f} MB/min, largest deviation {100 * spread:.0f} %")
    rep = res["report"]
    g = rep.get("c_growth")
    # c bounded: never above the projection's bound (known before the run: the manifest's), and
    # settled: the last quarter's c_max within 5 % of the quarter before. (Halves, the simulator's
    # rule over an hour, also fail a c that takes 18 of 30 min to reach its bound and then sits there.)
    cs = [float(r["c_max"]) for r in rows if r.get("c_max") is not None and np.isfinite(r["c_max"])]
    q = max(1, len(cs) // 4)
    c_bar = res.get("c_bar")
    under = c_bar is None or max(cs, default=0.0) <= float(c_bar) + 1e-9
    late, before = max(cs[-q:], default=np.nan), max(cs[-2 * q:-q], default=np.nan)
    settled = len(cs) >= 4 and late <= C_GROWTH * before
    out["c bounded"] = (under and settled, f"c_max {max(cs, default=np.nan):.3f} <= c_bar {c_bar}: {under}; last "
                        f"quarter {late:.3f} against the quarter before {before:.3f} (x{late / before:.3f}, bound "
                        f"{C_GROWTH}); halves {rep.get('c_max_first_half')} -> {rep.get('c_max_second_half')} (x{g})")
    lag = rep.get("recorder_lag_max_s")
    out["recorder lag"] = (lag is not None and lag <= RECORDER_LAG_BOUND_S, f"worst {lag} s (bound {RECORDER_LAG_BOUND_S} s)")
    return out


def table(res: dict[str, Any]) -> str:
    lines = ["| minute | error (max) | c_max | recorder lag max s | misses | RSS total MB | RSS max MB | MCAP MB "
             "| other processes, cores |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        rss = r["rss_mb"].values()
        oth = r.get("other_cpu_cores")
        lag = r["recorder_lag_max_s"]
        lines.append(f"| {r['minute']} | {r['error_max']:.3f} | {r['c_max']:.3f} | {'-' if lag is None else f'{lag:.2f}'} | "
                     f"{r['misses']} | {sum(rss):.0f} | {max(rss, default=0):.0f} | {r['mcap_mb']:.1f} | "
                     f"{'-' if oth is None else f'{oth:.2f}'} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=60.0, help="the ideal-exchange run (default 60; 0: skip)")
    ap.add_argument("--delay-minutes", type=float, default=30.0, help="the run at --delay (default 30; 0: skip)")
    ap.add_argument("--delay", default="20ms")
    ap.add_argument("--json")
    args = ap.parse_args()
    machine = time.perf_counter()
    s = 0
    for i in range(20_000_000):
        s += i
    loop = time.perf_counter() - machine
    results: dict[str, Any] = {"loop_s": loop, "date": time.strftime("%Y-%m-%d %H:%M")}
    ok = True
    with tempfile.TemporaryDirectory() as d:
        runs = [("ideal", args.minutes, [])] if args.minutes > 0 else []
        if args.delay_minutes > 0:
            runs.append((f"delay {args.delay}", args.delay_minutes, ["--delay", args.delay]))
        for name, minutes, extra in runs:
            print(f"soak: {name}, {minutes:g} min (machine: 20 M additions in {loop:.2f} s)", flush=True)
            res = soak(minutes, extra, Path(d) / f"soak_{len(results)}.mcap")
            res["verdicts"] = {k: {"ok": v[0], "detail": v[1]} for k, v in verdicts(res).items()}
            results[name] = res
            print(table(res))
            for k, v in res["verdicts"].items():
                print(f"  [{'PASS' if v['ok'] else 'FAIL'}] {k}: {v['detail']}")
                ok = ok and v["ok"]
            print(f"  report: {res['report']}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1, default=str))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
