"""Link cuts of the lab at run time: `HOST:T0:DURATION` parsing, the netqueue schedule the lab
writes once it knows the epoch, and netqueue's reading of it (re-read on change, each change
applied once, in time order)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.conftest import TOPOLOGIES
from tvf_mesh.deploy.lab import (
    LinkCut,
    Netem,
    cut_changes,
    epoch_of_leader_log,
    impairment_profile,
    layout,
    parse_cut,
    queue_argv,
)
from tvf_mesh.deploy.netqueue import Change, QueueProfile, Schedule, write_schedule
from tvf_mesh.deploy.plan import make_plan
from tvf_mesh.errors import LabError
from tvf_mesh.model.topology import load_scenario

EX1 = TOPOLOGIES / "example1.toml"
EPOCH = 1_797_000_000_000_000_000


def test_parse_cut() -> None:
    assert parse_cut("leader:10:5") == LinkCut("leader", 10.0, 5.0)
    assert parse_cut("follower-3:2.5s:0.5s") == LinkCut("follower-3", 2.5, 0.5)
    for bad in ("leader:10", "leader:10:5:1", ":1:2", "leader:x:5", "leader:-1:5", "leader:1:0", "leader:1:inf"):
        with pytest.raises(LabError, match="--cut: expected HOST:T0:DURATION"):
            parse_cut(bad)


def test_the_schedule_of_a_cut_and_its_restore() -> None:
    plan = make_plan(load_scenario(EX1), "example1.toml")
    lay = layout(plan, "tvflab-7")
    q3, q0 = lay.host("follower-3").queue, lay.host("leader").queue
    own = {"follower-3": Netem(0.01, 0.002, 0.05)}
    got = cut_changes(lay, own, [LinkCut("follower-3", 10.0, 5.0), LinkCut("leader", 2.0, 0.5)], EPOCH)
    assert got == [
        Change(EPOCH + 2_000_000_000, QueueProfile(q0, 0, 0, 1.0)),
        Change(EPOCH + 2_500_000_000, QueueProfile(q0, 0, 0, 0.0)),  # no profile of its own: pass-through
        Change(EPOCH + 10_000_000_000, QueueProfile(q3, 10000, 2000, 1.0)),  # its delay and jitter stay
        Change(EPOCH + 15_000_000_000, QueueProfile(q3, 10000, 2000, 0.05)),
    ]
    argv = queue_argv(lay, {"leader": Netem()}, "/py", 5, "/s.json", "/sched.json")
    assert argv[argv.index("--schedule") + 1] == "/sched.json" and argv[-1] == QueueProfile(q0, 0, 0, 0.0).arg()
    prof = impairment_profile(plan, {}, Netem(), "queue", 0, [LinkCut("leader", 10.0, 5.0)])
    assert prof["cuts"] == [{"host": "leader", "from_t": 10.0, "duration_s": 5.0, "loss": 1.0}]
    assert "cuts" not in impairment_profile(plan, {}, Netem(), "queue", 0)


def test_the_epoch_from_the_leaders_log(tmp_path: Path) -> None:
    log = tmp_path / "leader.log"
    assert epoch_of_leader_log(log) is None
    log.write_text("2026-12-15 02:39:36,895 leader-0 INFO tvf_mesh.agents.runtime: leader 0: waiting\n")
    assert epoch_of_leader_log(log) is None
    with log.open("a") as f:
        f.write(f"2026-12-15 02:39:36,895 leader-0 INFO tvf_mesh.agents.runtime: leader 0: epoch {EPOCH} (t = 0 in "
                f"1.00 s), first tick 0\n")
    assert epoch_of_leader_log(log) == EPOCH


def test_netqueue_applies_each_change_once_in_order_and_rereads_the_file(tmp_path: Path) -> None:
    path = tmp_path / "schedule.json"
    s = Schedule(str(path))
    s.poll(0.0)  # no file yet: nothing to do
    assert s.todo == [] and s.wait_s(0) == Schedule.POLL_S
    cut, back = Change(2000, QueueProfile(3, 0, 0, 1.0)), Change(5000, QueueProfile(3, 0, 0, 0.0))
    write_schedule(str(path), [back, cut])
    s.poll(0.01)  # within the poll period (50 ms) of the last look: not read yet
    assert s.todo == []
    s.poll(1.0)
    assert s.todo == [cut, back]  # time order
    assert s.wait_s(1500) == pytest.approx(500 / 1e9)
    assert s.due(1999) == [] and s.due(2000) == [cut]
    # a rewrite keeps what was applied applied and adds what is new
    later = Change(9000, QueueProfile(4, 100, 0, 0.5))
    write_schedule(str(path), [cut, back, later])
    os.utime(path, ns=(1, 1))  # a different stamp even within the file system's time resolution
    s.poll(1.01)
    assert s.todo == [back]
    s.poll(2.0)
    assert s.todo == [back, later]
    assert s.due(10_000) == [back, later] and s.todo == []
    # a half-written or wrong file keeps the last good one
    path.write_text('{"changes": [{"at_ns": 1, "queue": 3}]')
    s.poll(3.0)
    path.write_text('{"changes": [{"at_ns": 1, "queue": 3, "delay_us": 0, "jitter_us": 0, "loss": 2}]}')
    s.poll(4.0)
    assert s.todo == [] and s.done == {(2000, 3), (5000, 3), (9000, 4)}


def test_change_validation() -> None:
    good = {"at_ns": 1, "queue": 3, "delay_us": 0, "jitter_us": 0, "loss": 1}
    assert Change.from_json(good) == Change(1, QueueProfile(3, 0, 0, 1.0))
    assert Change.from_json(Change(7, QueueProfile(1, 2, 3, 0.25)).to_json()) == Change(7, QueueProfile(1, 2, 3, 0.25))
    for bad in ({**good, "loss": 1.5}, {**good, "queue": "3"}, {**good, "at_ns": True}, {k: good[k] for k in list(good)[:4]},
                [good]):
        with pytest.raises(ValueError, match="expected"):
            Change.from_json(bad)
    assert QueueProfile.parse("3=0/0/1.0").loss == 1.0  # a cut: every packet dropped
