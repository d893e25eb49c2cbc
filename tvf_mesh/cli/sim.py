"""`tvf simulate`: the centralised simulator (the digital twin)."""

from __future__ import annotations

import argparse
from typing import Any

from tvf_mesh.cli.args import _dump, _impair_args, _impairment, _positive
from tvf_mesh.cli.reports import _print_metrics


def simulate_cmd(
    path: str, duration: float | None, dt: float | None, variant: str | None, out: str | None,
    link: Any = None, record_rate: float | None = None, compensation: str = "none", stale: float = 0.5,
    adaptation: str | None = None, adaptation_delay: float | None = None,
) -> dict[str, Any]:
    from tvf_mesh.model.checks import require_assumptions
    from tvf_mesh.model.design import design
    from tvf_mesh.model.topology import load_scenario
    from tvf_mesh.sim.simulator import simulate

    sc = load_scenario(path)
    g = design(sc)
    require_assumptions(sc, g.K1)
    law: Any = adaptation
    if adaptation_delay is not None:  # sized for the given age instead of the link's
        from tvf_mesh.protocols.params import adaptation_for, coupling_norm, default_adaptation

        law = adaptation_for(adaptation or default_adaptation(compensation),
                             coupling_norm(sc, g), adaptation_delay)
    res = simulate(sc, g, duration=duration, dt=dt, variant=variant, out=out, record_rate=record_rate,
                   link=link, compensation=compensation, stale=stale, adaptation=law)
    return res.summary


def cmd_simulate(args: argparse.Namespace) -> int:
    """`tvf simulate`: run the twin and print (or --json) its summary."""
    s = simulate_cmd(args.file, args.duration, args.dt, args.variant, args.out, _impairment(args),
                     args.record_rate, args.compensation, args.stale, args.adaptation, args.adaptation_delay)
    if args.json:
        print(_dump(s))
    else:
        _print_metrics(s)
        imp = {k: v for k, v in s["link"].items() if v and k not in ("seed", "reorder_delay", "burst")}
        print(f"links: {imp or 'ideal exchange'}; compensation: {s['compensation']}")
        print(f"wall: {s['wall_s']:.2f} s" + (f"; run: {s['out']}" if "out" in s else ""))
    return 0


def add_parsers(sub: Any) -> None:
    """simulate"""
    p = sub.add_parser("simulate", help="centralised simulation (the digital twin)")
    p.add_argument("file")
    p.add_argument("--duration", type=_positive("--duration"))
    p.add_argument("--dt", type=_positive("--dt"))
    p.add_argument("--variant", choices=["discontinuous", "continuous"])
    p.add_argument("--out", help="write the run as MCAP")
    p.add_argument("--json", action="store_true")
    p.add_argument("--record-rate", type=_positive("--record-rate"), help="Hz of MCAP samples")
    _impair_args(p, "none")
