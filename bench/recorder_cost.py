"""Per-message cost of the recorder's hot path: decode + validate + encode + MCAP write, amortised.

    .venv/bin/python bench/recorder_cost.py [--seconds 10] [--profile]

Feeds real wire messages in the mix the recorder receives in Example 1 (7 agents; observer samples
at 200 Hz carried by observer logs of 4 ticks, tvf_mesh.net.wire.encode_obs_log; telemetry at 50 Hz;
statistics with link records at 1 Hz) through the recorder's decode-and-write path
(tvf_mesh.agents.recorder.RecordSink, with the Foxglove scene) into a real RunWriter on a temporary
file, closes it and reads it back. Prints µs per MCAP message written (the recorder's figure
``cost_us``, target <= 20), in CPU time of the thread (time.thread_time: other work on the machine
does not count).
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import pstats
import statistics
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from tvf_mesh.net.keys import SwarmKeys
from tvf_mesh.net.wire import Decoder, encode_obs_log, encode_observer, encode_record
from tvf_mesh.runfile.recording import RunWriter, read_run
from tvf_mesh.runfile.scene import builder_for

SWARM = "example1"
EDGES = [SimpleNamespace(src=s, dst=d) for s, d in ((0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 6), (6, 1))]
AGENTS = 7
N = 6


def messages(seconds: float, rate: float = 200.0, tel_rate: float = 50.0) -> list[tuple[str, bytes, int]]:
    keys = SwarmKeys(SWARM)
    rng = np.random.default_rng(1)
    out: list[tuple[str, bytes, int]] = []
    t0 = time.time_ns()
    seq = {(k, a): 0 for k in ("obs", "tel", "stats") for a in range(AGENTS)}
    ticks = int(seconds * rate)
    every = int(round(rate / tel_rate))
    logs: dict[int, list[bytes]] = {a: [] for a in range(AGENTS)}
    for k in range(ticks):
        t = k / rate
        for a in range(AGENTS):
            now = t0 + int(t * 1e9) + a * 1000
            if k % every == 0:
                body: dict[str, Any] = {
                    "role": "leader" if a == 0 else "follower",
                    "x": rng.normal(size=N).tolist(), "y": rng.normal(size=N - 1).tolist(),
                    "w": rng.normal(size=N).tolist(), "u": rng.normal(size=3).tolist(), "late_ms": 0.1,
                }
                if a:
                    body |= {"h": rng.normal(size=N).tolist(), "v": rng.normal(size=N).tolist(), "c": 2.0,
                             "src": [a - 1], "age_tick_ms": [5.0], "age_rx_ms": [0.5], "degraded": 0}
                out.append((keys.telemetry(a), encode_record("tel", a, seq["tel", a], t, now, body, inc=1), now + 500_000))
                seq["tel", a] += 1
            if k % int(rate) == 0:
                links = {} if a == 0 else {str(a - 1): {
                    "src": a - 1, "received": k, "lost": 0, "reordered": 0, "delivery": 1.0,
                    "age_rx_ms": {"p50": 0.5, "p99": 1.0, "max": 2.0}, "age_tick_ms": {"p50": 5.0, "p99": 9.9, "max": 10.0},
                    "age_steps": {"1": k}}}
                body = {"role": "leader" if a == 0 else "follower", "final": False, "pid": 1, "host": "vm",
                        "tick": {"ticks": k, "late_p99_ms": 0.2, "jitter_p99_ms": 0.1}, "sent": {"obs": k, "tel": k // 4},
                        "links": links}
                out.append((keys.stats(a), encode_record("stats", a, seq["stats", a], t, now, body, inc=1), now + 500_000))
                seq["stats", a] += 1
            w, v = rng.normal(size=N), rng.normal(size=N)
            logs[a].append(encode_observer(a, seq["obs", a], t, now, w, v, inc=1))
            seq["obs", a] += 1
            if k % every == every - 1:  # as the agents do: right after the tick's sample
                out.append((keys.obslog(a), encode_obs_log(logs[a]), now + 300_000))
                logs[a] = []
    return out


def run(seconds: float, profile: bool, repeat: int = 5) -> float:
    from tvf_mesh.agents.recorder import RecordSink

    msgs = messages(seconds)
    # as in the recorder: no full collections over the many objects (Recorder.__init__)
    gc.collect()
    gc.freeze()
    gc.set_threshold(700, 10, 1_000_000)
    full: list[float] = []
    decode_only: list[float] = []
    got = size = 0
    for _ in range(repeat):
        dec = Decoder(SwarmKeys(SWARM), N)
        t0 = time.thread_time()
        for key, payload, _rx in msgs:
            if "/obslog/" in key:
                dec.decode_log(key, payload)
            else:
                dec.decode(key, payload)
        decode_only.append((time.thread_time() - t0) / len(msgs) * 1e6)
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "bench.mcap"
            writer = RunWriter(path, {"format": "tvf_mesh.run/1", "swarm": SWARM}, flush_interval_s=0.5)
            sink = RecordSink(writer, Decoder(SwarmKeys(SWARM), N), SWARM,
                              builder_for(SWARM, range(1, AGENTS), 0, EDGES, (0, 1)))
            prof = cProfile.Profile() if profile else None
            if prof is not None:
                prof.enable()
            t0 = time.thread_time()
            written = 0
            for key, payload, rx in msgs:
                written += sink.write(key, payload, rx)
            writer.close()
            full.append((time.thread_time() - t0) / written * 1e6)
            if prof is not None:
                prof.disable()
                pstats.Stats(prof).sort_stats("cumulative").print_stats(25)
                profile = False
            run_ = read_run(path)
            got = sum(run_.counts.values())
            size = path.stat().st_size
    us = statistics.median(full)
    print(f"{len(msgs)} wire messages ({seconds:g} s of Example 1) -> {got} MCAP messages, {size / 1e6:.2f} MB, "
          f"{repeat} repeats: {us:.1f} us per message written, median (min {min(full):.1f}); decode + validate "
          f"{statistics.median(decode_only):.1f} us per wire message (min {min(decode_only):.1f}); "
          f"{us * got / seconds / 1e4:.1f} % of a core at {got / seconds:.0f} msg/s")
    return us


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    run(a.seconds, a.profile, a.repeat)


if __name__ == "__main__":
    main()
