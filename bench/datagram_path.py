"""What the data path itself does to samples on a lossy, delayed link, without the swarm.

One publisher in a namespace whose egress goes through the lab's queue (tvf_mesh.deploy.netqueue:
delay and Bernoulli loss), a router and one subscriber in a second namespace; 250-byte samples at
200 Hz, as an agent's observer outputs, with a reliable 50 Hz stream beside them, as its
telemetry and observer log. Three paths, one after the other:

- ``raw``: a plain UDP socket (what the queue alone does: the reference);
- ``quic``: zenoh's mixed-reliability QUIC, the product's data plane (samples best-effort, as
  QUIC datagrams; the reliable stream on the same connection);
- ``plain``: the plain lab's links (transport.plain_endpoints): a reliable QUIC link without TLS
  and a plain UDP link of one transport, the client opening both (``connect`` with
  ``{"strategy": "allOf", ...}``, ``max_links`` 2);
- ``multilink``: the same with a TCP link for the reliable half;
- ``multilink_from_router``: the same links, the other way: the router and the publisher behind
  the lossy egress, the subscriber a client beyond it (the router sends on the links it accepted).

For each: delivery, the samples' age (receive - send, one clock) p50 / p99 / max, the longest run
of lost samples, and the publisher's packets by protocol (iptables counters in its namespace):
which link really carried the samples.

Run as root from the repository: ``.venv/bin/python bench/datagram_path.py [--delay-ms 20]
[--loss 0.3] [--seconds 20] [--out FILE]``; prints one JSON object (and writes it to FILE).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
NS_TX, NS_RX = "tvfdp-tx", "tvfdp-rx"
TX_IP, RX_IP, PORT, RAW_PORT = "10.78.0.1", "10.78.0.2", 17447, 17999
QUEUE = 7
RATE_HZ = 200.0
SAMPLE_PAD = 234  # 16 bytes of (seq, send ns) + this: 250 bytes, an observer sample's size


def sh(*cmd: str, check: bool = True) -> str:
    return subprocess.run(cmd, check=check, capture_output=True, text=True).stdout


def setup() -> None:
    teardown()
    sh("ip", "netns", "add", NS_TX)
    sh("ip", "netns", "add", NS_RX)
    sh("ip", "link", "add", "tvfdp0", "type", "veth", "peer", "name", "tvfdp1")
    for ns, dev, ip in ((NS_TX, "tvfdp0", TX_IP), (NS_RX, "tvfdp1", RX_IP)):
        sh("ip", "link", "set", dev, "netns", ns)
        sh("ip", "-n", ns, "addr", "add", f"{ip}/24", "dev", dev)
        sh("ip", "-n", ns, "link", "set", dev, "up")
        sh("ip", "-n", ns, "link", "set", "lo", "up")
    ipt = ("ip", "netns", "exec", NS_TX, "iptables")
    sh(*ipt, "-A", "OUTPUT", "-o", "tvfdp0", "-p", "tcp")  # count-only rules first
    sh(*ipt, "-A", "OUTPUT", "-o", "tvfdp0", "-p", "udp")
    sh(*ipt, "-A", "OUTPUT", "-o", "tvfdp0", "-j", "NFQUEUE", "--queue-num", str(QUEUE), "--queue-bypass")


def teardown() -> None:
    for ns in (NS_TX, NS_RX):
        sh("ip", "netns", "del", ns, check=False)


def counters() -> dict[str, int]:
    out = sh("ip", "netns", "exec", NS_TX, "iptables", "-L", "OUTPUT", "-v", "-n", "-x")
    got: dict[str, int] = {}
    for line in out.splitlines():
        f = line.split()
        if len(f) > 3 and f[0].isdigit() and f[2] in ("6", "17", "tcp", "udp") and f[3] != "NFQUEUE":
            got["tcp" if f[2] in ("6", "tcp") else "udp"] = int(f[0])
    return got


def router_ip(path: str) -> str:
    return TX_IP if path == "multilink_from_router" else RX_IP


def zenoh_config(mode: str, path: str, listen: bool) -> Any:
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("transport/unicast/max_links", "2")
    c.insert_json5("transport/unicast/open_timeout", os.environ.get("TVFDP_OPEN_TIMEOUT_MS", "3000"))
    ip = router_ip(path)
    if path == "quic":
        eps: list[Any] = [f"udp/{ip}:{PORT}?rel=1;mixed_rel=1"]
    elif path == "plain":
        from tvf_mesh.net.transport import plain_endpoints

        eps = list(plain_endpoints(ip, PORT))
    else:
        eps = [f"tcp/{ip}:{PORT}", f"udp/{ip}:{PORT}"]
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(eps))
    else:
        c.insert_json5("connect/endpoints", json.dumps(eps if path == "quic" else [{"strategy": "allOf", "locators": eps}]))
        c.insert_json5("connect/timeout_ms", "20000")
        c.insert_json5("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 500,
                                                   "period_increase_factor": 2}))  # the product's clients'
    return c


def receive(path: str, seconds: float) -> dict[str, Any]:
    """The subscriber side (in NS_RX): every sample's (seq, age), then the figures."""
    got: list[tuple[int, float]] = []

    def take(payload: bytes) -> None:
        rx = time.time_ns()
        seq, tx = struct.unpack_from("<qq", payload)
        got.append((seq, (rx - tx) / 1e6))

    if path == "raw":
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((RX_IP, RAW_PORT))
        s.settimeout(seconds)
        end = time.monotonic() + seconds
        try:
            while time.monotonic() < end:
                take(s.recv(2048))
        except TimeoutError:
            pass
    else:
        import zenoh

        router = zenoh.open(zenoh_config("router", path, listen=True)) if router_ip(path) == RX_IP else None
        sub = zenoh.open(zenoh_config("client", path, listen=False))
        sub.declare_subscriber("dp/sample", lambda x: take(bytes(x.payload.to_bytes())))
        sub.declare_subscriber("dp/reliable", lambda x: None)
        time.sleep(seconds)
        del router
    return summary(got)


