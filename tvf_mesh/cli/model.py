"""`tvf check`, `tvf design`, `tvf export-row`: the scenario, its assumptions and its gains."""

from __future__ import annotations

import argparse
from typing import Any

from tvf_mesh.cli.args import _dump, _write_out


def cmd_check(path: str) -> int:
    from tvf_mesh.model.checks import check_assumptions
    from tvf_mesh.model.design import design
    from tvf_mesh.model.topology import load_scenario

    sc = load_scenario(path)
    K1 = design(sc).K1
    failed = 0
    for c in check_assumptions(sc, K1):
        print(f"{'ok  ' if c.ok else 'FAIL'} {c.name}: {c.detail}")
        failed += 0 if c.ok else 1
    return 1 if failed else 0


def design_json(path: str) -> dict[str, Any]:
    from tvf_mesh.model.checks import check_assumptions, require_assumptions
    from tvf_mesh.model.design import design, gains_to_json
    from tvf_mesh.model.topology import load_scenario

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


def cmd_export_row(args: argparse.Namespace) -> int:
    """`tvf export-row`: one follower's single-agent topology file."""
    from tvf_mesh.model.local import row_toml
    from tvf_mesh.model.topology import load_scenario

    text = row_toml(load_scenario(args.file), args.agent_id)
    if args.out:
        _write_out("--out", args.out, text)
    else:
        print(text, end="")
    return 0


def add_parsers(sub: Any) -> None:
    """check, design, export-row"""
    p = sub.add_parser("check", help="check the assumptions of the scenario's theorem")
    p.add_argument("file")
    p = sub.add_parser("design", help="design every gain and print the certificate")
    p.add_argument("file")
    p.add_argument("--json", action="store_true")
    p = sub.add_parser("export-row", help="write one follower's single-agent topology file")
    p.add_argument("file")
    p.add_argument("--id", type=int, required=True, dest="agent_id")
    p.add_argument("--out", help="default: stdout")
