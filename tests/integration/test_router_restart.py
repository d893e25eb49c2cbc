"""The Zenoh router of a routed swarm killed (SIGKILL) mid-run and restarted on the same endpoint
(issue 5): every process is a client of `tvf router`, so for the outage nothing reaches anyone.
The clients reconnect on their own (zenoh re-declares their subscribers, publishers and liveliness
tokens; transport.CLIENT_RETRY retries every 0.1-0.5 s) and the run continues."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import ROOT
from tests.hoststall import SlowHost, note_windows, once_more_if_the_host_explains
from tests.integration.test_faults import _recovery, _swarm, excused
from tests.integration.test_swarm import unique_topology
from tvf_mesh.deploy.plan import router_health
from tvf_mesh.net.transport import LINK_LEASE_MS, data_endpoint
from tvf_mesh.reports.netreport import network_metrics
from tvf_mesh.reports.report import tracking_errors
from tvf_mesh.runfile.recording import RunData, read_run

pytestmark = pytest.mark.timeout(240)

BOUND = 0.6  # Example 1's steady-state error bound (the fault tests' recovery criterion)


def recovered(run: RunData, fault_t: float, back_t: float, within_s: float,
              bound: float = BOUND) -> tuple[float, float, float, float]:
    """The tracking error under `bound` over the 2 s before the fault, its peak after it, how long after
    `back_t` it is back under `bound` for good (asserted < within_s), and its max over the last 5 s
    (asserted under `bound`): (before, peak, back after, last 5 s). A moment after a pause of the whole
    host is left out of the last two (test_faults.excused). `bound`: BOUND, or a slow, saturated
    host's (tests.hoststall.SlowHost: its steady state is higher, e.g. a compose twin of 0.70)."""
    t, _, mx = tracking_errors(run)
    before = float(mx[(t > fault_t - 2.0) & (t < fault_t)].max())
    peak = float(mx[t > fault_t].max())
    skip = excused(run, t, back_t)
    back_s, tail = _recovery(t, mx, back_t, bound, skip=skip)
    # on failure, say when it was above (and the stalls of single agents, which are not excused)
    above = t[(t > back_t) & (mx > bound) & ~skip]
    late = {a: s["late_ms"].reshape(-1)[s.t > back_t] for a, s in run.agents.items() if s.get("late_ms") is not None}
    where = (f"above {bound} at t = {above.min():.2f}..{above.max():.2f} s ({above.size} samples); largest "
             f"lateness after t = {back_t:.2f} s per agent: "
             + ", ".join(f"{a} {np.max(v, initial=0.0):.0f} ms" for a, v in late.items())) if above.size else ""
    assert before < bound, (before, bound)
    assert back_s < within_s, (back_s, within_s, bound, where)
    assert tail < bound, (tail, bound, where)
    return before, peak, back_s, tail


def _router(ep: str, log: Path) -> tuple[subprocess.Popen[bytes], int]:
    """`tvf router` on `ep`; returns it and the wall time (ns) its listener is up from."""
    port = int(ep.split("?", 1)[0].rsplit(":", 1)[1])
    with open(log, "ab") as fh:
        p = subprocess.Popen([sys.executable, "-m", "tvf_mesh.cli", "router", "--listen", ep], cwd=ROOT,
                             stdout=fh, stderr=subprocess.STDOUT)
    end = time.monotonic() + 30
    while time.monotonic() < end and p.poll() is None:
        if subprocess.run([sys.executable, "-c", router_health(port)]).returncode == 0:  # the deployment's probe
            return p, time.time_ns()
        time.sleep(0.01)
    p.kill()
    raise AssertionError(f"router on {ep} not listening: {log.read_text()[-1000:]}")


def test_router_sigkill_restart_clients_reconnect_and_the_run_continues(tmp_path: Path) -> None:
    once_more_if_the_host_explains(_restart_and_check, tmp_path)


