"""The zygote of `tvf swarm` (tvf_mesh.agents.launch.fork_child): real forked processes.

The fork happens in a fresh driver interpreter, as in the launcher: this test process may hold
Zenoh's threads from earlier tests, and a fork keeps only the calling thread."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from tests.conftest import ROOT, TOPOLOGIES, scenario_and_gains
from tvf_mesh.agents.launch import fork_child
from tvf_mesh.errors import AgentError
from tvf_mesh.model.design import gains_to_json

DRIVER = """
import json, sys
from pathlib import Path
from tvf_mesh.agents.launch import fork_child
argv, log = json.loads(sys.argv[1]), Path(sys.argv[2])
p = fork_child(argv, log)
print(p.pid, flush=True)
print(p.wait(timeout=60), flush=True)
"""


def _driver(argv: list[str], log: Path) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-c", DRIVER, json.dumps(argv), str(log)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _topology(tmp: Path) -> tuple[Path, Path]:
    topo = tmp / "t.toml"
    topo.write_text((TOPOLOGIES / "example1.toml").read_text().replace(
        'name = "example1"', f'name = "zygote_{os.getpid()}_{time.monotonic_ns() % 10**8}"', 1))
    gains = tmp / "g.json"
    gains.write_text(json.dumps(gains_to_json(scenario_and_gains("example1")[1]), default=float))
    return topo, gains


def test_a_forked_recorder_looks_like_an_execd_one(tmp_path: Path) -> None:
    topo, gains = _topology(tmp_path)  # the recorder: a long-running child that needs no compiled code
    argv = [sys.executable, "-m", "tvf_mesh.cli", "record", str(topo), "--out", str(tmp_path / "r.mcap"), "--gains",
            str(gains), "--no-scouting", "--launched-ns", "1"]
    log = tmp_path / "record.log"
    d = _driver(argv, log)
    try:
        assert d.stdout is not None
        pid = int(d.stdout.readline())
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and b"joined" not in (log.read_bytes() if log.exists() else b""):
            time.sleep(0.05)
        assert b"joined" in log.read_bytes(), log.read_text()
        # exactly the argv an exec'd child has: /proc cmdline (NUL-separated), pgrep -f, comm
        assert Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[:-1] == [a.encode() for a in argv]
        found = subprocess.run(["pgrep", "-f", f"tvf_mesh.cli record {topo} .*--out {tmp_path}"], capture_output=True,
                               text=True)
        assert str(pid) in found.stdout.split()
        assert Path(f"/proc/{pid}/comm").read_text().strip() == Path(sys.executable).name[:15]
        assert os.getsid(pid) == pid  # its own session, as start_new_session had it
        status = dict(ln.split(":\t", 1) for ln in Path(f"/proc/{pid}/status").read_text().splitlines() if ":\t" in ln)
        assert int(status["SigBlk"], 16) == 0  # the launcher's blocked SIGINT/SIGTERM do not stay blocked
        fds = {int(f) for f in os.listdir(f"/proc/{pid}/fd")}
        assert {1, 2} <= fds
        assert os.readlink(f"/proc/{pid}/fd/1") == str(log)
        os.kill(pid, signal.SIGINT)  # finishes its file and exits 0, as an exec'd recorder does
        out, err = d.communicate(timeout=30)
        assert d.returncode == 0, err
        assert int(out.split()[-1]) == 0, log.read_text()
        assert (tmp_path / "r.mcap").stat().st_size > 0
    finally:
        if d.poll() is None:
            d.kill()
            d.communicate()


def test_a_forked_cli_error_exits_2_with_its_message_in_the_log(tmp_path: Path) -> None:
    topo, _ = _topology(tmp_path)
    log = tmp_path / "bad.log"
    d = _driver([sys.executable, "-m", "tvf_mesh.cli", "agent", str(topo), "--id", "99"], log)
    out, err = d.communicate(timeout=60)
    assert d.returncode == 0, err
    assert int(out.split()[-1]) == 2
    assert "tvf agent: error:" in log.read_text()
    assert out.split()[0].isdigit() and len(out.split()) == 2  # the launcher's own output stays its own


def test_only_the_cli_can_be_forked(tmp_path: Path) -> None:
    with pytest.raises(AgentError, match=r"tvf_mesh\.cli"):
        fork_child([sys.executable, "-c", "pass"], tmp_path / "x.log")


def test_command_time_is_when_the_process_started_not_when_asked() -> None:
    before = time.time_ns()
    r = subprocess.run([sys.executable, "-c", "import time\nfrom tvf_mesh.agents.launch import command_time_ns\n"
                        "time.sleep(1.5)\nprint(command_time_ns(), time.time_ns())"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60, check=True)
    started, asked = map(int, r.stdout.split())
    assert before - 20_000_000 <= started <= before + 1_000_000_000, (started - before) / 1e9  # 10 ms ticks
    assert asked - started >= 1_400_000_000  # the import and the sleep came after


def test_startup_seconds_is_the_epoch_minus_the_command() -> None:
    from tvf_mesh.reports.netreport import startup_seconds
    from tvf_mesh.runfile.recording import RunData

    epoch = {"json": json.dumps({"epoch_ns": 5_500_000_000, "from": 0})}
    run = RunData(Path("r.mcap"), {"recorder": {"launched_ns": 1_000_000_000}}, {}, {}, metadata={"tvf.epoch": epoch})
    assert startup_seconds(run) == pytest.approx(4.5)
    # a restarted recorder's part holds the epoch; a recorder started by hand has no command time
    assert startup_seconds(replace(run, metadata={"tvf.epoch@r.1.mcap": epoch})) == pytest.approx(4.5)
    assert startup_seconds(replace(run, manifest={"recorder": {}})) is None
    assert startup_seconds(replace(run, metadata={})) is None
