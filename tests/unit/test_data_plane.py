"""The default peer mode's data plane (tvf_mesh.net.transport): two real Zenoh sessions joined by a
TCP link and a UDP link of one transport; best-effort samples travel as UDP datagrams (counted by
a relay on the UDP link), reliable ones on TCP; ``session_links`` tells both, and the report's ``data_plane``
names an agent left without a best-effort link."""

from __future__ import annotations

import json
import socket
import threading
import time

import zenoh

from tvf_mesh.net.transport import (
    PEER_LISTEN_PROTOCOLS,
    PEER_MAX_LINKS,
    NetConfig,
    open_session,
    session_links,
    zenoh_config,
)
from tvf_mesh.reports.netreport import data_plane


class UdpRelay:
    """A real hop on the UDP link: forwards datagrams between a client and ``target`` and counts
    those from the client (the lab's queue does the same between hosts)."""

    def __init__(self, target: int) -> None:
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.port = int(self.front.getsockname()[1])
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.connect(("127.0.0.1", target))
        self.client: tuple[str, int] | None = None
        self.forwarded = 0
        self._stop = False
        for sock in (self.front, self.back):
            sock.settimeout(0.2)
        self._threads = [threading.Thread(target=self._up, daemon=True), threading.Thread(target=self._down, daemon=True)]
        for t in self._threads:
            t.start()

    def _up(self) -> None:
        while not self._stop:
            try:
                data, self.client = self.front.recvfrom(65536)
            except TimeoutError:
                continue
            self.forwarded += 1
            self.back.send(data)

    def _down(self) -> None:
        while not self._stop:
            try:
                data = self.back.recv(65536)
            except (TimeoutError, ConnectionRefusedError):
                continue
            if self.client is not None:
                self.front.sendto(data, self.client)

    def close(self) -> None:
        self._stop = True
        for t in self._threads:
            t.join()
        self.front.close()
        self.back.close()


def _free_port() -> int:
    # a port free for both protocols, as zenoh will bind it for TCP and for UDP
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as t:
            t.bind(("127.0.0.1", 0))
            port = int(t.getsockname()[1])
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u:
                try:
                    u.bind(("127.0.0.1", port))
                except OSError:
                    continue
                return port


def test_default_peer_config_listens_on_tcp_and_udp_with_two_links_per_peer() -> None:
    cfg = zenoh_config(NetConfig())
    assert json.loads(cfg.get_json("listen/endpoints")) == [f"{p}/127.0.0.1:0" for p in PEER_LISTEN_PROTOCOLS]
    assert json.loads(cfg.get_json("transport/unicast/max_links")) == PEER_MAX_LINKS == 2
    # clients keep zenoh's one link (they have one router)
    assert json.loads(zenoh_config(NetConfig(mode="client", connect=("tcp/127.0.0.1:7447",))).get_json(
        "transport/unicast/max_links")) == 1


def test_best_effort_samples_travel_as_udp_datagrams_and_reliable_ones_on_tcp() -> None:
    port = _free_port()
    a = open_session(NetConfig(listen=(f"tcp/127.0.0.1:{port}", f"udp/127.0.0.1:{port}"), scouting=False))
    relay = UdpRelay(port)
    b = open_session(NetConfig(listen=("tcp/127.0.0.1:0",), connect=(f"tcp/127.0.0.1:{port}", f"udp/127.0.0.1:{relay.port}"),
                               scouting=False))
    got: dict[str, int] = {"be": 0, "rel": 0}
    try:
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and (len(session_links(a)) < 2 or len(session_links(b)) < 2):
            time.sleep(0.05)
        assert session_links(a) == {"tcp": {"reliable": 1}, "udp": {"best_effort": 1}}, session_links(a)
        assert session_links(b) == {"tcp": {"reliable": 1}, "udp": {"best_effort": 1}}, session_links(b)
        sub = a.declare_subscriber("dp/**", lambda s: got.__setitem__(str(s.key_expr)[3:], got[str(s.key_expr)[3:]] + 1))
        be = b.declare_publisher("dp/be", reliability=zenoh.Reliability.BEST_EFFORT, express=True,
                                 congestion_control=zenoh.CongestionControl.DROP)
        rel = b.declare_publisher("dp/rel", reliability=zenoh.Reliability.RELIABLE, express=True,
                                  congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.5)  # the subscription's declaration reaches b
        n = 300
        u0 = relay.forwarded
        for _ in range(n):
            rel.put(b"r" * 32)
            time.sleep(0.002)
        u1 = relay.forwarded
        for _ in range(n):
            be.put(b"b" * 32)
            time.sleep(0.002)
        time.sleep(0.3)
        u2 = relay.forwarded
        # reliable: at most the UDP link's keep-alives (one a second); best-effort: one datagram per
        # sample through the relay (loopback loses none at this rate)
        assert got["rel"] == n and u1 - u0 < 20, (got, u1 - u0)
        assert got["be"] >= n - 3 and u2 - u1 >= got["be"], (got, u2 - u1)
        sub.undeclare()
    finally:
        b.close()
        a.close()
        relay.close()


def test_data_plane_sums_links_and_names_agents_without_a_best_effort_link() -> None:
    timing = {
        "0": {"zenoh_links": {"tcp": {"reliable": 7}, "udp": {"best_effort": 8}}},
        "1": {"zenoh_links": {"tcp": {"reliable": 1}}},
        "2": {"zenoh_links": None},
    }
    dp = data_plane(timing)
    assert dp == {"links": {"tcp": {"reliable": 8}, "udp": {"best_effort": 8}},
                  "agents_without_best_effort_link": ["1"], "agents_reported": 2}
    assert data_plane({"0": {"zenoh_links": None}}) is None
