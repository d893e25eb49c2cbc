"""Idle sessions over a lossy link stay open: a mixed-reliability QUIC link's datagram half keeps
its lease alive with keep-alive datagrams, so at zenoh's 4 per lease a run of 4 lost ones closed
the whole session (the lab's 30 % runs lost followers before the epoch). Real processes in two
network namespaces, iptables dropping a share of the client host's packets. Needs root."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import ROOT
from tvf_mesh.agents.runtime import host_cpu_jiffies, host_steal_ms
from tvf_mesh.deploy.lab import delete_namespace
from tvf_mesh.net.transport import KEEP_ALIVES_PER_LEASE, LINK_LEASE_MS, data_endpoint

pytestmark = [
    pytest.mark.skipif(os.geteuid() != 0, reason="needs root (network namespaces, veth, iptables): "
                                                 "run the suite as root to include it"),
    pytest.mark.timeout(120),
]

LOSS = 0.30  # the lab grid's harshest
IDLE_S = 20.0
SESSIONS = 12

# Opens SESSIONS client sessions with the product's settings (transport.open_session), leaves them
# idle and polls each one's router list every 50 ms; prints the drops (router gone) per session.
CLIENT = """
import json, sys, time
from tvf_mesh.net.transport import NetConfig, open_session
endpoint, n, idle = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
ss = [open_session(NetConfig(mode="client", connect=(endpoint,), scouting=False)) for _ in range(n)]
# a session is up once its router is listed (an open at 30 % loss may list it a moment after it
# returns: counted as a drop at t = 0.05 s before); a drop is a session that was up and is not
up = [len(list(s.info.routers_zid())) > 0 for s in ss]
ever = list(up)
up_at_start = sum(up)
drops = [0] * n
drop_t = []
t0 = last = time.monotonic()
gap = 0.0  # the longest time between two polls: how long this process (its keep-alive task too) was held
while time.monotonic() - t0 < idle:
    for i, s in enumerate(ss):
        now = len(list(s.info.routers_zid())) > 0
        if up[i] and not now:
            drops[i] += 1
            drop_t.append(round(time.monotonic() - t0, 2))
        up[i] = now
        ever[i] = ever[i] or now
    time.sleep(0.05)
    now_t = time.monotonic()
    gap, last = max(gap, now_t - last), now_t
print(json.dumps({"drops": drops, "opened": n, "up_at_start": up_at_start,
                  "came_up": sum(ever), "drop_t": drop_t, "poll_gap_max_s": round(gap, 3)}))
for s in ss:
    s.close()
"""


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


# A drop while the client process was held this long is the host's: a lease (4 s) then saw at most
# 3 keep-alives, all lost with probability 0.3^3 = 2.7 % (and 0.3^10 when none is held back)
HELD_S = 2.0


def _busy(a: list[int] | None, b: list[int] | None) -> float | None:
    """The host's busy fraction between two host_cpu_jiffies readings."""
    return (b[0] - a[0]) / (b[1] - a[1]) if a and b and b[1] > a[1] else None


