"""Zenoh edge: session configuration, and thin callbacks that hand samples to the asyncio side.

zenoh-python runs callbacks on its own threads and forbids blocking in them, so a callback only
stamps the receive time and appends ``(key, payload, rx_ns)`` to a deque (an atomic operation under
the GIL); the agent drains the deque at its tick, the recorder every 0.1 s (BoundedInbox: capped,
drops counted). Nothing is
decoded or written on a Zenoh thread. Liveliness changes, which are rare, are forwarded to the loop
with ``call_soon_threadsafe``.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import json
import logging
import os
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Container, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import zenoh

from tvf_mesh.errors import TransportError
from tvf_mesh.net.wire import obs_log_count

log = logging.getLogger(__name__)

# Zenoh's async work runs on five tokio runtimes (zenoh-runtime: app, acc, tx, rx, net; six worker
# threads by default), set by ZENOH_RUNTIME when a process first uses one. ONE_THREAD_RUNTIME
# hands them all to one worker thread: measured in 15 interleaved pairs (bench/runtime_ab.py,
# docs/history.md) host busy x0.84-0.97 and observer age p99 lower in 13 of 15, tick CPU unchanged;
# NOT the default: one thread then both drains the QUIC socket and runs the receive callbacks,
# which wait for the GIL, so a burst into one process (the leader's catch-up after a freeze) lost
# samples on that process's other in-links (8 on a fault-free link in a suite run). The product
# leaves the variable to the user (either value works: the statistics say which threads ran,
# zenoh_threads).
ZENOH_RUNTIME_ENV = "ZENOH_RUNTIME"
ONE_THREAD_RUNTIME = ("(app: (worker_threads: 1), acc: (handover: app), tx: (handover: app), "
                      "rx: (handover: app), net: (handover: app))")
# zenoh's own runtimes spelled out (app 1, acc 1, tx 1, rx 2, net 1 worker threads)
ZENOH_DEFAULT_RUNTIME = ("(app: (worker_threads: 1), acc: (worker_threads: 1), tx: (worker_threads: 1), "
                         "rx: (worker_threads: 2), net: (worker_threads: 1))")

MODES = ("peer", "client", "router")
# The data plane: one QUIC connection per pair of Zenoh nodes that carries reliable traffic (epoch,
# statistics, telemetry, liveliness, declarations) on a stream and best-effort traffic (observer
# outputs) as QUIC datagrams, so a lost packet costs one sample and holds nothing else (zenoh's
# "mixed reliability" links, 1.10). ``udp/...?rel=1`` is QUIC without TLS (the plain modes),
# ``quic/...`` QUIC with TLS (the secure deployment). Measured on loopback with iptables dropping
# 5 % of the packets to the receiver, 200 Hz: best-effort 95.0 % delivered, p99 1.0 ms; reliable
# 100 %, p99 6.3 ms; over TCP both 100 % at p99 197 ms (docs/reliability.md).
PLAIN_DATAGRAMS = "rel=1;mixed_rel=1"
SECURE_DATAGRAMS = "mixed_rel=1"


def data_endpoint(host: str, port: int, *, secure: bool) -> str:
    """The mixed-reliability endpoint of ``host:port``: ``udp/...`` plain, ``quic/...`` with TLS."""
    return f"quic/{host}:{port}?{SECURE_DATAGRAMS}" if secure else f"udp/{host}:{port}?{PLAIN_DATAGRAMS}"


# The plain routed deployment over a lossy network (`tvf lab --insecure`, links "udp"): two links
# of one zenoh transport per client, which it opens in this order (connect strategy allOf,
# ``max_links`` 2; zenoh sends a message on the link whose reliability matches): a reliable QUIC
# link without TLS at the router's port (``udp/...?rel=1``: the epoch, statistics, telemetry,
# liveliness, declarations) and a plain UDP link at the next port (observer outputs). A sample is
# one datagram with no congestion window: a lost packet is that sample, never a hold. QUIC's
# datagrams are congestion-controlled: one sender at 20 ms / 30 % loss, p99 226 ms old and
# coalesced four to a packet, where a plain UDP link gives the plain socket's 21 ms
# (bench/datagram_path.py, docs/reliability.md). TCP for the reliable half was tried: at 20 and
# 50 ms with 30 % loss its retransmission back-off held telemetry and final statistics for
# seconds (the lab grid's two cells 5.4x and 22x their twin, their replays as far off). No TLS on
# either link: the secure deployment stays on mixed-reliability QUIC.
PLAIN_MAX_LINKS = 2
# Each attempt to open a link gets 1 s (QUIC's mixed links 3 s, OPEN_TIMEOUT_MS; the session's
# open waits for both links): a TCP + UDP client behind 30 % loss opened its links within ~2 s in
# 4 of 4 trials with 1 s, and in none of 3 within 15 s with 3 s (bench/datagram_path.py; the lab
# grid's 0 ms / 30 % cell lost a follower that way); the plain links' grid (docs/delay.md) started
# every cell with 1 s.
PLAIN_OPEN_TIMEOUT_MS = 1000


def plain_endpoints(host: str, port: int) -> tuple[str, str]:
    """The reliable QUIC endpoint (``port``) and the plain UDP one (``port + 1``) of a plain plan's
    router, in the order a client opens them."""
    return f"udp/{host}:{port}?rel=1", f"udp/{host}:{port + 1}"


DATA_QUEUE_BATCHES = 16
LINK_LEASE_MS = 4000
KEEP_ALIVES_PER_LEASE = 10
OPEN_TIMEOUT_MS = 3000
# (config path, zenoh's default, ours): applied to every session whose config keeps zenoh's value.
# - Deep send queues for data (16 batches, zenoh's maximum; 2 by default): with DROP, a put that
#   finds no free batch for 1 ms is dropped, and on a busy host the sending thread can be away that
#   long. Measured on loopback, Example 1 at 200 Hz: 2-9 samples of 4 000 lost per link with 2 (none
#   at the kernel's sockets), none with 16. Observer outputs have a queue of their own (priority
#   DATA_HIGH): each express sample takes a batch, and sharing one with telemetry, 16 batches were
#   63 ms of a host stall (18 samples lost in a 110 ms one).
# - A shorter link lease: over UDP (QUIC) a dead peer sends no reset, so a link is found dead only
#   when its lease expires (zenoh's 10 s: clients of a SIGKILLed router reconnected 10 s late, where
#   TCP's reset told them at once). 4 s, any data refreshes it (keep-alives below): a process
#   frozen for 3 s keeps its session (2 s made the frozen leader's peers drop it, and its catch-up
#   lost 1 055 samples instead of ~410).
# - Ten keep-alives per lease (zenoh's 4): a mixed-reliability QUIC link's datagram half sends its
#   own keep-alives as datagrams, and an idle one (before the epoch; the recorder's, which sends
#   little) is closed when a lease's worth of them is lost. Four per 4 s lost 2 of 6 idle client
#   sessions in 60 s at 30 % loss and 11 drops in 3 x 60 s at 50 % (the lab's 30 % runs: tokens
#   left before the epoch, a follower never joined); ten: none in 6 x 60 s at 30 %, 3 x 60 s at 50 %.
# - A link that expired during an outage is reopened by fresh attempts of 3 s each (zenoh's 10 s):
#   one attempt begun during the outage waits out QUIC's handshake back-off (1, 2, 4 s) and came
#   back 4 s after a 5 s cut ended. 1 s attempts came back ~1 s after the restore but left a lossy
#   link no time for QUIC's first retransmission (a PTO of about 1 s, before any RTT sample): at
#   30 % loss in the lab (20 and 50 ms) clients failed every attempt for 20 s and two of three runs
#   could not start; with 3 s three of three started, and the cut came back 2.1 s after its restore.
LINK_SETTINGS: tuple[tuple[str, int, int], ...] = (
    ("transport/link/tx/queue/size/data_high", 2, DATA_QUEUE_BATCHES),
    ("transport/link/tx/queue/size/data", 2, DATA_QUEUE_BATCHES),
    ("transport/link/tx/lease", 10000, LINK_LEASE_MS),
    ("transport/link/tx/keep_alive", 4, KEEP_ALIVES_PER_LEASE),
    ("transport/unicast/open_timeout", 10000, OPEN_TIMEOUT_MS),
)

# Default peer mode listens on loopback only; multicast scouting finds the other processes.
DEFAULT_PEER_LISTEN = (data_endpoint("127.0.0.1", 0, secure=False),)
# A client that loses its router reconnects on its own and its session declares its subscribers,
# publishers and liveliness tokens again on the new link (zenoh 1.10.2, tested). Zenoh's default
# retry schedule is 1, 2, 4, 4, ... s after the loss, so a router back after 3.5 s was found 3.5 s
# late; clients retry every 0.1-0.5 s instead (reconnected within 0.5 s of the router's return).
# Applied to every client session whose config does not set connect/retry itself.
CLIENT_RETRY: dict[str, float] = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2.0}
# ... and a client's first connection is retried on that schedule for this long (zenoh's default
# for clients: one attempt). On a lossy link a QUIC handshake can take seconds: in the lab at 50 ms
# and 30 % loss two of six followers failed their single attempt.
CLIENT_CONNECT_TIMEOUT_MS = 20000


@dataclass(frozen=True)
class NetConfig:
    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    scouting: bool = True  # multicast scouting (peer discovery without a router)

    def to_args(self) -> list[str]:
        """CLI flags that reproduce this configuration (the launcher passes them to children)."""
        out = ["--mode", self.mode]
        for c in self.connect:
            out += ["--connect", c]
        for a in self.listen:
            out += ["--listen", a]
        if self.config_file:
            out += ["--zenoh-config", self.config_file]
        if not self.scouting:
            out += ["--no-scouting"]
        return out

    def to_json(self) -> dict[str, Any]:
        return {
            "mode": self.mode, "connect": list(self.connect), "listen": list(self.listen),
            "config_file": self.config_file, "scouting": self.scouting,
        }


def zenoh_config(net: NetConfig) -> zenoh.Config:
    if net.mode not in MODES:
        raise TransportError(f"--mode: expected one of {', '.join(MODES)}, got {net.mode!r}")
    if net.config_file:
        p = Path(net.config_file)
        if not p.is_file():
            raise TransportError(f"--zenoh-config: expected a readable Zenoh config file, got {p} (missing)")
        try:
            cfg = zenoh.Config.from_file(str(p))
        except Exception as e:  # zenoh raises ZError with the parser's message
            raise TransportError(f"--zenoh-config {p}: expected a valid Zenoh JSON5 config, got: {e}") from e
    else:
        cfg = zenoh.Config()
    try:
        cfg.insert_json5("mode", json.dumps(net.mode))
        listen = list(net.listen) or (list(DEFAULT_PEER_LISTEN) if net.mode == "peer" and not net.config_file else [])
        if listen:
            cfg.insert_json5("listen/endpoints", json.dumps(listen))
        if net.connect:
            cfg.insert_json5("connect/endpoints", json.dumps(list(net.connect)))
        if not net.scouting:
            cfg.insert_json5("scouting/multicast/enabled", "false")
        for path, zenoh_default, ours in LINK_SETTINGS:  # ours where the config keeps zenoh's
            if json.loads(cfg.get_json(path)) == zenoh_default:
                cfg.insert_json5(path, str(ours))
        if net.mode == "client" and json.loads(cfg.get_json("connect/retry")) is None:
            cfg.insert_json5("connect/retry", json.dumps(CLIENT_RETRY))
        if net.mode == "client" and json.loads(cfg.get_json("connect/timeout_ms")) is None:
            cfg.insert_json5("connect/timeout_ms", str(CLIENT_CONNECT_TIMEOUT_MS))
    except Exception as e:
        raise TransportError(f"zenoh config: expected valid endpoints, got {net.to_json()}: {e}") from e
    return cfg


def session_links(session: zenoh.Session) -> dict[str, dict[str, int]]:
    """This session's links now, counted by protocol and by what they carry (the evidence of the data
    plane in an agent's final statistics). zenoh lists a mixed-reliability QUIC connection as two
    links, its stream (reliable) and its datagrams (best-effort): one peer over plain-mode QUIC is
    ``{"udp": {"reliable": 1, "best_effort": 1}}``, over TLS ``{"quic": {...}}``."""
    out: dict[str, dict[str, int]] = {}
    with contextlib.suppress(Exception):  # a closing session: no links to tell
        for link in cast(Any, session).info.links():
            proto = str(link.dst).split("/", 1)[0]
            kind = "reliable" if link.reliability == zenoh.Reliability.RELIABLE else "best_effort"
            by_kind = out.setdefault(proto, {})
            by_kind[kind] = by_kind.get(kind, 0) + 1
    return out


def undeclare(*objs: object) -> None:
    """Undeclare Zenoh entities, ignoring ones already gone with their session (shutdown path)."""
    for o in objs:
        with contextlib.suppress(Exception):
            cast(Any, o).undeclare()


def close_session(session: zenoh.Session) -> None:
    with contextlib.suppress(Exception):
        cast(Any, session).close()


def open_session(net: NetConfig) -> zenoh.Session:
    cfg = zenoh_config(net)
    try:
        return zenoh.open(cfg)
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as e:  # a bad ZENOH_RUNTIME is a Rust panic (pyo3's PanicException)
        rt = os.environ.get(ZENOH_RUNTIME_ENV)
        hint = "" if rt is None else f"; {ZENOH_RUNTIME_ENV}={rt!r} (expected RON such as {ONE_THREAD_RUNTIME!r})"
        raise TransportError(f"cannot open a Zenoh session ({net.to_json()}): {e}{hint}") from e


def zenoh_threads() -> dict[str, int]:
    """This process's Zenoh runtime threads counted by runtime, the evidence in an agent's final
    statistics of what ran its network: zenoh's default is app 1, acc 1, tx 1, rx 2, net 1;
    ``{"app": 1}`` under ONE_THREAD_RUNTIME; more while tokio's blocking threads (named like their
    runtime's) are alive."""
    out: dict[str, int] = {}
    for name in network_threads().values():
        if _CALLBACK_THREAD not in name:
            pool = name.split("-", 1)[0]
            out[pool] = out.get(pool, 0) + 1
    return out


