"""Machine pause probe: one process per CPU, pinned, SCHED_FIFO 99, sleeping 1 ms in a loop; records
every wake gap over 5 ms (wall start, gap in ms, that CPU's steal jiffies meanwhile).

Nothing in user space can keep a pinned SCHED_FIFO 99 thread from running for tens of ms, so a gap
here that coincides with a swarm-wide late tick is a pause of the machine (the hypervisor, or the
kernel), not of the swarm. Root only (SCHED_FIFO 99).

    python bench/pause_probe.py CPU SECONDS OUT.json    # run one per CPU, beside a swarm
"""

from __future__ import annotations

import json
import os
import sys
import time


def steal_jiffies(cpu: int) -> int:
    with open("/proc/stat") as f:
        for line in f:
            if line.startswith(f"cpu{cpu} "):
                return int(line.split()[8])
    return -1


def main() -> int:
    cpu, secs, out = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(99))
    gaps: list[list[float]] = []
    end_ns = time.time_ns() + int(secs * 1e9)
    prev = time.time_ns()
    st_prev = steal_jiffies(cpu)
    n = 0
    while prev < end_ns:
        time.sleep(0.001)
        now = time.time_ns()
        n += 1
        gap_ms = (now - prev) / 1e6
        if gap_ms > 5.0:
            gaps.append([prev / 1e9, round(gap_ms, 2), steal_jiffies(cpu) - st_prev])
        if n % 100 == 0:  # steal over the last ~0.1 s, plus the gap
            st_prev = steal_jiffies(cpu)
        prev = now
    with open(out, "w") as f:
        json.dump({"cpu": cpu, "wakes": n, "gaps": gaps}, f)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
