"""Userspace netem: delay, jitter and Bernoulli loss of queued packets through netfilter's NFQUEUE.

For kernels built without sch_netem (this project's VMs: CONFIG_NET_SCH_NETEM is not set). The lab
sends every packet leaving an impaired host to a queue (`iptables ... -j NFQUEUE --queue-num K`);
this process holds each packet's verdict: DROP with the profile's loss probability, otherwise
ACCEPT once `delay ± jitter` (uniform, like netem's default) has passed since it was queued. The
payload stays in the kernel (copy mode META): only the packet id crosses to userspace.

Verdicts may be given in any order, so jitter reorders packets as netem's does. The process runs
SCHED_FIFO when permitted, so the release times hold within ~0.1 ms under load; a packet due within
RELEASE_SLACK_S (0.2 ms) of a wake-up goes with it, early by at most that.

Run as `python -m tvf_mesh.deploy.netqueue [--seed S] [--stats FILE] [--schedule FILE] K=DELAY_US/JITTER_US/LOSS
...` in the namespace whose iptables rules queue the packets; it stops on SIGINT/SIGTERM and then
writes the packets it saw and dropped per queue, and the profile changes it applied (each with the
time of the first packet queued after it), to FILE (JSON).

Profiles change at run time through the schedule (`--schedule FILE`): a JSON object
``{"changes": [{"at_ns": T, "queue": K, "delay_us": D, "jitter_us": J, "loss": P}, ...]}`` that may
be written (atomically: write and rename) or rewritten while netqueue runs; it is re-read within
50 ms of a change, and each change takes effect on packets queued from wall-clock time T (ns since
the Unix epoch) on, once. ``loss`` 1 cuts the link (the lab's ``cuts``).
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import json
import os
import random
import select
import signal
import socket
import struct
import sys
import time
from dataclasses import dataclass
from typing import Any

NETLINK_NETFILTER = 12
NFNL_SUBSYS_QUEUE = 3
NFQNL_MSG_PACKET, NFQNL_MSG_VERDICT, NFQNL_MSG_CONFIG = 0, 1, 2
NFQA_CFG_CMD, NFQA_CFG_PARAMS, NFQA_CFG_QUEUE_MAXLEN = 1, 2, 3
NFQA_PACKET_HDR, NFQA_VERDICT_HDR = 1, 2
NFQNL_CFG_CMD_BIND = 1
NFQNL_COPY_META = 1
NLM_F_REQUEST = 1
NLMSG_ERROR = 2
NF_DROP, NF_ACCEPT = 0, 1
QUEUE_MAXLEN = 20000
# A packet due within this much of a wake-up is released with it (early by at most this): packets
# come in clusters (each agent's tick sends its samples together), and a wake-up per packet cost
# ~50 us of CPU each on a busy 2-core host (23 % of a core for the lab at 10 ms / 5 %).
RELEASE_SLACK_S = 0.0002


@dataclass(frozen=True)
class QueueProfile:
    queue: int
    delay_us: int
    jitter_us: int
    loss: float

    def arg(self) -> str:
        return f"{self.queue}={self.delay_us}/{self.jitter_us}/{self.loss!r}"

    @staticmethod
    def parse(s: str) -> QueueProfile:
        try:
            q, rest = s.split("=", 1)
            d, j, p = rest.split("/")
            prof = QueueProfile(int(q), int(d), int(j), float(p))
        except ValueError:
            raise ValueError(f"queue profile: expected K=DELAY_US/JITTER_US/LOSS, got {s!r}") from None
        prof.check(repr(s))
        return prof

    def check(self, what: str) -> None:
        if not (0 <= self.queue < 65536 and self.delay_us >= 0 and self.jitter_us >= 0 and 0 <= self.loss <= 1):
            raise ValueError(f"queue profile: expected queue in [0, 65535], delays >= 0, loss in [0, 1], got {what}")


@dataclass(frozen=True)
class Change:
    """A scheduled profile: from wall-clock time `at_ns` on, `profile` holds for its queue."""

    at_ns: int
    profile: QueueProfile

    def to_json(self) -> dict[str, int | float]:
        p = self.profile
        return {"at_ns": self.at_ns, "queue": p.queue, "delay_us": p.delay_us, "jitter_us": p.jitter_us, "loss": p.loss}

    @staticmethod
    def from_json(obj: object) -> Change:
        def number(v: object, kind: Any) -> bool:
            return isinstance(v, kind) and not isinstance(v, bool)

        keys = ("at_ns", "queue", "delay_us", "jitter_us")
        if not (isinstance(obj, dict) and all(number(obj.get(k), int) for k in keys)
                and number(obj.get("loss"), int | float)):
            raise ValueError(f"schedule change: expected {{at_ns, queue, delay_us, jitter_us: integers, loss: "
                             f"a number}}, got {obj!r}")
        ch = Change(obj["at_ns"], QueueProfile(obj["queue"], obj["delay_us"], obj["jitter_us"], float(obj["loss"])))
        ch.profile.check(repr(obj))
        return ch


def write_schedule(path: str, changes: list[Change]) -> None:
    """Write a schedule atomically (a reader never sees half a file)."""
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump({"changes": [c.to_json() for c in changes]}, f)
    os.replace(tmp, path)


class Schedule:
    """The changes of a schedule file not yet applied, re-read when the file changes."""

    POLL_S = 0.05

    def __init__(self, path: str) -> None:
        self.path = path
        self.todo: list[Change] = []
        self.done: set[tuple[int, int]] = set()
        self._stamp: tuple[int, int] | None = None
        self._next_poll = 0.0

    def poll(self, mono_now: float) -> None:
        if mono_now < self._next_poll:
            return
        self._next_poll = mono_now + self.POLL_S
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return
        if (st.st_mtime_ns, st.st_size) == self._stamp:
            return
        try:
            with open(self.path) as f:
                raw = json.load(f)
            changes = [Change.from_json(c) for c in raw["changes"]]
        except (OSError, ValueError, KeyError, TypeError) as e:
            print(f"netqueue: schedule {self.path}: expected {{\"changes\": [...]}}, got: {e}; keeping the last one",
                  file=sys.stderr, flush=True)
            return
        self._stamp = (st.st_mtime_ns, st.st_size)
        self.todo = sorted((c for c in changes if (c.at_ns, c.profile.queue) not in self.done),
                           key=lambda c: c.at_ns)

    def due(self, wall_ns: int) -> list[Change]:
        out: list[Change] = []
        while self.todo and self.todo[0].at_ns <= wall_ns:
            c = self.todo.pop(0)
            self.done.add((c.at_ns, c.profile.queue))
            out.append(c)
        return out

    def wait_s(self, wall_ns: int) -> float:
        """How long the loop may sleep: until the next change, and at most one poll period."""
        nxt = (self.todo[0].at_ns - wall_ns) / 1e9 if self.todo else self.POLL_S
        return max(0.0, min(self.POLL_S, nxt))


def _msg(msg_type: int, res_id: int, attrs: list[tuple[int, bytes]], seq: int) -> bytes:
    body = struct.pack("=BBH", socket.AF_UNSPEC, 0, socket.htons(res_id))
    for a_type, payload in attrs:
        ln = 4 + len(payload)
        body += struct.pack("=HH", ln, a_type) + payload + b"\0" * ((4 - ln % 4) % 4)
    return struct.pack("=IHHII", 16 + len(body), (NFNL_SUBSYS_QUEUE << 8) | msg_type, NLM_F_REQUEST, seq, 0) + body


def _attrs(buf: bytes, off: int, end: int) -> dict[int, bytes]:
    out: dict[int, bytes] = {}
    while off + 4 <= end:
        ln, a_type = struct.unpack_from("=HH", buf, off)
        if ln < 4:
            break
        out[a_type & 0x7FFF] = buf[off + 4 : off + ln]
        off += (ln + 3) & ~3
    return out


def verdict(queue: int, packet_id: int, decision: int) -> bytes:
    """One NFQNL_MSG_VERDICT message (sequence 0: its acknowledgement, if any, is ignored)."""
    return _msg(NFQNL_MSG_VERDICT, queue, [(NFQA_VERDICT_HDR, struct.pack("!II", decision, packet_id))], 0)


def bind(sock: socket.socket, prof: QueueProfile, seq: int) -> None:
    sock.send(_msg(NFQNL_MSG_CONFIG, prof.queue, [(NFQA_CFG_CMD, struct.pack("!BBH", NFQNL_CFG_CMD_BIND, 0, 0))], seq))
    sock.send(_msg(NFQNL_MSG_CONFIG, prof.queue, [(NFQA_CFG_PARAMS, struct.pack("!IB", 0, NFQNL_COPY_META))], seq + 1))
    sock.send(_msg(NFQNL_MSG_CONFIG, prof.queue, [(NFQA_CFG_QUEUE_MAXLEN, struct.pack("!I", QUEUE_MAXLEN))], seq + 2))


def run(profiles: list[QueueProfile], seed: int, stats: str | None = None, schedule: str | None = None) -> int:
    by_queue = {p.queue: p for p in profiles}
    sched = Schedule(schedule) if schedule else None
    applied: dict[int, list[dict[str, int | float]]] = {p.queue: [] for p in profiles}
    first_after: dict[int, dict[str, int | float]] = {}  # queue -> its last change, until a packet comes
    rng = random.Random(seed)
    sock = socket.socket(socket.AF_NETLINK, socket.SOCK_RAW, NETLINK_NETFILTER)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    sock.bind((0, 0))
    for k, p in enumerate(profiles):
        bind(sock, p, 3 * k + 1)
    with contextlib.suppress(OSError):  # above the agents' tick threads (10): release times hold under load
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
    stop = False

    def on_signal(_sig: int, _frm: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    pending: list[tuple[float, int, int, int]] = []  # (release monotonic s, order, queue, packet id)
    out = bytearray()  # verdicts not yet sent: netlink takes several messages in one send

    def flush() -> None:
        if out:
            sock.send(out)
            out.clear()

    order = 0
    counts = {p.queue: [0, 0] for p in profiles}  # queued, dropped
    overruns = 0  # receives that failed with ENOBUFS: this process fell behind the kernel's queue messages
    sock.setblocking(False)
    print(f"netqueue: queues {[p.arg() for p in profiles]}", file=sys.stderr, flush=True)
    while not stop:
        now = time.monotonic()
        if sched is not None:
            sched.poll(now)
            for ch in sched.due(time.time_ns()):
                if ch.profile.queue not in by_queue:
                    print(f"netqueue: schedule: queue {ch.profile.queue} is not one of {sorted(by_queue)}; ignored",
                          file=sys.stderr, flush=True)
                    continue
                by_queue[ch.profile.queue] = ch.profile
                applied[ch.profile.queue].append({**ch.to_json(), "applied_ns": time.time_ns()})
                first_after[ch.profile.queue] = applied[ch.profile.queue][-1]
                print(f"netqueue: queue {ch.profile.queue} now {ch.profile.arg()}", file=sys.stderr, flush=True)
        # what is due within the slack goes now, all verdicts in one send: one wake-up and one
        # system call for a cluster of packets (the agents' ticks send theirs together)
        while pending and pending[0][0] <= now + RELEASE_SLACK_S:
            _, _, q, pid = heapq.heappop(pending)
            out += verdict(q, pid, NF_ACCEPT)
        flush()
        timeout = max(0.0, pending[0][0] - time.monotonic()) if pending else 0.2
        if sched is not None:
            timeout = min(timeout, sched.wait_s(time.time_ns()))
        try:
            ready, _, _ = select.select([sock], [], [], timeout)
        except InterruptedError:
            continue
        if not ready:
            continue
        while True:
            try:
                buf = sock.recv(1 << 16)
            except BlockingIOError:
                break
            except OSError:  # ENOBUFS: the kernel dropped some queue messages (and their packets); carry on
                overruns += 1
                break
            t_rx = time.monotonic()
            off = 0
            while off + 16 <= len(buf):
                ln, m_type = struct.unpack_from("=IH", buf, off)
                if ln < 16:
                    break
                if m_type == (NFNL_SUBSYS_QUEUE << 8) | NFQNL_MSG_PACKET:
                    q = socket.ntohs(struct.unpack_from("=H", buf, off + 18)[0])
                    hdr = _attrs(buf, off + 20, off + ln).get(NFQA_PACKET_HDR)
                    prof = by_queue.get(q)
                    if hdr is not None and prof is not None:
                        pid = struct.unpack_from("!I", hdr, 0)[0]
                        counts[q][0] += 1
                        if q in first_after:  # the host's first packet since the change (after a cut: TCP's)
                            first_after.pop(q)["first_packet_ns"] = time.time_ns()
                        if prof.loss > 0 and rng.random() < prof.loss:
                            counts[q][1] += 1
                            out += verdict(q, pid, NF_DROP)
                        else:
                            d = prof.delay_us + (rng.uniform(-prof.jitter_us, prof.jitter_us) if prof.jitter_us else 0.0)
                            heapq.heappush(pending, (t_rx + max(0.0, d) * 1e-6, order, q, pid))
                            order += 1
                elif m_type == NLMSG_ERROR:
                    err, seq = struct.unpack_from("=i", buf, off + 16)[0], struct.unpack_from("=I", buf, off + 28)[0]
                    if err != 0 and seq != 0:  # a failed bind (verdicts use seq 0: a late one is harmless)
                        print(f"netqueue: netlink error {err}: expected a bindable queue (root, NFQUEUE)",
                              file=sys.stderr, flush=True)
                        return 2
                off += (ln + 3) & ~3
        flush()  # the drops of what came in
    for _, _, q, pid in pending:  # let what is in flight go rather than strand it
        out += verdict(q, pid, NF_ACCEPT)
    flush()
    kernel = kernel_queue_drops()  # while the queues are bound: their lines go with the socket
    print("netqueue: " + ", ".join(f"queue {q}: {c[0]} packets, {c[1]} dropped" for q, c in counts.items())
          + f"; in the kernel {kernel or 'unknown'}, {overruns} receive overruns", file=sys.stderr, flush=True)
    sock.close()
    if stats:
        with open(stats, "w") as f:
            json.dump({str(q): {"packets": c[0], "dropped": c[1], "changes": applied[q],
                                "kernel": kernel.get(q), "overruns": overruns} for q, c in counts.items()}, f)
    return 0


def kernel_queue_drops(path: str = "/proc/net/netfilter/nfnetlink_queue") -> dict[int, dict[str, int]]:
    """queue -> the packets the kernel dropped on it without a verdict of ours, from the queues' own
    counters (this namespace's): ``queue_full`` (queue_dropped: the queue at its maximum length) and
    ``undelivered`` (user_dropped: its message to this process did not fit the socket, ENOBUFS).
    Loss the profile did not ask for; {} when the file cannot be read."""
    out: dict[int, dict[str, int]] = {}
    try:
        with open(path) as f:
            lines = f.read().splitlines()
    except OSError:
        return out
    for line in lines:
        w = line.split()
        if len(w) >= 7 and all(x.isdigit() for x in w[:7]):
            out[int(w[0])] = {"queue_full": int(w[5]), "undelivered": int(w[6])}
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m tvf_mesh.deploy.netqueue", description="userspace netem over NFQUEUE")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stats", metavar="FILE", help="write per-queue packet/drop counts (JSON) on exit")
    ap.add_argument("--schedule", metavar="FILE", help="timed profile changes (JSON, re-read when it changes)")
    ap.add_argument("queues", nargs="+", metavar="K=DELAY_US/JITTER_US/LOSS")
    args = ap.parse_args(argv)
    try:
        profiles = [QueueProfile.parse(a) for a in args.queues]
    except ValueError as e:
        print(f"netqueue: {e}", file=sys.stderr)
        return 2
    return run(profiles, args.seed, args.stats, args.schedule)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