# Zenoh's receive threads are not Python's: pyo3 runs each callback on them inside
# PyGILState_Ensure/Release, which creates a Python thread state for the call and destroys it after
# (an mmap, a munmap and a gettid per sample: strace of a follower, 2 per tick with two in-links).
# One extra Ensure, never released, keeps the thread's state for good: 91-94 us of the receiving
# process's CPU per sample against 125 us (bench/thread_state.py, a bare subscriber at 2 kHz).
_KEPT: set[int] = set()
_ensure = ctypes.pythonapi.PyGILState_Ensure
os.register_at_fork(after_in_child=_KEPT.clear)  # a forked child has none of its parent's threads


def keep_thread_state() -> None:
    """Called first by a callback that may run on a Zenoh thread (it holds the GIL)."""
    tid = threading.get_ident()
    if tid not in _KEPT:
        _KEPT.add(tid)
        _ensure()


@dataclass
class Inbox:
    """Samples received on Zenoh threads, waiting for the loop: (key, payload, rx_ns)."""

    items: deque[tuple[str, bytes, int]] = field(default_factory=deque)

    def callback(self, sample: zenoh.Sample) -> None:
        rx = time.time_ns()
        if threading.get_ident() not in _KEPT:
            keep_thread_state()
        self.items.append((str(sample.key_expr), sample.payload.to_bytes(), rx))

    def drain(self) -> list[tuple[str, bytes, int]]:
        out: list[tuple[str, bytes, int]] = []
        items = self.items
        while items:
            out.append(items.popleft())
        return out


