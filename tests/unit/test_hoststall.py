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
