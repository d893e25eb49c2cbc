"""Run a command on an emulated slow host: one SCHED_DEADLINE spinner per CPU takes SHARE of every
PERIOD, above every real-time and normal task, as a hypervisor's steal or a busy neighbour would.

    sudo .venv/bin/python bench/slow_host.py 0.5 -- ./dev test
    sudo .venv/bin/python bench/slow_host.py 0.5 --period-ms 2 -- .venv/bin/python -m pytest tests/system/test_lab_cut.py

For reproducing, on a fast day, the slow hours at which this VM runs the suite 3-5 times slower
(docs/benchmarks.md). Calibrated against those hours by the figures they produced, not by the loop:
the plain loop of 20 M additions (1.1 s that day) took 3.9-4.2 s at 0.65 of 2 ms, 2.0 s at 0.6 of
2 ms, 1.85 s at 0.6 of 1 ms, 2.6 s at 0.7 of 1 ms (not 1 / (1 - SHARE): the kernel holds a deadline
task to its budget only so finely), while the networked runs slow more, since a task woken inside a
spinner's slice waits up to SHARE * PERIOD. At 0.45 (2 ms) the lab cut,
the secure routed swarm, the router restart and the recorder kills passed with the goals' bounds
(the lab 87 % busy); at 0.55 the lab was saturated (99.99 % busy) and lost 10-15 % of the samples
of its uncut links, harsher than the slowest CI run on record (97 % busy, 0.994). Needs root (a
deadline task); the spinners die with this process (PR_SET_PDEATHSIG)."""

from __future__ import annotations

import argparse
import ctypes
import os
import signal
import struct
import subprocess
import sys

SCHED_DEADLINE = 6
SYS_SCHED_SETATTR = 314  # x86_64
PR_SET_PDEATHSIG = 1


def _spin(share: float, period_ns: int) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    # struct sched_attr: size, policy, flags, nice, priority, runtime, deadline, period
    attr = ctypes.create_string_buffer(struct.pack("IIQiIQQQ", 48, SCHED_DEADLINE, 0, 0, 0, int(period_ns * share),
                                                   period_ns, period_ns))
    if libc.syscall(SYS_SCHED_SETATTR, 0, attr, 0) != 0:
        err = ctypes.get_errno()
        print(f"slow_host: sched_setattr(SCHED_DEADLINE) failed: {os.strerror(err)} (needs root; the kernel's "
              "deadline admission needs share below /proc/sys/kernel/sched_rt_runtime_us / sched_rt_period_us)",
              file=sys.stderr)
        os._exit(2)
    while True:
        pass


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0], usage="%(prog)s SHARE [--period-ms MS] -- COMMAND ...")
    ap.add_argument("share", type=float, help="the share of every CPU taken, 0 < share < 0.95")
    ap.add_argument("--period-ms", type=float, default=2.0, help="the spinners' period (default 2 ms)")
    args = sys.argv[1:] if argv is None else argv
    cut = args.index("--") if "--" in args else len(args)
    a = ap.parse_args(args[:cut])  # the command follows "--" (its own options are not ours)
    cmd = args[cut + 1:]
    if not 0.0 < a.share < 0.95 or not cmd:
        ap.error(f"expected a share in (0, 0.95) and a command after --, got share {a.share} and command {cmd}")
    spinners = []
    for _ in range(os.cpu_count() or 1):
        pid = os.fork()
        if pid == 0:
            _spin(a.share, int(a.period_ms * 1e6))
        spinners.append(pid)
    try:
        return subprocess.call(cmd)
    finally:
        for pid in spinners:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)


if __name__ == "__main__":
    raise SystemExit(main())