def on_receive_thread(cb: Callable[[zenoh.Sample], None], on_rx: bool) -> Any:
    """The handler for a subscription whose callback only stamps and queues (Inbox.callback): with
    ``on_rx`` it runs on Zenoh's receive thread (``indirect=False``) instead of zenoh-python's
    callback thread. With Zenoh's threads at SCHED_FIFO (--net-priority) that removes the one hop
    left at the normal policy: a bare ping alongside an Example 1 swarm measured p99 0.54-0.55 ms
    this way against 0.88-1.09 ms through the callback thread (docs/benchmarks.md). The receive thread
    then waits for the GIL while this process's tick holds it (at most the switch interval); every
    zenoh-python call releases the GIL while in Zenoh, so that wait cannot close a lock cycle."""
    return zenoh.handlers.Callback(cb, indirect=False) if on_rx else cb


# Kinds a BoundedInbox may drop, in the order it drops them (key segment after the swarm):
# telemetry first (50 Hz of it is a plot), then observer samples (the exchanged data, or the
# observer logs that carry them to the recorder, counted by the samples they hold); statistics
# and the epoch (1 Hz, the run's accounting) are never dropped.
DROPPABLE = ("telemetry", "obs")


class BoundedInbox(Inbox):
    """A subscription whose callback stamps the receive time, applies a cap and appends; with
    ``on_rx`` it runs on Zenoh's receive thread (on_receive_thread). The recorder's intake: no
    thread of its own competes with the consumer for the CPU and the GIL, and with the receive
    thread raised the stamp is taken as the sample is read, whatever the consumer is doing. That
    thread waits for the GIL while the consumer holds it: at most the switch interval per hold (the
    recorder's compression and file writes release it).

    Bounded: with ``cap`` samples waiting, telemetry is dropped from ``cap // 2`` on (and while the
    oldest waiting sample is older than ``telemetry_age_s``) and observer samples from ``cap`` on
    (or while it is older than ``obs_age_s``) (DROPPABLE); statistics and the epoch always get in (1 Hz each). ``dropped``
    counts by kind, ``queue_max`` is the most samples that waited at once (the consumer may reset it).

    ``on_behind(age_s)`` is called on the receive thread for each sample that arrives while the
    oldest waiting one is older than ``behind_s``: a consumer starved of the CPU cannot notice its
    own backlog, the receive thread (at --net-priority) still runs."""

    def __init__(
        self, session: zenoh.Session, key: str | Sequence[str], cap: int | None = None, on_rx: bool = True,
        telemetry_age_s: float | None = None, obs_age_s: float | None = None,
        behind_s: float | None = None, on_behind: Callable[[float], None] | None = None,
    ) -> None:
        super().__init__()
        if cap is not None and cap < 2:
            raise TransportError(f"BoundedInbox cap: expected at least 2 samples or None, got {cap!r}")
        self.cap = cap if cap is not None else 1 << 62
        self.on_rx = on_rx
        self._soft = self.cap // 2
        # telemetry is also dropped while the oldest waiting sample is older than this: a consumer
        # that falls behind sheds its most expensive, least needed kind first (None: count only)
        self._tel_age_ns = int(telemetry_age_s * 1e9) if telemetry_age_s is not None else 1 << 62
        # ... and observer samples while it is older than this (a cap in seconds' worth: what waits
        # stays within the consumer's lag bound, what does not fit is counted instead)
        self._obs_age_ns = int(obs_age_s * 1e9) if obs_age_s is not None else 1 << 62
        self.dropped: dict[str, int] = dict.fromkeys(DROPPABLE, 0)
        self.queue_max = 0
        self._behind_ns = int(behind_s * 1e9) if behind_s is not None and on_behind is not None else 1 << 62
        self._on_behind = on_behind
        keys = [key] if isinstance(key, str) else list(key)
        self._subs = [session.declare_subscriber(k, on_receive_thread(self._on_sample, on_rx)) for k in keys]

    def _on_sample(self, s: zenoh.Sample) -> None:
        rx = time.time_ns()
        if threading.get_ident() not in _KEPT:
            keep_thread_state()
        key = str(s.key_expr)
        items = self.items
        n = len(items)
        # the drop policy (rare path): over half the cap, or (past a few samples) too old a backlog
        age = rx - items[0][2] if n > 64 else 0
        if age > self._behind_ns and self._on_behind is not None:
            self._on_behind(age / 1e9)
        if n >= self._soft or age > self._tel_age_ns:
            kind = key.split("/", 3)[2] if key.count("/") >= 3 else ""
            if kind == "telemetry":
                self.dropped[kind] += 1
                return
            if kind in ("obs", "obslog") and (n >= self.cap or age > self._obs_age_ns):
                self.dropped["obs"] += obs_log_count(s.payload.to_bytes()) if kind == "obslog" else 1
                return
        items.append((key, s.payload.to_bytes(), rx))
        if n >= self.queue_max:
            self.queue_max = n + 1

    def close(self) -> None:
        undeclare(*self._subs)


