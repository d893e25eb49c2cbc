"""Recorder process: subscribes to one swarm's records (SwarmKeys.recorded: the observer logs,
telemetry, statistics, the epoch) and writes them to an MCAP run file; the observer samples come
from the logs, not from the 200 Hz obs streams, and are written on their obs channels.

log_time = receive time (stamped on Zenoh's receive thread as the sample is read,
transport.BoundedInbox), publish_time = the sender's send stamp. Every message is decoded and validated like an agent would
(garbage is counted, logged and not recorded), then written by :class:`RecordSink` (~10-20 us a
message: orjson and a direct path into the MCAP chunk, bench/recorder_cost.py).

Lag = now - the receive time of the oldest sample not yet on disk: what a ``kill -9`` now would
lose. It is bounded by scheduling and flushing: the drain thread runs SCHED_FIFO
``RECORDER_PRIORITY`` (below the agents' ticks and Zenoh threads, above everything else; armed with
the agents' RealtimeGuard, so a spinning recorder is demoted instead of hanging the host), raised to
``RECORDER_BOOST_PRIORITY`` (above Zenoh's threads) while its lag is past BOOST_LAG_S (raised by
Zenoh's receive thread when it gets no CPU to notice, lowered by itself once caught up), its Zenoh
threads (which stamp and queue) at --net-priority like an agent's, the drain loop works at most
DRAIN_BUDGET_S before it blocks, and the file is flushed every FLUSH_INTERVAL_S by the loop's clock. Every second the recorder writes its own figures (``tvf/<swarm>/recorder``,
``tvf.RecorderStats``: lag, queue, rates, cost, drops, CPU, RSS); the final ``tvf.recorder`` metadata
holds the run's worst lag and totals. When it cannot keep up it says so (a warning at once, then at
most every WARN_INTERVAL_S) and bounds its memory: at most QUEUE_CAP samples wait, telemetry is
dropped first, then observer samples (also while the backlog is older than TELEMETRY_DROP_AGE_S,
OBS_DROP_AGE_S: a cap in seconds), statistics and the epoch never; every
drop is counted by kind.
SIGINT/SIGTERM finish the file.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import os
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

from tvf_mesh.agents.live import LiveServer
from tvf_mesh.agents.runtime import RT_GUARD, RunSettings, install_signals, make_realtime, net_threads
from tvf_mesh.errors import RecordingError
from tvf_mesh.model.design import Gains
from tvf_mesh.model.scenario import Scenario
from tvf_mesh.net.keys import SwarmKeys
from tvf_mesh.net.sched import RECORDER_BOOST_PRIORITY, RECORDER_PRIORITY, allowed_cpus
from tvf_mesh.net.transport import (
    DROPPABLE,
    BoundedInbox,
    Liveliness,
    NetThreads,
    close_session,
    open_session,
    undeclare,
)
from tvf_mesh.net.wire import Decoder, ObserverMsg, Rejection
from tvf_mesh.protocols.params import adaptation_for, coupling_norm
from tvf_mesh.runfile.manifest import manifest
from tvf_mesh.runfile.recording import RECORDER_LAG_BOUND_S, RunWriter, next_part_path, recorder_topic
from tvf_mesh.runfile.scene import SceneBuilder, builder_for

log = logging.getLogger(__name__)

# Drain every 0.1 s while nothing is waiting long: batches of ~300 samples (Example 1) cost less
# per message than batches of 50 (caches warm, fewer wake-ups on a busy host), and the lag stays
# near FLUSH_INTERVAL_S + this.
DRAIN_INTERVAL_S = 0.1
# Flush (finish the chunk) this often, by the drain loop's clock: what is on disk is at most this
# old plus one drain, leaving ~4/5 of RECORDER_LAG_BOUND_S for a backlog or a stall of the host (a
# chunk of 0.1 s of Example 1 is ~60 kB before zstd: ~1 ms to compress). At 0.25 s the lag's floor
# was ~0.4 s and one 0.7 s pause of the VM (822 deadline misses in that minute of a 30 min soak)
# took it to 1.08 s.
FLUSH_INTERVAL_S = 0.1
# Work at most this long per drain before blocking (a short sleep): at SCHED_FIFO the loop must
# block regularly, or RLIMIT_RTTIME demotes it, and the polling thread needs the GIL.
DRAIN_BUDGET_S = 0.05
# ... and raised above Zenoh's threads (sched.RECORDER_BOOST_PRIORITY) while the lag is past
# BOOST_LAG_S, with a shorter budget so that it preempts them for a few ms at a time; back at
# RECORDER_PRIORITY once the lag is under UNBOOST_LAG_S.
BOOST_LAG_S = 0.4 * RECORDER_LAG_BOUND_S
UNBOOST_LAG_S = 0.3 * RECORDER_LAG_BOUND_S
BOOST_DRAIN_BUDGET_S = 0.005
BEHIND_SLEEP_S = 0.001  # the block between budgets while a backlog remains
STATS_INTERVAL_S = 1.0
WARN_INTERVAL_S = 5.0
# Samples waiting at most (Example 1 sends ~2750/s, Example 2 more: about half a minute's worth,
# ~40 MB at worst); telemetry is dropped from half of it (transport.BoundedInbox). A recorder starved
# by the real-time agents (the lab: eight of them and the queue process on two cores) lagged 13 s
# and caught up once the agents stopped; at 20 000 it shed a quarter of that run, observer samples
# among them.
QUEUE_CAP = 100_000
# ... and while the oldest waiting sample is older than these, telemetry, then observer samples
# are dropped (a cap in seconds' worth, for swarms that send more than the count allows for). A
# sample dropped is lost for good; a lag over the bound costs only if the recorder dies at that
# moment, and both are reported (a WARNING at once). So the recorder sheds only what it could not
# catch up with: shedding telemetry once the backlog was 0.3 s (then 1 s, 5 s) old kept the lag within
# its bound on a busy day, but lost 9-17 % of the telemetry of lab runs whose lag peaked at 2.8 s
# and recovered by itself, and with it the fault tests' view of the agents.
TELEMETRY_DROP_AGE_S = 15.0 * RECORDER_LAG_BOUND_S
OBS_DROP_AGE_S = 30.0 * RECORDER_LAG_BOUND_S
LINGER_S = 0.5
# ... and up to this long while an agent it heard from has not sent its final statistics yet: over a
# lossy link (the lab) a retransmitted last segment can take 0.3-0.7 s, and seconds at 30 % loss
# (20 ms / 30 %: a follower's liveliness token left 3.4 s after the stop; another's final statistics
# were not in within 3 s, its session closed 0.5 s after their put: the lab's agents now linger
# LOSSY_LINGER_S there)
LINGER_MAX_S = 6.0


def _flat_link(dst: int, link: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {"dst": dst}
    for k, v in link.items():
        if isinstance(v, dict):
            if k == "age_steps":
                continue
            for kk, vv in v.items():
                out[f"{k}_{kk}"] = vv
        else:
            out[k] = v
    return out


class RecordSink:
    """The recorder's hot path without Zenoh: decode and validate one sample, write it to the run file.

    Zenoh keys and MCAP topics are the same strings (``tvf/<swarm>/obs/<id>`` ...), and the decoder
    has checked the key against the sender, so the key is the topic; an observer log
    (``obslog/<id>``) is written as the ``obs/<id>`` messages it carries, at its receive time."""

    def __init__(self, writer: RunWriter, decoder: Decoder, swarm: str, scene: SceneBuilder | None = None) -> None:
        self.writer = writer
        self.decoder = decoder
        self.swarm = swarm
        self.scene = scene  # Foxglove's view of the formation, from the telemetry, decimated
        self.epoch: dict[str, Any] | None = None
        self.final_seen: set[int] = set()
        self.heard: set[int] = set()  # agents that sent telemetry or statistics

    def write(self, key: str, payload: bytes, rx: int) -> int:
        """Record one sample; returns the messages it carried (an observer log carries several)."""
        if "/obslog/" in key:
            try:
                topic, msgs = self.decoder.decode_log_fields(key, payload)
            except Rejection:
                return 1
            # each as it was put on obs/<id>, received with its log
            self.writer.write_many(topic, "tvf.Observer", msgs, rx, "sent_ns")
            return max(1, len(msgs))
        self._record(key, payload, rx)
        return 1

    def _record(self, key: str, payload: bytes, rx: int) -> None:
        try:
            m = self.decoder.decode(key, payload)
        except Rejection:
            return
        w = self.writer
        if type(m) is ObserverMsg:
            # w, v: read-only float64 arrays, finite (the decoder checked): orjson writes them as is
            w.write(key, "tvf.Observer", {
                "id": m.sender, "inc": m.inc, "seq": m.seq, "t": m.t, "sent_ns": m.sent_ns, "w": m.w, "v": m.v,
            }, rx, m.sent_ns)
            return
        assert not isinstance(m, ObserverMsg)
        head = {"id": m.sender, "inc": m.inc, "seq": m.seq, "t": m.t, "sent_ns": m.sent_ns}
        if m.kind in ("tel", "stats"):
            self.heard.add(m.sender)
        if m.kind == "tel":
            if m.body.get("role") in ("leader", "follower"):
                w.write(key, "tvf.Telemetry", {**head, **m.body}, rx, m.sent_ns)
                sc = self.scene
                if sc is not None and sc.update(m.sender, m.t, m.body.get("x"), m.body.get("h")):
                    for s in sc.build(m.t, rx):
                        w.write_encoded(s.topic, s.schema_name, s.schema_encoding, s.schema_data,
                                        s.message_encoding, s.data, rx, rx)
            else:  # what RunWriter.write_telemetry refuses: one more rejection, not a failed recording
                self.decoder.rejected["role"] += 1
        elif m.kind == "stats":
            w.write(key, "tvf.Stats", {**head, **m.body}, rx, m.sent_ns)
            links = m.body.get("links") or {}
            for link in links.values() if isinstance(links, dict) else []:
                if isinstance(link, dict) and isinstance(link.get("src"), int):
                    w.write_link(self.swarm, m.sender, int(link["src"]), {**head, **_flat_link(m.sender, link)}, rx, m.sent_ns)
            if m.body.get("final"):
                self.final_seen.add(m.sender)
        elif m.kind == "epoch" and self.epoch is None:
            self.epoch = {**m.body, "from": m.sender, "received_ns": rx}
            w.write_metadata("tvf.epoch", self.epoch)
            log.info("recorder: epoch %s from %s", m.body.get("epoch_ns"), m.sender)


def _rss_mb() -> float | None:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None


def recorder_realtime(mode: str) -> bool:
    """SCHED_FIFO RECORDER_PRIORITY for the calling (drain) thread, with the agents' RealtimeGuard
    armed first: a recorder thread that runs 1 s without blocking puts the process back at the
    normal policy (tvf_mesh.net.sched). ``mode`` as --realtime: off, auto (when permitted), on (or fail)."""
    return make_realtime(mode, RECORDER_PRIORITY, "recorder: recording")


class Recorder:
    def __init__(
        self, scenario: Scenario, gains: Gains, out: str | Path, settings: RunSettings,
        flush_interval_s: float = FLUSH_INTERVAL_S, impairment: dict[str, Any] | None = None,
        queue_cap: int = QUEUE_CAP, launched_ns: int | None = None,
    ) -> None:
        self.sc = scenario
        self.keys = SwarmKeys(scenario.name)
        self.swarm = scenario.name
        self.settings = settings
        man = manifest(scenario, gains, {**settings.to_json(), "dt": 1.0 / settings.rate}, "network")
        # the adaptive law the followers run, resolved as they resolve it (the twin replays it)
        norm_fc = coupling_norm(scenario, gains)
        man["adaptation"] = adaptation_for(settings.adaptation_mode(), norm_fc, settings.adaptation_tau()).to_json()
        man["recorder"] = {"pid": os.getpid(), "host": socket.gethostname(), "flush_interval_s": flush_interval_s,
                           "queue_cap": queue_cap, "lag_bound_s": RECORDER_LAG_BOUND_S}
        if launched_ns is not None:  # when the launcher started this process (tvf record --launched-ns)
            man["recorder"]["launched_ns"] = int(launched_ns)
        # the impairment profile of the run: given (the lab's netem), else the in-process one
        imp = settings.impairment
        man["impairment"] = impairment if impairment is not None else (
            {"backend": "in-process", **imp.to_json()} if imp.active() else {"backend": "none"})
        # a restarted recorder (or a second one on the same --out) writes the run's next part and
        # never overwrites what an earlier one kept; read_run merges the parts
        path, part = next_part_path(out)
        if part:
            log.warning("recorder: %s already holds a recording; writing part %d of the run to %s", out, part, path)
        man["part"] = {"index": part, "run_file": Path(out).name}
        # open the file first: an unwritable path fails before anything joins the swarm
        self.writer = RunWriter(path, man, flush_interval_s=flush_interval_s)
        # Keep every GIL hold short: Zenoh's receive thread (the intake callback) waits for it, and
        # behind it the senders' reliable publishers. A short switch interval, and no full
        # garbage collections over the writer's many objects (collected here, before the drain
        # thread is real-time: a full pass over a forked launcher's heap is no short hold).
        sys.setswitchinterval(0.0005)
        gc.collect()
        gc.freeze()
        gc.set_threshold(700, 10, 1_000_000)
        # --live: the same channels over Foxglove's WebSocket protocol, from this process; started
        # before anything here is real-time, so the SDK's threads keep the normal policy
        self.live: LiveServer | None = None
        if settings.live is not None:
            self.live = LiveServer(settings.live, f"tvf_mesh {self.swarm}")
            self.writer.tee = self.live.log
        self.session = open_session(settings.net)
        self.loop = asyncio.get_running_loop()
        # stamped and queued on Zenoh's receive thread (raised to --net-priority below, above the
        # drain thread): the intake, the stamps and the drop policy keep going while the writer
        # waits for the CPU, so what is waiting is always counted in the lag and bounded by the cap.
        # (A polling thread at the drain thread's priority starved with it on a saturated host:
        # samples then waited in Zenoh's own queue, unstamped, unbounded and unseen by the lag.)
        self.realtime = False  # set below, once the declarations are made
        self.boosted = False  # the drain thread at RECORDER_BOOST_PRIORITY (behind)
        self._prio_lock = threading.Lock()  # the drain thread and the receive thread both set it
        self._drain_tid = threading.get_native_id()  # this thread runs the drain loop
        self.inbox = BoundedInbox(self.session, self.keys.recorded, cap=queue_cap,
                                  on_rx=settings.realtime != "off" and settings.net_priority > 0,
                                  telemetry_age_s=TELEMETRY_DROP_AGE_S, obs_age_s=OBS_DROP_AGE_S,
                                  behind_s=BOOST_LAG_S, on_behind=self._behind_from_rx)
        self.alive = Liveliness(self.session, self.keys.alive_all, self.loop, self._member)
        self.token = self.session.liveliness().declare_token(self.keys.alive("recorder"))
        # real-time after the declarations (threads Zenoh starts for them would inherit the policy),
        # then Zenoh's threads at the agents' network priority
        self.boosts = 0
        self.boosts_from_rx = 0  # of which the receive thread raised (the drain thread could not run)
        self.boosted_s = 0.0
        self._boost_t0 = 0.0
        self.realtime = recorder_realtime(settings.realtime)
        self.net_threads: NetThreads | None = net_threads(self.realtime, settings)
        self.decoder = Decoder(self.keys, scenario.dynamics.n)
        g = scenario.graph
        self.sink = RecordSink(self.writer, self.decoder, self.swarm,
                               builder_for(self.swarm, g.followers, g.leader, g.edges, scenario.report.position))
        self.stop = asyncio.Event()
        self.started_ns = time.time_ns()
        self.drain_max_s = 0.0
        self.failure: RecordingError | None = None  # a write failed (disk full...): stop, keep the file
        # figures: the run's, and the current second's (written as tvf.RecorderStats)
        self.taken = 0  # samples taken from the queue (accepted or rejected)
        self.written = 0  # the messages they carried (an observer log carries a few ticks' samples)
        # CPU time of the drain thread spent decoding, writing and flushing them (thread time: being
        # preempted by the agents' real-time threads is not the recorder's cost)
        self.busy_s = 0.0
        self.lag_max_s = 0.0
        self.queue_max = 0
        self.stats_seq = 0
        self._sec: dict[str, float] = {"taken": 0, "msgs": 0, "busy_s": 0.0, "wall_s": 0.0, "lag_max_s": 0.0, "queue_max": 0}
        self._sec_main_cpu = time.thread_time()
        self._sec_start = time.monotonic()
        self._sec_cpu = time.process_time()
        self._sec_received = 0
        self._costs: list[float] = []  # per-second mean cost, us
        self._warned_at: float | None = None
        self._warned_dropped = 0

    # compatibility: the sink holds what the recorder heard
    @property
    def epoch(self) -> dict[str, Any] | None:
        return self.sink.epoch

    @property
    def heard(self) -> set[int]:
        return self.sink.heard

    @property
    def final_seen(self) -> set[int]:
        return self.sink.final_seen

    def _member(self, key: str, up: bool) -> None:
        log.info("recorder: %s %s", key, "joined" if up else "left")

    def lag_s(self, now_ns: int | None = None) -> float:
        """now - the receive time of the oldest sample not on disk yet (waiting, or written and not
        flushed): what a kill -9 now would lose; 0 when everything received is on disk."""
        now = time.time_ns() if now_ns is None else now_ns
        oldest = self.writer.unflushed_oldest_log_ns
        items = self.inbox.items
        if items:
            with contextlib.suppress(IndexError):  # the polling thread only appends
                rx = items[0][2]
                oldest = rx if oldest is None or rx < oldest else oldest
        return 0.0 if oldest is None else max(0.0, (now - oldest) / 1e9)

    def drain(self, budget_s: float | None = DRAIN_BUDGET_S) -> int:
        """Write waiting samples for at most ``budget_s`` (None: all of them; shorter while raised);
        returns how many."""
        if budget_s is not None and self.boosted:
            budget_s = BOOST_DRAIN_BUDGET_S
        if self.failure is not None:
            self.inbox.items.clear()
            return 0
        t0 = time.perf_counter()
        c0 = time.thread_time()
        items = self.inbox.items
        write = self.sink.write
        n = 0
        msgs = 0
        try:
            while items:
                key, payload, rx = items.popleft()
                msgs += write(key, payload, rx)
                n += 1
                if budget_s is not None and not n & 31 and time.perf_counter() - t0 >= budget_s:
                    break
            self.writer.maybe_flush()
        except RecordingError as e:
            self.failure = e
            log.error("recorder: %s; stopping the recording. %s keeps every chunk written before (%d "
                      "messages; read it with tvf report, or tvf recover)", e, self.writer.path,
                      self.writer.message_count)
            self.stop.set()
        took = time.perf_counter() - t0
        if took > self.drain_max_s:
            self.drain_max_s = took
        cpu = time.thread_time() - c0
        self.taken += n
        self.written += msgs
        self.busy_s += cpu
        sec = self._sec
        sec["taken"] += n
        sec["msgs"] += msgs
        sec["busy_s"] += cpu
        sec["wall_s"] += took
        return n

    def observe(self) -> None:
        """After a drain: the lag and queue figures, warnings, and once a second the statistics."""
        lag = self.lag_s()
        q = len(self.inbox.items)
        self._boost(lag)
        sec = self._sec
        sec["lag_max_s"] = max(sec["lag_max_s"], lag)
        sec["queue_max"] = max(sec["queue_max"], q, self.inbox.queue_max)
        self.inbox.queue_max = q
        self.lag_max_s = max(self.lag_max_s, lag)
        self.queue_max = max(self.queue_max, int(sec["queue_max"]))
        dropped = sum(self.inbox.dropped.values())
        now = time.monotonic()
        if (lag > RECORDER_LAG_BOUND_S or dropped > self._warned_dropped) and (
                self._warned_at is None or now - self._warned_at >= WARN_INTERVAL_S):
            self._warned_at = now
            self._warned_dropped = dropped
            log.warning("recorder: falling behind: lag %.2f s (bound %.1f s: a kill -9 now would lose that much), "
                        "%d samples waiting (cap %d), dropped %s; %.1f us per message, CPU %.2f s",
                        lag, RECORDER_LAG_BOUND_S, q, self.inbox.cap, dict(self.inbox.dropped),
                        sec["busy_s"] / max(1, sec["msgs"]) * 1e6, time.process_time())
        if now - self._sec_start >= STATS_INTERVAL_S:
            self.write_stats(now, lag, q)

    def _boost(self, lag: float) -> None:
        """Raise the drain thread while it is behind, lower it once caught up (sched)."""
        if not self.realtime or RT_GUARD.demotions:
            return
        want = lag > BOOST_LAG_S if not self.boosted else lag >= UNBOOST_LAG_S
        if want == self.boosted:
            return
        try:
            if not self._set_boost(want):
                return  # the receive thread raised it meanwhile
        except OSError as e:
            log.warning("recorder: could not change the drain thread's priority: %s", e)
            return
        if want:
            log.info("recorder: lag %.2f s: drain thread raised to SCHED_FIFO %d until caught up", lag,
                     RECORDER_BOOST_PRIORITY)
        else:
            log.info("recorder: caught up (lag %.2f s): drain thread back at SCHED_FIFO %d", lag, RECORDER_PRIORITY)

    def _behind_from_rx(self, age_s: float) -> None:
        """On Zenoh's receive thread, the oldest waiting sample older than BOOST_LAG_S: raise the drain
        thread from here. Real-time agents and Zenoh threads above RECORDER_PRIORITY can take every
        cycle of a slow host, and then the drain thread never runs to see its own lag (Example 2 at
        loop 6.7 s: 61 s behind, raised only once the agents had stopped). It lowers itself once
        caught up (_boost)."""
        if self.boosted or not self.realtime or RT_GUARD.demotions:
            return
        with contextlib.suppress(OSError):  # the drain thread says so when it runs (_boost)
            if self._set_boost(True):
                self.boosts_from_rx += 1

    def _set_boost(self, want: bool) -> bool:
        """The drain thread at RECORDER_BOOST_PRIORITY (want) or RECORDER_PRIORITY, from either thread;
        False when it already was. Raises OSError when the scheduler refuses."""
        with self._prio_lock:
            if want == self.boosted:
                return False
            os.sched_setscheduler(self._drain_tid, os.SCHED_FIFO,
                                  os.sched_param(RECORDER_BOOST_PRIORITY if want else RECORDER_PRIORITY))
            self.boosted = want
            if want:
                self.boosts += 1
                self._boost_t0 = time.monotonic()
            else:
                self.boosted_s += time.monotonic() - self._boost_t0
            return True

    def boosted_total_s(self) -> float:
        return self.boosted_s + (time.monotonic() - self._boost_t0 if self.boosted else 0.0)

    def write_stats(self, now: float, lag: float, queue: int, final: bool = False) -> None:
        sec = self._sec
        wall = max(1e-9, now - self._sec_start)
        cpu = time.process_time()
        main_cpu = time.thread_time()  # observe() runs on the drain thread
        cost = sec["busy_s"] / sec["msgs"] * 1e6 if sec["msgs"] else None
        if cost is not None:
            self._costs.append(cost)
        dropped = dict(self.inbox.dropped)
        body = {
            "seq": self.stats_seq, "final": final, "lag_s": lag, "lag_max_s": max(sec["lag_max_s"], lag),
            "queue": queue, "queue_max": int(max(sec["queue_max"], queue)),
            "received_per_s": (sec["taken"] + queue - self._sec_received) / wall, "written_per_s": sec["msgs"] / wall,
            "cost_us": cost, "cost_wall_us": sec["wall_s"] / sec["msgs"] * 1e6 if sec["msgs"] else None,
            "drain_cpu_share": (main_cpu - self._sec_main_cpu) / wall, "dropped": dropped, "dropped_total": sum(dropped.values()),
            "cpu_s": cpu, "cpu_share": (cpu - self._sec_cpu) / wall, "rss_mb": _rss_mb(),
            "flushes": self.writer.flush_count, "realtime": self.realtime and RT_GUARD.demotions == 0,
            "boosted": self.boosted, "boosts": self.boosts, "boosts_from_rx": self.boosts_from_rx,
            "boosted_s": self.boosted_total_s(),
            "cpus": allowed_cpus(),  # where this process may run (tvf swarm --cpus spread: one)
        }
        self.stats_seq += 1
        self._sec = {"taken": 0, "msgs": 0, "busy_s": 0.0, "wall_s": 0.0, "lag_max_s": 0.0, "queue_max": 0}
        self._sec_main_cpu = main_cpu
        self._sec_start, self._sec_cpu, self._sec_received = now, cpu, queue
        if self.net_threads is not None:
            self.net_threads.scan()  # Zenoh starts threads as links come up
        try:
            ts = time.time_ns()
            self.writer.write(recorder_topic(self.swarm), "tvf.RecorderStats", body, ts, ts)
        except RecordingError as e:
            if self.failure is None:
                self.failure = e
                self.stop.set()

    async def _pause(self) -> None:
        # still behind: block briefly and go on; else wait for the next drain or the stop
        if self.inbox.items:
            await asyncio.sleep(BEHIND_SLEEP_S)
        else:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.stop.wait(), timeout=DRAIN_INTERVAL_S)

    async def run(self) -> None:
        while not self.stop.is_set():
            self.drain()
            self.observe()
            await self._pause()
        if self.failure is not None:
            return  # nothing more can be written: no point waiting for the agents' final statistics
        # a signal to the whole process group also stops the agents: their final statistics are
        # still on the way
        t0 = time.monotonic()
        while True:
            self.drain()
            self.observe()
            now = time.monotonic() - t0
            if not self.inbox.items and (now >= LINGER_MAX_S or (now >= LINGER_S and self.heard <= self.final_seen)):
                break
            if now >= 2 * LINGER_MAX_S:
                break
            await asyncio.sleep(BEHIND_SLEEP_S if self.inbox.items else DRAIN_INTERVAL_S)
        if not self.heard <= self.final_seen:
            log.warning("recorder: no final statistics from %s within %.1f s of the stop",
                        sorted(self.heard - self.final_seen), LINGER_MAX_S)

    def summary(self) -> dict[str, Any]:
        """The run's recorder figures for the final metadata."""
        costs = sorted(self._costs)
        return {
            "lag_max_s": self.lag_max_s, "lag_bound_s": RECORDER_LAG_BOUND_S, "queue_max": self.queue_max,
            "queue_cap": self.inbox.cap, "dropped": dict(self.inbox.dropped),
            "dropped_total": sum(self.inbox.dropped.values()), "taken": self.taken,
            "written": self.written,
            "cost_us_mean": self.busy_s / self.written * 1e6 if self.written else None,
            "cost_us_median": costs[len(costs) // 2] if costs else None,
            "flushes": self.writer.flush_count, "flush_interval_s": self.writer._flush_interval_s,
            "cpu_s": time.process_time(), "rss_mb": _rss_mb(), "realtime": self.realtime,
            "boosts": self.boosts, "boosts_from_rx": self.boosts_from_rx, "boosted_s": self.boosted_total_s(),
            "rt_demotions": RT_GUARD.demotions,
            "receive_on_rx_thread": self.inbox.on_rx,
            "net_threads_raised": self.net_threads.raised if self.net_threads is not None else 0,
            "scenes": self.sink.scene.emitted if self.sink.scene is not None else 0,
            "live": ({"url": f"ws://{self.live.host}:{self.live.port}", "logged": self.live.logged}
                     if self.live is not None else None),
        }

    def close(self) -> None:
        if self.live is not None:
            self.writer.tee = None
            self.live.close()
        self.alive.close()
        self.inbox.close()
        undeclare(self.token)
        close_session(self.session)
        self.drain(None)  # whatever arrived before the session closed
        if self.failure is not None:
            try:
                self.writer.close()
            except RecordingError as e:
                log.error("recorder: %s (the file ends with its last complete chunk)", e)
            return
        self.write_stats(time.monotonic(), self.lag_s(), len(self.inbox.items), final=True)
        self.writer.write_metadata("tvf.recorder", {
            "pid": os.getpid(), "host": socket.gethostname(), "started_ns": self.started_ns,
            "stopped_ns": time.time_ns(), "accepted": self.decoder.accepted,
            "rejected": dict(self.decoder.rejected), "messages": self.writer.message_count,
            "drain_max_ms": self.drain_max_s * 1e3, **self.summary(),
            "members": [{"t_ns": t, "key": k, "alive": up} for t, k, up in self.alive.events], "final_stats_from": sorted(self.final_seen),
        })
        self.writer.close()
        log.info("recorder: %d messages in %s (%d rejected); lag max %.2f s, dropped %s, %.1f us per message",
                 self.writer.message_count, self.writer.path, sum(self.decoder.rejected.values()), self.lag_max_s,
                 dict(self.inbox.dropped), (self.busy_s / self.written * 1e6) if self.written else 0.0)


async def run_recorder(
    scenario: Scenario, gains: Gains, out: str | Path, settings: RunSettings, impairment: dict[str, Any] | None = None,
    launched_ns: int | None = None,
) -> int:
    stop = asyncio.Event()
    install_signals(stop)
    rec = Recorder(scenario, gains, out, settings, impairment=impairment, launched_ns=launched_ns)
    rec.stop = stop
    try:
        await rec.run()
    finally:
        rec.close()
    if rec.failure is not None:
        raise rec.failure  # the CLI prints it as `tvf record: error: ...` and exits 2
    return 0


__all__ = ["DROPPABLE", "RecordSink", "Recorder", "recorder_realtime", "run_recorder"]
