"""The delay/loss table of docs/delay.md ("The held exchange against delay and loss"), re-measured with each compensation mode.

Centralized simulator, continuous variant (delta = 0.01, eps = 1e-3 as in the topologies), dt = 1 ms,
max tracking error over [190, 200] (Example 1: also over the last 10 s of each 50 s segment).

    .venv/bin/python bench/delay_table.py [--duration 200] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tvf_mesh.errors import SimulationError  # noqa: E402
from tvf_mesh.model.design import design  # noqa: E402
from tvf_mesh.model.topology import load_scenario  # noqa: E402
from tvf_mesh.protocols.impair import Impairment  # noqa: E402
from tvf_mesh.sim.simulator import simulate  # noqa: E402

ROWS = [
    ("nothing", Impairment()),
    ("5 ms delay", Impairment(delay=0.005)),
    ("20 ms delay", Impairment(delay=0.02)),
    ("50 ms delay", Impairment(delay=0.05)),
    ("10 ms sample-and-hold", Impairment(exchange_period=0.01)),
    ("10 ms sample-and-hold, 30 % loss", Impairment(exchange_period=0.01, loss=0.3)),
]
MODES = ("none", "derivative", "align")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=200.0)
    ap.add_argument("--dt", type=float, default=1e-3)
    ap.add_argument("--json")
    args = ap.parse_args()
    T = args.duration
    out: dict[str, dict[str, dict[str, dict[str, object]]]] = {}
    for ex in ("example1", "example2"):
        sc = load_scenario(ROOT / "topologies" / f"{ex}.toml")
        g = design(sc)
        out[ex] = {}
        for label, imp in ROWS:
            out[ex][label] = {}
            for mode in MODES:
                t0 = time.perf_counter()
                try:
                    r = simulate(sc, g, duration=T, dt=args.dt, variant="continuous", link=imp, compensation=mode,
                                 progress=False)
                except SimulationError as e:
                    out[ex][label][mode] = {"diverged": str(e)}
                    print(f"{ex:9s} {label:34s} {mode:10s} {e}", flush=True)
                    continue
                last = float(np.max(r.err[r.t >= T - 10.0]))
                w4050 = float(np.max(r.err[(r.t >= 40.0) & (r.t < 50.0)])) if T >= 50 else float("nan")
                out[ex][label][mode] = {"last_10s": last, "40_50": w4050, "c_bounded": bool(r.summary["c_bounded"]),
                                        "wall_s": time.perf_counter() - t0}
                print(f"{ex:9s} {label:34s} {mode:10s} [T-10,T] {last:8.3f}  [40,50] {w4050:8.3f}  "
                      f"c bounded {r.summary['c_bounded']}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
