"""A link cut for 5 s in the netns lab (issues 5, 14): Example 1 with every packet the leader's host
sends dropped from t = 14 s to t = 19 s (tvf_mesh.deploy.netqueue's schedule, set by `tvf lab`'s cuts),
then restored. Needs root."""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import TOPOLOGIES
from tests.hoststall import SlowHost, note_windows, once_more_if_the_host_explains
from tests.integration.test_router_restart import BOUND, recovered
from tests.integration.test_swarm import _host_state
from tvf_mesh.deploy.lab import LinkCut, run_lab
from tvf_mesh.reports.netreport import network_metrics
from tvf_mesh.runfile.recording import read_run

pytestmark = [
    pytest.mark.skipif(os.geteuid() != 0, reason="tvf lab needs root (network namespaces, veth, traffic control): "
                                                 "run the suite as root to include it"),
    pytest.mark.timeout(240),
]

EX1 = TOPOLOGIES / "example1.toml"
# the cut starts well after convergence (~6 s): at t = 8-10 s a busy lab was seen above the 0.6 bound
CUT_FROM, CUT_S, RUN_S = 14.0, 5.0, 34.0


def namespaces(prefix: str) -> list[str]:
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=True).stdout
    return [ln.split()[0] for ln in out.splitlines() if ln.startswith(prefix)]


def test_leader_link_cut_for_5s_followers_degrade_and_recover(tmp_path: Path) -> None:
    once_more_if_the_host_explains(_cut_and_check, tmp_path)


