"""What `--live` costs: Example 1 swarms with the Foxglove server off and on (a client subscribed to
every channel), alternated so that a drifting host loads both alike; the recorder's lag and cost,
the agents' tick jitter and misses, per run and as on/off ratios of the medians.

    .venv/bin/python bench/live.py [--pairs 2] [--duration 30] [--json bench/results/live.json]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.foxglove_check import free_port, ws_collect  # noqa: E402 - after the path

KEYS = ("recorder_lag_max_s", "tick_jitter_p99_ms", "deadline_miss_fraction", "recorder_cost_us", "recorder_cpu_share",
        "tracking_error_max_last_10s")


def one(live: bool, duration: float, tmp: Path) -> dict[str, Any]:
    topo = ROOT / "topologies" / "example1.toml"
    out = tmp / f"run-{'on' if live else 'off'}-{time.monotonic_ns()}.mcap"
    argv = [sys.executable, "-m", "tvf_mesh.cli", "swarm", str(topo), "--duration", str(duration), "--out", str(out),
            "--json"]
    port = free_port()
    if live:
        argv += ["--live", f"127.0.0.1:{port}"]
    so, se = out.with_suffix(".out"), out.with_suffix(".err")
    with so.open("w") as fo, se.open("w") as fe:
        p = subprocess.Popen(argv, cwd=ROOT, stdout=fo, stderr=fe, text=True)
        counts: dict[str, int] = {}
        if live:
            info = asyncio.run(ws_collect(port, None, p, time.monotonic() + duration + 200, keep=False))
            counts = info["counts"]
        p.wait(timeout=duration + 200)
    if p.returncode != 0:
        raise SystemExit(f"swarm exited {p.returncode}: {se.read_text()[-2000:]}")
    m = json.loads(so.read_text())
    row = {k: m.get(k) for k in KEYS}
    row["live"] = live
    row["host_busy"] = max((b["mean"] for b in (m.get("host_busy") or {}).values()), default=None)
    row["live_messages"] = sum(counts.values())
    return row


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--json")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for _ in range(args.pairs):
            for live in (False, True):
                r = one(live, args.duration, Path(d))
                rows.append(r)
                print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in r.items()), flush=True)

    def med(live: bool, k: str) -> float | None:
        v = [float(r[k]) for r in rows if r["live"] is live and r[k] is not None]
        return statistics.median(v) if v else None

    summary = {}
    for k in KEYS:
        off, on = med(False, k), med(True, k)
        summary[k] = {"off": off, "on": on, "ratio": (on / off) if off and on is not None else None}
        print(f"{k:32s} off {off!s:>10.8} on {on!s:>10.8} ratio {summary[k]['ratio']!s:.5}")
    if args.json:
        Path(args.json).write_text(json.dumps({"runs": rows, "summary": summary, "duration_s": args.duration}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
