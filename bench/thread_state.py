"""CPU a received sample costs when the callback runs on Zenoh's receive thread, with the thread's
Python state kept (`tvf_mesh.net.transport.keep_thread_state`, what the product does) against
pyo3's default (a thread state made and destroyed around every callback).

    .venv/bin/python bench/thread_state.py [--pairs 2] [--rate 2000] [--seconds 6]

A child process publishes to a subscriber (``indirect=False``, the agents' form) in a fresh
process per measurement, the two modes interleaved; prints the receiver's process CPU per sample
and the ratio kept / default of the medians.
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import time

CHILD = r"""
import json, sys, threading, time, subprocess
import zenoh
from tvf_mesh.net.transport import keep_thread_state
mode, port, rate, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
def session(role):
    c = zenoh.Config()
    c.insert_json5(role + "/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    c.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(c)
if mode == "pub":
    s = session("connect")
    p = s.declare_publisher("bench/thread_state", express=True)
    time.sleep(1.0)
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds + 3.0:
        p.put(b"x" * 100)
        time.sleep(1.0 / rate)
    s.close()
    sys.exit(0)
s = session("listen")
items = []
def cb(sample):
    if mode == "kept":
        keep_thread_state()
    items.append((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))
sub = s.declare_subscriber("bench/**", zenoh.handlers.Callback(cb, indirect=False))
pub = subprocess.Popen([sys.executable, "-c", __CHILD__, "pub", str(port), str(rate), str(seconds)])
time.sleep(2.0)
c0, n0 = time.process_time(), len(items)
time.sleep(seconds)
c1, n1 = time.process_time(), len(items)
pub.wait()
print(json.dumps({"mode": mode, "samples": n1 - n0, "cpu_us_per_sample": (c1 - c0) / max(1, n1 - n0) * 1e6}))
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def measure(mode: str, rate: float, seconds: float) -> dict[str, float]:
    code = CHILD.replace("__CHILD__", repr(CHILD.replace("__CHILD__", "''")))
    r = subprocess.run([sys.executable, "-c", code, mode, str(free_port()), str(rate), str(seconds)],
                       capture_output=True, text=True, timeout=seconds + 60)
    if r.returncode != 0:
        raise SystemExit(f"bench/thread_state.py: the {mode} run failed: {r.stderr[-2000:]}")
    out: dict[str, float] = json.loads(r.stdout.strip().splitlines()[-1])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--rate", type=float, default=2000.0, help="samples a second")
    ap.add_argument("--seconds", type=float, default=6.0, help="measured seconds per run")
    a = ap.parse_args()
    got: dict[str, list[float]] = {"default": [], "kept": []}
    for i in range(a.pairs):
        for mode in (("default", "kept") if i % 2 == 0 else ("kept", "default")):
            m = measure(mode, a.rate, a.seconds)
            got[mode].append(m["cpu_us_per_sample"])
            print(f"{mode:8s} {m['samples']:6.0f} samples  {m['cpu_us_per_sample']:6.1f} us a sample", flush=True)
    kept, base = statistics.median(got["kept"]), statistics.median(got["default"])
    print(f"kept {kept:.1f} us against default {base:.1f} us a sample: ratio {kept / base:.2f} "
          f"({time.strftime('%Y-%m-%d %H:%M')})")


if __name__ == "__main__":
    main()