def _cut_and_check(tmp_path: Path, seen: dict[str, Any]) -> None:
    """Every packet the leader's host sends is dropped for t in [14, 19) s. The leader keeps its
    schedule (no publisher blocks: its tick lateness during the cut is measured); followers 1 and 4
    (the only ones hearing the leader) declare it lost 0.2 s in and track its model (degraded); the
    other links lose nothing. QUIC resumes at its next probe after the restore (its probe timeout
    backed off during the cut), so the leader's links return late (figures below); then the error
    falls back under 0.6 and stays there."""
    out = tmp_path / "cut.mcap"
    host = SlowHost()
    t0 = time.monotonic()
    res = run_lab(str(EX1), str(out), RUN_S, cuts=[LinkCut("leader", CUT_FROM, CUT_S)])
    wall = time.monotonic() - t0
    assert set(res.codes.values()) == {0}, res.codes
    assert namespaces(res.prefix) == [], namespaces(res.prefix)
    assert res.backend == "queue" and res.impairment["cuts"] == [
        {"host": "leader", "from_t": CUT_FROM, "duration_s": CUT_S, "loss": 1.0}]
    # netqueue applied the cut and the restore on time (seen: within 1 ms), and dropped what the leader sent
    cut, restore = res.changes["leader"]
    assert (cut["loss"], restore["loss"]) == (1.0, 0.0)
    for c in (cut, restore):
        assert c["t"] is not None and c["planned_t"] is not None and 0.0 <= c["t"] - c["planned_t"] < 0.06, c
    cut_on, cut_off = float(cut["t"] or 0.0), float(restore["t"] or 0.0)
    dropped = res.packets["leader"]["dropped"]
    assert dropped > 0, res.packets
    # the leader's host sent nothing more until QUIC's probe timer fired (backed off during the cut;
    # seen 1.86 s after the restore); every packet on the wire is UDP (QUIC), none TCP
    assert res.protocols and all(c["tcp"] == 0 and c["udp"] > 0 for c in res.protocols.values()), res.protocols
    assert restore["first_packet_t"] is not None
    first_tx = float(restore["first_packet_t"]) - cut_off
    assert 0.0 < first_tx < 4.0, first_tx

    run = read_run(out)
    net = network_metrics(run)
    note_windows(seen, net)
    host.judge(net)
    assert net["agents_with_final_stats"] == [0, 1, 2, 3, 4, 5, 6]
    # a hang, not a slow day: 47-52 s seen; 95 and 100 s twice on a host that had been idle for minutes
    assert wall < 150.0, (wall, res.wall_s, net["startup_s"], net["host_busy"], _host_state())
    links = {(ln["src"], ln["dst"]): ln for ln in net["links"]}
    assert len(links) == 9
    # the report's gap: the leader's two links are silent from the cut until QUIC resumes; the others
    # not, and they lose nothing (seen: delivery 1.0 on all seven)
    back = {}
    for dst in (1, 4):
        ln = links[(0, dst)]
        assert abs(ln["link_gap_from_t"] - cut_on) < 0.05, ln
        assert CUT_S < ln["link_gap_max_s"] < CUT_S + 4.0, ln
        back[dst] = ln["link_gap_from_t"] + ln["link_gap_max_s"]
    quic_delay = max(back.values()) - cut_off
    others_gap = {k: ln["link_gap_max_s"] for k, ln in links.items() if k[0] != 0}
    # (the goal, 0.999, held in three runs with 1.0; a host stall of 110 ms once dropped 18 samples
    # of 2 -> 3 at its sender's queue: best-effort data is dropped, not held, when a stall outlasts it)
    deliv = {k: round(ln["delivery"], 4) for k, ln in links.items() if k[0] != 0}
    # where a loss happened, when one did: the queue's own drops in the kernel (full, or netqueue
    # behind), the receivers' UDP buffers (a process that did not read in time), else the sender.
    # A slow host saturated by the lab all run (a CI run at 97 % busy: 0.9937-0.9978 on the links shown)
    # loses up to 2 % at the senders, whose sending threads wait for a CPU past their queues' depth
    least = host.bound(0.999, 0.98)  # the goal; 1.0 on every link 2026-12-24 (59 % busy)
    assert all(d >= least for d in deliv.values()), (deliv, least, host.why, net["worst_window"], res.packets,
                                                     res.udp_errors)
    # seen: 25-220 ms (the router's forwarding to the cut host can hold the others' data briefly)
    assert max(others_gap.values()) < 1.0, others_gap
    assert net["link_gap_max_s"] == max(ln["link_gap_max_s"] for ln in links.values())
    # 1 and 4 degraded: the leader declared lost 0.2 s in, its model tracked until its samples were back
    finals = {a: [m for m in v if m.get("final")][-1] for a, v in run.stats.items() if a != 0}
    for a in (1, 4):
        ep = finals[a]["leader_lost"]
        assert ep["episodes"] >= 1 and not ep["degraded_now"], ep  # a late sample can add a short one
        last = ep["longest"]
        assert 0.2 <= last["detected_after_s"] <= 0.21 and abs(last["from_t"] - (cut_on + 0.2)) < 0.05, last
        # the first fresh sample ends it, or the leader's token when zenoh's replacing of the leader's
        # session takes the old token away after that (seen: gone 0.11 s, back 0.32 s after the samples)
        ends = max(back[a], last.get("token_back_t", 0.0))
        assert -0.03 < last["to_t"] - ends < 0.3, (last, back[a])  # telemetry: 20 ms apart
        if "token_gone_t" in last:
            assert "token_back_t" in last and last["token_gone_t"] <= last["token_back_t"] <= last["to_t"], last
        tel = run.agents[a]
        deg = tel["degraded"]
        assert deg[(tel.t > cut_on + 0.25) & (tel.t < cut_off)].min() == 1
        assert deg[(tel.t < cut_on) | (tel.t > last["to_t"] + 0.05)].mean() < 0.01  # at most short hiccups
    # the others never knew: no episode, no stale edge; and every follower kept ticking (telemetry every 20 ms)
    for a in (2, 3, 5, 6):
        assert finals[a]["leader_lost"]["episodes"] == 0 and finals[a]["stale_edge_ticks"] == 0, finals[a]
    tel_gap = {a: float(np.max(np.diff(run.agents[a].t))) for a in range(1, 7)}
    assert max(tel_gap.values()) < 0.05, tel_gap
    # the leader kept its schedule through the cut: no put waits on the network (every publisher
    # drops on a full queue; seen: lateness during the cut 4.5-12.2 ms, longest put 0.14-0.24 ms)
    # The leader's final statistics carry its lateness per second (its telemetry and periodic
    # statistics of the cut are lost: its session's 2 s lease expired, and what was queued went
    # with it); its ticks start at k0, one second = 200 ticks from there
    final0 = [m for m in run.stats[0] if m.get("final")][-1]
    lead = final0["tick"]
    per_s = np.asarray(lead["late_max_ms_per_s"], dtype=np.float64)
    t0_s = int(final0["k0"]) / 200.0
    secs = np.arange(per_s.size) + t0_s
    late_cut = float(per_s[(secs >= cut_on - 1.0) & (secs < cut_off)].max())

    def others_late(lo: float, hi: float) -> float:
        """The followers' largest lateness in [lo, hi): what the host did to everyone at once."""
        worst = 0.0
        for aid, recs in run.stats.items():
            fin = [m for m in recs if m.get("final")]
            if aid == 0 or not fin or "late_max_ms_per_s" not in fin[-1]["tick"]:
                continue
            v = np.asarray(fin[-1]["tick"]["late_max_ms_per_s"], dtype=np.float64)
            s_ = np.arange(v.size) + int(fin[-1]["k0"]) / 200.0
            sel = v[(s_ >= lo) & (s_ < hi)]
            worst = max(worst, float(sel.max()) if sel.size else 0.0)
        return worst

    followers_late = others_late(cut_on - 1.0, cut_off)
    timing = net["agent_timing"]["0"]
    # The goal, 20 ms, where the host is not slow and saturated (3.6 ms at 59 % busy, 2026-12-24);
    # a host 97-99 % busy made every agent late together (the leader 38 and 67 ms, the followers as
    # late), so a slow, saturated one is held to 60 ms, or to what the followers' own lateness shows.
    # The longest put likewise: 0.14-0.24 ms, once 31 ms at 98 % busy, a preemption inside the call.
    # The old reliable BLOCK publishers held the leader 5 s, which every bound still catches
    host_allows = 1.5 * followers_late + 10.0
    assert late_cut <= max(host.bound(20.0, 60.0), host_allows) and timing["put_max_ms"] < max(5.0, min(host_allows, 100.0)), (
        late_cut, followers_late, timing, net["host_busy"], net["worst_window"])
    lost = {d: links[(0, d)]["lost"] for d in (1, 4)}
    # recovery: back under the steady-state bound (seen: 0.24-5.4 s after the restore; 11.3 and 11.6 s
    # once each on a busy hour, every agent 45-87 ms late after the restore), under it for the last 5 s
    # (an emulated slow host, 99 % busy: the tail 0.69 over the last 5 s; a slow, saturated host is held to 1.0)
    before, peak, back_s, tail = recovered(run, cut_on, cut_off, 15.0, host.bound(BOUND, 1.0))
    gap_txt = ", ".join(f"0->{d} {links[(0, d)]['link_gap_max_s']:.2f}" for d in (1, 4))
    print(f"lab link cut (leader's host, t = {cut_on:.3f} -> {cut_off:.3f} s): {dropped} packets dropped; the host's "
          f"first packet {first_tx:.2f} s after the restore; leader links back at t = "
          f"{', '.join(f'{b:.2f}' for b in back.values())} s (QUIC delay {quic_delay:.2f} s), gap "
          f"{gap_txt} s, other links' gap "
          f"max {max(others_gap.values()) * 1e3:.0f} ms; followers 1, 4 degraded from t = "
          f"{finals[1]['leader_lost']['last']['from_t']:.2f} to {finals[1]['leader_lost']['last']['to_t']:.2f} s; "
          f"leader tick late up to {late_cut:.1f} ms during the cut (followers {followers_late:.1f} ms), "
          f"{lead['late_max_ms']:.1f} ms over the run "
          f"({lead['deadline_misses']} deadline misses), longest put {timing['put_max_ms']:.2f} ms, "
          f"observer messages lost 0->1 {lost[1]}, 0->4 {lost[4]}; followers' telemetry gap max "
          f"{max(tel_gap.values()) * 1e3:.0f} ms; error before {before:.3f}, peak {peak:.1f}, back under {BOUND} "
          f"{back_s:.2f} s after the restore ({back_s - quic_delay:.2f} s after the links), last 5 s {tail:.3f}; "
          f"wall {wall:.1f} s")