def _restart_and_check(tmp_path: Path, seen: dict[str, Any]) -> None:
    """Example 1 through `tvf router` (every process a client, no scouting). At t ~ 10 s the router
    is SIGKILLed and 2 s later started again on the same endpoint (it accepts 0.2-0.6 s after
    that: Python's and Zenoh's start-up; 1.6-2.9 s while `tvf router` imported the agents' code). Every client reconnects within 0.5 s of its return, every link carries
    samples again, the followers hearing the leader ran degraded on its model meanwhile (and the
    others too: the leader's token went with the router), the error is back under 0.6 and stays
    there, every agent exits 0 with its final statistics recorded."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ep = data_endpoint("127.0.0.1", port, secure=False)  # the product's links (QUIC, datagrams)
    rlog = tmp_path / "router.log"
    host = SlowHost()
    router, _ = _router(ep, rlog)
    topo = unique_topology(tmp_path, "example1", "rtr")
    out = tmp_path / "run.mcap"
    swarm = _swarm(topo, out, 28.0, "--mode", "client", "--connect", ep, "--no-scouting")
    log0 = tmp_path / "run.logs" / "leader-0.log"
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < 90 and (not log0.exists() or "first tick" not in log0.read_text()):
            assert swarm.poll() is None, swarm.communicate()[1][-2000:]
            time.sleep(0.1)
        time.sleep(11.0)  # about t = 10 s: converged
        kill_ns = time.time_ns()
        os.kill(router.pid, signal.SIGKILL)
        router.wait()
        time.sleep(2.0)
        router, up_ns = _router(ep, rlog)
        stdout, err = swarm.communicate(timeout=150)
    finally:
        if swarm.poll() is None:
            swarm.kill()
        router.send_signal(signal.SIGINT)
        router.wait(timeout=20)
    # every agent process exited 0 (the launcher exits non-zero naming any that did not)
    assert swarm.returncode == 0, stdout[-1000:] + err[-2000:]
    run = read_run(out)
    net = network_metrics(run)
    note_windows(seen, net)
    host.judge(net)
    assert net["agents_with_final_stats"] == [0, 1, 2, 3, 4, 5, 6]
    epoch_ns = int(run.stats[0][-1]["epoch_ns"])
    t_kill, t_up = (kill_ns - epoch_ns) / 1e9, (up_ns - epoch_ns) / 1e9
    downtime = t_up - t_kill
    assert 8.0 < t_kill < 13.0 and 2.0 < downtime < 4.5, (t_kill, downtime)
    # the exchange resumed on every link (9 edges): the receivers used new samples after the restart
    # at the telemetry rate, and the longest interval without one spans the outage plus the reconnect
    links = {(ln["src"], ln["dst"]): ln for ln in net["links"]}
    assert sorted(links) == [(0, 1), (0, 4), (1, 2), (2, 3), (3, 1), (3, 6), (4, 5), (5, 6), (6, 4)]
    fresh: dict[tuple[int, int], int] = {}
    for (src, dst), ln in links.items():
        tel = run.agents[dst]
        e = list(tel["src"][-1].astype(int)).index(src)
        after = tel.t > t_up + 1.0
        used = tel.t[after] - tel["age_tick_ms"][after, e] / 1e3
        fresh[(src, dst)] = int(np.unique(used[np.isfinite(used)]).size)
        # one per telemetry row (50 Hz) but where the row's tick used the row before's sample; a slow
        # host saturated all run delays ticks and samples alike (an emulated one: 0.8 of them)
        assert fresh[(src, dst)] > host.bound(0.9, 0.7) * 50 * (float(tel.t[-1]) - t_up - 1.0), (
            src, dst, fresh[(src, dst)], host.why)
        gap, gap_from = ln["link_gap_max_s"], ln["link_gap_from_t"]
        assert abs(gap_from - t_kill) < 0.1, (src, dst, gap_from, t_kill)
        # a client finds the dead router when its link's lease expires (no reset over UDP), then
        # reconnects within its retry period once the router is back
        lease = LINK_LEASE_MS / 1e3
        assert downtime - 0.05 < gap < max(downtime, lease) + 1.0, (src, dst, gap, downtime)
    # the last link back had its first new sample soon after the router's return, or after the
    # lease when that ends later (seen: 0.37 s over TCP; over QUIC 0.77 and 1.08 s with a 2 s lease)
    reconnect = max(ln["link_gap_from_t"] + ln["link_gap_max_s"] for ln in links.values()) - t_up
    assert 0.0 < reconnect < max(0.0, LINK_LEASE_MS / 1e3 - downtime) + 1.5, (reconnect, downtime)
    # the recorder reconnected too: every sender's observer stream in the file resumes
    for aid, obs in run.observers.items():
        rec = (obs.log_time_ns - epoch_ns) / 1e9
        assert ((rec > t_kill + 0.05) & (rec < t_up)).sum() == 0, aid  # nothing recorded while the router was down
        assert (rec > t_up).sum() > 0.9 * 200 * (28.0 - t_up - 1.0), aid
    # degraded meanwhile: 1 and 4 lost the leader's samples (after the 0.2 s timeout); the others
    # may have lost its token with the router (over TCP they always did: the reset ended their link
    # at once; over QUIC their link ends when its lease expires, and when the router is back by then
    # the token's removal and return can fall together: seen 0-4 of them); over by the end
    finals = {a: [m for m in v if m.get("final")][-1] for a, v in run.stats.items() if a != 0}
    spans: list[tuple[float, float]] = []
    for a in range(1, 7):
        ep_ = finals[a]["leader_lost"]
        assert ep_["episodes"] >= (1 if a in (1, 4) else 0) and not ep_["degraded_now"], (a, ep_)
        if not ep_["episodes"]:
            continue
        last = ep_["longest"]
        # 1 and 4 miss the leader's samples (0.2 s timeout); the others learn it from its token, which
        # goes when their link's lease expires: over QUIC a dead router sends no reset (TCP's did),
        # so within the lease (transport.LINK_LEASE_MS; seen 1.94 s with 2 s)
        detect = 0.25 if a in (1, 4) else LINK_LEASE_MS / 1e3 + 0.5
        back = max(0.0, LINK_LEASE_MS / 1e3 - downtime) + 1.0  # over when the links are back (above)
        assert -0.05 < last["from_t"] - t_kill < detect and 0 < last["to_t"] - t_up < back, (a, last)
        spans.append((last["from_t"], last["to_t"]))
        deg, tt = run.agents[a]["degraded"], run.agents[a].t
        # at most short hiccups after the reconnect (a late sample under load: one of 0.26 s seen in
        # CI, none here), none over the last 5 s
        hiccups_s = float(deg[tt > t_up + 1.0].sum()) * float(np.median(np.diff(tt)))
        assert hiccups_s < 0.5 and deg[tt > tt[-1] - 5.0].max() == 0, (a, hiccups_s)
    # ... and their neighbours' samples, older than 0.5 s, were left out (stale edges)
    assert all(finals[a]["stale_edge_ticks"] > 0 for a in (2, 3, 5, 6)), {a: finals[a]["stale_edge_ticks"] for a in finals}
    # recovery: back under the steady-state bound (seen: 3.4-3.5 s after the return), under it for the last 5 s
    before, peak, back_s, tail = recovered(run, t_kill, t_up, 8.0, host.bound(BOUND, 1.0))
    per_link = ", ".join(f"{s}->{d} {ln['link_gap_max_s']:.2f}" for (s, d), ln in sorted(links.items()))
    print(f"router SIGKILL at t = {t_kill:.2f} s, accepting again at t = {t_up:.2f} s (down {downtime:.2f} s); "
          f"clients reconnected {reconnect:.2f} s after; link gaps "
          f"{min(ln['link_gap_max_s'] for ln in links.values()):.2f}-"
          f"{max(ln['link_gap_max_s'] for ln in links.values()):.2f} s "
          f"({per_link}); "
          f"fresh samples per link after the restart {min(fresh.values())}-{max(fresh.values())}; followers 1-6 "
          f"degraded from t = {min(a for a, _ in spans):.2f}-{max(a for a, _ in spans):.2f} to "
          f"{min(b for _, b in spans):.2f}-{max(b for _, b in spans):.2f} s; error before "
          f"{before:.3f}, peak {peak:.2f}, back under {BOUND} {back_s:.1f} s after the router returned, "
          f"{tail:.3f} over the last 5 s")
