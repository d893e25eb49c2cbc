"""`tvf lab` end to end: Example 1 in 10 network namespaces (hub, router, recorder, leader, six
followers) with 10 ms delay and 5 % loss on every host's egress, and the lab's cleanup on success,
on a setup failure and on SIGTERM. Needs root (CI runs as root)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import ROOT, TOPOLOGIES
from tests.hoststall import (
    SlowHost,
    assert_matches_its_replay,
    host_state,
    note_windows,
    once_more_if_the_host_explains,
)
from tvf_mesh.deploy.lab import UDP_ERRORS
from tvf_mesh.errors import LabError
from tvf_mesh.reports.report import tracking_errors
from tvf_mesh.runfile.recording import read_run

pytestmark = [
    pytest.mark.skipif(os.geteuid() != 0, reason="tvf lab needs root (network namespaces, veth, traffic control): "
                                                 "run the suite as root to include it"),
    pytest.mark.timeout(480),  # two attempts where the host explains the first
]

EX1 = TOPOLOGIES / "example1.toml"


def namespaces(prefix: str) -> list[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=True).stdout
    return [ln.split()[0] for ln in out.splitlines() if ln.startswith(prefix)]


def root_links() -> str:
    return subprocess.run(["ip", "-o", "link"], capture_output=True, text=True, check=True).stdout


def tvf(*args: str, timeout: float = 200.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "tvf_mesh.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def record_has_impairment_flag() -> bool:
    return "--impairment-json" in tvf("record", "--help").stdout


@pytest.mark.parametrize("secure", [True, False], ids=["mtls", "insecure"])
def test_example1_in_the_lab_with_10ms_delay_and_5pct_loss(tmp_path: Path, secure: bool) -> None:
    """Datagrams: the 5 % the queue drops are lost samples (each link's delivery ~0.95), not
    retransmission stalls; the error is the twin's that replays the measured links. Held to the
    goals unless the host was slow and saturated; measured once more when the run's worst second
    shows the host."""
    once_more_if_the_host_explains(lambda workdir, seen: _ten_ms_five_pct(workdir, seen, secure), tmp_path)


def _ten_ms_five_pct(tmp_path: Path, seen: dict[str, Any], secure: bool) -> None:
    out = tmp_path / "lab.mcap"
    links_before = root_links()
    slow = SlowHost()
    t0 = time.monotonic()
    r = tvf("lab", str(EX1), "--duration", "30", "--delay", "10ms", "--loss", "5%", "--out", str(out), "--json",
            "--compare-sim", *(() if secure else ("--insecure",)))
    wall = time.monotonic() - t0
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    prefix = re.search(r"namespaces (tvflab-\d+)-\*", r.stderr)
    assert prefix is not None, r.stderr[:500]
    m: dict[str, Any] = json.loads(r.stdout)  # with --json, standard output is the report alone
    note_windows(seen, m)
    assert wall < 180.0, (wall, m["startup_window"], host_state())  # seen 42-45 s; 130 s once at a busy hour
    assert f"report: {tmp_path / 'lab.report.json'}" in r.stderr
    slow.judge(m)
    host = (f"{slow.why}, worst second {m['worst_window']}, tick jitter p99 "
            f"{m['tick_jitter_p99_ms']} ms, misses {m['deadline_miss_fraction']}, recorder lag {m['recorder_lag_max_s']} s")
    # 8 tvf processes report (recorder, leader, six followers; the router sends no statistics)
    assert m["processes"] == 8 and m["agents_with_final_stats"] == [0, 1, 2, 3, 4, 5, 6]
    wire = m["lab_wire_packets"]
    assert set(wire) == {"router", "recorder", "leader", *(f"follower-{i}" for i in range(1, 7))}, wire
    # on the wire: UDP only, every host (QUIC streams and datagrams; the plain lab's QUIC stream and
    # plain datagrams, one a sample: 6 000 in 30 s from each agent)
    assert all(c["tcp"] == 0 and c["udp"] > 1000 for c in wire.values()), wire
    if not secure:
        assert all(c["udp"] >= 5000 for h, c in wire.items() if h != "recorder"), wire
    # the injected loss: the queue dropped 5 % of the packets (seen 3767 of 74 560 = 5.05 %) ...
    counts = json.loads((tmp_path / "lab.netqueue.json").read_text())
    sent = sum(c["packets"] for c in counts.values())
    dropped = sum(c["dropped"] for c in counts.values())
    assert sent > 20000 and 0.04 <= dropped / sent <= 0.06
    # ... and each link lost that share of its samples (sequence gaps; seen 0.947-0.954)
    deliv = {f"{ln['src']}->{ln['dst']}": round(ln["delivery"], 4) for ln in m["links"]}
    # (with where else a sample could have gone: the kernel's queue, the hosts' UDP buffers)
    unasked = ({h: c.get("kernel_dropped") for h, c in m["lab_packets"].items()}, m["lab_udp_errors"])
    # A slow host saturated all run adds up to 2 points of loss at the senders, waiting for a CPU
    # past their queues' depth (a suite run at a slow hour: 0.928, every kernel and UDP counter 0)
    least = slow.bound(0.93, 0.91)
    assert len(deliv) == 9 and all(least <= d <= 0.97 for d in deliv.values()), (deliv, least, unasked, host)
    # every host's UDP counters were read (a namespace per host, fresh: its counters are the run's)
    assert set(m["lab_udp_errors"]) == set(wire) and all(set(c) == set(UDP_ERRORS) for c in m["lab_udp_errors"].values())
    # the injected delay is in the link ages: never below it, and not far above (seen: median
    # 11.0 ms). The p99 is the host's: 12-14 ms in a quiet second, 25-60 ms in the busiest, 26 ms
    # over a run at 93 % busy, 85 ms at 96 %. Over TCP the retransmissions made it 101-266 ms,
    # so the bound below (under TCP's 200 ms timeout) tells datagrams from a stream on any day
    ages = {f"{ln['src']}->{ln['dst']}": (ln["age_rx_ms"]["p50"], ln["age_rx_ms"]["p99"]) for ln in m["links"]}
    assert 10.0 <= m["link_age_ms"]["median"] <= 20.0, (m["link_age_ms"], host)
    assert all(10.0 <= p50 <= 25.0 for p50, _ in ages.values()), (ages, host)
    p99 = float(m["link_age_ms"]["p99"])
    print(f"lab 10 ms / 5 % ({'mtls' if secure else 'insecure'}): delivery {min(deliv.values())}-"
          f"{max(deliv.values())}, link age median {m['link_age_ms']['median']:.2f} ms, p99 {p99:.1f} ms; error "
          f"{m['tracking_error_max_last_10s']:.3f}, twin {m['sim_tracking_error_max_last_10s']:.3f}, ratio "
          f"{m['ratio_to_sim']:.3f}, replay ratio {m['ratio_to_replay']} over {m['replay_coverage']} of the ticks, "
          f"c_max {m['c_max']:.2f}; {host}; wall {wall:.1f} s; dropped unasked (kernel queue, UDP errors) {unasked}")
    # the goal: the p99 of the ages in use <= 15 ms, on a quiet host (2026-12-24 at 51-63 % busy:
    # QUIC with mTLS 13.1-13.4 ms, plain UDP 11.0 ms; at 83-90 % busy and 1.15x a normal day's loop
    # the plain lab gave 15.1 and 19.9 ms). A busy host is held to 40 ms, a slow and saturated one to
    # 150 ms: both still tell datagrams from a stream (TCP's retransmissions: 101-266 ms). Over QUIC
    # each link's p99 over every sample it received is higher (16-22 ms, 11.2-11.9 over plain
    # UDP): QUIC's congestion window holds samples and sends them together, and the older of a
    # pair is never used (docs/reliability.md)
    assert p99 <= slow.bound(slow.unless_busy(15.0, 40.0), 150.0), (p99, ages, host)
    # every message is recorded or counted as shed (a lost datagram to the recorder is counted as
    # not recorded: its observer samples cross an impaired link too)
    shed = m["recorder_dropped"] or {}
    acc = m["accounting"]
    state = (f"recorded fraction {m['recorded_fraction']}, shed {shed}, {host}")
    assert all(a["obs"]["recorded"] >= 0.9 * a["obs"]["sent"] for a in acc.values()), state
    assert m["recorder_lag_max_s"] is not None and m["recorder_lag_max_s"] <= 5.0, state  # seen 0.97-2.8 s
    # the error: the twin replays each link's measured delay and loss. The goal (<= 0.8, <= 1.3x,
    # c bounded): 0.456-0.458, ratio 1.001-1.01 at 63-74 % busy (2026-12-24); at 96-97 % busy (3-4 %
    # deadline misses, ticks up to 0.34 s late, 2026-12-17) 1.2-3.1, ratio 1.9. A slow, saturated
    # host is held to the busy host's bounds: converged and bounded, as the TCP-era test asked
    assert m["c_max"] is not None and m["c_max"] <= 10.0, (m["c_max"], host)
    assert m["ratio_to_sim"] is not None and 0.7 <= m["ratio_to_sim"] <= slow.bound(1.3, 10.0), (m["ratio_to_sim"], host)
    assert m["tracking_error_max_last_10s"] <= slow.bound(0.8, 12.0), (m["tracking_error_max_last_10s"], host)
    assert m["c_bounded"] or slow.slow, (m["c_max"], m["c_growth"], host)
    # what the busy host adds is in the ages: given the run's own sample ages, tick by tick, the
    # simulator computes the run's error to rounding (telemetry is reliable: every row arrives)
    assert_matches_its_replay(m, 1e-3)
    run = read_run(out)
    t, _, err = tracking_errors(run)
    last = (t >= 20.0) & (t <= 30.0)
    assert float(t[-1]) == pytest.approx(30.0, abs=0.1)
    assert float(np.median(err[last])) <= 2.0 and float(err[last].max()) <= 12.0, (
        float(np.median(err[last])), float(err[last].max()), m["ratio_to_sim"], host)
    # the profile is beside the run, and in its manifest once `tvf record` stores it
    prof = json.loads((tmp_path / "lab.impairment.json").read_text())
    assert prof["hosts"]["follower-1"] == {"delay_ms": 10.0, "jitter_ms": 0.0, "loss": 0.05}
    assert "router" not in prof["hosts"] and prof["backend"] in ("netem", "queue")
    assert prof["transport"] == ("quic+tls" if secure else "quic+udp")
    if record_has_impairment_flag():
        assert run.manifest["impairment"] == prof
    # nothing left behind: no namespace of this lab, no new link in the root namespace
    assert namespaces(prefix.group(1)) == []
    assert root_links().count("\n") == links_before.count("\n") and "tvflab" not in root_links()


def test_plain_links_at_20ms_and_30pct_loss_lose_samples_not_seconds(tmp_path: Path) -> None:
    """The grid's 20 ms / 30 % cell over the plain lab's links (plain UDP datagrams): 30 % of the samples
    lost, one by one, none held (QUIC's datagrams: p99 of the tick's sample 28-104 ticks old, the
    error 2.6-5.0x its twin); the error is the twin's. Held to the goals unless the host was slow
    and saturated; measured once more when the run's worst second shows the host."""
    once_more_if_the_host_explains(_twenty_ms_thirty_pct, tmp_path)


def _twenty_ms_thirty_pct(tmp_path: Path, seen: dict[str, Any]) -> None:
    slow = SlowHost()
    r = tvf("lab", str(EX1), "--duration", "30", "--delay", "20ms", "--loss", "30%", "--out", str(tmp_path / "lab.mcap"),
            "--json", "--compare-sim", "--compensation", "derivative", "--insecure")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    m: dict[str, Any] = json.loads(r.stdout)
    note_windows(seen, m)
    slow.judge(m)
    host = f"{slow.why}, worst second {m['worst_window']}"
    assert m["agents_with_final_stats"] == [0, 1, 2, 3, 4, 5, 6], (m["agents_with_final_stats"], host)
    assert m["data_plane"]["links"] == {"udp": {"reliable": 7, "best_effort": 7}}, m["data_plane"]
    wire = m["lab_wire_packets"]
    assert all(c["tcp"] == 0 for c in wire.values()) and all(
        c["udp"] >= 5000 for h, c in wire.items() if h not in ("router", "recorder")), wire
    # loss is loss: each link lost the injected share of its samples (seen 0.69-0.71) ...
    deliv = {f"{ln['src']}->{ln['dst']}": round(ln["delivery"], 4) for ln in m["links"]}
    assert len(deliv) == 9 and all(slow.bound(0.68, 0.66) <= d <= 0.72 for d in deliv.values()), (deliv, host)
    # ... and what arrived is no later than the delay and the host: each link's p99 over every
    # sample it received (seen 24.5-26.4 ms at 64 % busy, 29.7-37.2 at 72-84 % and 1.15x a normal
    # day's loop; QUIC's datagrams: 96-226 ms for one sender alone, bench/datagram_path.py)
    p99 = {k: ln["age_rx_ms"]["p99"] for k, ln in zip(deliv, m["links"], strict=True)}
    assert all(v <= slow.bound(slow.unless_busy(30.0, 60.0), 150.0) for v in p99.values()), (p99, host)
    # the error: the twin replays each link's measured delay and loss (seen ratio 0.995)
    ratio = m["ratio_to_sim"]
    print(f"lab 20 ms / 30 % (plain links): delivery {min(deliv.values())}-{max(deliv.values())}, link age p99 "
          f"{min(p99.values()):.1f}-{max(p99.values()):.1f} ms, error {m['tracking_error_max_last_10s']:.3f}, twin "
          f"{m['sim_tracking_error_max_last_10s']:.3f}, ratio {ratio:.3f}, replay {m['ratio_to_replay']}; {host}")
    assert ratio is not None and slow.bound(0.7, 0.5) <= ratio <= slow.bound(1.3, 10.0), (ratio, host)
    # c_i bounded wherever its twin's is (at 20 ms it keeps rising in both: docs/delay.md)
    assert m["c_bounded"] or not m["sim_c_bounded"] or slow.slow, (m["c_max"], m["c_growth"], m["sim_c_bounded"], host)
    assert_matches_its_replay(m, 1e-3)


def test_a_failure_mid_setup_deletes_what_the_lab_made_and_only_that(tmp_path: Path) -> None:
    from tvf_mesh.deploy.lab import run_lab

    prefix = f"tvflab-{os.getpid()}t"
    squatter = f"{prefix}-follower-3"  # someone else's namespace, in the way of the lab's fifth host
    subprocess.run(["ip", "netns", "add", squatter], check=True)
    try:
        with pytest.raises(LabError, match=rf"ip netns add {squatter}: expected exit 0, got 1"):
            run_lab(str(EX1), str(tmp_path / "x.mcap"), 5.0, prefix=prefix)
        assert namespaces(prefix) == [squatter]
    finally:
        subprocess.run(["ip", "netns", "del", squatter], check=True)
    assert namespaces(prefix) == []


def test_sigterm_stops_every_process_and_deletes_every_namespace(tmp_path: Path) -> None:
    p = subprocess.Popen([sys.executable, "-m", "tvf_mesh.cli", "lab", str(EX1), "--duration", "60", "--delay", "5ms",
                          "--out", str(tmp_path / "t.mcap")], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    prefix = f"tvflab-{p.pid}"
    try:
        end = time.monotonic() + 60
        while len(namespaces(prefix)) < 10 and time.monotonic() < end and p.poll() is None:
            time.sleep(0.2)
        assert len(namespaces(prefix)) == 10  # hub + router, recorder, leader, six followers
        leader_log = tmp_path / "t.logs" / "leader.log"
        while time.monotonic() < end and "epoch" not in (leader_log.read_text() if leader_log.exists() else ""):
            time.sleep(0.2)
        time.sleep(3.0)  # mid-run: the swarm ticks
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=90)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, out[-1500:] + err[-2000:]
    assert "lab: interrupted (SIGINT/SIGTERM); every process stopped cleanly" in err
    assert namespaces(prefix) == []
    # agents stopped first, then the recorder: a whole file with every agent's final statistics
    run = read_run(tmp_path / "t.mcap")
    assert not run.truncated and sorted(run.agents) == [0, 1, 2, 3, 4, 5, 6]
    assert all(any(s.get("final") for s in run.stats[i]) for i in range(7))


def test_cleanup_removes_leftovers_of_dead_labs_only() -> None:
    dead = "tvflab-999999999-hub"  # no such pid
    live = f"tvflab-{os.getppid()}-hub"  # a running process: its lab may still be running
    for ns in (dead, live):
        subprocess.run(["ip", "netns", "add", ns], check=True)
    try:
        r = tvf("lab", "--cleanup", timeout=60)
        assert r.returncode == 0, r.stderr
        assert dead in r.stdout and namespaces(dead) == []
        assert namespaces(live) == [live] and "still running" in r.stdout
    finally:
        for ns in (dead, live):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)