def summary(got: list[tuple[int, float]]) -> dict[str, Any]:
    import numpy as np

    if len(got) < 2:
        return {"received": len(got)}
    seq = np.array([g[0] for g in got])
    age = np.array([g[1] for g in got])
    d = np.diff(np.sort(seq))
    runs = d[d > 1] - 1
    span = int(seq.max() - seq.min() + 1)
    return {"received": len(got), "span": span, "delivery": round(len(got) / span, 4),
            "age_ms": {k: round(float(np.percentile(age, q)), 2) for k, q in (("p50", 50), ("p99", 99), ("max", 100))},
            "longest_loss_run": int(runs.max()) if runs.size else 0,
            "reordered": int((np.diff(seq) < 0).sum())}


def send(path: str, seconds: float) -> None:
    """The publisher side (in NS_TX): 200 Hz samples, a reliable 50 Hz stream beside them."""
    pad = b"x" * SAMPLE_PAD
    if path == "raw":
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

        def put(i: int) -> None:
            s.sendto(struct.pack("<qq", i, time.time_ns()) + pad, (RX_IP, RAW_PORT))
    else:
        import zenoh

        router = zenoh.open(zenoh_config("router", path, listen=True)) if router_ip(path) == TX_IP else None
        ses = zenoh.open(zenoh_config("client", path, listen=False))
        drop = zenoh.CongestionControl.DROP
        pub = ses.declare_publisher("dp/sample", reliability=zenoh.Reliability.BEST_EFFORT, congestion_control=drop,
                                    express=True)
        rel = ses.declare_publisher("dp/reliable", reliability=zenoh.Reliability.RELIABLE, congestion_control=drop)
        time.sleep(3.0)  # the subscriber's declaration reaches the publisher (and its links open)
        sender = router if router is not None else ses  # whose links carry the samples off the host
        links = [(str(lk.dst), str(lk.reliability)) for lk in sender.info.links()]
        print(json.dumps({"sender_links": links}), flush=True)

        def put(i: int) -> None:
            pub.put(struct.pack("<qq", i, time.time_ns()) + pad)
            if i % 4 == 0:
                rel.put(b"y" * 1600)  # a telemetry row and an observer log, reliable
    t0 = time.monotonic()
    i = 0
    while time.monotonic() - t0 < seconds:
        put(i)
        i += 1
        time.sleep(max(0.0, t0 + i / RATE_HZ - time.monotonic()))


