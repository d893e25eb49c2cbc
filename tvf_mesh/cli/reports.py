"""`tvf report`, `tvf recover`, `tvf layout`, and the report every networked command prints at its end."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from tvf_mesh.cli.args import _dump
from tvf_mesh.errors import TvfError


def cmd_report(path: str, as_json: bool, plots: str | None, compare: bool = False) -> int:
    m = report_metrics(path, compare, plots)
    if as_json:
        print(_dump(m))
    else:
        _print_metrics(m)
        _print_network(m)
    return 0


def _print_metrics(m: dict[str, Any]) -> None:
    def f(x: Any) -> str:
        return "n/a" if x is None else f"{x:.4g}"

    print(f"tracking error: final {f(m.get('tracking_error_final'))}, "
          f"max over the last 10 s {f(m.get('tracking_error_max_last_10s'))}")
    for s in m.get("segments", []):
        print(f"  segment [{s['start']:g}, {s['end']:g}): max over its last 10 s {f(s['max_last_10s'])}")
    print(f"c_i bounded: {m.get('c_bounded')}  (max c {f(m.get('c_max'))})")
    print(f"leader estimation error final: {f(m.get('leader_estimation_error_final'))}")
    for p in m.get("plots", []):
        print(f"plot: {p}")


def report_metrics(path: str, compare: bool, plots: str | None) -> dict[str, Any]:
    from tvf_mesh.reports.netreport import compare_sim, network_metrics
    from tvf_mesh.reports.report import make_plots, run_metrics
    from tvf_mesh.runfile.recording import read_run

    run = read_run(path)
    m = run_metrics(run)
    if run.manifest.get("source") == "network":
        m.update(network_metrics(run))
        if compare:
            m.update(compare_sim(run, m))
    elif compare:
        raise TvfError(f"{path}: --compare-sim: expected a networked run (manifest source 'network'), "
                       f"got source {run.manifest.get('source')!r}")
    if plots:
        m["plots"] = [str(p) for p in make_plots(run, plots)]
    return m


def _print_network(m: dict[str, Any]) -> None:
    from tvf_mesh.reports.netreport import REFERENCE_LOOP_NS

    def f(x: Any, unit: str = "") -> str:
        return "n/a" if x is None else f"{x:.4g}{unit}"

    if "processes" not in m:
        return
    age = m.get("link_age_ms") or {}
    print(f"processes: {m['processes']}   observer delivery (lowest link): {f(m.get('observer_delivery_min'))}"
          f"   recorded fraction: {f(m.get('recorded_fraction'))}")
    sw = m.get("startup_window")
    print(f"start-up (command -> t = 0): {f(m.get('startup_s'), ' s')}"
          + (f"; its ticks up to {f(sw['late_max_ms'], ' ms')} late, {sw['deadline_misses']} deadline misses"
             + (f", host busy {100 * sw['host_busy_fraction']:.0f} %" if sw.get("host_busy_fraction") is not None else "")
             if sw else ""))
    print(f"link age (receive - send): median {f(age.get('median'), ' ms')}, p99 {f(age.get('p99'), ' ms')};"
          f" tick jitter p99 {f(m.get('tick_jitter_p99_ms'), ' ms')}; deadline misses {f(m.get('deadline_miss_fraction'))}")
    if m.get("recorder_lag_max_s") is not None:  # netreport.recorder_metrics
        dropped = {k: v for k, v in (m.get("recorder_dropped") or {}).items() if v}
        print(f"recorder: worst lag {f(m['recorder_lag_max_s'], ' s')} (bound {f(m.get('recorder_lag_bound_s'), ' s')}),"
              f" queue max {m.get('recorder_queue_max')}, {f(m.get('recorder_cost_us'), ' us')} per message,"
              f" CPU {f(m.get('recorder_cpu_share'))} of a core"
              + (f" (CPU {m['recorder_cpus'][0]} only)" if len(m.get("recorder_cpus") or []) == 1 else "")
              + f", dropped {dropped or 'nothing'}"
              + (f"; raised while behind {m['recorder_boosts']} time(s), {f(m.get('recorder_boosted_s'), ' s')}"
                 if m.get("recorder_boosts") else ""))
        if m.get("recorder_lag_exceeded") or dropped:
            print(f"WARNING: the recorder fell behind: its lag reached {f(m['recorder_lag_max_s'], ' s')}, over the "
                  f"{f(m.get('recorder_lag_bound_s'), ' s')} a kill -9 may lose" if m.get("recorder_lag_exceeded") else
                  f"WARNING: the recorder dropped samples over its queue cap: {dropped}")
    for ln in m.get("links", []):
        a = ln.get("age_rx_ms") or {}
        t = ln.get("age_tick_ms") or {}
        print(f"  link {ln.get('src')} -> {ln.get('dst')}: received {ln.get('received')}, lost {ln.get('lost')}, "
              f"reordered {ln.get('reordered')}, delivery {f(ln.get('delivery'))}; age rx-send p50 "
              f"{f(a.get('p50'), ' ms')} p99 {f(a.get('p99'), ' ms')}; tick-sample p99 {f(t.get('p99'), ' ms')}")
    timing = m.get("agent_timing") or {}
    cpu = {a: t["tick_cpu_us"] for a, t in timing.items() if t.get("tick_cpu_us")}
    if cpu:
        worst = max(cpu, key=lambda a: cpu[a]["median"])
        print(f"tick CPU (thread time per tick): median {f(min(c['median'] for c in cpu.values()), ' us')}"
              f"-{f(cpu[worst]['median'], ' us')} over agents (highest: {worst}), p99 up to "
              f"{f(max(c['p99'] for c in cpu.values()), ' us')}; longest put "
              f"{f(max((t.get('put_max_ms') or 0.0) for t in timing.values()), ' ms')}")
    dp = m.get("data_plane")
    if dp:
        links = ", ".join(f"{proto} {kind.replace('_', '-')} {n}" for proto, kinds in sorted(dp["links"].items())
                          for kind, n in sorted(kinds.items()))
        threads = ", ".join(f"{pool} {n}" for pool, n in sorted((dp.get("zenoh_threads_max") or {}).items()))
        print(f"data plane (links at the agents' ends): {links}"
              + (f"; Zenoh runtime threads per agent (most): {threads}" if threads else "")
              + (f"; WARNING: no best-effort link at agents {', '.join(dp['agents_without_best_effort_link'])}"
                 " (their observer outputs went on a reliable link)" if dp["agents_without_best_effort_link"] else ""))
    speed = m.get("host_speed") or {}
    for host, b in (m.get("host_busy") or {}).items():
        sp = speed.get(host)
        print(f"host {host}: CPUs busy {100 * b['mean']:.0f} % over the run, {100 * b['max_1s']:.0f} % in its busiest second"
              + (f"; speed: a plain loop {sp['loop_ns']:.0f} ns an iteration ({sp['vs_reference']:.2f}x the reference "
                 f"machine's {REFERENCE_LOOP_NS:.0f}; slowest second {sp['loop_ns_max_1s']:.0f}): CPU figures move with it"
                 if sp else ""))
    for host in m.get("hosts_saturated") or []:
        print(f"WARNING: host {host} was saturated ({100 * m['host_busy'][host]['mean']:.0f} % busy over the run, "
              f"{m['processes']} processes): late ticks, a recorder behind and an error above the twin's follow "
              f"from it, not from the network. Fewer processes help: tvf swarm --per-process 2 ran Example 2 at "
              f"65-69 % busy on two cores (docs/network.md)")
    ww = m.get("worst_window")
    if ww:
        loop = ww.get("host_loop_ns")
        slow = (f"a slow host (a plain loop {loop / REFERENCE_LOOP_NS:.1f}x the reference machine's time, no steal "
                "to show for it)" if ww.get("slow_host") and loop is not None else "")
        if ww.get("host_explains"):
            why = "the host: " + ", ".join(x for x in (
                f"steal {ww['host_steal_ms']:.0f} ms" if ww["host_steal_ms"] > 0 else "",
                f"a common stall of {ww['common_stall_ms']:.0f} ms" if ww["common_stall_ms"] > 0 else "", slow) if x)
        elif ww.get("saturated"):
            why = ("a saturated host (no steal, no common stall; every process waited for a CPU, the swarm's own "
                   "included)" + (f", and {slow}" if slow else ""))
        elif slow:
            why = f"{slow}: CPUs to spare, but every figure slower"
        else:
            why = "not the host (no steal, no common stall, CPUs to spare, speed normal): the swarm's own"
        print(f"worst second after the start: t = {ww['from_t']:g}-{ww['to_t']:g} s, lateness up to {f(ww['late_max_ms'], ' ms')}, "
              f"{ww['deadline_misses']} deadline misses"
              + (f", host busy {100 * ww['host_busy_fraction']:.0f} %" if ww.get("host_busy_fraction") is not None else "")
              + (f", recorder lag {f(ww.get('recorder_lag_max_s'), ' s')}" if ww.get("recorder_lag_max_s") is not None else "")
              + f"; cause: {why}")
    stalls = m.get("common_stalls") or []
    if stalls:
        print(f"common stalls (every agent behind its ticks at once, a pause of the host): {len(stalls)}, at t = "
              + ", ".join(f"{x['from_t']:.2f} s ({x['ms']:.0f} ms)" for x in stalls[:8])
              + (", ..." if len(stalls) > 8 else ""))
    clock = m.get("clock_offset_ms") or {}
    if clock:
        print("clock offset against the recorder (delay included): " + ", ".join(
            f"{a} {v:+.2f} ms" for a, v in clock.items()) + f"; spread {f(m.get('clock_offset_spread_ms'), ' ms')}")
    if m.get("rejected"):
        print(f"rejected messages by reason: {m['rejected']}")
    if m.get("sim_diverged_at_s") is not None:
        print(f"digital twin: the simulator DIVERGED at t = {m['sim_diverged_at_s']:.3f} s under the run's measured links "
              f"(it predicts this configuration unstable with them); network {f(m.get('tracking_error_max_last_10s'))} "
              "over the last 10 s")
    elif "sim_tracking_error_max_last_10s" in m:
        print(f"digital twin: network {f(m.get('tracking_error_max_last_10s'))} vs simulator "
              f"{f(m.get('sim_tracking_error_max_last_10s'))} over the last 10 s (ratio {f(m.get('ratio_to_sim'))})")
    if m.get("replay_diverged_at_s") is not None:
        print(f"replay twin (every link's sample ages, tick by tick): DIVERGED at t = {m['replay_diverged_at_s']:.3f} s")
    if m.get("replay_tracking_error_max_last_10s") is not None:
        cov = m.get("replay_coverage")
        print(f"replay twin (every link's sample ages, tick by tick; {f(None if cov is None else 100 * cov)} % of "
              f"the ticks recorded): {f(m.get('replay_tracking_error_max_last_10s'))} "
              f"(ratio {f(m.get('ratio_to_replay'))})")
        rs, rr = m.get("ratio_to_sim"), m.get("ratio_to_replay")
        if isinstance(rs, float) and isinstance(rr, float) and rs > 1.2 and abs(rr - 1.0) <= 0.05:
            print(f"  the {rs:.2f}x over the link model came with the ages the run had (late, held or lost samples: "
                  "the worst second above says whether the host), not from the control")


def _report_run(what: str, out: Path, compare: bool, as_json: bool, interrupted: bool,
                extra: dict[str, Any] | None = None) -> int:
    """Print and write `<out>.report.json` of a finished networked run (swarm or lab); `extra`:
    what only the launcher knows (the lab's packets on the wire)."""
    say = sys.stderr if as_json else sys.stdout  # with --json, standard output carries the report alone
    print(f"run: {out}   logs: {out.parent / (out.stem + '.logs')}", file=say)
    report = out.parent / f"{out.stem}.report.json"
    try:
        m = report_metrics(str(out), compare, None)
        m.update(extra or {})
    except TvfError as e:
        if not interrupted:
            raise
        print(f"{what}: interrupted before the run had anything to report ({e})", file=sys.stderr)
        return 130
    report.write_text(_dump(m) + "\n")
    if as_json:
        print(_dump(m))
    else:
        _print_metrics(m)
        _print_network(m)
    print(f"report: {report}", file=say)
    if interrupted:
        print(f"{what}: interrupted (SIGINT/SIGTERM); every process stopped cleanly", file=sys.stderr)
        return 130
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    """`tvf recover`: a run rewritten as one finished MCAP file."""
    from tvf_mesh.runfile.recording import recover

    src = Path(args.file)
    res = recover(src, args.out or src.with_name(f"{src.stem}.recovered{src.suffix}"))
    if args.json:
        print(_dump(res))
    else:
        for f in res["files"]:
            state = "complete" if f["complete"] else "truncated: " + "; ".join(f["problems"])
            print(f"{f['file']}: {f['messages']} messages ({state})")
        print(f"recovered {res['messages']} messages into {res['out']}")
    return 0


def cmd_layout(path: str, out: str | None) -> int:
    """`tvf layout`: the Foxglove layout of a scenario's run (tvf_mesh.runfile.layout)."""
    from tvf_mesh.cli.args import _write_out
    from tvf_mesh.model.topology import load_scenario
    from tvf_mesh.runfile.layout import layout_for_scenario

    text = layout_json(layout_for_scenario(load_scenario(path)))
    if out:
        print(f"layout: {_write_out('--out', out, text)} (Foxglove: Layouts, Import from file)")
    else:
        print(text, end="")
    return 0


def layout_json(layout: dict[str, Any]) -> str:
    import json

    return json.dumps(layout, indent=2) + "\n"


def add_parsers(sub: Any) -> None:
    """report, recover, layout"""
    p = sub.add_parser("report", help="metrics and the paper's figures from a run MCAP")
    p.add_argument("file")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plots", metavar="DIR")
    p.add_argument("--compare-sim", action="store_true",
                   help="re-run the simulator with the run's settings and measured link ages/losses")
    p = sub.add_parser("recover", help="rewrite a run (truncated by a crash, or in parts written by restarted "
                                       "recorders) as one finished MCAP file")
    p.add_argument("file")
    p.add_argument("--out", default=None, help="the finished file (default <stem>.recovered.mcap beside it)")
    p.add_argument("--json", action="store_true")
    p = sub.add_parser("layout", help="a Foxglove layout (3D formation, tracking errors, c_i, link ages) for the "
                                      "scenario's run files and live server")
    p.add_argument("file")
    p.add_argument("--out", default=None, help="default: stdout")