def _quiet(limit_s: float = 10.0) -> float:
    """Wait (up to limit_s) for half a second with the host's CPUs under half busy: not in the wake
    of the previous test's teardown. Returns the seconds waited."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < limit_s:
        a = host_cpu_jiffies()
        time.sleep(0.5)
        busy = _busy(a, host_cpu_jiffies())
        if busy is None or busy < 0.5:
            break
    return time.monotonic() - t0


def test_idle_sessions_survive_30pct_loss(tmp_path: Path) -> None:
    """Measured once more only when a drop came while the client process was held (HELD_S); the
    second attempt must then pass on its own."""
    first = _idle_sessions(tmp_path / "attempt-1")
    if sum(first["drops"]) and first["poll_gap_max_s"] >= HELD_S:
        print(f"attempt 1: a drop while the client was held {first['poll_gap_max_s']} s (the host's): {first}; "
              "measuring once more")
        first = _idle_sessions(tmp_path / "attempt-2")
    assert first["opened"] == SESSIONS and first["came_up"] == SESSIONS and sum(first["drops"]) == 0, first


def _idle_sessions(tmp_path: Path) -> dict[str, Any]:
    tmp_path.mkdir(parents=True)
    waited = _quiet()
    pre = f"tvfidle{os.getpid() % 100000}"
    r_ns, c_ns = f"{pre}-r", f"{pre}-c"
    endpoint = data_endpoint("10.217.0.1", 7447, secure=False)
    router = None
    try:
        _ip("netns", "add", r_ns)
        _ip("netns", "add", c_ns)
        _ip("link", "add", f"{pre}a", "type", "veth", "peer", "name", f"{pre}b")
        _ip("link", "set", f"{pre}a", "netns", r_ns)
        _ip("link", "set", f"{pre}b", "netns", c_ns)
        _ip("-n", r_ns, "addr", "add", "10.217.0.1/24", "dev", f"{pre}a")
        _ip("-n", c_ns, "addr", "add", "10.217.0.2/24", "dev", f"{pre}b")
        for ns, dev in ((r_ns, f"{pre}a"), (c_ns, f"{pre}b")):
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        # the client host's egress loses LOSS of its packets: its keep-alives, ACKs and handshakes
        subprocess.run(["ip", "netns", "exec", c_ns, "iptables", "-A", "OUTPUT", "-o", f"{pre}b", "-p", "udp", "-m",
                        "statistic", "--mode", "random", "--probability", str(LOSS), "-j", "DROP"], check=True)
        with open(tmp_path / "router.log", "wb") as log:  # the child keeps its own descriptor
            router = subprocess.Popen(["ip", "netns", "exec", r_ns, sys.executable, "-m", "tvf_mesh.cli", "router",
                                       "--listen", endpoint], stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
        time.sleep(2.0)
        t0, cpu0, steal0 = time.monotonic(), host_cpu_jiffies(), host_steal_ms()
        c = subprocess.run(["ip", "netns", "exec", c_ns, sys.executable, "-c", CLIENT, endpoint, str(SESSIONS),
                            str(IDLE_S)], capture_output=True, text=True, timeout=90, cwd=ROOT)
        wall, busy, steal1 = time.monotonic() - t0, _busy(cpu0, host_cpu_jiffies()), host_steal_ms()
        assert c.returncode == 0, c.stdout[-1000:] + c.stderr[-2000:]
        res: dict[str, Any] = json.loads(c.stdout.strip().splitlines()[-1])
        res["host"] = {"busy": None if busy is None else round(busy, 3),
                       "steal_ms": None if steal0 is None or steal1 is None else steal1 - steal0,
                       "waited_for_quiet_s": round(waited, 1)}
        # a lease's worth of consecutive keep-alives lost closes a session: with 4 per 4 s lease a
        # run starts at a given second with probability 0.7 * 0.3^4 (1.4 drops expected in this
        # test's 240 session-seconds; measured 0.33 a minute per session at 30 %, 3.7 at 50 %, as
        # that predicts; with 4 this test saw 4 drops); with 10 per lease 0.7 * 0.3^10 per 0.4 s (0.0025
        # expected here)
        print(f"{SESSIONS} idle sessions for {IDLE_S:.0f} s at {LOSS:.0%} loss, {KEEP_ALIVES_PER_LEASE} keep-alives "
              f"per {LINK_LEASE_MS} ms lease: drops {res['drops']} at t = {res['drop_t']} s; the client held up to "
              f"{res['poll_gap_max_s']} s; host {res['host']}; wall {wall:.1f} s, load {os.getloadavg()}")
        return res
    finally:
        if router is not None:
            router.terminate()
            try:
                router.wait(10)
            except subprocess.TimeoutExpired:
                router.kill()
        for ns in (r_ns, c_ns):
            delete_namespace(ns)
