"""Zenoh's runtime threads, A/B in one invocation: the product's default (every runtime handed to one
worker thread, tvf_mesh.net.transport.ONE_THREAD_RUNTIME) against zenoh's own runtimes (six worker
threads per process), runs interleaved so that both meet the same hour of this VM.

    .venv/bin/python bench/runtime_ab.py [--pairs 2] [--duration 20] [--topology topologies/example2.toml]
    .venv/bin/python bench/runtime_ab.py --lab            # the lab at 10 ms / 5 %, mTLS (root)

Prints, per run and as ratios of the means (one worker / zenoh's), the host's busy fraction, the
followers' tick CPU medians, the observer age p99, the ratio to the twin, the deadline misses; the
raw figures go to bench/results/runtime_ab_<date>.json.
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

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

from tvf_mesh.net.transport import ONE_THREAD_RUNTIME, ZENOH_DEFAULT_RUNTIME, ZENOH_RUNTIME_ENV  # noqa: E402

VARIANTS = {"one_worker": ONE_THREAD_RUNTIME, "zenoh_default": ZENOH_DEFAULT_RUNTIME}


def python_loop_s() -> float:
    t = time.perf_counter()
    s = 0
    for i in range(20_000_000):
        s += i
    return time.perf_counter() - t


def run(runtime: str, args: argparse.Namespace, out: Path) -> dict[str, Any]:
    tvf = [sys.executable, "-m", "tvf_mesh.cli"]
    if args.lab:
        cmd = [*tvf, "lab", args.topology, "--duration", str(args.duration), "--delay", "10ms", "--loss", "5%"]
    else:
        cmd = [*tvf, "swarm", args.topology, "--duration", str(args.duration)]
    cmd += ["--compare-sim", "--json", "--out", str(out)]
    env = {**os.environ, ZENOH_RUNTIME_ENV: runtime}
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=ROOT, timeout=args.duration * 10 + 300)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} exited {r.returncode}: {r.stderr[-2000:]}")
    m: dict[str, Any] = json.loads(r.stdout)
    timing = m["agent_timing"]
    lead = str(min(int(a) for a in timing))
    cpu = [t["tick_cpu_us"]["median"] for a, t in timing.items() if a != lead and t.get("tick_cpu_us")]
    return {
        "busy": m["host_busy"]["vm"]["mean"], "busy_max_1s": m["host_busy"]["vm"]["max_1s"],
        "tick_cpu_median_us_max": max(cpu), "tick_cpu_median_us_min": min(cpu),
        "link_age_p99_ms": m["link_age_ms"]["p99"], "ratio_to_sim": m["ratio_to_sim"],
        "c_bounded": m["c_bounded"], "deadline_miss_fraction": m["deadline_miss_fraction"],
        "zenoh_threads_max": (m.get("data_plane") or {}).get("zenoh_threads_max"),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--topology", default="topologies/example1.toml")
    ap.add_argument("--lab", action="store_true", help="tvf lab at 10 ms / 5 %% loss instead of the loopback swarm")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.pairs):
            order = list(VARIANTS.items())
            # interleaved, so both meet the same hour; the order alternates, so that neither is
            # always the one that runs right after the other's linger
            for name, rt in (order if i % 2 == 0 else order[::-1]):
                loop = python_loop_s()
                row = {"variant": name, "pair": i, "loop_s": loop, **run(rt, args, Path(tmp) / f"{name}{i}.mcap")}
                rows.append(row)
                print(f"{name:14s} loop {loop:.2f} s  busy {row['busy']:.2f} ({row['busy_max_1s']:.2f})  "
                      f"tick CPU {row['tick_cpu_median_us_min']:.0f}-{row['tick_cpu_median_us_max']:.0f} us  "
                      f"age p99 {row['link_age_p99_ms']:.2f} ms  ratio {row['ratio_to_sim']:.3f}  "
                      f"misses {100 * row['deadline_miss_fraction']:.2f} %  threads {row['zenoh_threads_max']}",
                      flush=True)

    def mean(name: str, key: str) -> float:
        v = [float(r[key]) for r in rows if r["variant"] == name]
        return sum(v) / len(v)

    summary = {k: mean("one_worker", k) / mean("zenoh_default", k)
               for k in ("busy", "tick_cpu_median_us_max", "link_age_p99_ms", "deadline_miss_fraction")
               if mean("zenoh_default", k) > 0}
    print("one worker / zenoh's runtimes: " + ", ".join(f"{k} x{v:.2f}" for k, v in summary.items()))
    out = args.json or HERE / "results" / f"runtime_ab_{'lab_' if args.lab else ''}{time.strftime('%Y-%m-%d')}.json"
    out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "rows": rows,
                               "ratios": summary}, indent=1))
    print(f"results: {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
