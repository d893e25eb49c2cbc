"""`tvf demo`: the main job (README's first command)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tvf_mesh.cli.args import _dump, _positive
from tvf_mesh.cli.model import cmd_design
from tvf_mesh.cli.reports import _print_metrics
from tvf_mesh.cli.run import cmd_swarm
from tvf_mesh.cli.sim import simulate_cmd


def cmd_demo(out_dir: str, duration: float | None) -> int:
    """The main job: Example 1 as a networked swarm (leader, six followers, recorder as separate
    processes over Zenoh) with its report against the digital twin; then the paper's 200 s figures
    from the simulator."""
    from tvf_mesh.agents.runtime import RunSettings
    from tvf_mesh.reports.report import make_plots, run_metrics
    from tvf_mesh.runfile.recording import read_run

    here = Path(__file__).resolve().parents[2] / "topologies" / "example1.toml"
    topo = str(here) if here.exists() else "topologies/example1.toml"
    od = Path(out_dir)
    od.mkdir(parents=True, exist_ok=True)
    print(f"design: {topo}")
    cmd_design(topo, as_json=False)
    swarm_s = duration if duration is not None else 40.0
    print(f"\n== networked swarm: 8 processes over Zenoh, {swarm_s:g} s at 200 Hz (continuous z)")
    code = cmd_swarm(topo, str(od / "swarm.mcap"), RunSettings(duration=swarm_s), True, False, [])
    plots = make_plots(read_run(od / "swarm.mcap"), od / "swarm_plots")
    print(f"swarm figures: {od / 'swarm_plots'} ({len(plots)} files)")
    print("\n== simulator: the paper's Example 1, 200 s (figures of the paper)")
    mcap = od / "example1.mcap"
    summary = simulate_cmd(topo, None, None, None, str(mcap))
    print(f"simulated {summary['duration']:g} s at dt {summary['dt']:g} in {summary['wall_s']:.2f} s wall -> {mcap}")
    run = read_run(mcap)
    m = run_metrics(run)
    m["plots"] = [str(p) for p in make_plots(run, od)]
    _print_metrics(m)
    (od / "report.json").write_text(_dump({"simulator": summary, "report": m}) + "\n")
    print(f"report: {od / 'swarm.report.json'} (network), {od / 'report.json'} (simulator)")
    return code


def add_parsers(sub: Any) -> None:
    """demo"""
    p = sub.add_parser("demo", help="Example 1: networked swarm + report vs its twin, then the paper's figures")
    p.add_argument("--out-dir", default="runs/example1")
    p.add_argument("--duration", type=_positive("--duration"), help="swarm seconds (default 40)")
