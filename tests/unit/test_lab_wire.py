"""The lab's per-protocol packet counts (what is on the wire) and the followers' clock-offset bound
in a lab that delays the epoch beacon: pure parts of tvf_mesh.deploy.lab."""

from __future__ import annotations

from pathlib import Path

from tests.conftest import TOPOLOGIES
from tvf_mesh.agents.runtime import DEFAULT_MAX_CLOCK_OFFSET
from tvf_mesh.deploy.lab import (
    LOSSY_BEACON_S,
    Layout,
    Netem,
    clock_bound,
    count_commands,
    layout,
    parse_protocol_counts,
)
from tvf_mesh.deploy.plan import make_plan
from tvf_mesh.model.topology import load_scenario

EX1 = TOPOLOGIES / "example1.toml"


def _lay() -> Layout:
    return layout(make_plan(load_scenario(EX1), "example1.toml", duration=5.0), "tvflab-7")


def test_count_rules_one_per_host_and_protocol_and_their_counters_read_back() -> None:
    lay = _lay()
    cmds = count_commands(lay)
    rules = [c for c in cmds if "iptables" in c]
    assert len(rules) == 2 * len(lay.hosts) and all("-j" not in c for c in rules)  # count only, no target
    v_router, v_leader = lay.host("router").veth, lay.host("leader").veth
    saved = "\n".join([
        "*filter", ":FORWARD ACCEPT [0:0]",
        f"[95499:123] -A FORWARD -p udp -m physdev --physdev-in {v_router}",
        f"[0:0] -A FORWARD -p tcp -m physdev --physdev-in {v_router}",
        f"[4842:77] -A FORWARD -p udp -m physdev --physdev-in {v_leader}",
        f"[3:180] -A FORWARD -p tcp -m physdev --physdev-in {v_leader}",
        # the queue's rule (a target) and someone else's interface are not ours
        f"[5067:9] -A FORWARD -m physdev --physdev-in {v_leader} -j NFQUEUE --queue-num 3 --queue-bypass",
        "[7:7] -A FORWARD -p udp -m physdev --physdev-in vXX",
        "COMMIT",
    ])
    assert parse_protocol_counts(saved, lay) == {"router": {"udp": 95499, "tcp": 0}, "leader": {"udp": 4842, "tcp": 3}}
    assert parse_protocol_counts("", lay) == {}


def test_the_clock_bound_widens_by_the_delay_the_beacon_crosses() -> None:
    assert clock_bound({}) is None
    assert clock_bound({"follower-1": Netem(0.05)}) is None  # a follower's egress: not on the beacon's path
    assert clock_bound({"leader": Netem(0.05, 0.002)}) == DEFAULT_MAX_CLOCK_OFFSET + 0.052
    assert clock_bound({"leader": Netem(0.02), "router": Netem(0.01)}) == DEFAULT_MAX_CLOCK_OFFSET + 0.03
    # a lossy host: a beacon may wait for QUIC's retransmission
    assert clock_bound({"leader": Netem(0.05, 0.0, 0.3)}) == DEFAULT_MAX_CLOCK_OFFSET + 0.05 + LOSSY_BEACON_S
    plan = make_plan(load_scenario(EX1), "example1.toml", max_clock_offset=0.1)
    assert plan.service("follower-2").args[-6:-4] == ("--max-clock-offset", "0.1")
    assert "--max-clock-offset" not in plan.service("leader").args


def test_udp_errors_and_the_kernels_queue_drops_are_read_from_their_proc_files(tmp_path: Path) -> None:
    from tvf_mesh.deploy.lab import UDP_ERRORS, parse_udp_errors
    from tvf_mesh.deploy.netqueue import kernel_queue_drops

    # /proc/net/snmp as this kernel writes it (Udp and UdpLite share the layout; the first pair counts)
    snmp = ("Ip: Forwarding DefaultTTL\nIp: 1 64\n"
            "Udp: InDatagrams NoPorts InErrors OutDatagrams RcvbufErrors SndbufErrors InCsumErrors IgnoredMulti MemErrors\n"
            "Udp: 74210 3 17 75002 17 0 0 0 0\n"
            "UdpLite: InDatagrams NoPorts InErrors OutDatagrams RcvbufErrors SndbufErrors InCsumErrors IgnoredMulti MemErrors\n"
            "UdpLite: 0 0 0 0 0 0 0 0 0\n")
    assert parse_udp_errors(snmp) == {"InErrors": 17, "RcvbufErrors": 17, "SndbufErrors": 0, "MemErrors": 0}
    assert set(parse_udp_errors(snmp)) == set(UDP_ERRORS)
    assert parse_udp_errors("") == {} and parse_udp_errors("Udp: InErrors\n") == {}
    # /proc/net/netfilter/nfnetlink_queue: queue, portid, waiting, copy mode, range, queue_dropped,
    # user_dropped, id sequence, 1
    f = tmp_path / "nfnetlink_queue"
    f.write_text("    1  12345     0 1     0     4     9   80017 1\n    2  12345     0 1     0     0     0   4470 1\n")
    assert kernel_queue_drops(str(f)) == {1: {"queue_full": 4, "undelivered": 9}, 2: {"queue_full": 0, "undelivered": 0}}
    assert kernel_queue_drops(str(tmp_path / "none")) == {}
