"""Watch a run file being written: every second, how old the newest message on disk is.

    .venv/bin/python bench/recorder_lag_probe.py RUN.mcap [--seconds 40]

Reads the growing file with mcap's plain stream reader (every complete chunk), independent of
tvf_mesh.runfile.recording, and prints ``t  newest-on-disk age``: the recorder's lag as a kill -9 would see it.
"""

from __future__ import annotations

import argparse
import io
import os
import time
from pathlib import Path

from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk


def newest_log_ns(path: Path) -> tuple[int | None, int]:
    """(the newest log time of the agents' messages on disk, when the file was read): the
    recorder's own statistics, stamped when written, are left out."""
    data = path.read_bytes()
    read_ns = time.time_ns()  # parsing takes a while: the age is as of the read
    newest: int | None = None
    own: set[int] = set()
    try:
        for rec in StreamReader(io.BytesIO(data), emit_chunks=True).records:
            for m in breakup_chunk(rec) if isinstance(rec, Chunk) else [rec]:
                if isinstance(m, Channel) and m.topic.endswith("/recorder"):
                    own.add(m.id)
                elif isinstance(m, Message) and m.channel_id not in own and (newest is None or m.log_time > newest):
                    newest = m.log_time
    except Exception:  # the file ends mid-record: everything before it counts
        pass
    return newest, read_ns


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("path", type=Path)
    ap.add_argument("--seconds", type=float, default=40.0)
    ap.add_argument("--pid", type=int, help="the recorder's pid: also print its CPU share")
    a = ap.parse_args()
    t0 = time.monotonic()
    worst = 0.0
    tick = os.sysconf("SC_CLK_TCK")
    last_cpu: tuple[float, float] | None = None
    while time.monotonic() - t0 < a.seconds:
        time.sleep(1.0)
        if not a.path.exists():
            continue
        newest, read_ns = newest_log_ns(a.path)
        if newest is None:
            continue
        age = (read_ns - newest) / 1e9
        worst = max(worst, age)
        cpu = ""
        if a.pid:
            try:
                f = Path(f"/proc/{a.pid}/stat").read_text().rsplit(")", 1)[1].split()
                now = (time.monotonic(), (int(f[11]) + int(f[12])) / tick)
                if last_cpu is not None:
                    cpu = f"  recorder CPU {(now[1] - last_cpu[1]) / (now[0] - last_cpu[0]):.2f} of a core"
                last_cpu = now
            except (OSError, IndexError, ValueError):
                pass
        print(f"t {time.monotonic() - t0:6.1f} s  newest on disk {age:6.2f} s old{cpu}", flush=True)
    print(f"worst {worst:.2f} s")


if __name__ == "__main__":
    main()
