"""`tvf router`: a Zenoh router from Python, for deployments without zenohd; and the processes'
logging set-up.

A module of its own that imports nothing but Zenoh: a restarted router is back as soon as Python
and Zenoh are up. Importing the agents' code (scipy among it) took 1.0 s of the router's 1.6-2.0 s
start-up on an idle machine, and up to 2.9 s next to a running swarm.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
from dataclasses import replace

from tvf_mesh.net import transport
from tvf_mesh.net.sched import RealtimeGuard
from tvf_mesh.net.transport import NetConfig, NetThreads

log = logging.getLogger(__name__)


def setup_logging(level: str = "INFO", name: str = "") -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format=f"%(asctime)s {name + ' ' if name else ''}%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


# Niceness of the router's threads at the normal policy (set before Zenoh starts them: they inherit
# it). Where SCHED_FIFO is refused, or its budget is too small to be worth asking for (a container:
# with 150 ms of real-time per second the router's threads were throttled every second, the leader's
# samples stopping ~0.2 s at the same phase and every link losing 13.5 %), this puts every routed
# message ahead of the normal-policy work beside it (the recorder's drain, builds, shells).
ROUTER_NICE = -10


def _raise_nice() -> int | None:
    try:
        os.setpriority(os.PRIO_PROCESS, 0, ROUTER_NICE)
    except OSError:
        return None
    return ROUTER_NICE


def run_router(net: NetConfig, net_priority: int) -> int:
    """Run until SIGINT/SIGTERM. Its Zenoh threads run at the agents' network priority when
    permitted: every routed message crosses them, and at the normal policy they forward behind the
    agents' raised threads (measured: the routed router-restart test delivered 3-16 % too few fresh
    samples on the leader's link)."""
    # SIGINT/SIGTERM blocked before Zenoh starts its threads (they inherit the mask), taken below
    ends = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, ends)
    try:
        setup_logging(name="router")
        nice = _raise_nice()
        log.info("router: nice %s%s", nice if nice is not None else os.getpriority(os.PRIO_PROCESS, 0),
                 "" if nice is not None else f" ({ROUTER_NICE} refused: no CAP_SYS_NICE)")
        # the product's QUIC endpoint unless told where to listen (--listen, or a config file's own
        # endpoints: a plain plan's pair, transport.plain_endpoints)
        in_file = json.loads(transport.zenoh_config(replace(net, mode="router")).get_json("listen/endpoints")) or []
        default = () if in_file else (transport.data_endpoint("0.0.0.0", 7447, secure=False),)
        net = replace(net, mode="router", listen=net.listen or default)
        sess = transport.open_session(net)
        log.info("router %s listening on %s", sess.zid(), list(net.listen) or in_file)
        threads = NetThreads(net_priority)
        guard = RealtimeGuard()
        if threads.priority and guard.arm():
            guard.on_demote.append(threads.stop_raising)
        seen = -1
        while True:
            threads.scan()  # links (and their threads) come and go with the clients
            if threads.raised != seen:
                seen = threads.raised
                log.info("router: Zenoh's threads at SCHED_FIFO %d: %d raised", threads.priority, seen)
            if signal.sigtimedwait(ends, 0.1) is not None:
                break
        transport.close_session(sess)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
    return 0
