"""Recorder process: subscribes to everything of one swarm and writes it to an MCAP run file.

log_time = receive time (the Zenoh callback's wall clock), publish_time = the sender's send stamp.
Every message is decoded and validated like an agent would (garbage is counted, logged and not
recorded). The writer flushes at least once a second; SIGINT/SIGTERM finish the file.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any

from tvf_mesh.agents.runtime import RunSettings, install_signals
from tvf_mesh.design import Gains
from tvf_mesh.errors import RecordingError
from tvf_mesh.keys import SwarmKeys
from tvf_mesh.recording import RunWriter, next_part_path
from tvf_mesh.scenario import Scenario
from tvf_mesh.sim import manifest
from tvf_mesh.transport import Liveliness, PolledInbox, close_session, open_session, undeclare
from tvf_mesh.wire import Decoder, ObserverMsg, Rejection

log = logging.getLogger(__name__)

DRAIN_INTERVAL_S = 0.02
LINGER_S = 0.5
# ... and up to this long while an agent it heard from has not sent its final statistics yet: over a
# lossy link (the lab) a retransmitted last segment can take 0.3-0.7 s.
LINGER_MAX_S = 3.0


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


class Recorder:
    def __init__(
        self, scenario: Scenario, gains: Gains, out: str | Path, settings: RunSettings,
        flush_interval_s: float = 1.0, impairment: dict[str, Any] | None = None,
    ) -> None:
        self.sc = scenario
        self.keys = SwarmKeys(scenario.name)
        self.swarm = scenario.name
        self.settings = settings
        man = manifest(scenario, gains, {**settings.to_json(), "dt": 1.0 / settings.rate}, "network")
        man["recorder"] = {"pid": os.getpid(), "host": socket.gethostname()}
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
        self.session = open_session(settings.net)
        self.loop = asyncio.get_running_loop()
        self.inbox = PolledInbox(self.session, self.keys.everything)
        self.alive = Liveliness(self.session, self.keys.alive_all, self.loop, self._member)
        self.token = self.session.liveliness().declare_token(self.keys.alive("recorder"))
        self.decoder = Decoder(self.keys, scenario.dynamics.n)
        self.epoch: dict[str, Any] | None = None
        self.final_seen: set[int] = set()
        self.heard: set[int] = set()  # agents that sent telemetry or statistics
        self.stop = asyncio.Event()
        self.started_ns = time.time_ns()
        self.drain_max_s = 0.0
        self.failure: RecordingError | None = None  # a write failed (disk full...): stop, keep the file
        # Zenoh's receive threads need the GIL for the callback; while they wait, TCP backpressure
        # reaches the senders (whose reliable publishers then block). Keep every GIL hold short:
        # a short switch interval, and no full garbage collections over the writer's many objects.
        sys.setswitchinterval(0.0005)
        gc.collect()
        gc.freeze()
        gc.set_threshold(700, 10, 1_000_000)

    def _member(self, key: str, up: bool) -> None:
        log.info("recorder: %s %s", key, "joined" if up else "left")

    def _write(self, key: str, payload: bytes, rx: int) -> None:
        try:
            m = self.decoder.decode(key, payload)
        except Rejection:
            return
        w = self.writer
        if isinstance(m, ObserverMsg):
            w.write_observer(self.swarm, m.sender, {
                "id": m.sender, "inc": m.inc, "seq": m.seq, "t": m.t, "sent_ns": m.sent_ns, "w": m.w, "v": m.v,
            }, rx, m.sent_ns)
            return
        head = {"id": m.sender, "inc": m.inc, "seq": m.seq, "t": m.t, "sent_ns": m.sent_ns}
        if m.kind in ("tel", "stats"):
            self.heard.add(m.sender)
        if m.kind == "tel":
            w.write_telemetry(self.swarm, m.sender, {**head, **m.body}, rx, m.sent_ns)
        elif m.kind == "stats":
            w.write_stats(self.swarm, m.sender, {**head, **m.body}, rx, m.sent_ns)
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

    def drain(self) -> int:
        t0 = time.perf_counter()
        items = self.inbox.drain()
        if self.failure is not None:
            return 0
        for key, payload, rx in items:
            try:
                self._write(key, payload, rx)
            except RecordingError as e:
                self.failure = e
                log.error("recorder: %s; stopping the recording. %s keeps every chunk written before (%d "
                          "messages; read it with tvf report, or tvf recover)", e, self.writer.path,
                          self.writer.message_count)
                self.stop.set()
                break
        took = time.perf_counter() - t0
        if took > self.drain_max_s:
            self.drain_max_s = took
        return len(items)

    async def run(self) -> None:
        while not self.stop.is_set():
            self.drain()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.stop.wait(), timeout=DRAIN_INTERVAL_S)
        if self.failure is not None:
            return  # nothing more can be written: no point waiting for the agents' final statistics
        # a signal to the whole process group also stops the agents: their final statistics are
        # still on the way
        t0 = time.monotonic()
        while True:
            self.drain()
            now = time.monotonic() - t0
            if now >= LINGER_MAX_S or (now >= LINGER_S and self.heard <= self.final_seen):
                break
            await asyncio.sleep(DRAIN_INTERVAL_S)
        if not self.heard <= self.final_seen:
            log.warning("recorder: no final statistics from %s within %.1f s of the stop",
                        sorted(self.heard - self.final_seen), LINGER_MAX_S)

    def close(self) -> None:
        self.alive.close()
        self.inbox.close()
        undeclare(self.token)
        close_session(self.session)
        self.drain()  # whatever arrived before the session closed
        if self.failure is not None:
            try:
                self.writer.close()
            except RecordingError as e:
                log.error("recorder: %s (the file ends with its last complete chunk)", e)
            return
        self.writer.write_metadata("tvf.recorder", {
            "pid": os.getpid(), "host": socket.gethostname(), "started_ns": self.started_ns,
            "stopped_ns": time.time_ns(), "accepted": self.decoder.accepted,
            "rejected": dict(self.decoder.rejected), "messages": self.writer.message_count,
            "drain_max_ms": self.drain_max_s * 1e3,
            "members": [{"t_ns": t, "key": k, "alive": up} for t, k, up in self.alive.events], "final_stats_from": sorted(self.final_seen),
        })
        self.writer.close()
        log.info("recorder: %d messages in %s (%d rejected)", self.writer.message_count, self.writer.path,
                 sum(self.decoder.rejected.values()))


async def run_recorder(
    scenario: Scenario, gains: Gains, out: str | Path, settings: RunSettings, impairment: dict[str, Any] | None = None,
) -> int:
    stop = asyncio.Event()
    install_signals(stop)
    rec = Recorder(scenario, gains, out, settings, impairment=impairment)
    rec.stop = stop
    try:
        await rec.run()
    finally:
        rec.close()
    if rec.failure is not None:
        raise rec.failure  # the CLI prints it as `tvf record: error: ...` and exits 2
    return 0


__all__ = ["Recorder", "run_recorder"]
