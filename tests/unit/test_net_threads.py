"""The network threads of a process with a real Zenoh session: found by name and raised to
SCHED_FIFO below the tick (the callback threads left alone), the calling thread left alone; the
observer callbacks on the receive thread. Runs in a child process: Zenoh's
runtime threads outlive a session, and raising them in the test process would change the timing
of every later test."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

# two sessions linked on a free loopback port: Zenoh's tx/rx threads start with the link
LINKED = r"""
import json, os, socket, threading, time
import zenoh
from tvf_mesh.net.transport import network_threads, on_receive_thread, raise_network_threads
with socket.socket() as k:
    k.bind(("127.0.0.1", 0))
    port = k.getsockname()[1]
def session(role, ep):
    cfg = zenoh.Config()
    cfg.insert_json5(role + "/endpoints", json.dumps([ep]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(cfg)
s = session("listen", f"tcp/127.0.0.1:{port}")
peer = session("connect", f"tcp/127.0.0.1:{port}")
"""

CHILD = LINKED + r"""
key = "tvf_test/net_threads/" + str(os.getpid())
got = threading.Event()
sub = s.declare_subscriber(key, lambda smp: got.set())
deadline = time.monotonic() + 10.0
while not got.is_set() and time.monotonic() < deadline:
    peer.put(key, b"x")
    got.wait(0.1)
assert got.is_set(), "no sample over the link"
done = set()
first = raise_network_threads(5, done)
again = raise_network_threads(5, done)
# the rescan of every second: a thread under another name is looked at twice, then never again
done2, passed2 = set(done), set()
scans = [raise_network_threads(5, done2, passed2), len(passed2)]
scans += [raise_network_threads(5, done2, passed2), len(passed2)]
settled = len(done2)
hold = threading.Event()
late = threading.Thread(target=hold.wait)
late.start()
scans += [raise_network_threads(5, done2, passed2), len(passed2), late.native_id in passed2, len(done2) - settled]
hold.set()
late.join()
def pol(tid):
    return [os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority]
print(json.dumps({"first": first, "again": again, "main": pol(threading.get_native_id()), "scans": scans,
                  "threads": {str(t): [n, *pol(t)] for t, n in network_threads().items()}}))
sub.undeclare()
peer.close()
s.close()
"""


def test_network_threads_are_raised_below_the_tick_and_the_caller_is_not() -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=60, cwd=ROOT, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    threads = out["threads"]
    names = [v[0] for v in threads.values()]
    # Zenoh's pools and zenoh-python's callback thread are all found
    for pool in ("tx-", "rx-", "net-"):
        assert any(n.startswith(pool) for n in names), names
    assert any("pyo3-closure" in n for n in names), names
    assert out["main"] == [os.SCHED_OTHER, 0]  # the caller keeps its policy
    assert out["again"] == 0  # each thread is raised once
    # with `passed` (NetThreads' rescan): the other threads (main, callback, ...) wait in passed
    # after one look, settle in done after the second, and a new thread is then the only one read
    r1, p1, r2, p2, r3, p3, late_passed, new_done = out["scans"]
    assert (r1, r2, r3) == (0, 0, 0) and p1 >= 2 and p2 == 0 and (p3, late_passed, new_done) == (1, True, 0), out["scans"]
    n_cb = sum("pyo3-closure" in n for n in names)
    if os.geteuid() == 0:  # permitted: Zenoh's at SCHED_FIFO 5, the callback threads left at the normal policy
        assert out["first"] == len(threads) - n_cb
        for name, policy, prio in threads.values():
            want = [os.SCHED_OTHER, 0] if "pyo3-closure" in name else [os.SCHED_FIFO, 5]
            assert [policy, prio] == want, threads
    else:  # refused: counted as not raised, the threads left as they were
        assert out["first"] == 0
        assert all(v[1] == os.SCHED_OTHER for v in threads.values()), threads


CHILD_ON_RX = LINKED + r"""
seen = {}
def probe(tag):
    def cb(smp):
        tid = threading.get_native_id()
        with open(f"/proc/self/task/{tid}/comm") as f:
            comm = f.read().strip()
        seen.setdefault(tag, []).append([comm, threading.current_thread().name, os.sched_getscheduler(0),
                                         os.sched_getparam(0).sched_priority])
    return cb
base = "tvf_test/on_rx/" + str(os.getpid())
subs = [s.declare_subscriber(base + "/rx", on_receive_thread(probe("rx"), True)),
        s.declare_subscriber(base + "/cb", on_receive_thread(probe("cb"), False))]
def send(n):
    deadline = time.monotonic() + 10.0
    while min(len(seen.get("rx", [])), len(seen.get("cb", []))) < n and time.monotonic() < deadline:
        peer.put(base + "/rx", b"x")
        peer.put(base + "/cb", b"x")
        time.sleep(0.05)
send(1)
raised = raise_network_threads(5, set())
seen.clear()
send(3)
print(json.dumps({"raised": raised, "seen": seen}))
for sb in subs:
    sb.undeclare()
peer.close()
s.close()
"""


def test_observer_callbacks_on_the_receive_thread_share_its_priority() -> None:
    """on_receive_thread(cb, True): the callback runs on Zenoh's rx thread (raised with it);
    False: on zenoh-python's callback thread, which stays at the normal policy."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-c", CHILD_ON_RX], capture_output=True, text=True, timeout=60, cwd=ROOT,
                       env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    rx, cb = out["seen"]["rx"], out["seen"]["cb"]
    assert len(rx) >= 3 and len(cb) >= 3, out
    assert all(c[0].startswith("rx-") for c in rx), rx
    assert all("pyo3-closure" in c[1] for c in cb), cb
    assert all(c[2:] == [os.SCHED_OTHER, 0] for c in cb), cb
    if os.geteuid() == 0:
        assert out["raised"] > 0
        assert all(c[2:] == [os.SCHED_FIFO, 5] for c in rx), rx
    else:
        assert all(c[2:] == [os.SCHED_OTHER, 0] for c in rx), rx


CHILD_KEPT = LINKED + r"""
import sys
from tvf_mesh.net.transport import keep_thread_state
KEEP = sys.argv[1] == "keep"
local = threading.local()  # its values live in the calling thread's Python state
calls, fresh, tids = [0], [0], set()
def cb(smp):
    if KEEP:
        keep_thread_state()
    calls[0] += 1
    tids.add(threading.get_ident())
    if not hasattr(local, "seen"):
        local.seen = True
        fresh[0] += 1
key = "tvf_test/kept/" + str(os.getpid())
sub = s.declare_subscriber(key, on_receive_thread(cb, True))
deadline = time.monotonic() + 10.0
while calls[0] < 20 and time.monotonic() < deadline:
    peer.put(key, b"x")
    time.sleep(0.02)
print(json.dumps({"calls": calls[0], "fresh": fresh[0], "threads": len(tids)}))
sub.undeclare()
peer.close()
s.close()
"""


def test_a_receive_thread_keeps_its_python_thread_state() -> None:
    """pyo3 gives each callback on a Zenoh thread a Python thread state of its own and destroys it
    after (an mmap, a munmap and a gettid a sample); keep_thread_state keeps the first for good."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = {}
    for mode in ("plain", "keep"):
        r = subprocess.run([sys.executable, "-c", CHILD_KEPT, mode], capture_output=True, text=True, timeout=60,
                           cwd=ROOT, env=env)
        assert r.returncode == 0, r.stderr[-2000:]
        out[mode] = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["plain"]["calls"] >= 20 and out["keep"]["calls"] >= 20, out
    assert out["plain"]["fresh"] == out["plain"]["calls"], out  # a new state every call
    assert out["keep"]["fresh"] == out["keep"]["threads"] <= 2, out  # one per receive thread
