"""`tvf` command line: argument parsing only; every command is a typed function over the library."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tvf_mesh.errors import TvfError


def _jsonable(x: Any) -> Any:
    if isinstance(x, complex):
        return [x.real, x.imag]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if hasattr(x, "tolist"):
        return _jsonable(x.tolist())
    return x


def _dump(obj: Any) -> str:
    return json.dumps(_jsonable(obj), indent=2, sort_keys=False)


def _positive(name: str) -> Any:
    def parse(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected a positive number, got {s!r}") from None
        if not (math.isfinite(v) and v > 0):
            raise argparse.ArgumentTypeError(f"{name}: expected a positive number, got {s!r}")
        return v

    return parse


def _fraction(name: str) -> Any:
    def parse(s: str) -> float:
        try:
            v = float(s.rstrip("%")) / (100.0 if s.endswith("%") else 1.0)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected a probability in [0, 1) or a percentage, got {s!r}") from None
        if not (0.0 <= v < 1.0):
            raise argparse.ArgumentTypeError(f"{name}: expected a probability in [0, 1) or a percentage, got {s!r}")
        return v

    return parse


def _seconds(name: str) -> Any:
    def parse(s: str) -> float:
        txt = s.strip()
        scale = 1.0
        for suffix, f in (("ms", 1e-3), ("us", 1e-6), ("s", 1.0)):
            if txt.endswith(suffix):
                txt, scale = txt[: -len(suffix)], f
                break
        try:
            v = float(txt) * scale
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected a duration like 20ms or 0.02, got {s!r}") from None
        if not (math.isfinite(v) and v >= 0):
            raise argparse.ArgumentTypeError(f"{name}: expected a duration >= 0, got {s!r}")
        return v

    return parse


def cmd_check(path: str) -> int:
    from tvf_mesh.checks import check_assumptions
    from tvf_mesh.design import design
    from tvf_mesh.topology import load_scenario

    sc = load_scenario(path)
    K1 = design(sc).K1
    failed = 0
    for c in check_assumptions(sc, K1):
        print(f"{'ok  ' if c.ok else 'FAIL'} {c.name}: {c.detail}")
        failed += 0 if c.ok else 1
    return 1 if failed else 0


def design_json(path: str) -> dict[str, Any]:
    from tvf_mesh.checks import check_assumptions, require_assumptions
    from tvf_mesh.design import design, gains_to_json
    from tvf_mesh.topology import load_scenario

    sc = load_scenario(path)
    g = design(sc)
    require_assumptions(sc, g.K1)
    out = gains_to_json(g)
    out["scenario"] = sc.name
    out["protocol"] = sc.protocol.name
    out["assumptions"] = [{"name": c.name, "ok": c.ok, "detail": c.detail} for c in check_assumptions(sc, g.K1)]
    return out


def cmd_design(path: str, as_json: bool) -> int:
    out = design_json(path)
    if as_json:
        print(_dump(out))
        return 0
    cert = out["certificate"]
    print(f"{out['scenario']}: {out['protocol']}  (gains: {out['source']})")
    for a in out["assumptions"]:
        print(f"  assumption ok: {a['name']} — {a['detail']}")
    for key in ("max_re_eig_A_BK2", "max_re_eig_A_FC", "max_re_eig_A_BFt", "max_eig_Q_lmi", "max_eig_Qt_lmi",
                "max_eig_S_lmi", "F_residual"):
        if key in cert:
            print(f"  {key:18s} {cert[key]: .6g}")
    for key in ("eig_Q", "eig_Qt", "eig_S"):
        if key in cert:
            print(f"  {key:18s} min {min(cert[key]):.6g}  max {max(cert[key]):.6g}")
    print(f"  conditions of the theorem hold: {cert['conditions_hold']}")
    return 0 if cert["conditions_hold"] else 1


def simulate_cmd(
    path: str, duration: float | None, dt: float | None, variant: str | None, out: str | None,
    delay: float, loss: float, seed: int, record_rate: float | None,
) -> dict[str, Any]:
    from tvf_mesh.checks import require_assumptions
    from tvf_mesh.design import design
    from tvf_mesh.sim import LinkImpairment, simulate
    from tvf_mesh.topology import load_scenario

    sc = load_scenario(path)
    g = design(sc)
    require_assumptions(sc, g.K1)
    res = simulate(sc, g, duration=duration, dt=dt, variant=variant, out=out, record_rate=record_rate,
                   link=LinkImpairment(delay=delay, loss=loss, seed=seed))
    return res.summary


def cmd_report(path: str, as_json: bool, plots: str | None) -> int:
    from tvf_mesh.recording import read_run
    from tvf_mesh.report import make_plots, run_metrics

    run = read_run(path)
    m = run_metrics(run)
    if plots:
        m["plots"] = [str(p) for p in make_plots(run, plots)]
    if as_json:
        print(_dump(m))
    else:
        _print_metrics(m)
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


def cmd_demo(out_dir: str, duration: float | None) -> int:
    """The main job: design + simulate Example 1 and write its report and figures."""
    from tvf_mesh.recording import read_run
    from tvf_mesh.report import make_plots, run_metrics

    here = Path(__file__).resolve().parent.parent / "topologies" / "example1.toml"
    topo = str(here) if here.exists() else "topologies/example1.toml"
    od = Path(out_dir)
    od.mkdir(parents=True, exist_ok=True)
    print(f"design: {topo}")
    cmd_design(topo, as_json=False)
    mcap = od / "example1.mcap"
    summary = simulate_cmd(topo, duration, None, None, str(mcap), 0.0, 0.0, 0, None)
    print(f"simulated {summary['duration']:g} s at dt {summary['dt']:g} in {summary['wall_s']:.2f} s wall -> {mcap}")
    run = read_run(mcap)
    m = run_metrics(run)
    m["plots"] = [str(p) for p in make_plots(run, od)]
    _print_metrics(m)
    (od / "report.json").write_text(_dump({"simulator": summary, "report": m}) + "\n")
    print(f"report: {od / 'report.json'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tvf", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("check", help="check the assumptions of the scenario's theorem")
    p.add_argument("file")

    p = sub.add_parser("design", help="design every gain and print the certificate")
    p.add_argument("file")
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("simulate", help="centralised simulation (the digital twin)")
    p.add_argument("file")
    p.add_argument("--duration", type=_positive("--duration"))
    p.add_argument("--dt", type=_positive("--dt"))
    p.add_argument("--variant", choices=["discontinuous", "continuous"])
    p.add_argument("--out", help="write the run as MCAP")
    p.add_argument("--json", action="store_true")
    p.add_argument("--delay", type=_seconds("--delay"), default=0.0, help="constant delay on every link")
    p.add_argument("--loss", type=_fraction("--loss"), default=0.0, help="Bernoulli loss on every link")
    p.add_argument("--seed", type=int, default=0, help="seed of the link impairments")
    p.add_argument("--record-rate", type=_positive("--record-rate"), help="Hz of MCAP samples")

    p = sub.add_parser("report", help="metrics and the paper's figures from a run MCAP")
    p.add_argument("file")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plots", metavar="DIR")

    p = sub.add_parser("demo", help="Example 1: design, simulate, report and figures")
    p.add_argument("--out-dir", default="runs/example1")
    p.add_argument("--duration", type=_positive("--duration"))
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.cmd == "check":
            return cmd_check(args.file)
        if args.cmd == "design":
            return cmd_design(args.file, args.json)
        if args.cmd == "simulate":
            s = simulate_cmd(args.file, args.duration, args.dt, args.variant, args.out, args.delay, args.loss,
                             args.seed, args.record_rate)
            if args.json:
                print(_dump(s))
            else:
                _print_metrics(s)
                print(f"wall: {s['wall_s']:.2f} s" + (f"; run: {s['out']}" if "out" in s else ""))
            return 0
        if args.cmd == "report":
            return cmd_report(args.file, args.json, args.plots)
        if args.cmd == "demo":
            return cmd_demo(args.out_dir, args.duration)
    except TvfError as exc:
        print(f"tvf {args.cmd}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"tvf {args.cmd}: error: {exc}", file=sys.stderr)
        return 2
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