# Zenoh's runtime threads (zenoh-runtime names them <pool>-<n>: tx, rx, net, acc, app) and the
# threads zenoh-python runs Python callbacks on ("Thread-N (pyo3-closure)").
_ZENOH_THREAD = re.compile(r"^(tx|rx|net|acc|app)-\d+$")
_CALLBACK_THREAD = "pyo3-closure"


def _task_names(skip: Container[int] = ()) -> dict[int, str]:
    """Native thread ids -> kernel names (comm) of this process's threads not in ``skip``."""
    out: dict[int, str] = {}
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return out
    for t in tids:
        tid = int(t)
        if tid in skip:
            continue
        try:
            with open(f"/proc/self/task/{t}/comm") as f:
                out[tid] = f.read().strip()
        except OSError:  # the thread ended meanwhile
            continue
    return out


def network_threads() -> dict[int, str]:
    """Native thread ids -> names of this process's Zenoh threads and zenoh-python callback threads."""
    out = {tid: name for tid, name in _task_names().items() if _ZENOH_THREAD.match(name)}
    for th in threading.enumerate():
        if _CALLBACK_THREAD in th.name and th.native_id is not None:
            out[th.native_id] = th.name
    return out


def raise_network_threads(priority: int, done: set[int], passed: set[int] | None = None) -> int:
    """SCHED_FIFO ``priority`` for every Zenoh runtime thread not in ``done`` (each thread found is
    added to it); returns how many were raised now. zenoh-python's callback threads keep the normal
    policy (tvf_mesh.net.sched says why). Why raise at all: a sample's path from a sender's put to the
    receiver's callback crosses the sender's tx thread and the receiver's net and rx threads; at
    the normal policy each waits behind every other process's work on a busy host. Threads that
    refuse (no permission, gone) are skipped.

    ``passed``: threads seen once under another name. Seen so a second time (a thread names itself
    just after it starts), a thread joins ``done`` and is not looked at again: a rescan then reads
    only new threads' names (reading all ~20 each second cost 250-400 us of the tick thread)."""
    callbacks = {th.native_id for th in threading.enumerate() if _CALLBACK_THREAD in th.name}
    n = 0
    for tid, name in _task_names(done).items():
        if tid in callbacks or not _ZENOH_THREAD.match(name):
            if passed is not None:
                if tid in passed:
                    done.add(tid)
                    passed.discard(tid)
                else:
                    passed.add(tid)
            continue
        done.add(tid)
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        except OSError as e:
            log.debug("thread %d (%s): SCHED_FIFO %d refused (%s)", tid, name, priority, e)
            continue
        n += 1
    return n


