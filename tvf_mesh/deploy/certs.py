"""``python -m tvf_mesh.deploy.certs``: the certificates and the router's access control of a routed
deployment from a topology file (what ``deploy/make_certs.sh`` runs). Apart from
:mod:`tvf_mesh.deploy.security`, which the plan uses, so that the two do not import each other."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from tvf_mesh.deploy.plan import SUBNET, make_plan
from tvf_mesh.deploy.security import CERT_DAYS, access_control, make_certs
from tvf_mesh.errors import TvfError
from tvf_mesh.model.topology import load_scenario


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tvf_mesh.deploy.certs",
                                 description="certificates and the Zenoh access control of a routed deployment")
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("certs", help="a CA and one certificate per principal (kept if present)")
    c.add_argument("file", help="topology")
    c.add_argument("--out", default="deploy/certs", help="folder (default deploy/certs)")
    c.add_argument("--subnet", default=SUBNET, help="the deployment's subnet (the router's address goes in its "
                                                    "certificate)")
    c.add_argument("--days", type=int, default=CERT_DAYS)
    a = sub.add_parser("acl", help="print the router's access_control object (JSON)")
    a.add_argument("file", help="topology")
    args = ap.parse_args(argv)
    try:
        sc = load_scenario(args.file)
        if args.cmd == "acl":
            print(json.dumps(access_control(sc), indent=1))
            return 0
        plan = make_plan(sc, Path(args.file).name, subnet=args.subnet, secure=True)
        written = make_certs(Path(args.out), plan.principals, plan.addresses, sc.name, days=args.days)
        for f in written:
            print(f"wrote {f}")
        if not written:
            print(f"{args.out}: every certificate of {sc.name} is there (kept)")
        return 0
    except TvfError as e:
        print(f"tvf_mesh.deploy.certs {args.cmd}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
