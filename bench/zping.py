"""Bare zenoh-python one-way latency at a fixed rate: the floor tvf_mesh's observer messages are
held against (bench/net.py runs both in one invocation).

    zping.py sub KEY COUNT OUT.json [IDX]      # records receive - send (ns) of COUNT messages
    zping.py pub KEY COUNT RATE SIZE [NSUBS]   # COUNT puts of SIZE bytes at RATE Hz, send stamp inside,
                                               # once NSUBS subscribers are ready (fan-out)
Same session settings as the agents (tvf_mesh.net.transport: peer mode, the mixed-reliability QUIC
loopback listener, multicast scouting), BLOCK.
With ZPING_SCHED=agent both ends also get the agents' scheduling with --net-priority (tvf_mesh.net.sched):
Zenoh's threads at SCHED_FIFO NET_PRIORITY, the publishing thread at TICK_PRIORITY (like a tick),
the subscriber's callback on Zenoh's receive thread (tvf_mesh.net.transport.on_receive_thread); the
like-for-like control for a swarm on the same machine.
"""

from __future__ import annotations

import json
import os
import struct
import sys
import time
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tvf_mesh.net.transport import NetConfig, open_session

AGENT_SCHED = os.environ.get("ZPING_SCHED") == "agent"
if AGENT_SCHED:
    from tvf_mesh.net.sched import NET_PRIORITY, TICK_PRIORITY
    from tvf_mesh.net.transport import NetThreads, on_receive_thread

    THREADS = NetThreads(NET_PRIORITY)


def rescan() -> None:
    if AGENT_SCHED:
        THREADS.scan()


def session() -> zenoh.Session:
    return open_session(NetConfig())  # the agents' own session settings and links


def sub(key: str, count: int, out: str, idx: int = 0) -> None:
    s = session()
    lat: list[int] = []

    def cb(sample: zenoh.Sample) -> None:
        rx = time.time_ns()
        sent = struct.unpack_from("<q", sample.payload.to_bytes())[0]
        lat.append(rx - sent)

    sb = s.declare_subscriber(key, on_receive_thread(cb, True) if AGENT_SCHED else cb)
    tok = s.liveliness().declare_token(f"{key}/ready/{idx}")
    deadline = time.monotonic() + 60 + count / 50
    seen, quiet_since = 0, time.monotonic()
    # best-effort samples (the agents' observer publisher) can be lost: once samples stopped coming
    # for 2 s after the first, the publisher is done and the lost ones are not coming
    while len(lat) < count and time.monotonic() < deadline:
        rescan()
        time.sleep(0.05)
        if len(lat) != seen:
            seen, quiet_since = len(lat), time.monotonic()
        elif seen and time.monotonic() - quiet_since > 2.0:
            break
    tok.undeclare()
    sb.undeclare()
    s.close()
    with open(out, "w") as f:
        json.dump(lat, f)


def pub(key: str, count: int, rate: float, size: int, nsubs: int = 1) -> None:
    s = session()
    ready: set[str] = set()
    ls = s.liveliness().declare_subscriber(f"{key}/ready/*", lambda smp: ready.add(str(smp.key_expr)), history=True)
    while len(ready) < nsubs:
        time.sleep(0.01)
    time.sleep(1.0)
    # as the agents' observer publisher: best-effort (a QUIC datagram), DROP
    p = s.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP, express=True,
                            reliability=zenoh.Reliability.BEST_EFFORT)
    rescan()
    if AGENT_SCHED:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(TICK_PRIORITY))
        except OSError as e:  # as an agent would: tick at the normal policy
            print(f"zping: SCHED_FIFO refused ({e})", file=sys.stderr)
    period = 1.0 / rate
    t0 = time.monotonic() + 0.1
    pad = b"\0" * max(0, size - 8)
    for k in range(count):
        due = t0 + k * period
        d = due - time.monotonic()
        if d > 0:
            time.sleep(d)
        p.put(struct.pack("<q", time.time_ns()) + pad)
        if k % 200 == 0:
            rescan()
    time.sleep(0.5)
    ls.undeclare()
    s.close()


if __name__ == "__main__":
    if sys.argv[1] == "sub":
        sub(sys.argv[2], int(sys.argv[3]), sys.argv[4], int(sys.argv[5]) if len(sys.argv) > 5 else 0)
    else:
        pub(sys.argv[2], int(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5]),
            int(sys.argv[6]) if len(sys.argv) > 6 else 1)