class NetThreads:
    """This process's Zenoh threads at SCHED_FIFO ``priority``, rescanned by ``scan`` (Zenoh starts
    threads as links come up); ``raised`` counts the threads raised so far."""

    def __init__(self, priority: int) -> None:
        self.priority = priority
        self.done: set[int] = set()
        self.passed: set[int] = set()
        self.raised = 0

    def scan(self) -> None:
        if self.priority:
            self.raised += raise_network_threads(self.priority, self.done, self.passed)

    def stop_raising(self) -> None:
        """After a demotion (tvf_mesh.net.sched.RealtimeGuard): new threads keep the normal policy."""
        self.priority = 0


class Liveliness:
    """Members alive on a key pattern, kept up to date on the loop thread."""

    def __init__(
        self,
        session: zenoh.Session,
        pattern: str,
        loop: asyncio.AbstractEventLoop,
        on_change: Callable[[str, bool], None] | None = None,
    ) -> None:
        self.alive: set[str] = set()
        self.changed = asyncio.Event()
        self.events: list[tuple[int, str, bool]] = []
        self._loop = loop
        self._on_change = on_change

        def cb(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            up = sample.kind == zenoh.SampleKind.PUT
            with contextlib.suppress(RuntimeError):  # loop closed during shutdown
                loop.call_soon_threadsafe(self._update, key, up)

        self._sub = session.liveliness().declare_subscriber(pattern, cb, history=True)

    def _update(self, key: str, up: bool) -> None:
        if up:
            self.alive.add(key)
        else:
            self.alive.discard(key)
        self.events.append((time.time_ns(), key, up))
        self.changed.set()
        if self._on_change is not None:
            self._on_change(key, up)

    async def wait_for(self, keys: Sequence[str], timeout: float) -> set[str]:
        """Wait until every key is alive or timeout; returns the keys still missing."""
        deadline = time.monotonic() + timeout
        while True:
            missing = set(keys) - self.alive
            left = deadline - time.monotonic()
            if not missing or left <= 0:
                return missing
            self.changed.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.changed.wait(), timeout=min(left, 1.0))

    def close(self) -> None:
        undeclare(self._sub)


__all__ = ["CLIENT_CONNECT_TIMEOUT_MS", "CLIENT_RETRY", "DEFAULT_PEER_LISTEN", "DROPPABLE", "MODES", "ONE_THREAD_RUNTIME", "PLAIN_DATAGRAMS", "PLAIN_MAX_LINKS", "PLAIN_OPEN_TIMEOUT_MS", "SECURE_DATAGRAMS", "ZENOH_DEFAULT_RUNTIME", "ZENOH_RUNTIME_ENV", "BoundedInbox", "Inbox", "Liveliness", "NetConfig", "TransportError", "close_session", "data_endpoint", "network_threads", "open_session", "plain_endpoints", "raise_network_threads", "session_links", "undeclare", "zenoh_config", "zenoh_threads"]
