"""tests.hoststall: a failed attempt is measured once more only when its host explains it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from tests.hoststall import once_more_if_the_host_explains


def test_a_failure_the_host_explains_is_measured_once_more_and_must_then_pass(tmp_path: Path) -> None:
    tried: list[str] = []

    def body(work: Path, seen: dict[str, Any]) -> None:
        tried.append(work.name)
        seen["worst_window"] = {"host_explains": True, "common_stall_ms": 480.0}
        assert len(tried) == 2, "spoiled by the host"

    once_more_if_the_host_explains(body, tmp_path)
    assert tried == ["attempt-1", "attempt-2"]

    def always(work: Path, seen: dict[str, Any]) -> None:
        seen["worst_window"] = {"host_explains": True}
        raise AssertionError(f"fails at {work.name}")

    with pytest.raises(AssertionError, match="attempt-2"):  # a regression fails the second attempt too
        (tmp_path / "again").mkdir()
        once_more_if_the_host_explains(always, tmp_path / "again")


def test_a_failure_on_a_saturated_host_is_measured_once_more(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    tried: list[str] = []

    def body(work: Path, seen: dict[str, Any]) -> None:
        tried.append(work.name)
        seen["worst_window"] = {"host_explains": False, "saturated": True, "host_busy_fraction": 0.995}
        assert len(tried) == 2, "ratio 4.04 on a saturated host"

    once_more_if_the_host_explains(body, tmp_path)
    assert tried == ["attempt-1", "attempt-2"]
    assert "spent on a saturated host" in capsys.readouterr().out


@pytest.mark.parametrize("ww", [None, {"host_explains": False}, {"host_explains": False, "saturated": False}])
def test_a_failure_the_host_does_not_explain_fails_at_once(tmp_path: Path, ww: object) -> None:
    tried: list[str] = []

    def body(work: Path, seen: dict[str, Any]) -> None:
        tried.append(work.name)
        if ww is not None:
            seen["worst_window"] = ww
        raise AssertionError("a regression")

    with pytest.raises(AssertionError, match="a regression"):
        once_more_if_the_host_explains(body, tmp_path)
    assert tried == ["attempt-1"]


def test_a_run_is_held_to_the_saturated_bounds_only_on_a_slow_and_saturated_host(monkeypatch: pytest.MonkeyPatch) -> None:
    import tests.hoststall as hs

    speeds = iter([2.0, 1.0, 1.0, 1.0, 1.0, 3.0])  # before / after of three runs (the loop's slowdown)
    monkeypatch.setattr(hs, "loop_slowdown", lambda: next(speeds))
    saturated = {"host_busy": {"vm": {"mean": 0.97, "max_1s": 1.0}}, "hosts_saturated": ["vm"]}
    slow = hs.SlowHost()
    assert slow.judge(saturated) and slow.bound(0.995, 0.98) == 0.98 and "saturated host's bounds" in slow.why
    # a host of normal speed that the run saturated: a heavier product, held to the goal
    normal = hs.SlowHost()
    assert not normal.judge(saturated) and normal.bound(0.995, 0.98) == 0.995 and "goals" in normal.why
    # slow (measured after the run) but not saturated: the goal
    idle = hs.SlowHost()
    assert not idle.judge({"host_busy": {"vm": {"mean": 0.6, "max_1s": 0.9}}, "hosts_saturated": []})
    assert idle.bound(0.995, 0.98) == 0.995


def test_a_tail_is_held_to_its_goal_only_on_a_quiet_host(monkeypatch: pytest.MonkeyPatch) -> None:
    """unless_busy: the goal below 1.1x a normal day and 80 % busy, else the busy host's bound."""
    import tests.hoststall as hs

    speeds = iter([1.0, 1.0, 1.0, 1.0, 1.15, 1.0])
    monkeypatch.setattr(hs, "loop_slowdown", lambda: next(speeds))
    quiet = hs.SlowHost()
    quiet.judge({"host_busy": {"vm": {"mean": 0.6}}, "hosts_saturated": []})
    assert quiet.quiet and quiet.unless_busy(15.0, 40.0) == 15.0 and "busy host's" not in quiet.why
    busy = hs.SlowHost()
    busy.judge({"host_busy": {"vm": {"mean": 0.85}}, "hosts_saturated": []})
    assert not busy.quiet and busy.unless_busy(15.0, 40.0) == 40.0 and "busy host's" in busy.why
    slower = hs.SlowHost()  # 1.15x before the run, idle: not quiet either
    slower.judge({"host_busy": {"vm": {"mean": 0.5}}, "hosts_saturated": []})
    assert not slower.quiet and slower.unless_busy(15.0, 40.0) == 40.0


def test_the_loop_measures_this_host() -> None:
    from tests.hoststall import loop_slowdown

    s = loop_slowdown()
    assert 0.05 < s < 20.0, s  # a few tenths of a second of a plain loop on any host this suite runs on


@pytest.mark.parametrize("windows", [
    {"worst_window": {"host_explains": False, "saturated": False, "slow_host": True, "host_loop_ns": 260.0}},
    {"worst_window": {"host_explains": False, "saturated": False}, "startup_window": {"saturated": True}},
])
def test_a_slow_host_or_a_saturated_start_up_is_measured_once_more(tmp_path: Path, windows: dict[str, Any],
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from tests.hoststall import note_windows

    tried: list[str] = []

    def body(work: Path, seen: dict[str, Any]) -> None:
        tried.append(work.name)
        note_windows(seen, windows)
        assert len(tried) == 2, "tick CPU 310 us"

    once_more_if_the_host_explains(body, tmp_path)
    assert tried == ["attempt-1", "attempt-2"]
    out = capsys.readouterr().out
    assert ("spent on a slow host (worst second" in out) if "slow_host" in windows["worst_window"] else (
        "spent on a saturated host (start-up" in out), out
