"""CPU per tick of a real Example 1 follower, and where it goes, next to a bare Zenoh put.

A real ``Follower`` (its own Zenoh session, the default settings: derivative compensation, a state
file, telemetry every 4th tick) is driven tick by tick: each tick its in-neighbours' samples are put
into its inbox as Zenoh's receive thread would, then ``on_tick`` runs as the timer would. The
figure is the tick's own thread CPU time, the same one the agents put in their statistics
(``tick.cpu_p50_us``). Two cases, each measured in this invocation:

* ``alone``: nobody subscribes, so Zenoh's put finds no route (the Python side of the tick);
* ``subscribed``: a second process subscribes to ``tvf/**`` (the recorder's and the out-neighbours'
  place), so every put is routed and sent;

and, as the baseline, a bare zenoh-python publisher putting a payload of the same size at the same
rate to that same subscriber: the floor a tick that publishes once cannot go below. Follower 1 also
ticks through numba's dispatcher instead of the C entry point (tvf_mesh.agents.tick_abi), back to
back and 5 ms apart (as the timer spaces ticks: every tick then starts with cold caches, the case
the live swarm is in).

    .venv/bin/python bench/tick_cost.py [--ticks 4000] [--json out.json]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from tvf_mesh.agents.runtime import Follower, RunSettings, quiet_gc  # noqa: E402
from tvf_mesh.model.design import design  # noqa: E402
from tvf_mesh.model.local import local_view  # noqa: E402
from tvf_mesh.model.topology import load_scenario  # noqa: E402
from tvf_mesh.net.transport import NetConfig, open_session  # noqa: E402
from tvf_mesh.net.wire import encode_observer  # noqa: E402

SUBSCRIBER = """
import sys, time, zenoh
from tvf_mesh.net.transport import NetConfig, open_session
s = open_session(NetConfig()); n = [0]
sub = s.declare_subscriber("tvf/**", lambda _s: n.__setitem__(0, n[0] + 1))
time.sleep(float(sys.argv[1])); print(n[0])
"""


def pct(a: np.ndarray) -> dict[str, float]:
    return {"p10": float(np.percentile(a, 10)), "median": float(np.median(a)), "p99": float(np.percentile(a, 99))}


async def follower_ticks(fid: int, ticks: int, scouting: bool, state_dir: str, abi: bool = True,
                         apart_s: float = 0.0) -> dict[str, float]:
    sc = load_scenario(str(ROOT / "topologies" / "example1.toml"))
    view = local_view(sc, design(sc), fid)
    os.environ["TVF_TICK_ABI"] = "1" if abi else "0"  # the C entry point or numba's dispatcher
    try:
        f = Follower(view, RunSettings(net=NetConfig(scouting=scouting), state_dir=state_dir, duration=None))
    finally:
        os.environ.pop("TVF_TICK_ABI")
    if scouting:
        await asyncio.sleep(2.0)  # the subscriber found, its routes declared
    f.epoch_ns, f.k0 = time.time_ns(), 0
    if f.state_file is not None:  # as Follower.run binds it
        f.core.store_plant_state(f.state_file.head, f.state_file.vals, f.epoch_ns, f.state_file.MAGIC)
    n = f.core.n
    keys = {j: f.keys.obs(j) for j in f.order}
    zeros = np.zeros(n)
    quiet_gc()
    cpu = np.zeros(ticks)
    for k in range(-1, ticks):
        for j in f.order:  # what the receive thread would have queued for this tick
            f.inbox.items.append((keys[j], encode_observer(j, k + 1, (k + 1) * f.dt, time.time_ns(), zeros, zeros,
                                                           inc=1), time.time_ns()))
        f.on_tick(k, time.time_ns())
        if apart_s:
            time.sleep(apart_s)  # as the timer spaces them: the caches cold again at each tick
        if k >= 0:
            cpu[k] = f.ticks.cpu_us[-1]
    f.shutdown()
    return pct(cpu[min(200, ticks // 4):])


def bare_put(ticks: int) -> dict[str, float]:
    s = open_session(NetConfig())  # the agents' session settings and links
    time.sleep(2.0)
    # the agents' observer publisher (tvf_mesh.agents.runtime): best-effort datagrams, DROP
    pub = s.declare_publisher("tvf/bench/obs/1", express=True, congestion_control=zenoh.CongestionControl.DROP,
                              reliability=zenoh.Reliability.BEST_EFFORT)
    time.sleep(0.5)
    payload = b"x" * 166  # an Example 1 observer message
    cpu = np.zeros(ticks)
    for i in range(ticks):
        c0 = time.thread_time_ns()
        pub.put(payload)
        cpu[i] = (time.thread_time_ns() - c0) / 1e3
        time.sleep(0.005)
    pub.undeclare()
    s.close()
    return pct(cpu)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=4000)
    ap.add_argument("--json")
    args = ap.parse_args()
    out: dict[str, Any] = {"ticks": args.ticks, "load_before": os.getloadavg()}
    with tempfile.TemporaryDirectory() as d:
        for fid in (1, 4):  # two in-neighbours each (the leader among 1's)
            out[f"follower{fid}_alone"] = asyncio.run(follower_ticks(fid, args.ticks, False, d))
        # the baseline of the C entry point: numba's dispatcher, back to back and 5 ms apart
        out["follower1_alone_dispatcher"] = asyncio.run(follower_ticks(1, args.ticks, False, d, abi=False))
        for abi in (True, False):
            key = "follower1_alone_5ms_apart" + ("" if abi else "_dispatcher")
            out[key] = asyncio.run(follower_ticks(1, args.ticks // 2, False, d, abi=abi, apart_s=0.005))
        sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, str(3 * args.ticks * 0.006 + 20)],
                               stdout=subprocess.DEVNULL)
        try:
            time.sleep(1.0)
            for fid in (1, 4):
                out[f"follower{fid}_subscribed"] = asyncio.run(follower_ticks(fid, args.ticks, True, d))
            out["bare_put_subscribed"] = bare_put(args.ticks)
        finally:
            sub.kill()
    base = out["bare_put_subscribed"]["median"]
    out["ratio_median_to_bare_put"] = {k: v["median"] / base for k, v in out.items()
                                       if k.startswith("follower") and isinstance(v, dict)}
    out["load_after"] = os.getloadavg()
    for k, v in out.items():
        if isinstance(v, dict) and "median" in v:
            print(f"{k:26s} thread CPU per tick: p10 {v['p10']:7.1f} us  median {v['median']:7.1f} us  "
                  f"p99 {v['p99']:7.1f} us")
    out["ratio_abi_to_dispatcher"] = {
        "back_to_back": out["follower1_alone"]["median"] / out["follower1_alone_dispatcher"]["median"],
        "5ms_apart": out["follower1_alone_5ms_apart"]["median"] / out["follower1_alone_5ms_apart_dispatcher"]["median"],
    }
    print("C entry point against numba's dispatcher (medians): " + ", ".join(
        f"{k} {r:.2f}" for k, r in out["ratio_abi_to_dispatcher"].items()))
    print("ratio of the median to a bare put's: " + ", ".join(
        f"{k} {r:.2f}" for k, r in out["ratio_median_to_bare_put"].items()))
    print(f"load average before {out['load_before'][0]:.2f}, after {out['load_after'][0]:.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