def one_path(path: str, seconds: float) -> dict[str, Any]:
    py = sys.executable
    me = str(Path(__file__).resolve())
    before = counters()
    rx_argv = ["ip", "netns", "exec", NS_RX, py, me, "_rx", path, str(seconds + 5.0)]
    tx_argv = ["ip", "netns", "exec", NS_TX, py, me, "_tx", path, str(seconds)]
    if router_ip(path) == RX_IP:  # the router comes up first, beside the subscriber
        rx = subprocess.Popen(rx_argv, stdout=subprocess.PIPE, text=True, cwd=ROOT)
        time.sleep(1.5)
        tx = subprocess.run(tx_argv, capture_output=True, text=True, cwd=ROOT, timeout=seconds + 60)
    else:
        txp = subprocess.Popen(tx_argv, stdout=subprocess.PIPE, text=True, cwd=ROOT)
        time.sleep(0.5)
        rx = subprocess.Popen(rx_argv, stdout=subprocess.PIPE, text=True, cwd=ROOT)
        tx_out, _ = txp.communicate(timeout=seconds + 60)
        tx = subprocess.CompletedProcess(tx_argv, txp.returncode, tx_out, "")
    out, _ = rx.communicate(timeout=seconds + 60)
    after = counters()
    res: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    res["publisher_packets"] = {k: after.get(k, 0) - before.get(k, 0) for k in ("tcp", "udp")}
    for line in tx.stdout.splitlines():
        if line.startswith("{"):
            res.update(json.loads(line))
    return res


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] in ("_rx", "_tx"):
        path, seconds = sys.argv[2], float(sys.argv[3])
        if sys.argv[1] == "_rx":
            print(json.dumps(receive(path, seconds)), flush=True)
        else:
            send(path, seconds)
        os._exit(0)  # zenoh's threads can hold an interpreter's exit
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--delay-ms", type=float, default=20.0)
    ap.add_argument("--loss", type=float, default=0.3)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--paths", default="raw,quic,plain,multilink,multilink_from_router")
    ap.add_argument("--open-timeout-ms", type=int, default=1000,
                    help="each link open attempt (the product's: 3000 for QUIC's mixed links, 1000 for the plain ones)")
    ap.add_argument("--out")
    a = ap.parse_args()
    os.environ["TVFDP_OPEN_TIMEOUT_MS"] = str(a.open_timeout_ms)  # the sides read it
    if os.geteuid() != 0:
        sys.exit(f"datagram_path: expected root (network namespaces, iptables), got uid {os.geteuid()}")
    setup()
    stats = Path(tempfile.mkdtemp()) / "netqueue.json"
    nq = subprocess.Popen(["ip", "netns", "exec", NS_TX, sys.executable, "-m", "tvf_mesh.deploy.netqueue",
                           "--seed", "1", "--stats", str(stats), f"{QUEUE}={int(a.delay_ms * 1000)}/0/{a.loss}"],
                          cwd=ROOT)
    try:
        time.sleep(1.0)
        res: dict[str, Any] = {"delay_ms": a.delay_ms, "loss": a.loss, "seconds": a.seconds, "rate_hz": RATE_HZ,
                               "paths": {p: one_path(p, a.seconds) for p in a.paths.split(",")}}
    finally:
        nq.terminate()
        nq.wait(timeout=10)
        teardown()
        stats.unlink(missing_ok=True)
    text = json.dumps(res, indent=1)
    print(text)
    if a.out:
        Path(a.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
