"""The guard against a spinning real-time thread (tvf_mesh.net.sched.RealtimeGuard), for real: a child
process arms it with a 0.1 s budget, and a thread of it raised to SCHED_FIFO spins without blocking
while the main thread waits in select on the signal wakeup fd (as an agent's event loop does).
The kernel's RLIMIT_RTTIME signal must put it (and every other real-time thread of the process) back
at the normal policy long before it would have stopped by itself. Runs in a child: the limit, the
handler and a spinning real-time thread must not touch the test process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

CHILD = r"""
import json, os, select, signal, threading, time
from tvf_mesh.net.sched import RealtimeGuard
guard = RealtimeGuard(budget_s=0.1, kill_s=5.0)
armed = guard.arm()
hooked = []
guard.on_demote.append(lambda: hooked.append(time.monotonic()))
out = {}
def spin():
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(5))
    t0 = time.monotonic()
    while os.sched_getscheduler(0) == os.SCHED_FIFO and time.monotonic() - t0 < 3.0:
        pass  # no blocking call: RLIMIT_RTTIME counts this
    out["spun_s"] = time.monotonic() - t0
    out["policy_after"] = os.sched_getscheduler(0)
# the main thread waits as an agent's loop does: in select on the signal wakeup fd, not asking for
# the GIL (a GIL request would make the spinner block for a moment, which resets the kernel's count)
r, w = os.pipe()
os.set_blocking(w, False)
signal.set_wakeup_fd(w)
th = threading.Thread(target=spin)
th.start()
while th.is_alive():
    select.select([r], [], [], 5.0)
    os.read(r, 64) if select.select([r], [], [], 0)[0] else None
print(json.dumps({"armed": armed, "demotions": guard.demotions, "threads": guard.threads_demoted,
                  "hooked": len(hooked), **out}))
"""


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root or CAP_SYS_NICE")
def test_a_spinning_realtime_thread_is_put_back_at_the_normal_policy() -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=60, cwd=ROOT, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["armed"] is True
    # demoted after the 0.1 s budget (the kernel checks at its 4 ms tick), far before the 3 s cap
    assert 0.09 <= out["spun_s"] < 1.5, out
    assert out["policy_after"] == os.SCHED_OTHER, out
    assert out["demotions"] == 1 and out["threads"] == 1 and out["hooked"] == 1, out
    assert "back at the normal policy" in r.stderr


def test_the_guard_is_refused_quietly_without_rlimit_rttime(monkeypatch: pytest.MonkeyPatch) -> None:
    import resource

    from tvf_mesh.net import sched
    monkeypatch.delattr(resource, "RLIMIT_RTTIME", raising=False)
    g = sched.RealtimeGuard()
    assert g.arm() is False and g.armed is False


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root or CAP_SYS_NICE")
def test_the_tick_thread_steps_under_the_ticks_for_its_statistics_and_back() -> None:
    """set_own_fifo changes the calling thread only, and only from the priority it expects: a
    thread the guard demoted is not raised again."""
    import threading

    from tvf_mesh.net.sched import STATS_PRIORITY, TICK_PRIORITY, set_own_fifo

    out: dict[str, object] = {}

    def tick_thread() -> None:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(TICK_PRIORITY))
        out["down"] = set_own_fifo(STATS_PRIORITY, TICK_PRIORITY)
        out["at"] = os.sched_getparam(0).sched_priority
        out["up"] = set_own_fifo(TICK_PRIORITY, STATS_PRIORITY)
        out["back"] = os.sched_getparam(0).sched_priority
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # as the guard demotes
        out["demoted_up"] = set_own_fifo(TICK_PRIORITY, STATS_PRIORITY)
        out["policy"] = os.sched_getscheduler(0)

    th = threading.Thread(target=tick_thread)
    th.start()
    th.join(10)
    assert out == {"down": True, "at": STATS_PRIORITY, "up": True, "back": TICK_PRIORITY, "demoted_up": False,
                   "policy": os.SCHED_OTHER}, out
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # the test's own thread untouched
